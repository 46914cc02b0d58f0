//! Camera sources: every way frames reach the agent, behind one trait.
//!
//! A source knows its cameras (role, calibration, response model) up front
//! and then yields timestamped items: raw frames in a camera's pixel format,
//! or — replaying a recording — frames that are already radiance (or the
//! recorded frames of codes, re-sent as they are), and poses.
//! What happens to a frame next (linearisation, the light camera's lat-long
//! map) is [`crate::process`]'s, the same for every source.
//!
//! - [`replay`]: a recording file (`rhocap record` or `--record`), at its
//!   timestamps or as fast as possible.
//! - [`v4l2`]: a V4L2 device (the device part behind the `v4l` feature);
//!   its pixel formats are in [`pixel`], usable without a device.
//! - [`genicam`]: a GenICam device through Aravis (feature `aravis`),
//!   including Aravis's fake camera.
//! - [`sensor_sim`]: a simulated 12-bit RGB camera filming a replay's
//!   observation frames (the device path without a device).
//! - [`merge`]: several sources as one (a device for one camera, a replay
//!   for the other and the poses), in capture-time order.

pub mod genicam;
pub mod merge;
pub mod pixel;
pub mod replay;
pub mod select;
pub mod sensor_sim;
pub mod v4l2;

use crate::linearise::Response;
use rhocap_shared::wire::{CalibrationV1, CameraRole, ObservationFrameV2, PixelsV1, PoseV1};
use std::path::PathBuf;

/// One camera of a source.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraInfo {
    pub role: CameraRole,
    /// Intrinsics (and, for the fixed light camera, its placement): sent to
    /// the host in the handshake. `None` where the host needs none (a
    /// replayed light camera, whose frames are lat-long already).
    pub calibration: Option<CalibrationV1>,
    /// How codes become radiance; `None` when frames arrive as radiance
    /// (a replay of frames of codes: their recorded table).
    pub response: Option<Response>,
}

/// What a source yields.
#[derive(Clone, Debug, PartialEq)]
pub enum SourceItem {
    Frame(RawFrame),
    /// The observation camera's pose at a capture time (replayed; marker
    /// tracking is a later step of the agent issue).
    Pose(PoseV1),
}

/// One frame as the camera delivered it, with its capture time.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    pub role: CameraRole,
    pub frame_index: u32,
    pub capture_time_micros: u64,
    pub width: u32,
    pub height: u32,
    pub pixels: FramePixels,
    /// The exposure the frame was taken at, where the rig states or the
    /// camera reports it: folded into the frame's radiance scale by
    /// [`crate::process`]. `None`: the response's radiance as it is.
    pub exposure: Option<FrameExposure>,
}

/// A frame's exposure time and gain: radiance = linearised codes ÷
/// (exposure in seconds × gain).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameExposure {
    pub exposure_micros: f64,
    /// A factor (1 = no amplification), whatever unit the camera uses.
    pub gain: f64,
}

impl FrameExposure {
    /// What the linearised codes are multiplied by; `None` unless exposure
    /// and gain are finite and positive.
    pub fn radiance_scale(&self) -> Option<f32> {
        let k = 1e6 / (self.exposure_micros * self.gain);
        (self.exposure_micros > 0.0 && self.gain > 0.0 && k.is_finite() && (k as f32) > 0.0)
            .then_some(k as f32)
    }
}

/// How a camera's exposure is known (the rig file's `exposure`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ExposureSetting {
    /// Stated: every frame is stamped with it; the camera is not changed.
    Fixed(FrameExposure),
    /// Read from the camera with every frame (GenICam `ExposureTime` and
    /// `Gain`, V4L2 `exposure_time_absolute`).
    PerFrame {
        /// How the camera's `Gain` reads (GenICam; SFNC says dB).
        gain_unit: GainUnit,
        /// The gain factor where the camera reports none (V4L2, whose
        /// `gain` control has no unit).
        gain: f64,
    },
}

/// What a GenICam `Gain` value is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GainUnit {
    /// Decibels: factor = 10^(dB / 20).
    Decibel,
    /// A factor.
    Factor,
}

impl GainUnit {
    pub fn factor(self, value: f64) -> f64 {
        match self {
            Self::Decibel => 10f64.powf(value / 20.0),
            Self::Factor => value,
        }
    }
}

impl RawFrame {
    /// A frame of codes in `format` with rows packed (no padding), at
    /// index and time 0: what the bench and the tests feed the processor.
    pub fn packed(
        role: CameraRole,
        format: pixel::PixelFormat,
        width: u32,
        height: u32,
        bytes: Vec<u8>,
    ) -> Self {
        Self {
            role,
            frame_index: 0,
            capture_time_micros: 0,
            width,
            height,
            pixels: FramePixels::Codes {
                format,
                stride_bytes: format.row_bytes(width),
                bytes,
            },
            exposure: None,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum FramePixels {
    /// Sensor codes in a pixel format; rows `stride_bytes` apart.
    Codes {
        format: pixel::PixelFormat,
        stride_bytes: usize,
        bytes: Vec<u8>,
    },
    /// Linear RGB radiance, ready for the link (a replayed recording).
    Radiance {
        pixels: PixelsV1,
        exposure_scale: f32,
        valid_mask: Option<Vec<u8>>,
    },
    /// An observation frame of sensor codes as a recording holds it (a
    /// replay): it goes on the link unchanged, region and compression
    /// included; the host decodes it through the camera's recorded
    /// response ([`Response::Recorded`]), sent once per connection.
    Recorded(ObservationFrameV2),
}

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("no V4L2 device {path}{hint}")]
    NoDevice { path: PathBuf, hint: &'static str },
    #[error("{what}: this rhocap-agent was built without it; rebuild with `--features {feature}`")]
    NotBuilt { what: String, feature: &'static str },
    #[error("{name}: cannot open: {reason}")]
    Open { name: String, reason: String },
    /// The camera went away (unplugged, file cut, driver error) mid-stream.
    #[error("{name}: the camera disappeared after {frames} frames: {reason}")]
    Lost {
        name: String,
        frames: u64,
        reason: String,
    },
    #[error("{name}: {reason}")]
    Format { name: String, reason: String },
    /// `per-frame` exposure on a camera that cannot report it.
    #[error("{name}: cannot read its exposure: {reason}")]
    Exposure { name: String, reason: String },
    #[error("source `{0}`: expected replay:FILE, v4l2:/dev/videoN or aravis:ID")]
    BadSpec(String),
}

/// A camera source. `next_item` blocks until the camera has something;
/// `Ok(None)` is a clean end (a replay's last frame).
pub trait CameraSource: Send {
    /// For messages: `replay:path`, `v4l2:/dev/video0`.
    fn name(&self) -> &str;
    fn cameras(&self) -> &[CameraInfo];
    fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError>;
    /// Whether [`SourceItem::Pose`]s come from this source (a replay's
    /// recorded poses); a [`merge::MergedSource`] takes them from the
    /// first source that has them.
    fn yields_poses(&self) -> bool {
        false
    }
}

/// Which kind of source a `--source` argument names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SourceSpec {
    Replay(PathBuf),
    V4l2(PathBuf),
    /// An Aravis device id, or `fake`.
    Aravis(String),
}

impl std::str::FromStr for SourceSpec {
    type Err = SourceError;
    fn from_str(s: &str) -> Result<Self, SourceError> {
        match s.split_once(':') {
            Some(("replay", p)) if !p.is_empty() => Ok(Self::Replay(p.into())),
            Some(("v4l2", p)) if !p.is_empty() => Ok(Self::V4l2(p.into())),
            Some(("aravis", id)) if !id.is_empty() => Ok(Self::Aravis(id.into())),
            _ => Err(SourceError::BadSpec(s.to_owned())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_specs_parse() {
        assert_eq!(
            "replay:/tmp/a.rhorec".parse::<SourceSpec>().unwrap(),
            SourceSpec::Replay("/tmp/a.rhorec".into())
        );
        assert_eq!(
            "v4l2:/dev/video3".parse::<SourceSpec>().unwrap(),
            SourceSpec::V4l2("/dev/video3".into())
        );
        assert_eq!(
            "aravis:fake".parse::<SourceSpec>().unwrap(),
            SourceSpec::Aravis("fake".into())
        );
        for bad in ["replay:", "usb:/dev/x", "file"] {
            let e = bad.parse::<SourceSpec>().unwrap_err();
            assert!(e.to_string().contains("replay:FILE"), "{e}");
        }
    }
}
