//! Getting recorded sessions into the host.
//!
//! [`capture`] reads and writes capture folders (format version 1, see
//! `shared/spec/capture-format.md`): `capture.json` plus the observation,
//! environment and ground-truth EXR files it names.
//! [`recording`] reads and writes recordings (the agent's framed stream in
//! a file); [`assembler`] turns the agent's messages into frames, for a
//! recording and a live link alike, and [`codes`] frames of sensor codes
//! (protocol 4) into radiance.
//!
//! All three entrances check what comes in by one set of rules: the
//! observation camera by `Calibration::validate`, poses by
//! `rhocap_shared::pose::check_world_from_camera_rows`, image sizes against
//! the camera and the caps of [`crate::image`] before anything is allocated
//! (`entrances` tests each rule at each entrance).
pub mod assembler;
pub mod capture;
pub mod codes;
#[cfg(test)]
mod entrances;
pub mod recording;
pub mod source;
