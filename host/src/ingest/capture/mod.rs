//! Capture folders, format version 1 (`shared/spec/capture-format.md`).
//!
//! [`read_capture`] parses `DIR/capture.json` into a [`Capture`]: problems
//! with the capture as a whole (no `capture.json`, wrong `format`, a newer
//! `version`, a bad `observation_camera`, ...) are a [`CaptureError`]; a bad
//! *frame entry* (malformed matrix, time going backwards, no environment...)
//! is recorded in [`Capture::rejected`] and skipped. Images are read lazily,
//! one frame at a time, by [`Capture::load_frame`], whose [`FrameError`]s are
//! again per frame. [`CaptureWriter`] writes a folder that this reader reads
//! back to the same values.
//!
//! Every message names the file and the field or frame, e.g.
//! `capture.json: frames[3].transform_matrix: expected 4 rows of 4 finite numbers`.
//!
//! Conventions (from the spec): `transform_matrix` is row-major
//! camera-to-world with OpenGL camera axes, converted with
//! [`mat4_from_rows`](rhocap_shared::pose::mat4_from_rows); `environment.world_from_environment` is a 4×4 rotation
//! (read into a [`DMat3`]); paths are relative to the capture folder.
//!
//! Paths are confined to the capture folder: an absolute path, a `..` that
//! climbs out of it, or a path that resolves outside it through a symbolic
//! link is refused, naming the field (for a frame's images, the frame is
//! rejected). Images are checked from their EXR header (size within the caps
//! of [`crate::image`], the observation camera's size, 2:1 for environments)
//! before their pixels are read. The rules for the camera and the poses are
//! shared with recordings and the live link: [`Calibration::validate`] and
//! [`rhocap_shared::pose::check_world_from_camera_rows`].
//!
//! One file per concern: `parse` (capture.json and its validation), `load`
//! (a frame's images), `env_cache` (environment images shared between
//! frames), `write` ([`CaptureWriter`]) and `checks` (the rules the reader,
//! the loader and the writer share, so that what is written reads back).

mod checks;
mod env_cache;
#[cfg(test)]
mod fixtures;
mod load;
mod parse;
mod write;

pub use checks::PathRefusal;
pub use env_cache::EnvCache;
pub use parse::read_capture;
pub use write::CaptureWriter;

use std::fmt;
use std::io;
use std::path::PathBuf;
use std::sync::Arc;

use glam::{DMat3, DMat4};
use rhocap_shared::camera::{Calibration, CameraError};
use rhocap_shared::pose::PoseError;
use serde_json::{Map, Value};

use crate::image::{ImageError, RgbImage};

/// Value of the top-level `"format"` key.
pub const FORMAT: &str = "rhocap-capture";
/// The format version this module reads and writes.
pub const VERSION: u64 = 1;
/// Name of the description file inside a capture folder.
pub const CAPTURE_FILE: &str = "capture.json";
/// Top-level key under which [`CaptureWriter::set_extra`] stores its object.
pub const EXTRA_KEY: &str = "rhocap_synth";
/// How far `world_from_environment` may be from a rotation (max deviation of
/// an entry of `RᵀR − I`, and of `det R − 1`).
pub const ENVIRONMENT_ROTATION_TOLERANCE: f64 = 1e-6;
/// The same for the rotation part of a frame's `transform_matrix`; looser
/// because poses from other tools are often printed with 6–7 digits. The
/// pose rule is shared with recordings and the live link
/// ([`rhocap_shared::pose`]).
pub const POSE_ROTATION_TOLERANCE: f64 = rhocap_shared::pose::ROTATION_TOLERANCE;

/// A parsed capture folder. Images are not loaded; see [`Capture::load_frame`].
#[derive(Clone, Debug, PartialEq)]
pub struct Capture {
    pub dir: PathBuf,
    /// `dir` joined with `mesh`, confined to `dir`. Not checked for existence
    /// here ([`crate::scene::Mesh::load_obj`] checks it is a regular file).
    pub mesh_path: PathBuf,
    pub observation_camera: Calibration,
    /// Maps environment directions to world; identity when absent.
    pub world_from_environment: DMat3,
    /// The valid frame entries, in file order (`time_secs` non-decreasing).
    pub frames: Vec<FrameEntry>,
    /// Entries of `frames` that were bad; skipped.
    pub rejected: Vec<FrameRejection>,
    /// `dir` joined with `ground_truth.albedo`, when given, confined to `dir`.
    /// Not checked for existence here.
    pub ground_truth_albedo: Option<PathBuf>,
    /// Unknown keys and other oddities that were ignored.
    pub warnings: Vec<String>,
    /// The object under [`EXTRA_KEY`] (`"rhocap_synth"`), empty when absent.
    pub extra: Map<String, Value>,
}

/// One valid entry of `capture.json`'s `frames`.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameEntry {
    /// Position in `capture.json`'s `frames` array.
    pub index: usize,
    pub time_secs: f64,
    /// Absolute (dir-joined) paths.
    pub observation: PathBuf,
    /// The frame's own environment, else the capture's `environment.image`.
    pub environment: PathBuf,
    /// Camera-to-world, OpenGL camera axes (x right, y up, looking along −z).
    pub world_from_camera: DMat4,
}

/// A frame entry that was skipped, and why (the reason names file and field).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRejection {
    pub index: usize,
    pub reason: String,
}

/// A frame with its images read and checked.
pub struct LoadedFrame {
    pub index: usize,
    pub time_secs: f64,
    pub observation: RgbImage,
    pub environment: Arc<RgbImage>,
    /// Share of the sphere (solid angle over 4π) the light camera did not
    /// see and the environment was filled in ([`crate::lighting::mask`]);
    /// 0 for capture folders, whose maps are whole.
    pub environment_masked_fraction: f64,
    /// The part of it in latitude bands with no valid texel at all, filled
    /// by extrapolation from the nearest band that has some.
    pub environment_extrapolated_fraction: f64,
    pub world_from_camera: DMat4,
    /// As [`crate::recon::Frame::observed_region`]: `None` for capture
    /// folders, whose images are whole.
    pub observed_region: Option<rhocap_shared::codes::PixelRegion>,
}

impl fmt::Debug for LoadedFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LoadedFrame")
            .field("index", &self.index)
            .field("time_secs", &self.time_secs)
            .field(
                "observation",
                &format_args!("{}x{}", self.observation.width, self.observation.height),
            )
            .field(
                "environment",
                &format_args!("{}x{}", self.environment.width, self.environment.height),
            )
            .field(
                "environment_masked_fraction",
                &self.environment_masked_fraction,
            )
            .field(
                "environment_extrapolated_fraction",
                &self.environment_extrapolated_fraction,
            )
            .field("world_from_camera", &self.world_from_camera)
            .finish()
    }
}

/// Errors about a capture as a whole (or a misuse of [`CaptureWriter`]).
/// The message always names the file, and the field where there is one.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("{path}: not found (a capture folder must contain {CAPTURE_FILE})")]
    Missing { path: PathBuf },
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{path}: not valid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error(
        "{path}: version: {found} is newer than this reader supports (version {VERSION}); \
         update rhocap to read this capture"
    )]
    NewerVersion { path: PathBuf, found: String },
    /// A missing or invalid field; `field` is its JSON path, e.g. `observation_camera.fl_x`.
    #[error("{path}: {field}: {reason}")]
    Field {
        path: PathBuf,
        field: String,
        reason: String,
    },
    /// `observation_camera` breaks a rule of [`Calibration::validate`].
    #[error("{path}: observation_camera: {source}")]
    Camera {
        path: PathBuf,
        #[source]
        source: CameraError,
    },
    /// A pose handed to [`CaptureWriter::add_frame`] is not rigid; `field`
    /// is `frames[N].transform_matrix`.
    #[error("{path}: {field}: {source}")]
    Pose {
        path: PathBuf,
        field: String,
        #[source]
        source: PoseError,
    },
    /// A path that would leave the capture folder; `field` names it.
    #[error("{path}: {field}: {source}")]
    Path {
        path: PathBuf,
        field: String,
        #[source]
        source: PathRefusal,
    },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error(transparent)]
    Image(#[from] ImageError),
}

/// A frame whose images could not be used. `path` is the offending file.
#[derive(Debug, thiserror::Error)]
#[error("frame {index} ({path}): {reason}")]
pub struct FrameError {
    pub index: usize,
    pub path: PathBuf,
    pub reason: String,
    /// The image error behind `reason`, when reading the EXR failed (shared:
    /// an environment's failure is cached and reported for every frame).
    #[source]
    pub source: Option<Arc<ImageError>>,
}
