//! Getting recorded sessions into the host.
//!
//! [`capture`] reads and writes capture folders (format version 1, see
//! `shared/spec/capture-format.md`): `capture.json` plus the observation,
//! environment and ground-truth EXR files it names.
//! [`recording`] reads and writes recordings (the agent's framed stream in
//! a file); [`assembler`] turns the agent's messages into frames, for a
//! recording and a live link alike.
pub mod assembler;
pub mod capture;
pub mod recording;
