//! A source's frame → the message that goes on the link: sensor codes are
//! unpacked and linearised, the light camera's fisheye becomes a masked
//! lat-long map in the object frame; frames that are radiance already (a
//! replay) pass through. Tables are built once, per camera, here; the
//! per-frame half-float table and the marker map come from the same
//! unpacked codes.
//!
//! An observation camera's codes go out as codes by default
//! ([`WireFormat::Codes`], protocol 4; planar since 5): [`ObservationFrameV2`]
//! with the codes of the region the object can project into, in the planar
//! form (row deltas, zigzag, byte planes) compressed with zstd; the host linearises them through the lineariser's
//! own table, sent once as [`SensorResponseV1`]
//! ([`FrameProcessor::sensor_response`]). A replay's recorded frames of
//! codes ([`FramePixels::Recorded`]) go out as they were recorded, with
//! the recorded table as that response. The region needs the frame's pose,
//! which marker tracking finds on the frame's marker map: so a frame is
//! processed in two steps, [`FrameProcessor::process_frame`] (codes and
//! marker map) and then [`Processed::into_message`] (with the pose).

use crate::linearise::{LineariseError, Lineariser, Response, encode_f16_scaled_fast};
use crate::pose::detect::Gray8;
use crate::reparam::LatLongTable;
use crate::source::{CameraInfo, FrameExposure, FramePixels, RawFrame};
use glam::{DMat4, DVec3};
use rhocap_shared::camera::Calibration;
use rhocap_shared::codes::{PixelRegion, planar_encode};
use rhocap_shared::wire::{
    CameraRole, CodesV1, EnvironmentFrameV1, Message, ObservationFrameV1, ObservationFrameV2,
    PixelsV1, SensorResponseV1, pack_mask,
};

#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error("{role:?} camera: {reason}")]
    Setup { role: CameraRole, reason: String },
    #[error("{role:?} frame {frame_index}: {source}")]
    Frame {
        role: CameraRole,
        frame_index: u32,
        #[source]
        source: LineariseError,
    },
    #[error("{role:?} frame {frame_index}: {reason}")]
    Mismatch {
        role: CameraRole,
        frame_index: u32,
        reason: String,
    },
    #[error("{role:?} frame {frame_index}: cannot compress its codes: {reason}")]
    Compress {
        role: CameraRole,
        frame_index: u32,
        reason: String,
    },
}

/// The light camera's lat-long map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LightMapOptions {
    /// Map width (height is half); the wire default is 256×128.
    pub width: u32,
    /// The lens's field of view from its axis.
    pub half_fov_radians: f64,
}

impl Default for LightMapOptions {
    fn default() -> Self {
        Self {
            width: crate::reparam::DEFAULT_WIDTH,
            half_fov_radians: 95f64.to_radians(),
        }
    }
}

/// How an observation camera's frames of codes go on the wire. Frames that
/// arrive as radiance (a replay) and light frames are not affected.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WireFormat {
    /// [`ObservationFrameV2`] (protocol 5): the region's codes in the
    /// planar form, zstd level [`CODES_ZSTD_LEVEL`]; radiance is the sensor
    /// response's entry for the code, exactly.
    #[default]
    Codes,
    /// [`ObservationFrameV1`]: RGB half floats with an exposure scale.
    F16,
}

impl std::str::FromStr for WireFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "codes" => Ok(Self::Codes),
            "f16" => Ok(Self::F16),
            _ => Err(format!("{s:?}: expected codes or f16")),
        }
    }
}

/// The zstd level of [`WireFormat::Codes`] (measured on the wire budget's
/// noisy 1.3 MP frame: level 3 makes the planar form 1.3 % smaller than
/// level 1 does, at over four times the time).
pub const CODES_ZSTD_LEVEL: i32 = 1;

/// The object's bounding sphere in the object (world) frame, metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectBounds {
    pub centre: DVec3,
    pub radius: f64,
}

impl std::str::FromStr for ObjectBounds {
    type Err = String;
    /// `X,Y,Z,R`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let v = s
            .split(',')
            .map(|p| p.trim().parse::<f64>())
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| format!("{s:?}: {e} (expected X,Y,Z,R in metres)"))?;
        let [x, y, z, r] = v[..] else {
            return Err(format!(
                "{s:?}: expected four numbers X,Y,Z,R (centre and radius, metres)"
            ));
        };
        if !v.iter().all(|v| v.is_finite()) || r <= 0.0 {
            return Err(format!(
                "{s:?}: the centre must be finite and the radius positive"
            ));
        }
        Ok(Self {
            centre: DVec3::new(x, y, z),
            radius: r,
        })
    }
}

/// Which pixels of an observation frame of codes are sent: those where the
/// object's bounding sphere can project, plus a margin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RegionOptions {
    pub bounds: ObjectBounds,
    /// Pixels added on every side of the sphere's projected bounding box
    /// (covers the motion since the pose when it is not the frame's own).
    pub margin_px: u32,
}

/// The default `--roi-margin-px`.
pub const DEFAULT_ROI_MARGIN_PX: u32 = 16;

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProcessOptions {
    pub light: LightMapOptions,
    pub wire: WireFormat,
    /// `None`: the whole frame.
    pub region: Option<RegionOptions>,
}

impl ProcessOptions {
    /// Today's half floats for every frame (the V1 path).
    pub fn f16(light: LightMapOptions) -> Self {
        Self {
            light,
            wire: WireFormat::F16,
            region: None,
        }
    }
}

/// Points on the sphere's outline that are projected: the polygon through
/// them circumscribes the outline, so nothing of the sphere falls outside.
const OUTLINE_SAMPLES: usize = 128;

/// The region of a `width`×`height` frame where `bounds` can be seen by a
/// camera of `calibration` at `world_from_camera` (OpenGL camera axes): the
/// bounding box of the sphere's projected outline, `margin_px` added on
/// every side, clipped to the image. The whole frame when the camera is
/// inside (or on) the sphere, when part of the sphere cannot be projected
/// (behind a pinhole camera, beyond the lens's view), or when the pose or
/// bounds are not finite. A sphere that projects entirely outside the
/// image gives the one-pixel-wide strip of the image nearest to it (a
/// region is never empty).
pub fn projected_region(
    calibration: &Calibration,
    world_from_camera: &DMat4,
    bounds: &ObjectBounds,
    margin_px: u32,
    width: u32,
    height: u32,
) -> PixelRegion {
    let whole = PixelRegion::whole(width, height);
    if width == 0 || height == 0 {
        return whole;
    }
    let camera_from_world = world_from_camera.inverse();
    let c = camera_from_world.transform_point3(bounds.centre);
    let r = bounds.radius;
    let d2 = c.length_squared();
    if !(camera_from_world.is_finite() && c.is_finite() && r.is_finite() && r >= 0.0) {
        return whole;
    }
    // Inside or on the sphere (with a little room for rounding): it fills the view.
    if d2 <= r * r * (1.0 + 1e-9) {
        return whole;
    }
    let d = d2.sqrt();
    // The outline: the circle where rays from the camera touch the sphere,
    // its radius widened so that a polygon of OUTLINE_SAMPLES corners on it
    // circumscribes the true circle.
    let axis = c / d;
    let centre = c * (1.0 - r * r / d2);
    let radius =
        r * (d2 - r * r).sqrt() / d / (std::f64::consts::PI / OUTLINE_SAMPLES as f64).cos();
    let u = axis.any_orthonormal_vector();
    let v = axis.cross(u);
    let (mut x0, mut y0, mut x1, mut y1) = (
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    );
    for k in 0..OUTLINE_SAMPLES {
        let a = std::f64::consts::TAU * k as f64 / OUTLINE_SAMPLES as f64;
        let p = centre + radius * (a.cos() * u + a.sin() * v);
        match calibration.project(p) {
            Some(px) if px.is_finite() => {
                x0 = x0.min(px.x);
                y0 = y0.min(px.y);
                x1 = x1.max(px.x);
                y1 = y1.max(px.y);
            }
            _ => return whole,
        }
    }
    // Pixel i covers [i, i + 1): every pixel the box touches, then the margin.
    let m = margin_px as f64;
    let span = |lo: f64, hi: f64, n: u32| -> (u32, u32) {
        let last = (n - 1) as f64;
        let a = (lo - m).floor().clamp(0.0, last);
        let b = (hi + m).floor().clamp(a, last);
        (a as u32, b as u32)
    };
    let (cx0, cx1) = span(x0, x1, width);
    let (cy0, cy1) = span(y0, y1, height);
    PixelRegion {
        x: cx0,
        y: cy0,
        width: cx1 - cx0 + 1,
        height: cy1 - cy0 + 1,
    }
}

/// A region's codes, row-major, clamped to `top`, in the planar form (row
/// deltas, zigzag, byte planes), compressed with zstd.
pub fn encode_region_codes(
    codes: &[u16],
    width: u32,
    channels: u32,
    region: PixelRegion,
    top: u16,
) -> std::io::Result<Vec<u8>> {
    let ch = channels as usize;
    let row_values = region.width as usize * ch;
    let mut out = Vec::with_capacity(region.pixels() * ch);
    for row in region.y..region.y + region.height {
        let start = (row as usize * width as usize + region.x as usize) * ch;
        out.extend(codes[start..start + row_values].iter().map(|&c| c.min(top)));
    }
    let bytes = planar_encode(&mut out, row_values, ch);
    // A compression context per thread, made once: a fresh one costs a
    // quarter of a frame's compression (its tables are set up each time).
    thread_local! {
        static ZSTD: std::cell::RefCell<Option<zstd::bulk::Compressor<'static>>> =
            const { std::cell::RefCell::new(None) };
    }
    ZSTD.with(|z| {
        let mut z = z.borrow_mut();
        if z.is_none() {
            *z = Some(zstd::bulk::Compressor::new(CODES_ZSTD_LEVEL)?);
        }
        z.as_mut().expect("just made").compress(&bytes)
    })
}

#[derive(Debug)]
struct CameraTables {
    role: CameraRole,
    lineariser: Option<Lineariser>,
    lat_long: Option<LatLongTable>,
    calibration: Option<Calibration>,
    /// The response is a recording's table ([`Response::Recorded`]): the
    /// camera's frames are recorded codes, whatever the wire format.
    recorded: bool,
}

#[derive(Debug)]
pub struct FrameProcessor {
    cameras: Vec<CameraTables>,
    wire: WireFormat,
    region: Option<RegionOptions>,
}

impl FrameProcessor {
    pub fn new(cameras: &[CameraInfo], options: &ProcessOptions) -> Result<Self, ProcessError> {
        let light = options.light;
        let mut tables = Vec::new();
        for c in cameras {
            let setup = |reason: String| ProcessError::Setup {
                role: c.role,
                reason,
            };
            let lineariser = c
                .response
                .as_ref()
                .map(Lineariser::new)
                .transpose()
                .map_err(|e| setup(e.to_string()))?;
            // A light camera that delivers codes delivers a fisheye image.
            let lat_long = match (c.role, &lineariser) {
                (CameraRole::Light, Some(_)) => {
                    let cal = c.calibration.as_ref().ok_or_else(|| {
                        setup("a light camera needs a calibration for its lat-long table".into())
                    })?;
                    let world_from_camera = cal.world_from_camera().ok_or_else(|| {
                        setup("a light camera needs its world_from_camera placement".into())
                    })?;
                    Some(LatLongTable::new(
                        &cal.calibration,
                        glam::DMat3::from_mat4(world_from_camera),
                        light.half_fov_radians,
                        light.width,
                    ))
                }
                _ => None,
            };
            // The region is the object's projection through this camera.
            if c.role == CameraRole::Observation
                && lineariser.is_some()
                && options.wire == WireFormat::Codes
                && options.region.is_some()
                && c.calibration.is_none()
            {
                return Err(setup(
                    "the object's bounds (--object-bounds) need the observation camera's calibration (--calibration)".into(),
                ));
            }
            tables.push(CameraTables {
                role: c.role,
                lineariser,
                lat_long,
                calibration: c.calibration.map(|c| c.calibration),
                recorded: matches!(c.response, Some(Response::Recorded { .. })),
            });
        }
        Ok(Self {
            cameras: tables,
            wire: options.wire,
            region: options.region,
        })
    }

    /// What the host needs before this camera's frames of codes: the
    /// lineariser's table itself, when the camera's frames go out as codes
    /// (an observation camera with a response, [`WireFormat::Codes`]; or
    /// with a recorded one, whose recorded codes go out whatever the wire
    /// format).
    pub fn sensor_response(&self, role: CameraRole) -> Option<SensorResponseV1> {
        Some(SensorResponseV1 {
            camera: role,
            radiance_per_code: self.response_to_send(role)?.table().to_vec(),
        })
    }

    /// The lineariser whose table [`Self::sensor_response`] sends, without
    /// copying it (a recorded frame checks this on every frame).
    fn response_to_send(&self, role: CameraRole) -> Option<&Lineariser> {
        let c = self.cameras.iter().find(|c| c.role == role)?;
        let sends = role == CameraRole::Observation
            && (self.wire == WireFormat::Codes || c.recorded)
            && c.lat_long.is_none();
        c.lineariser.as_ref().filter(|_| sends)
    }

    /// The frame as a wire message (the whole frame, no pose).
    pub fn process(&self, frame: RawFrame) -> Result<Message, ProcessError> {
        self.process_frame(frame, false)?.into_message(None)
    }

    /// The frame, unpacked and linearised, and, for an observation frame
    /// when `marker_map` is set, the 8-bit map marker detection reads: the
    /// same as [`Gray8::from_rgb`] of the radiance the host decodes from
    /// the message, made from the codes through tables where the frame has
    /// them. [`Processed::into_message`] then makes the message.
    pub fn process_frame(
        &self,
        frame: RawFrame,
        marker_map: bool,
    ) -> Result<Processed, ProcessError> {
        let RawFrame {
            role,
            frame_index,
            capture_time_micros,
            width,
            height,
            pixels,
            exposure,
        } = frame;
        let id = FrameId {
            role,
            frame_index,
            capture_time_micros,
        };
        let k = id.radiance_scale(exposure)?;
        let marker_map = marker_map && role == CameraRole::Observation;
        match pixels {
            FramePixels::Radiance {
                pixels,
                exposure_scale,
                valid_mask,
            } => {
                let gray = marker_map
                    .then(|| Gray8::from_rgb(&pixels.to_radiance(exposure_scale), width, height));
                let image = FrameImage {
                    width,
                    height,
                    pixels,
                    exposure_scale: exposure_scale * k,
                    valid_mask,
                };
                Ok(id.done(image, gray))
            }
            FramePixels::Codes {
                format,
                stride_bytes,
                bytes,
            } => {
                let frame = CodesFrame {
                    format,
                    stride_bytes,
                    bytes,
                    width,
                    height,
                };
                self.process_codes(id, frame, k, marker_map)
            }
            FramePixels::Recorded(recorded) => self.pass_recorded(id, recorded, k),
        }
    }

    /// A replay's recorded frame of codes, as recorded: its region stays
    /// (the host observes nothing outside it) and its codes are not
    /// decoded, so it has no marker map (the stream refuses markers for
    /// such a camera). A stated exposure would go into its scale, as for
    /// replayed radiance; without one the frame is bit for bit the same.
    fn pass_recorded(
        &self,
        id: FrameId,
        mut frame: ObservationFrameV2,
        k: f32,
    ) -> Result<Processed, ProcessError> {
        // Without its response sent first the host could not decode it.
        if id.role != CameraRole::Observation || self.response_to_send(id.role).is_none() {
            return Err(id.mismatch(
                "a recorded frame of codes needs the observation camera's recorded sensor response"
                    .into(),
            ));
        }
        if k != 1.0 {
            frame.radiance_scale *= k;
        }
        Ok(id.processed(Body::Message(Message::ObservationFrameV2(frame)), None))
    }

    /// A frame of sensor codes: unpacked, then a light camera's lat-long
    /// map, an observation frame's codes themselves (for
    /// [`WireFormat::Codes`]) or half floats.
    fn process_codes(
        &self,
        id: FrameId,
        frame: CodesFrame,
        k: f32,
        marker_map: bool,
    ) -> Result<Processed, ProcessError> {
        let CodesFrame {
            format,
            stride_bytes,
            bytes,
            width,
            height,
        } = frame;
        let tables = self
            .cameras
            .iter()
            .find(|c| c.role == id.role)
            .ok_or_else(|| id.mismatch("no such camera in this source".into()))?;
        let lineariser = tables
            .lineariser
            .as_ref()
            .ok_or_else(|| id.mismatch("the camera has no response model".into()))?;
        let codes = format
            .unpack(&bytes, width, height, stride_bytes)
            .map_err(|source| ProcessError::Frame {
                role: id.role,
                frame_index: id.frame_index,
                source,
            })?;
        let channels = format.channels();
        Ok(match &tables.lat_long {
            // The map reads four pixels a texel: only those are linearised.
            Some(table) => {
                let (map, valid) = table.apply_codes(&codes, channels, lineariser.table());
                let (values, scale) = encode_f16_scaled_fast(&map);
                let image = FrameImage {
                    width: table.width,
                    height: table.height,
                    pixels: PixelsV1::F16 { values },
                    exposure_scale: scale * k,
                    valid_mask: Some(pack_mask(&valid)),
                };
                id.done(image, None)
            }
            // The codes themselves; the host linearises through the same
            // table, so the map is made through it too.
            None if id.role == CameraRole::Observation && self.wire == WireFormat::Codes => {
                let gray = marker_map.then(|| {
                    Gray8::from_codes(&codes, channels, lineariser.table(), width, height)
                });
                let region = match (&self.region, tables.calibration) {
                    (Some(r), Some(c)) => Some((*r, c)),
                    _ => None,
                };
                id.processed(
                    Body::Codes(PendingCodes {
                        width,
                        height,
                        channels,
                        codes,
                        top: lineariser.max_code(),
                        region,
                        radiance_scale: k,
                    }),
                    gray,
                )
            }
            // Codes → half floats in one lookup per value.
            None => {
                let f16 = lineariser.f16_table(&codes);
                let values = f16.rgb(&codes, channels);
                let gray = marker_map
                    .then(|| Gray8::from_codes(&codes, channels, &f16.decoded(), width, height));
                let image = FrameImage {
                    width,
                    height,
                    pixels: PixelsV1::F16 { values },
                    exposure_scale: f16.exposure_scale * k,
                    valid_mask: None,
                };
                id.done(image, gray)
            }
        })
    }
}

/// Which frame is being processed: what its message and errors name.
#[derive(Clone, Copy, Debug)]
struct FrameId {
    role: CameraRole,
    frame_index: u32,
    capture_time_micros: u64,
}

/// A frame of codes as the camera handed it over.
struct CodesFrame {
    format: crate::source::pixel::PixelFormat,
    stride_bytes: usize,
    bytes: Vec<u8>,
    width: u32,
    height: u32,
}

/// A finished frame's pixels, as its message carries them.
struct FrameImage {
    width: u32,
    height: u32,
    pixels: PixelsV1,
    exposure_scale: f32,
    valid_mask: Option<Vec<u8>>,
}

impl FrameId {
    fn mismatch(self, reason: String) -> ProcessError {
        ProcessError::Mismatch {
            role: self.role,
            frame_index: self.frame_index,
            reason,
        }
    }

    /// Exposure and gain go into the frame's scale, never into the codes:
    /// a frame of codes keeps its codes, the host multiplies.
    fn radiance_scale(self, exposure: Option<FrameExposure>) -> Result<f32, ProcessError> {
        match exposure {
            None => Ok(1.0),
            Some(e) => e.radiance_scale().ok_or_else(|| {
                self.mismatch(format!(
                    "exposure {} µs × gain {} is not a positive exposure",
                    e.exposure_micros, e.gain
                ))
            }),
        }
    }

    fn processed(self, body: Body, marker_map: Option<Gray8>) -> Processed {
        Processed {
            role: self.role,
            frame_index: self.frame_index,
            capture_time_micros: self.capture_time_micros,
            marker_map,
            body,
        }
    }

    /// The camera's message for a finished frame.
    fn done(self, image: FrameImage, marker_map: Option<Gray8>) -> Processed {
        let FrameImage {
            width,
            height,
            pixels,
            exposure_scale,
            valid_mask,
        } = image;
        let (frame_index, capture_time_micros) = (self.frame_index, self.capture_time_micros);
        let message = match self.role {
            CameraRole::Light => Message::EnvironmentFrameV1(EnvironmentFrameV1 {
                frame_index,
                capture_time_micros,
                width,
                height,
                pixels,
                exposure_scale,
                valid_mask,
            }),
            CameraRole::Observation => Message::ObservationFrameV1(ObservationFrameV1 {
                frame_index,
                capture_time_micros,
                width,
                height,
                pixels,
                exposure_scale,
            }),
        };
        self.processed(Body::Message(message), marker_map)
    }
}

/// A processed frame, its message still to be made (an observation frame
/// of codes needs its pose for the region).
#[derive(Clone, Debug, PartialEq)]
pub struct Processed {
    pub role: CameraRole,
    pub frame_index: u32,
    pub capture_time_micros: u64,
    /// The observation frame's 8-bit map for marker detection, when asked.
    pub marker_map: Option<Gray8>,
    body: Body,
}

#[derive(Clone, Debug, PartialEq)]
enum Body {
    Message(Message),
    Codes(PendingCodes),
}

#[derive(Clone, Debug, PartialEq)]
struct PendingCodes {
    width: u32,
    height: u32,
    channels: u32,
    codes: Vec<u16>,
    /// The sensor's top code: larger (corrupt) codes are sent as it.
    top: u16,
    /// The object's bounds and the camera's calibration.
    region: Option<(RegionOptions, Calibration)>,
    /// The frame's exposure folded in (1 without one).
    radiance_scale: f32,
}

impl PendingCodes {
    fn region(&self, world_from_camera: Option<&DMat4>) -> PixelRegion {
        match (&self.region, world_from_camera) {
            (Some((r, cal)), Some(pose))
                if (cal.width, cal.height) == (self.width, self.height) =>
            {
                projected_region(cal, pose, &r.bounds, r.margin_px, self.width, self.height)
            }
            _ => PixelRegion::whole(self.width, self.height),
        }
    }
}

impl Processed {
    /// The region an observation frame of codes will send under this pose
    /// (the frame's own from markers, or the latest); `None` for every
    /// other frame (they go out whole, or a recorded frame of codes with
    /// its own region).
    pub fn region(&self, world_from_camera: Option<&DMat4>) -> Option<PixelRegion> {
        match &self.body {
            Body::Codes(p) => Some(p.region(world_from_camera)),
            Body::Message(_) => None,
        }
    }

    /// The message. `world_from_camera` (the observation camera's pose for
    /// this frame, or the most recent one) places the region of a frame of
    /// codes; without it, or without object bounds, the whole frame goes.
    pub fn into_message(self, world_from_camera: Option<&DMat4>) -> Result<Message, ProcessError> {
        let p = match self.body {
            Body::Message(m) => return Ok(m),
            Body::Codes(p) => p,
        };
        let region = p.region(world_from_camera);
        let bytes =
            encode_region_codes(&p.codes, p.width, p.channels, region, p.top).map_err(|e| {
                ProcessError::Compress {
                    role: self.role,
                    frame_index: self.frame_index,
                    reason: e.to_string(),
                }
            })?;
        Ok(Message::ObservationFrameV2(ObservationFrameV2 {
            frame_index: self.frame_index,
            capture_time_micros: self.capture_time_micros,
            width: p.width,
            height: p.height,
            region,
            channels: p.channels as u8,
            codes: CodesV1::PlanarZstd { bytes },
            radiance_scale: p.radiance_scale,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linearise::Response;
    use crate::reparam::LatLongTable;
    use crate::source::pixel::PixelFormat;
    use rhocap_shared::camera::{Calibration, CameraModel};
    use rhocap_shared::radiance::LogResponse;
    use rhocap_shared::wire::CalibrationV1;

    fn log12() -> Response {
        Response::Log(LogResponse {
            min_radiance: 1e-3,
            max_radiance: 1e9,
            bits: 12,
        })
    }

    #[test]
    fn observation_codes_become_scaled_half_floats() {
        let cams = [CameraInfo {
            role: CameraRole::Observation,
            calibration: None,
            response: Some(log12()),
        }];
        let p =
            FrameProcessor::new(&cams, &ProcessOptions::f16(LightMapOptions::default())).unwrap();
        // Y12 codes 0, 2048, 4095: 1e-3, ~1e3, 1e9 (the sun) in one frame.
        let bytes = [0x00, 0x00, 0x00, 0x08, 0xff, 0x0f];
        let m = p
            .process(RawFrame {
                role: CameraRole::Observation,
                frame_index: 5,
                capture_time_micros: 99,
                exposure: None,
                width: 3,
                height: 1,
                pixels: FramePixels::Codes {
                    format: PixelFormat::Y12,
                    stride_bytes: 6,
                    bytes: bytes.to_vec(),
                },
            })
            .unwrap();
        let Message::ObservationFrameV1(o) = m else {
            panic!("{m:?}")
        };
        o.validate().unwrap();
        let r = o.pixels.to_radiance(o.exposure_scale);
        assert_eq!(r.len(), 9);
        assert!((r[8] / 1e9 - 1.0).abs() < 2e-3, "{}", r[8]);
        assert!((r[3] / 1e3 - 1.0).abs() < 0.01, "{}", r[3]);
        assert_eq!((o.frame_index, o.capture_time_micros), (5, 99));
        // A short buffer names the camera and the frame.
        let e = p
            .process(RawFrame {
                role: CameraRole::Observation,
                frame_index: 6,
                capture_time_micros: 0,
                exposure: None,
                width: 3,
                height: 1,
                pixels: FramePixels::Codes {
                    format: PixelFormat::Y12,
                    stride_bytes: 6,
                    bytes: vec![0; 4],
                },
            })
            .unwrap_err();
        assert!(e.to_string().starts_with("Observation frame 6"), "{e}");
    }

    #[test]
    fn a_fisheye_light_frame_becomes_a_masked_lat_long_map() {
        let size = 64;
        let f = (size as f64 / 2.0) / std::f64::consts::FRAC_PI_2;
        let cal = Calibration {
            model: CameraModel::OpenCvFisheye {
                k1: 0.0,
                k2: 0.0,
                k3: 0.0,
                k4: 0.0,
            },
            ..Calibration::pinhole(size, size, f, f, size as f64 / 2.0, size as f64 / 2.0)
        };
        // Looking straight up: camera −z → world +y.
        let rows = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, -1.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let cams = [CameraInfo {
            role: CameraRole::Light,
            calibration: Some(CalibrationV1 {
                camera: CameraRole::Light,
                calibration: cal,
                world_from_camera_rows: Some(rows),
            }),
            response: Some(Response::Linear {
                bits: 8,
                black: 0,
                scale: 2.0,
            }),
        }];
        // Light frames are half floats whatever the observation frames are.
        let p = FrameProcessor::new(
            &cams,
            &ProcessOptions {
                light: LightMapOptions {
                    width: 32,
                    half_fov_radians: std::f64::consts::FRAC_PI_2,
                },
                ..ProcessOptions::default()
            },
        )
        .unwrap();
        let m = p
            .process(RawFrame {
                role: CameraRole::Light,
                frame_index: 0,
                capture_time_micros: 0,
                exposure: None,
                width: size,
                height: size,
                pixels: FramePixels::Codes {
                    format: PixelFormat::Grey,
                    stride_bytes: size as usize,
                    bytes: vec![100; (size * size) as usize],
                },
            })
            .unwrap();
        let Message::EnvironmentFrameV1(e) = m else {
            panic!("{m:?}")
        };
        e.validate().unwrap();
        assert_eq!((e.width, e.height), (32, 16));
        // The top row is seen (radiance 200), the bottom row masked.
        assert!(e.is_texel_valid(0, 0) && !e.is_texel_valid(0, 15));
        let r = e.pixels.to_radiance(e.exposure_scale);
        assert!((r[0] - 200.0).abs() < 0.5, "{}", r[0]);
        // Without a placement the table cannot be built.
        let mut no_pose = cams.clone();
        no_pose[0]
            .calibration
            .as_mut()
            .unwrap()
            .world_from_camera_rows = None;
        let e = FrameProcessor::new(&no_pose, &ProcessOptions::default()).unwrap_err();
        assert!(e.to_string().contains("world_from_camera"), "{e}");
    }

    /// Exposure × gain divides the radiance of every kind of frame, through
    /// its scale: f16 observations, codes (radiance_scale), light maps and
    /// replayed radiance.
    #[test]
    fn a_frames_exposure_divides_its_radiance() {
        use crate::source::FrameExposure;
        // 10 ms at gain 2: radiance × 1 / (0.01 s × 2) = × 50.
        let exposure = Some(FrameExposure {
            exposure_micros: 10_000.0,
            gain: 2.0,
        });
        let linear = Response::Linear {
            bits: 8,
            black: 0,
            scale: 1.0,
        };
        let obs = [CameraInfo {
            role: CameraRole::Observation,
            calibration: None,
            response: Some(linear.clone()),
        }];
        let frame = |role, exposure| RawFrame {
            exposure,
            ..RawFrame::packed(role, PixelFormat::Grey, 2, 1, vec![10, 200])
        };
        let f16 =
            FrameProcessor::new(&obs, &ProcessOptions::f16(LightMapOptions::default())).unwrap();
        let radiance = |m: Message| match m {
            Message::ObservationFrameV1(o) => o.pixels.to_radiance(o.exposure_scale),
            Message::EnvironmentFrameV1(e) => e.pixels.to_radiance(e.exposure_scale),
            m => panic!("{m:?}"),
        };
        let plain = radiance(f16.process(frame(CameraRole::Observation, None)).unwrap());
        let exposed = radiance(
            f16.process(frame(CameraRole::Observation, exposure))
                .unwrap(),
        );
        for (a, b) in plain.iter().zip(&exposed) {
            assert!((b / a - 50.0).abs() < 0.05, "{a} → {b}");
        }
        // Codes keep their codes; the scale carries the exposure.
        let codes = FrameProcessor::new(&obs, &ProcessOptions::default()).unwrap();
        for (e, k) in [(None, 1.0), (exposure, 50.0)] {
            let Message::ObservationFrameV2(o) =
                codes.process(frame(CameraRole::Observation, e)).unwrap()
            else {
                panic!("not codes")
            };
            o.validate().unwrap();
            assert!((o.radiance_scale - k).abs() < 1e-4, "{}", o.radiance_scale);
        }
        // Replayed radiance too.
        let replayed = |exposure| RawFrame {
            pixels: FramePixels::Radiance {
                pixels: PixelsV1::F32 {
                    values: vec![1.0; 3],
                },
                exposure_scale: 2.0,
                valid_mask: None,
            },
            ..frame(CameraRole::Observation, exposure)
        };
        let r = radiance(f16.process(replayed(exposure)).unwrap());
        assert_eq!(r, vec![100.0; 3]);
        // A nonsense exposure is the frame's error, named.
        let bad = Some(FrameExposure {
            exposure_micros: 0.0,
            gain: 1.0,
        });
        let e = f16
            .process(frame(CameraRole::Observation, bad))
            .unwrap_err();
        assert!(e.to_string().contains("not a positive exposure"), "{e}");
        // The light camera's map: a fisheye looking straight up.
        let size = 16;
        let f = (size as f64 / 2.0) / std::f64::consts::FRAC_PI_2;
        let fisheye = Calibration {
            model: CameraModel::OpenCvFisheye {
                k1: 0.0,
                k2: 0.0,
                k3: 0.0,
                k4: 0.0,
            },
            ..Calibration::pinhole(size, size, f, f, 8.0, 8.0)
        };
        let up = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, -1.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let light = [CameraInfo {
            role: CameraRole::Light,
            calibration: Some(CalibrationV1 {
                camera: CameraRole::Light,
                calibration: fisheye,
                world_from_camera_rows: Some(up),
            }),
            response: Some(linear),
        }];
        let p = FrameProcessor::new(&light, &ProcessOptions::default()).unwrap();
        let fisheye_frame = |exposure| RawFrame {
            exposure,
            ..RawFrame::packed(
                CameraRole::Light,
                PixelFormat::Grey,
                size,
                size,
                vec![100; (size * size) as usize],
            )
        };
        let plain = radiance(p.process(fisheye_frame(None)).unwrap());
        let exposed = radiance(p.process(fisheye_frame(exposure)).unwrap());
        assert!(plain.iter().any(|v| *v > 0.0));
        for (a, b) in plain.iter().zip(&exposed) {
            assert!((b - a * 50.0).abs() <= a * 1e-3, "{a} → {b}");
        }
    }

    /// What the agent sent before the per-frame tables: unpack, linearise,
    /// repeat mono into RGB, resample (light) and encode the floats.
    fn reference_message(
        cams: &[CameraInfo],
        light: LightMapOptions,
        frame: &RawFrame,
    ) -> (u32, u32, Vec<half::f16>, f32, Option<Vec<u8>>) {
        let FramePixels::Codes {
            format,
            stride_bytes,
            bytes,
        } = &frame.pixels
        else {
            panic!("codes only")
        };
        let c = cams.iter().find(|c| c.role == frame.role).unwrap();
        let lin = Lineariser::new(c.response.as_ref().unwrap()).unwrap();
        let codes = format
            .unpack(bytes, frame.width, frame.height, *stride_bytes)
            .unwrap();
        let linear = lin.apply(&codes, frame.width, frame.height, format.channels());
        let rgb: Vec<f32> = if linear.channels == 3 {
            linear.values
        } else {
            linear.values.iter().flat_map(|v| [*v, *v, *v]).collect()
        };
        match &c.calibration {
            Some(cal) if frame.role == CameraRole::Light => {
                let table = LatLongTable::new(
                    &cal.calibration,
                    glam::DMat3::from_mat4(cal.world_from_camera().unwrap()),
                    light.half_fov_radians,
                    light.width,
                );
                let (map, valid) = table.apply(&rgb);
                let (values, scale) = rhocap_shared::radiance::encode_f16_scaled(&map);
                (
                    table.width,
                    table.height,
                    values,
                    scale,
                    Some(pack_mask(&valid)),
                )
            }
            _ => {
                let (values, scale) = rhocap_shared::radiance::encode_f16_scaled(&rgb);
                (frame.width, frame.height, values, scale, None)
            }
        }
    }

    fn bits(v: &[half::f16]) -> Vec<u16> {
        v.iter().map(|h| h.to_bits()).collect()
    }

    #[test]
    fn frames_go_out_bit_for_bit_as_before_with_the_stream_s_marker_map() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(9);
        let size = 48u32;
        let f = (size as f64 / 2.0) / std::f64::consts::FRAC_PI_2;
        let fisheye = CalibrationV1 {
            camera: CameraRole::Light,
            calibration: Calibration {
                model: CameraModel::OpenCvFisheye {
                    k1: 0.0,
                    k2: 0.0,
                    k3: 0.0,
                    k4: 0.0,
                },
                ..Calibration::pinhole(size, size, f, f, size as f64 / 2.0, size as f64 / 2.0)
            },
            world_from_camera_rows: Some([
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, -1.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ]),
        };
        let light = LightMapOptions {
            width: 32,
            half_fov_radians: 1.6,
        };
        let linear12 = Response::Linear {
            bits: 12,
            black: 32,
            scale: 0.125,
        };
        for response in [log12(), linear12] {
            let cams = [
                CameraInfo {
                    role: CameraRole::Observation,
                    calibration: None,
                    response: Some(response.clone()),
                },
                CameraInfo {
                    role: CameraRole::Light,
                    calibration: Some(fisheye),
                    response: Some(response.clone()),
                },
            ];
            let p = FrameProcessor::new(&cams, &ProcessOptions::f16(light)).unwrap();
            for format in [PixelFormat::Y12, PixelFormat::Rgb12, PixelFormat::Y12Mipi] {
                for role in [CameraRole::Observation, CameraRole::Light] {
                    // Padded rows; codes 0 and 4095 always present, stray high bits.
                    let stride = format.row_bytes(size) + 4;
                    let mut bytes: Vec<u8> =
                        (0..stride * size as usize).map(|_| rng.random()).collect();
                    bytes[..3].fill(0);
                    bytes[stride..stride + 3].fill(0xff);
                    let frame = RawFrame {
                        role,
                        frame_index: 3,
                        capture_time_micros: 7,
                        exposure: None,
                        width: size,
                        height: size,
                        pixels: FramePixels::Codes {
                            format,
                            stride_bytes: stride,
                            bytes,
                        },
                    };
                    let (w, h, values, scale, mask) = reference_message(&cams, light, &frame);
                    let what = format!("{response:?} {format:?} {role:?}");
                    let got = p.process_frame(frame, true).unwrap();
                    let marker_map = got.marker_map.clone();
                    let message = got.into_message(None).unwrap();
                    let (gw, gh, pixels, gscale, gmask) = match &message {
                        Message::ObservationFrameV1(o) => {
                            (o.width, o.height, &o.pixels, o.exposure_scale, None)
                        }
                        Message::EnvironmentFrameV1(e) => (
                            e.width,
                            e.height,
                            &e.pixels,
                            e.exposure_scale,
                            e.valid_mask.clone(),
                        ),
                        m => panic!("{m:?}"),
                    };
                    let PixelsV1::F16 { values: got_values } = pixels else {
                        panic!("{what}: not f16")
                    };
                    assert_eq!((gw, gh), (w, h), "{what}");
                    assert_eq!(gscale.to_bits(), scale.to_bits(), "{what}");
                    assert_eq!(bits(got_values), bits(&values), "{what}");
                    assert_eq!(gmask, mask, "{what}");
                    // The marker map the stream made from the frame on the wire.
                    match role {
                        CameraRole::Observation => {
                            let rgb = pixels.to_radiance(gscale);
                            assert_eq!(
                                marker_map,
                                Some(Gray8::from_luminance(
                                    &crate::pose::detect::luminance_of_rgb(&rgb),
                                    w,
                                    h
                                )),
                                "{what}"
                            );
                        }
                        CameraRole::Light => assert_eq!(marker_map, None, "{what}"),
                    }
                }
            }
        }
    }

    #[test]
    fn a_replayed_frame_passes_through_with_its_marker_map() {
        let cams = [CameraInfo {
            role: CameraRole::Observation,
            calibration: None,
            response: None,
        }];
        // Replayed radiance stays half floats under the default (codes) wire.
        let p = FrameProcessor::new(&cams, &ProcessOptions::default()).unwrap();
        let (values, scale) =
            rhocap_shared::radiance::encode_f16_scaled(&[1.0, 2.0, 3.0, 1e6, 1e6, 1e6]);
        let pixels = PixelsV1::F16 { values };
        let got = p
            .process_frame(
                RawFrame {
                    role: CameraRole::Observation,
                    frame_index: 1,
                    capture_time_micros: 2,
                    exposure: None,
                    width: 2,
                    height: 1,
                    pixels: FramePixels::Radiance {
                        pixels: pixels.clone(),
                        exposure_scale: scale,
                        valid_mask: None,
                    },
                },
                true,
            )
            .unwrap();
        let gray = got.marker_map.clone().unwrap();
        let message = got.into_message(None).unwrap();
        let Message::ObservationFrameV1(o) = &message else {
            panic!("{message:?}")
        };
        assert_eq!((&o.pixels, o.exposure_scale), (&pixels, scale));
        assert_eq!(gray, Gray8::from_rgb(&pixels.to_radiance(scale), 2, 1));
        assert!(gray.pixels[0] < gray.pixels[1], "{gray:?}");
    }

    /// What the host does with a frame of codes: decompress, undo the
    /// planar form, look each code up in the sensor response. RGB radiance
    /// of the region, row-major (mono repeated into R, G, B), and the codes.
    fn decode_v2(f: &ObservationFrameV2, table: &[f32]) -> (Vec<f32>, Vec<u16>) {
        let n = f.validate().unwrap();
        let CodesV1::PlanarZstd { bytes } = &f.codes else {
            panic!("not planar zstd")
        };
        let raw = zstd::bulk::decompress(bytes, n * 2).unwrap();
        let ch = f.channels as usize;
        let codes =
            rhocap_shared::codes::planar_decode(&raw, f.region.width as usize * ch, ch).unwrap();
        assert_eq!(codes.len(), n);
        let rgb = codes
            .chunks_exact(ch)
            .flat_map(|p| {
                let at =
                    |c: usize| table[p[if ch == 1 { 0 } else { c }] as usize] * f.radiance_scale;
                [at(0), at(1), at(2)]
            })
            .collect();
        (rgb, codes)
    }

    fn pinhole_observation(w: u32, h: u32, response: Response) -> CameraInfo {
        let f = w as f64 * 0.9;
        CameraInfo {
            role: CameraRole::Observation,
            calibration: Some(CalibrationV1 {
                camera: CameraRole::Observation,
                calibration: Calibration::pinhole(w, h, f, f, w as f64 / 2.0, h as f64 / 2.0),
                world_from_camera_rows: None,
            }),
            response: Some(response),
        }
    }

    #[test]
    fn codes_frames_decode_to_exactly_the_table_s_radiance_mono_and_rgb() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(15);
        let (w, h) = (40u32, 30u32);
        let linear12 = Response::Linear {
            bits: 12,
            black: 32,
            scale: 0.125,
        };
        // A sphere in front of the camera, off centre: a region inside the frame.
        let bounds = ObjectBounds {
            centre: DVec3::new(0.3, -0.2, 0.0),
            radius: 0.25,
        };
        let pose = rhocap_shared::pose::world_from_camera_looking_at(
            DVec3::new(0.0, 0.0, 3.0),
            DVec3::ZERO,
        );
        for response in [log12(), linear12] {
            let cams = [pinhole_observation(w, h, response.clone())];
            let lin = Lineariser::new(&response).unwrap();
            let options = ProcessOptions {
                region: Some(RegionOptions {
                    bounds,
                    margin_px: 2,
                }),
                ..ProcessOptions::default()
            };
            let p = FrameProcessor::new(&cams, &options).unwrap();
            let v1 = FrameProcessor::new(&cams, &ProcessOptions::f16(LightMapOptions::default()))
                .unwrap();
            // The host's table is the lineariser's, entry for entry.
            let r = p.sensor_response(CameraRole::Observation).unwrap();
            r.validate().unwrap();
            assert_eq!(r.radiance_per_code, lin.table());
            assert_eq!(v1.sensor_response(CameraRole::Observation), None);
            for format in [PixelFormat::Y12, PixelFormat::Rgb12, PixelFormat::Y12Mipi] {
                let ch = format.channels();
                let stride = format.row_bytes(w) + 2;
                let mut bytes: Vec<u8> = (0..stride * h as usize).map(|_| rng.random()).collect();
                bytes[..3].fill(0);
                bytes[stride..stride + 3].fill(0xff);
                let frame = RawFrame {
                    role: CameraRole::Observation,
                    frame_index: 4,
                    capture_time_micros: 8,
                    exposure: None,
                    width: w,
                    height: h,
                    pixels: FramePixels::Codes {
                        format,
                        stride_bytes: stride,
                        bytes: bytes.clone(),
                    },
                };
                // Codes above the top (stray high bits) are sent as the top.
                let unpacked: Vec<u16> = format
                    .unpack(&bytes, w, h, stride)
                    .unwrap()
                    .iter()
                    .map(|&c| c.min(lin.max_code()))
                    .collect();
                let Message::ObservationFrameV1(old) = v1.process(frame.clone()).unwrap() else {
                    panic!("the f16 path sends V1")
                };
                let old_rgb = old.pixels.to_radiance(old.exposure_scale);
                // Half floats round to 11 bits, subnormals to 2⁻²⁴ of the scale.
                let subnormal_step = old.exposure_scale * 2f32.powi(-24);
                let what = format!("{response:?} {format:?}");
                for pose in [None, Some(&pose)] {
                    let got = p.process_frame(frame.clone(), true).unwrap();
                    let gray = got.marker_map.clone().unwrap();
                    let expected_region = got.region(pose).unwrap();
                    let m = got.into_message(pose).unwrap();
                    let Message::ObservationFrameV2(f) = &m else {
                        panic!("{what}: {m:?}")
                    };
                    assert_eq!((f.frame_index, f.capture_time_micros), (4, 8), "{what}");
                    assert_eq!((f.width, f.height, f.radiance_scale), (w, h, 1.0), "{what}");
                    // Mono stays mono on the wire.
                    assert_eq!(f.channels as u32, ch, "{what}");
                    assert_eq!(f.region, expected_region, "{what}");
                    match pose {
                        None => assert_eq!(f.region, PixelRegion::whole(w, h), "{what}"),
                        Some(_) => assert!(
                            f.region.pixels() < (w * h) as usize / 2 && f.region.x > 0,
                            "{what}: {:?}",
                            f.region
                        ),
                    }
                    let (rgb, codes) = decode_v2(f, &r.radiance_per_code);
                    // The reused context compresses as a one-shot call does.
                    let CodesV1::PlanarZstd { bytes } = &f.codes else {
                        unreachable!()
                    };
                    let planar = planar_encode(
                        &mut codes.clone(),
                        f.region.width as usize * ch as usize,
                        ch as usize,
                    );
                    assert_eq!(bytes, &zstd::bulk::compress(&planar, 1).unwrap(), "{what}");
                    let region = f.region;
                    let mut i = 0;
                    for row in region.y..region.y + region.height {
                        for col in region.x..region.x + region.width {
                            let at = (row * w + col) as usize;
                            for c in 0..ch as usize {
                                let code = unpacked[at * ch as usize + c];
                                assert_eq!(codes[i * ch as usize + c], code, "{what}");
                            }
                            for c in 0..3 {
                                let code = unpacked[at * ch as usize + if ch == 1 { 0 } else { c }];
                                let exact = lin.table()[code as usize];
                                let got = rgb[i * 3 + c];
                                assert_eq!(got.to_bits(), exact.to_bits(), "{what} ({col}, {row})");
                                // Today's half floats agree up to their rounding.
                                let v1 = old_rgb[at * 3 + c];
                                let tol = exact.abs() * 2f32.powi(-11) + subnormal_step;
                                assert!((v1 - got).abs() <= tol, "{what}: {v1} vs {got}");
                            }
                            i += 1;
                        }
                    }
                    // The marker map is that of the radiance the host decodes.
                    let whole: Vec<f32> = unpacked
                        .chunks_exact(ch as usize)
                        .flat_map(|p| {
                            let at =
                                |c: usize| lin.table()[p[if ch == 1 { 0 } else { c }] as usize];
                            [at(0), at(1), at(2)]
                        })
                        .collect();
                    assert_eq!(gray, Gray8::from_rgb(&whole, w, h), "{what}");
                }
            }
        }
    }

    #[test]
    fn the_region_holds_the_sphere_s_projection_and_is_whole_without_a_pose_or_from_inside() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(16);
        let (w, h) = (640u32, 480u32);
        let f = 500.0;
        let pinhole = Calibration::pinhole(w, h, f, f, 320.0, 240.0);
        let cameras = [
            pinhole,
            Calibration {
                model: CameraModel::OpenCv {
                    k1: -0.2,
                    k2: 0.05,
                    p1: 0.001,
                    p2: -0.002,
                },
                ..pinhole
            },
            Calibration {
                model: CameraModel::OpenCvFisheye {
                    k1: 0.05,
                    k2: -0.01,
                    k3: 0.0,
                    k4: 0.0,
                },
                ..Calibration::pinhole(w, h, 250.0, 250.0, 320.0, 240.0)
            },
        ];
        let mut partial = 0;
        for cal in &cameras {
            for trial in 0..200 {
                let bounds = ObjectBounds {
                    centre: DVec3::new(
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                    ),
                    radius: rng.random_range(0.05..0.6),
                };
                let eye = DVec3::new(
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(1.0..4.0),
                );
                let target = bounds.centre
                    + DVec3::new(
                        rng.random_range(-0.6..0.6),
                        rng.random_range(-0.6..0.6),
                        rng.random_range(-0.6..0.6),
                    );
                let pose = rhocap_shared::pose::world_from_camera_looking_at(eye, target);
                let margin = [0, 16][trial % 2];
                let r = projected_region(cal, &pose, &bounds, margin, w, h);
                assert!(r.fits(w, h), "{r:?}");
                if r != PixelRegion::whole(w, h) {
                    partial += 1;
                }
                let camera_from_world = pose.inverse();
                for k in 0..500 {
                    let n = DVec3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                    )
                    .normalize();
                    // On the sphere and inside it.
                    let depth = if k % 2 == 0 {
                        1.0
                    } else {
                        rng.random_range(0.0..1.0)
                    };
                    let p = bounds.centre + n * bounds.radius * depth;
                    let Some(px) = cal.project(camera_from_world.transform_point3(p)) else {
                        continue;
                    };
                    let m = margin as f64;
                    // Every pixel within the margin of the point's image is inside.
                    for (dx, dy) in [(0.0, 0.0), (-m, -m), (m, m), (-m, m), (m, -m)] {
                        let (x, y) = (px.x + dx, px.y + dy);
                        if x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64 {
                            assert!(
                                r.contains(x as u32, y as u32),
                                "{:?}: ({x}, {y}) of {p} outside {r:?}",
                                cal.model
                            );
                        }
                    }
                }
            }
        }
        assert!(
            partial > 100,
            "only {partial} regions smaller than the frame"
        );
        // A small sphere far in front: a small box around its centre's image.
        let bounds = ObjectBounds {
            centre: DVec3::ZERO,
            radius: 0.1,
        };
        let pose = rhocap_shared::pose::world_from_camera_looking_at(
            DVec3::new(0.0, 0.0, 5.0),
            DVec3::ZERO,
        );
        let r = projected_region(&pinhole, &pose, &bounds, 4, w, h);
        // Outline radius f·tan(asin(0.1 / 5)) ≈ 10 px, the margin 4 px.
        assert!(
            (r.width as i32 - 30).abs() <= 2 && (r.height as i32 - 30).abs() <= 2,
            "{r:?}"
        );
        assert!(r.contains(320, 240));
        // The camera inside the sphere, or on it: the whole frame.
        for radius in [5.0, 6.0] {
            let inside = ObjectBounds {
                centre: DVec3::ZERO,
                radius,
            };
            for cal in &cameras {
                assert_eq!(
                    projected_region(cal, &pose, &inside, 0, w, h),
                    PixelRegion::whole(w, h)
                );
            }
        }
        // Behind a pinhole camera, or straddling its plane: the whole frame.
        let behind = rhocap_shared::pose::world_from_camera_looking_at(
            DVec3::new(0.0, 0.0, 5.0),
            DVec3::new(0.0, 0.0, 10.0),
        );
        assert_eq!(
            projected_region(&pinhole, &behind, &bounds, 0, w, h),
            PixelRegion::whole(w, h)
        );
        let beside = rhocap_shared::pose::world_from_camera_looking_at(
            DVec3::new(0.0, 0.0, 0.3),
            DVec3::new(1.0, 0.0, 0.3),
        );
        assert_eq!(
            projected_region(&pinhole, &beside, &bounds, 0, w, h),
            PixelRegion::whole(w, h)
        );
        // Entirely off the image (in front, far to the side): a one-pixel strip at the edge.
        let aside = rhocap_shared::pose::world_from_camera_looking_at(
            DVec3::new(0.0, 0.0, 5.0),
            DVec3::new(-4.0, 0.0, 0.0),
        );
        let r = projected_region(&pinhole, &aside, &bounds, 0, w, h);
        assert!(r.fits(w, h) && r.width == 1 && r.x == w - 1, "{r:?}");
        // Without a pose, or without a calibration of the frame's size, the whole frame.
        let cams = [pinhole_observation(w, h, log12())];
        let options = ProcessOptions {
            region: Some(RegionOptions {
                bounds,
                margin_px: 16,
            }),
            ..ProcessOptions::default()
        };
        let p = FrameProcessor::new(&cams, &options).unwrap();
        let frame = |w: u32, h: u32| {
            RawFrame::packed(
                CameraRole::Observation,
                PixelFormat::Y12,
                w,
                h,
                vec![0; (w * h * 2) as usize],
            )
        };
        let got = p.process_frame(frame(w, h), false).unwrap();
        assert_eq!(got.region(None), Some(PixelRegion::whole(w, h)));
        assert_eq!(
            got.region(Some(&pose)),
            Some(projected_region(
                &cams[0].calibration.unwrap().calibration,
                &pose,
                &bounds,
                16,
                w,
                h
            ))
        );
        let small = p.process_frame(frame(32, 24), false).unwrap();
        assert_eq!(small.region(Some(&pose)), Some(PixelRegion::whole(32, 24)));
        // Bounds without the camera's calibration cannot be projected.
        let mut no_cal = cams.clone();
        no_cal[0].calibration = None;
        let e = FrameProcessor::new(&no_cal, &options).unwrap_err();
        assert!(e.to_string().contains("--calibration"), "{e}");
        // The flag's syntax.
        assert_eq!(
            "0.1,-2,3e-1,0.5".parse::<ObjectBounds>(),
            Ok(ObjectBounds {
                centre: DVec3::new(0.1, -2.0, 0.3),
                radius: 0.5
            })
        );
        for bad in ["1,2,3", "1,2,3,0", "1,2,x,1", "1,2,3,4,5", "nan,0,0,1"] {
            assert!(bad.parse::<ObjectBounds>().is_err(), "{bad}");
        }
    }
}
