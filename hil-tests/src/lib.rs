//! Helpers for the hardware-in-the-loop tests live in tests/.
