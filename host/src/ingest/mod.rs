//! Getting recorded sessions into the host.
//!
//! [`capture`] reads and writes capture folders (format version 1, see
//! `shared/spec/capture-format.md`): `capture.json` plus the observation,
//! environment and ground-truth EXR files it names.
pub mod capture;
pub mod recording;
