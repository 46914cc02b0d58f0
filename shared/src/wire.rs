//! Messages between capture agent and host, serialised with postcard.
//!
//! Versioning: every wire type is a variant of [`Message`], and postcard encodes a variant by
//! its index. A changed type is therefore added as a new variant (`…V2`) **at the end**;
//! existing variants are never reordered, removed or changed, so old data stays readable.
//! [`PROTOCOL_VERSION`] is raised when a build starts sending new variants, which lets an
//! older peer refuse cleanly ([`crate::framing::ProtocolError::NewerVersion`]) instead of
//! failing on an unknown variant.

use alloc::string::String;
use alloc::vec::Vec;
use core::fmt;

use half::f16;
use serde::{Deserialize, Serialize};

use crate::camera::Calibration;
use crate::pose::mat4_from_rows;

/// Version of the message set this build sends and understands. 2 added [`LinkStatsV1`],
/// 3 [`HelloV2`] (the agent's session id), 4 [`SensorResponseV1`] and
/// [`ObservationFrameV2`] (frames as sensor codes), 5 [`CodesV1::PlanarZstd`].
pub const PROTOCOL_VERSION: u16 = 5;

/// One message on the wire (or in a recording), with the sender's protocol version and a
/// per-sender sequence number so the receiver can spot gaps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    /// Must stay the first field: decoders read it before the rest.
    pub protocol_version: u16,
    pub seq: u32,
    pub message: Message,
}

impl Envelope {
    /// An envelope stamped with this build's [`PROTOCOL_VERSION`].
    pub fn new(seq: u32, message: Message) -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            seq,
            message,
        }
    }
}

/// All wire types. Append new variants at the end only (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Message {
    HelloV1(HelloV1),
    CalibrationV1(CalibrationV1),
    EnvironmentFrameV1(EnvironmentFrameV1),
    ObservationFrameV1(ObservationFrameV1),
    PoseV1(PoseV1),
    ErrorV1(WireError),
    ByeV1,
    /// Since protocol version 2.
    LinkStatsV1(LinkStatsV1),
    /// Since protocol version 3: [`HelloV1`] with the agent's session id.
    HelloV2(HelloV2),
    /// Since protocol version 4: the radiance of every code of a camera's sensor.
    SensorResponseV1(SensorResponseV1),
    /// Since protocol version 4: an observation frame as sensor codes.
    ObservationFrameV2(ObservationFrameV2),
}

impl Message {
    /// The hello of either version, as the newest one (a [`HelloV1`] has no session id).
    pub fn hello(&self) -> Option<HelloV2> {
        match self {
            Self::HelloV1(h) => Some(HelloV2 {
                protocol_version: h.protocol_version,
                agent_name: h.agent_name.clone(),
                capabilities: h.capabilities,
                max_frame_bytes: h.max_frame_bytes,
                session_id: None,
            }),
            Self::HelloV2(h) => Some(h.clone()),
            _ => None,
        }
    }
}

/// First message from the agent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HelloV1 {
    pub protocol_version: u16,
    pub agent_name: String,
    pub capabilities: Capabilities,
    /// Largest framed payload (postcard bytes) the agent will send; the host sizes its
    /// [`crate::framing::FrameDecoder`] with it.
    pub max_frame_bytes: u32,
}

/// First message from the agent, since protocol version 3.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HelloV2 {
    pub protocol_version: u16,
    pub agent_name: String,
    pub capabilities: Capabilities,
    /// As in [`HelloV1`].
    pub max_frame_bytes: u32,
    /// Drawn at random when the agent starts streaming and sent again on every reconnect:
    /// the host's session belongs to the first id it hears, and a connection with another
    /// id is a stranger's. Not a secret (the link key is): it tells one agent run from
    /// another, so a restarted or second agent cannot join a session that is not its own.
    pub session_id: Option<u64>,
}

/// What the agent can do (a struct of bools rather than bit flags so it reads in logs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Capabilities {
    pub light_camera: bool,
    pub observation_camera: bool,
    pub pose: bool,
    pub f16_frames: bool,
    pub recording: bool,
}

/// Which of the two cameras.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum CameraRole {
    /// Fixed camera imaging the environment lighting.
    Light,
    /// Camera imaging the object.
    Observation,
}

/// Intrinsics of one camera.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationV1 {
    pub camera: CameraRole,
    pub calibration: Calibration,
    /// Row-major camera-to-object-frame transform for the fixed light camera (OpenGL camera
    /// axes, like nerfstudio); `None` for a moving camera, whose pose comes in [`PoseV1`].
    pub world_from_camera_rows: Option<[[f64; 4]; 4]>,
}

impl CalibrationV1 {
    /// `world_from_camera_rows` as a glam matrix.
    pub fn world_from_camera(&self) -> Option<glam::DMat4> {
        self.world_from_camera_rows.map(mat4_from_rows)
    }
}

/// Interleaved RGB pixel values, row-major from the top row; radiance = value · exposure_scale
/// (the scale travels beside the pixels in the frame). Serialised as little-endian byte
/// strings: 2 or 4 bytes a value, rather than postcard's per-element varints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PixelsV1 {
    F16 {
        #[serde(with = "f16_bytes")]
        values: Vec<f16>,
    },
    F32 {
        #[serde(with = "f32_bytes")]
        values: Vec<f32>,
    },
}

impl PixelsV1 {
    /// Number of values (3 per pixel).
    pub fn len(&self) -> usize {
        match self {
            Self::F16 { values } => values.len(),
            Self::F32 { values } => values.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear radiance of every value.
    pub fn to_radiance(&self, exposure_scale: f32) -> Vec<f32> {
        match self {
            Self::F16 { values } => crate::radiance::decode_f16_scaled(values, exposure_scale),
            Self::F32 { values } => values.iter().map(|v| v * exposure_scale).collect(),
        }
    }
}

/// One lat-long environment map from the light camera, in the [`crate::envmap`] convention.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvironmentFrameV1 {
    pub frame_index: u32,
    pub capture_time_micros: u64,
    pub width: u32,
    pub height: u32,
    pub pixels: PixelsV1,
    pub exposure_scale: f32,
    /// One bit per texel, texel index row·width + col, least significant bit first in each
    /// byte (see [`pack_mask`]); `None` means every texel is valid.
    pub valid_mask: Option<Vec<u8>>,
}

/// One image from the observation camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObservationFrameV1 {
    pub frame_index: u32,
    pub capture_time_micros: u64,
    pub width: u32,
    pub height: u32,
    pub pixels: PixelsV1,
    pub exposure_scale: f32,
}

/// The radiance of every code of one camera's sensor (linear, before the
/// frame's `radiance_scale`), sent once before that camera's frames of codes
/// and again after a reconnect. Entry c is code c's radiance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorResponseV1 {
    pub camera: CameraRole,
    #[serde(with = "f32_bytes")]
    pub radiance_per_code: Vec<f32>,
}

impl SensorResponseV1 {
    /// 2 to 65536 entries, every one finite and ≥ 0.
    pub fn validate(&self) -> Result<(), FrameValidationError> {
        let n = self.radiance_per_code.len();
        if !(2..=crate::codes::MAX_RESPONSE_ENTRIES).contains(&n)
            || !self
                .radiance_per_code
                .iter()
                .all(|v| v.is_finite() && *v >= 0.0)
        {
            return Err(FrameValidationError::BadResponse { entries: n });
        }
        Ok(())
    }
}

/// How a frame's codes travel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum CodesV1 {
    /// u16 little-endian codes, row-major within the region, channels interleaved.
    U16 {
        #[serde(with = "u8_bytes")]
        bytes: Vec<u8>,
    },
    /// The same codes after [`crate::codes::row_delta_encode`], compressed as one zstd frame.
    RowDeltaZstd {
        #[serde(with = "u8_bytes")]
        bytes: Vec<u8>,
    },
    /// Since protocol version 5: the same codes in the planar form of
    /// [`crate::codes::planar_encode`] (row deltas, zigzag, low bytes then high bytes),
    /// compressed as one zstd frame.
    PlanarZstd {
        #[serde(with = "u8_bytes")]
        bytes: Vec<u8>,
    },
}

/// One image from the observation camera as its sensor's codes, inside `region` only: the
/// agent leaves out the pixels the object cannot project into, and the host does not
/// observe there. Radiance = `radiance_per_code[code]` ([`SensorResponseV1`]) ·
/// `radiance_scale`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObservationFrameV2 {
    pub frame_index: u32,
    pub capture_time_micros: u64,
    /// The whole image's size (the camera's).
    pub width: u32,
    pub height: u32,
    pub region: crate::codes::PixelRegion,
    /// 1 (mono: R = G = B) or 3 (RGB).
    pub channels: u8,
    pub codes: CodesV1,
    /// Exposure and gain folded in (1 for a fixed exposure).
    pub radiance_scale: f32,
}

impl ObservationFrameV2 {
    /// Checks the size, the region, the channels and the scale, before any pixel is
    /// decoded; returns the number of codes the region holds.
    pub fn validate(&self) -> Result<usize, FrameValidationError> {
        texel_count(self.width, self.height)?;
        if !self.region.fits(self.width, self.height) {
            return Err(FrameValidationError::RegionOutside {
                region: self.region,
                width: self.width,
                height: self.height,
            });
        }
        if !matches!(self.channels, 1 | 3) {
            return Err(FrameValidationError::BadChannels(self.channels));
        }
        if !(self.radiance_scale.is_finite() && self.radiance_scale > 0.0) {
            return Err(FrameValidationError::BadExposureScale(self.radiance_scale));
        }
        let codes = self.region.pixels() * self.channels as usize;
        if let CodesV1::U16 { bytes } = &self.codes
            && bytes.len() != codes * 2
        {
            return Err(FrameValidationError::PixelCountMismatch {
                expected: codes,
                found: bytes.len() / 2,
            });
        }
        Ok(codes)
    }
}

/// Pose of the observation camera in the object frame at a capture time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseV1 {
    pub capture_time_micros: u64,
    /// Row-major camera-to-world (object frame), OpenGL camera axes, as nerfstudio.
    pub world_from_camera_rows: [[f64; 4]; 4],
    pub reprojection_error_px: f32,
    pub markers_used: u8,
}

impl PoseV1 {
    /// `world_from_camera_rows` as a glam matrix.
    pub fn world_from_camera(&self) -> glam::DMat4 {
        mat4_from_rows(self.world_from_camera_rows)
    }
}

/// The agent's counters since it started, sent now and then and before [`Message::ByeV1`],
/// so the host can log what the link could not carry. Counts are totals, not deltas, so a
/// lost report costs nothing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LinkStatsV1 {
    /// Agent clock when the counters were read.
    pub capture_time_micros: u64,
    pub observation_frames_captured: u64,
    /// Observation frames dropped because the link was slower than the camera.
    pub observation_frames_dropped: u64,
    pub light_frames_captured: u64,
    /// Light frames dropped for newer ones waiting behind them (the newest is never dropped).
    pub light_frames_superseded: u64,
    /// Small messages (poses) dropped because the link was down for long.
    pub other_messages_dropped: u64,
    /// Envelopes written to the link, this one excluded.
    pub messages_sent: u64,
    /// Times the link was opened again after failing.
    pub reconnects: u32,
}

/// An error reported by the agent.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct WireError {
    pub code: ErrorCode,
    pub detail: String,
}

/// Kinds of agent error (append only, like [`Message`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ErrorCode {
    VersionMismatch,
    FrameTooLarge,
    Corrupt,
    CameraLost,
    Internal,
}

impl fmt::Display for WireError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "agent error {:?}: {}", self.code, self.detail)
    }
}

#[cfg(feature = "std")]
impl std::error::Error for WireError {}

/// Why a frame's contents are inconsistent.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FrameValidationError {
    ZeroSize {
        width: u32,
        height: u32,
    },
    /// width·height·3 does not fit in memory.
    TooLarge {
        width: u32,
        height: u32,
    },
    PixelCountMismatch {
        expected: usize,
        found: usize,
    },
    /// The scale must be positive and finite.
    BadExposureScale(f32),
    MaskLengthMismatch {
        expected: usize,
        found: usize,
    },
    /// A sensor response must have 2 to 65536 finite, non-negative entries.
    BadResponse {
        entries: usize,
    },
    RegionOutside {
        region: crate::codes::PixelRegion,
        width: u32,
        height: u32,
    },
    /// Codes come 1 or 3 a pixel.
    BadChannels(u8),
}

impl fmt::Display for FrameValidationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ZeroSize { width, height } => write!(f, "frame size {width}x{height} is empty"),
            Self::TooLarge { width, height } => {
                write!(f, "frame size {width}x{height} is too large")
            }
            Self::PixelCountMismatch { expected, found } => write!(
                f,
                "frame has {found} pixel values, expected {expected} (width·height·3)"
            ),
            Self::BadExposureScale(s) => {
                write!(f, "exposure scale {s} is not positive and finite")
            }
            Self::MaskLengthMismatch { expected, found } => {
                write!(f, "valid mask has {found} bytes, expected {expected}")
            }
            Self::BadResponse { entries } => write!(
                f,
                "sensor response of {entries} entries: it needs 2 to 65536, each finite and >= 0"
            ),
            Self::RegionOutside {
                region,
                width,
                height,
            } => write!(
                f,
                "region {}x{} at ({}, {}) is empty or outside the {width}x{height} image",
                region.width, region.height, region.x, region.y
            ),
            Self::BadChannels(c) => write!(f, "{c} channels: codes come 1 or 3 a pixel"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for FrameValidationError {}

/// Number of texels, checking size and overflow.
fn texel_count(width: u32, height: u32) -> Result<usize, FrameValidationError> {
    if width == 0 || height == 0 {
        return Err(FrameValidationError::ZeroSize { width, height });
    }
    (width as usize)
        .checked_mul(height as usize)
        .filter(|n| n.checked_mul(3).is_some())
        .ok_or(FrameValidationError::TooLarge { width, height })
}

fn validate_pixels(
    width: u32,
    height: u32,
    pixels: &PixelsV1,
    exposure_scale: f32,
) -> Result<usize, FrameValidationError> {
    let texels = texel_count(width, height)?;
    if pixels.len() != texels * 3 {
        return Err(FrameValidationError::PixelCountMismatch {
            expected: texels * 3,
            found: pixels.len(),
        });
    }
    if !(exposure_scale.is_finite() && exposure_scale > 0.0) {
        return Err(FrameValidationError::BadExposureScale(exposure_scale));
    }
    Ok(texels)
}

impl EnvironmentFrameV1 {
    /// Checks pixel count = width·height·3, a positive finite scale, and the mask length.
    pub fn validate(&self) -> Result<(), FrameValidationError> {
        let texels = validate_pixels(self.width, self.height, &self.pixels, self.exposure_scale)?;
        if let Some(mask) = &self.valid_mask {
            let expected = texels.div_ceil(8);
            if mask.len() != expected {
                return Err(FrameValidationError::MaskLengthMismatch {
                    expected,
                    found: mask.len(),
                });
            }
        }
        Ok(())
    }

    /// Whether texel (col, row) is valid; out-of-range texels (or a short mask) are invalid.
    pub fn is_texel_valid(&self, col: u32, row: u32) -> bool {
        if col >= self.width || row >= self.height {
            return false;
        }
        match &self.valid_mask {
            None => true,
            Some(mask) => mask_bit(mask, row as usize * self.width as usize + col as usize),
        }
    }
}

impl ObservationFrameV1 {
    /// Checks pixel count = width·height·3 and a positive finite scale.
    pub fn validate(&self) -> Result<(), FrameValidationError> {
        validate_pixels(self.width, self.height, &self.pixels, self.exposure_scale).map(|_| ())
    }
}

/// Packs one bool per texel into the `valid_mask` layout (LSB first; unused bits 0).
pub fn pack_mask(valid: &[bool]) -> Vec<u8> {
    let mut out = alloc::vec![0u8; valid.len().div_ceil(8)];
    for (i, _) in valid.iter().enumerate().filter(|(_, v)| **v) {
        out[i / 8] |= 1 << (i % 8);
    }
    out
}

/// Bit `index` of a packed mask (false beyond its end).
pub fn mask_bit(mask: &[u8], index: usize) -> bool {
    mask.get(index / 8)
        .is_some_and(|b| b & (1 << (index % 8)) != 0)
}

/// Generates a serde adapter writing a `Vec` of fixed-size numbers as one little-endian
/// byte string (compact and fast in postcard); it also reads a sequence of bytes.
macro_rules! le_bytes_adapter {
    ($module:ident, $ty:ty, $size:expr, $to:expr, $from:expr) => {
        mod $module {
            use alloc::vec::Vec;
            use core::fmt;
            use serde::de::{Error, SeqAccess, Visitor};
            use serde::{Deserializer, Serializer};

            pub fn serialize<S: Serializer>(values: &[$ty], s: S) -> Result<S::Ok, S::Error> {
                let mut bytes = Vec::with_capacity(values.len() * $size);
                for v in values {
                    bytes.extend_from_slice(&$to(*v));
                }
                s.serialize_bytes(&bytes)
            }

            pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<$ty>, D::Error> {
                d.deserialize_bytes(LeVisitor)
            }

            struct LeVisitor;

            fn from_bytes<E: Error>(bytes: &[u8]) -> Result<Vec<$ty>, E> {
                if bytes.len() % $size != 0 {
                    return Err(E::invalid_length(bytes.len(), &LeVisitor));
                }
                Ok(bytes
                    .chunks_exact($size)
                    .map(|c| $from(c.try_into().expect("exact chunk")))
                    .collect())
            }

            impl<'de> Visitor<'de> for LeVisitor {
                type Value = Vec<$ty>;

                fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                    write!(f, "a byte string of little-endian {}-byte values", $size)
                }

                fn visit_bytes<E: Error>(self, v: &[u8]) -> Result<Self::Value, E> {
                    from_bytes(v)
                }

                fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
                    let mut bytes = Vec::new();
                    while let Some(b) = seq.next_element::<u8>()? {
                        bytes.push(b);
                    }
                    from_bytes(&bytes)
                }
            }
        }
    };
}

le_bytes_adapter!(
    f16_bytes,
    half::f16,
    2,
    |v: half::f16| v.to_bits().to_le_bytes(),
    |b: [u8; 2]| half::f16::from_bits(u16::from_le_bytes(b))
);
/// Bytes as one byte string (postcard would otherwise write a sequence).
mod u8_bytes {
    use alloc::vec::Vec;
    use core::fmt;
    use serde::de::{SeqAccess, Visitor};
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(bytes: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(bytes)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        d.deserialize_bytes(BytesVisitor)
    }

    struct BytesVisitor;

    impl<'de> Visitor<'de> for BytesVisitor {
        type Value = Vec<u8>;

        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            write!(f, "a byte string")
        }

        fn visit_bytes<E: serde::de::Error>(self, v: &[u8]) -> Result<Self::Value, E> {
            Ok(v.to_vec())
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            let mut bytes = Vec::new();
            while let Some(b) = seq.next_element::<u8>()? {
                bytes.push(b);
            }
            Ok(bytes)
        }
    }
}
le_bytes_adapter!(
    f32_bytes,
    f32,
    4,
    |v: f32| v.to_le_bytes(),
    f32::from_le_bytes
);

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::camera::CameraModel;
    use alloc::string::ToString;
    use alloc::vec;

    pub(crate) fn sample_messages() -> Vec<Message> {
        let rows = [
            [1.0, 0.0, 0.0, 0.5],
            [0.0, 0.0, -1.0, 0.25],
            [0.0, 1.0, 0.0, 2.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        vec![
            Message::HelloV1(HelloV1 {
                protocol_version: PROTOCOL_VERSION,
                agent_name: "board-7 ✓".to_string(),
                capabilities: Capabilities {
                    light_camera: true,
                    observation_camera: true,
                    pose: false,
                    f16_frames: true,
                    recording: false,
                },
                max_frame_bytes: 1 << 24,
            }),
            Message::CalibrationV1(CalibrationV1 {
                camera: CameraRole::Light,
                calibration: Calibration {
                    model: CameraModel::OpenCvFisheye {
                        k1: 0.01,
                        k2: -0.002,
                        k3: 1e-4,
                        k4: -1e-5,
                    },
                    ..Calibration::pinhole(1024, 1024, 300.0, 300.5, 512.0, 511.5)
                },
                world_from_camera_rows: Some(rows),
            }),
            Message::CalibrationV1(CalibrationV1 {
                camera: CameraRole::Observation,
                calibration: Calibration {
                    model: CameraModel::OpenCv {
                        k1: -0.1,
                        k2: 0.02,
                        p1: 1e-3,
                        p2: -2e-3,
                    },
                    ..Calibration::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0)
                },
                world_from_camera_rows: None,
            }),
            Message::EnvironmentFrameV1(EnvironmentFrameV1 {
                frame_index: 3,
                capture_time_micros: 1_700_000_000_123_456,
                width: 4,
                height: 2,
                pixels: PixelsV1::F16 {
                    values: (0..24).map(|i| f16::from_f32(i as f32 * 0.5)).collect(),
                },
                exposure_scale: 0.25,
                valid_mask: Some(pack_mask(&[
                    true, false, true, true, false, true, true, true,
                ])),
            }),
            Message::ObservationFrameV1(ObservationFrameV1 {
                frame_index: u32::MAX,
                capture_time_micros: u64::MAX,
                width: 2,
                height: 1,
                pixels: PixelsV1::F32 {
                    values: vec![1.0, -2.5, 3e9, f32::MIN_POSITIVE, 0.0, 7.0],
                },
                exposure_scale: 1.0,
            }),
            Message::PoseV1(PoseV1 {
                capture_time_micros: 42,
                world_from_camera_rows: rows,
                reprojection_error_px: 0.31,
                markers_used: 12,
            }),
            Message::ErrorV1(WireError {
                code: ErrorCode::CameraLost,
                detail: "observation camera unplugged".to_string(),
            }),
            Message::ByeV1,
            Message::LinkStatsV1(LinkStatsV1 {
                capture_time_micros: 7_000_000,
                observation_frames_captured: 300,
                observation_frames_dropped: 17,
                light_frames_captured: 30,
                light_frames_superseded: 2,
                other_messages_dropped: 0,
                messages_sent: 1234,
                reconnects: 1,
            }),
            Message::HelloV2(HelloV2 {
                protocol_version: PROTOCOL_VERSION,
                agent_name: "board-7".to_string(),
                capabilities: Capabilities::default(),
                max_frame_bytes: 1 << 24,
                session_id: Some(0x0123_4567_89ab_cdef),
            }),
        ]
    }

    #[test]
    fn every_message_round_trips() {
        for (i, message) in sample_messages().into_iter().enumerate() {
            let env = Envelope::new(i as u32, message);
            let bytes = postcard::to_allocvec(&env).unwrap();
            let back: Envelope = postcard::from_bytes(&bytes).unwrap();
            assert_eq!(back, env);
            if let Message::EnvironmentFrameV1(f) = &back.message {
                f.validate().unwrap();
            }
            if let Message::ObservationFrameV1(f) = &back.message {
                f.validate().unwrap();
            }
        }
    }

    #[test]
    fn variant_indices_are_stable() {
        // postcard writes the variant index first: these numbers are the wire format.
        let msgs = sample_messages();
        let index = |m: &Message| postcard::to_allocvec(m).unwrap()[0];
        let expected = [0u8, 1, 1, 2, 3, 4, 5, 6, 7, 8];
        for (m, e) in msgs.iter().zip(expected) {
            assert_eq!(index(m), e, "{m:?}");
        }
        // Pixels are raw little-endian bytes: tag, length, then 2 bytes a value.
        let px = PixelsV1::F16 {
            values: vec![f16::ONE, f16::from_f32(-2.0)],
        };
        assert_eq!(
            postcard::to_allocvec(&px).unwrap(),
            [0, 4, 0x00, 0x3c, 0x00, 0xc0]
        );
        // An odd byte count is refused.
        assert!(postcard::from_bytes::<PixelsV1>(&[0, 3, 1, 2, 3]).is_err());
        // The forms of codes: tag, length, bytes; the planar form is the third.
        for (codes, tag) in [
            (CodesV1::U16 { bytes: vec![7] }, 0u8),
            (CodesV1::RowDeltaZstd { bytes: vec![7] }, 1),
            (CodesV1::PlanarZstd { bytes: vec![7] }, 2),
        ] {
            assert_eq!(postcard::to_allocvec(&codes).unwrap(), [tag, 1, 7]);
        }
    }

    #[test]
    fn validation() {
        let mut f = ObservationFrameV1 {
            frame_index: 0,
            capture_time_micros: 0,
            width: 2,
            height: 2,
            pixels: PixelsV1::F32 {
                values: vec![0.0; 12],
            },
            exposure_scale: 1.0,
        };
        f.validate().unwrap();
        f.width = 3;
        assert_eq!(
            f.validate(),
            Err(FrameValidationError::PixelCountMismatch {
                expected: 18,
                found: 12
            })
        );
        f.width = 0;
        assert!(matches!(
            f.validate(),
            Err(FrameValidationError::ZeroSize { .. })
        ));
        f.width = 2;
        f.exposure_scale = f32::NAN;
        assert!(matches!(
            f.validate(),
            Err(FrameValidationError::BadExposureScale(_))
        ));

        let mut e = EnvironmentFrameV1 {
            frame_index: 0,
            capture_time_micros: 0,
            width: 3,
            height: 3,
            pixels: PixelsV1::F16 {
                values: vec![f16::ZERO; 27],
            },
            exposure_scale: 1.0,
            valid_mask: None,
        };
        e.validate().unwrap();
        assert!(e.is_texel_valid(2, 2) && !e.is_texel_valid(3, 0));
        let mut valid = [true; 9];
        valid[4] = false;
        valid[8] = false;
        e.valid_mask = Some(pack_mask(&valid));
        e.validate().unwrap();
        assert!(e.is_texel_valid(0, 0) && !e.is_texel_valid(1, 1) && !e.is_texel_valid(2, 2));
        assert!(e.is_texel_valid(0, 2));
        e.valid_mask = Some(vec![0xff]);
        assert_eq!(
            e.validate(),
            Err(FrameValidationError::MaskLengthMismatch {
                expected: 2,
                found: 1
            })
        );
    }
}
