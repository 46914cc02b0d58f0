//! What every entrance hands the frame loop: a [`FrameSource`] (frames in
//! time order with what is known about them up front) and the
//! [`Rejection`]s of frames it could not use. Capture folders, recordings
//! and the live link produce one; `pipeline` consumes it, so the type lives
//! here, below both.

use super::assembler::AssemblyError;
use super::capture::LoadedFrame;
use crate::eval::Patch;
use crate::image::RgbaImage;
use serde::{Deserialize, Serialize};

/// A frame that was not used, and why (names the file and frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rejection {
    pub frame: usize,
    pub reason: String,
}

/// One frame from a source: (index, the frame or why it is unusable).
pub type SourceFrame = (usize, Result<LoadedFrame, FrameError>);

/// Why a source's frame is unusable. The text names the file or the stream
/// and the frame; it is what the report's rejection says.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// A capture folder's frame whose images could not be used.
    #[error(transparent)]
    Capture(#[from] super::capture::FrameError),
    /// An observation of a recording or the live link that did not become
    /// a frame; `stream` names the stream.
    #[error("{stream}: {source}")]
    Assembly {
        stream: String,
        #[source]
        source: AssemblyError,
    },
}

/// Frames from anywhere (a capture folder, a recording, the live link),
/// with what is known about them up front.
pub struct FrameSource<'a> {
    /// Where the frames come from, for the report.
    pub name: String,
    pub camera: rhocap_shared::camera::Calibration,
    pub world_from_environment: glam::DMat3,
    /// Frames in time order: (index, the frame or why it is unusable).
    pub frames: Box<dyn Iterator<Item = SourceFrame> + 'a>,
    /// How many frames to expect (for progress).
    pub expected: usize,
    /// Frames already known to be bad.
    pub rejected: Vec<Rejection>,
    pub warnings: Vec<String>,
    pub truth: Option<RgbaImage>,
    pub patches: Option<Vec<Patch>>,
}

impl std::fmt::Debug for FrameSource<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameSource")
            .field("name", &self.name)
            .field("expected", &self.expected)
            .field("rejected", &self.rejected.len())
            .finish_non_exhaustive()
    }
}
