//! rhocap's wire protocol and the conventions both ends (capture agent and host) share.
//!
//! Everything here is pure computation: no I/O, no threads, `no_std` + `alloc`, so the very
//! same code runs on the capture board and on the host and the two can never disagree.
//!
//! - [`camera`]: intrinsic calibration (pinhole, OpenCV, OpenCV fisheye) with `project` /
//!   `unproject` in OpenGL camera axes.
//! - [`envmap`]: the lat-long environment map direction convention (Mitsuba 3 `envmap`).
//! - [`atlas`]: the texture-atlas texel convention (OBJ/OpenGL, v up).
//! - [`pose`]: row-major (nerfstudio `transform_matrix`) ↔ column-major (glam) matrices.
//! - [`radiance`]: per-frame scaled f16 encoding and the logarithmic sensor response.
//! - [`wire`]: the versioned postcard message types.
//! - [`codes`]: observation frames as sensor codes (region, row deltas), protocol 4.
//! - [`framing`]: COBS + CRC-32 stream framing with a resynchronising decoder.
//! - [`recording`]: the recording file format (header + the same framed stream).
//! - `secure` (feature `secure`): the link's Noise handshake and encrypted records.
#![cfg_attr(not(feature = "std"), no_std)]

extern crate alloc;

pub mod atlas;
pub mod camera;
pub mod codes;
pub mod envmap;
pub mod framing;
pub mod pose;
pub mod radiance;
pub mod recording;
#[cfg(feature = "secure")]
pub mod secure;
pub mod wire;
