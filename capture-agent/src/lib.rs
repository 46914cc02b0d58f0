//! The capture agent's library: what runs on the camera board between the
//! sensors and the link.
//!
//! - `source`: camera sources behind one trait (replay of a recording, V4L2)
//!   and the pixel formats they deliver.
//! - `linearise`: sensor codes → radiance, flagged ends, half floats with an
//!   exposure scale.
//! - `reparam`: fisheye → lat-long lookup table, masked where the lens does
//!   not see.
//! - `process`: a source's frame → the wire message, with both of the above.
//! - `link`: transports (TCP, serial, memory), the bounded send queue and the
//!   streaming loop with reconnects.
//! - `pose`: the observation camera's pose from AprilTag markers (detection,
//!   PnP over every marker seen, reprojection error), stamped with the frame's time.
//! - `bench`: per-frame cost and link throughput (`rhocap-agent bench`).
//! - `calibrate`: a camera's intrinsics from images of a printed AprilTag
//!   board (`rhocap-agent calibrate intrinsics`), and the calibration file.
//! - `rig`: the rig file (every camera's source, role, calibration,
//!   response and exposure; placement, markers, link) and `check`.

pub mod bench;
pub mod calibrate;
pub mod linearise;
pub mod link;
pub mod pose;
pub mod process;
pub mod reparam;
pub mod rig;
pub mod source;
pub mod wire_budget;
