//! The agent's messages → the pipeline's frames, for a recording file and a
//! live link alike.
//!
//! Calibration, poses, environment frames and observation frames arrive as
//! separate messages, each with its own capture timestamp: tracking and
//! frames do not come in lockstep on a real rig. Each observation is paired
//! with the latest environment frame at or before it and with the pose
//! interpolated to its capture time (translation linear, rotation slerp).
//! An observation therefore waits until a pose at or after its time has
//! arrived — at most `max_pending` observations wait; beyond that, or at the
//! end of the stream, the oldest is resolved with what there is.
//!
//! An environment frame's `valid_mask` (the part of the sphere the light
//! camera saw) is applied here, once for every backend and lighting model:
//! masked texels are filled from their latitude band
//! ([`crate::lighting::mask`]), and the masked share of the sphere goes
//! with each frame to the report. A frame masked entirely is kept as what
//! it is — the light camera saw nothing then — and the observations paired
//! with it are rejected, naming it.
//!
//! Messages are trusted no further than their validation, by the rules a
//! capture folder's are checked with: an observation calibration must pass
//! [`Calibration::validate`] (else it is refused with a warning and not
//! adopted), a pose [`check_world_from_camera_rows`] (else it is refused with
//! a warning), frames the image caps of [`crate::image`]. A bad frame becomes
//! a rejection naming the source and frame, never a panic.
//!
//! Memory is bounded whatever arrives: poses are kept in time order in a
//! `BTreeMap` (O(log n) per pose, in any arrival order) and at most
//! [`MAX_POSES`] of them; environment frames waiting for observations are
//! capped by count and bytes ([`EnvironmentLimits`]); at most
//! [`MAX_WARNINGS`] warnings are listed. What a cap drops is the oldest (by
//! capture time), and it is counted ([`Assembler::dropped`]).

use super::capture::LoadedFrame;
use super::source::FrameError;
use crate::image::RgbImage;
use crate::lighting::mask::{MaskError, MaskFill, fill_masked};
use glam::{DMat4, DQuat};
use rhocap_shared::camera::{Calibration, CameraError};
use rhocap_shared::codes::PixelRegion;
use rhocap_shared::pose::check_world_from_camera_rows;
use rhocap_shared::wire::{
    CameraRole, EnvironmentFrameV1, FrameValidationError, Message, ObservationFrameV1, PixelsV1,
};
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

/// A frame for the pipeline: (index, the frame or why it is unusable).
pub type AssembledFrame = super::source::SourceFrame;

/// A frame's size beyond the caps of [`crate::image`] ("W×H is more than …").
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{width}×{height} is {limit}")]
pub struct TooLarge {
    pub width: u32,
    pub height: u32,
    /// The caps, as [`crate::image::check_size`] states them.
    pub limit: String,
}

/// Why a message's pixels are not an image (a protocol-1 observation or an
/// environment frame).
#[derive(Debug, thiserror::Error)]
pub enum PixelsError {
    #[error(transparent)]
    Header(#[from] FrameValidationError),
    #[error(transparent)]
    TooLarge(#[from] TooLarge),
    #[error("{width}×{height} is not a 2:1 lat-long map")]
    NotLatLong { width: u32, height: u32 },
    #[error(
        "pixel ({col}, {row}) channel {channel} is {value}, not a finite non-negative radiance"
    )]
    NotRadiance {
        col: usize,
        row: usize,
        channel: usize,
        value: f32,
    },
}

/// Why an observation did not become a frame; each names the frame (the
/// stream is named by [`super::source::FrameError::Assembly`]).
#[derive(Debug, thiserror::Error)]
pub enum AssemblyError {
    /// A protocol-1 observation's pixels.
    #[error(transparent)]
    Pixels(#[from] PixelsError),
    #[error(
        "frame {index}: observation {width}×{height} differs from the camera's {camera_width}×{camera_height}"
    )]
    SizeMismatch {
        index: usize,
        width: u32,
        height: u32,
        camera_width: u32,
        camera_height: u32,
    },
    #[error("frame {index}: no observation camera calibration before it")]
    NoCalibration { index: usize },
    #[error("frame {index}: sensor codes before any sensor response")]
    NoResponse { index: usize },
    #[error("frame {index}: {source}")]
    Codes {
        index: usize,
        #[source]
        source: super::codes::CodesError,
    },
    #[error(
        "frame {index}: its environment frame was dropped (more than {frames} \
         environment frames or {} of them waited)",
        bytes_text(*.bytes)
    )]
    EnvironmentDropped {
        index: usize,
        frames: usize,
        bytes: usize,
    },
    #[error("frame {index}: no environment frame at or before it")]
    NoEnvironment { index: usize },
    /// Its environment frame was masked entirely.
    #[error("frame {index}: its environment frame {environment}: {source}")]
    EnvironmentMasked {
        index: usize,
        environment: u32,
        #[source]
        source: MaskError,
    },
    #[error("frame {index}: no pose around t = {micros} µs")]
    NoPose { index: usize, micros: u64 },
}

impl AssemblyError {
    fn size_mismatch(index: usize, (width, height): (u32, u32), camera: &Calibration) -> Self {
        Self::SizeMismatch {
            index,
            width,
            height,
            camera_width: camera.width,
            camera_height: camera.height,
        }
    }
}

/// Poses kept at most, in either mode: 2¹⁸ = 262 144, 2.4 h of poses at
/// 30 fps (a 30-minute recording at 30 fps has 54 000), about 40 MB.
/// Beyond it the oldest pose is dropped. Poses have a fixed size, so this
/// bounds their bytes too.
pub const MAX_POSES: usize = 1 << 18;
/// Warnings listed at most; the rest are counted, and [`Assembler::finish`]
/// adds one line with their number.
pub const MAX_WARNINGS: usize = 100;

/// How many environment frames (each an RGB f32 map: 12 bytes a texel)
/// may wait, and how many bytes of maps; beyond either, the oldest is
/// dropped (counted), and an observation it would have lit is rejected
/// saying so.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvironmentLimits {
    pub frames: usize,
    pub bytes: usize,
}

impl EnvironmentLimits {
    /// A live link keeps an environment frame only until the observations
    /// after it are resolved, so only frames stamped ahead of the
    /// observations wait: 64 of them (6 s at 10 fps) and 256 MiB (170 maps
    /// of 512×256).
    pub const LIVE: Self = Self {
        frames: 64,
        bytes: 256 << 20,
    };
    /// A recording is resolved at its end, so it keeps all its environment
    /// frames until then: 4 GiB of maps. A 30-minute recording at 10 fps
    /// (18 000 frames) fits at 64×32 (24 KiB a map: 0.4 GiB) and 128×64
    /// (1.7 GiB); at 512×256 (1.5 MiB a map, 27 GiB in all) the last 4.5
    /// minutes are kept and the earlier observations are rejected, naming
    /// the cause. The count (2²⁰) never binds first below 4 KiB a map.
    pub const WHOLE_FILE: Self = Self {
        frames: 1 << 20,
        bytes: 4 << 30,
    };
}

/// What the assembler's bounds dropped so far (for the live link's report).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct AssemblerDrops {
    /// Poses dropped beyond [`MAX_POSES`] (the oldest first).
    pub poses: u64,
    /// Environment frames dropped beyond the [`EnvironmentLimits`].
    pub environment_frames: u64,
    /// Warnings counted but not listed beyond [`MAX_WARNINGS`].
    pub warnings: u64,
}

struct Timed<T> {
    micros: u64,
    value: T,
}

/// An observation waiting for its pose: already radiance, or still the
/// sensor's (compressed) codes, which are smaller and decoded once its
/// pose and the sensor response are known.
enum PendingImage {
    Radiance(Result<RgbImage, AssemblyError>),
    Codes(Box<rhocap_shared::wire::ObservationFrameV2>),
}

/// Interpolates a pose to time `t` between the poses around it (keyed by
/// capture time in µs).
fn pose_at(poses: &BTreeMap<u64, DMat4>, t: u64) -> Option<DMat4> {
    let before = poses.range(..=t).next_back();
    let after = poses
        .range((std::ops::Bound::Excluded(t), std::ops::Bound::Unbounded))
        .next();
    match (before, after) {
        (Some((&b, &value)), _) if b == t => Some(value),
        (Some((&b, vb)), Some((&a, va))) => {
            let s = (t - b) as f64 / (a - b) as f64;
            let (_, rb, tb) = vb.to_scale_rotation_translation();
            let (_, ra, ta) = va.to_scale_rotation_translation();
            Some(DMat4::from_rotation_translation(
                DQuat::slerp(rb, ra, s),
                tb.lerp(ta, s),
            ))
        }
        _ => None,
    }
}

/// A frame's size within the caps of [`crate::image`].
pub(super) fn check_size(width: u32, height: u32) -> Result<(), TooLarge> {
    crate::image::check_size(width as usize, height as usize).map_err(|limit| TooLarge {
        width,
        height,
        limit,
    })
}

/// The frame's radiance as an image; a value that is not a finite,
/// non-negative radiance (NaN, ∞ from an absurd exposure scale, < 0) is
/// refused, as the capture reader refuses it — except at pixels `valid`
/// rules out, which become 0 (whatever a masked texel holds is not light).
fn to_image(
    width: u32,
    height: u32,
    pixels: &PixelsV1,
    exposure_scale: f32,
    valid: impl Fn(usize) -> bool,
) -> Result<RgbImage, PixelsError> {
    let mut v = pixels.to_radiance(exposure_scale);
    for (i, x) in v.iter_mut().enumerate() {
        if !valid(i / 3) {
            *x = 0.0;
        }
    }
    if let Some((i, x)) = v
        .iter()
        .enumerate()
        .find(|(_, x)| !(x.is_finite() && **x >= 0.0))
    {
        let px = i / 3;
        return Err(PixelsError::NotRadiance {
            col: px % width as usize,
            row: px / width as usize,
            channel: i % 3,
            value: *x,
        });
    }
    Ok(RgbImage::from_fn(width, height, |c, r| {
        let i = ((r * width + c) * 3) as usize;
        [v[i], v[i + 1], v[i + 2]]
    }))
}

/// A usable environment frame, or one the light camera saw nothing of.
type EnvEntry = Result<(Arc<RgbImage>, MaskFill), (u32, MaskError)>;

/// An environment frame's map with its mask applied.
fn to_environment(e: &EnvironmentFrameV1) -> Result<EnvEntry, PixelsError> {
    e.validate()?;
    check_size(e.width, e.height)?;
    if e.width != 2 * e.height {
        return Err(PixelsError::NotLatLong {
            width: e.width,
            height: e.height,
        });
    }
    let texel_valid = |i: usize| {
        e.valid_mask
            .as_deref()
            .is_none_or(|m| rhocap_shared::wire::mask_bit(m, i))
    };
    let mut img = to_image(e.width, e.height, &e.pixels, e.exposure_scale, texel_valid)?;
    Ok(
        match fill_masked(&mut img, |c, r| {
            texel_valid(r as usize * e.width as usize + c as usize)
        }) {
            Ok(fill) => Ok((Arc::new(img), fill)),
            Err(err) => Err((e.frame_index, err)),
        },
    )
}

/// "256 MiB", or "240 bytes" below a MiB.
fn bytes_text(bytes: usize) -> String {
    if bytes >= 1 << 20 {
        format!("{} MiB", bytes >> 20)
    } else {
        format!("{bytes} bytes")
    }
}

/// Bytes an environment entry holds (its map; a refused map holds none).
fn env_bytes(entry: &EnvEntry) -> usize {
    match entry {
        Ok((img, _)) => img.pixels.len() * std::mem::size_of::<[f32; 3]>(),
        Err(_) => 0,
    }
}

/// Builds frames from messages in stream order.
pub struct Assembler {
    /// Names the stream in rejections and warnings.
    name: String,
    camera: Option<Calibration>,
    /// Why the last observation calibration was refused, while none is adopted.
    refused_calibration: Option<CameraError>,
    /// By capture time (µs); a pose at a time already held replaces it.
    poses: BTreeMap<u64, DMat4>,
    /// By (capture time, arrival): among equal times the latest arrival is
    /// the one at or before an observation.
    envs: BTreeMap<(u64, u64), EnvEntry>,
    env_arrivals: u64,
    env_bytes: usize,
    env_limits: EnvironmentLimits,
    /// The earliest capture time of an environment frame a bound dropped.
    env_dropped_since: Option<u64>,
    pending: VecDeque<Timed<(u32, PendingImage)>>,
    max_pending: usize,
    /// The observation sensor's radiance per code, once it has arrived
    /// (frames of codes are decoded with it when they are resolved).
    response: Option<Vec<f32>>,
    /// A file: resolve nothing before the end, then in time order with
    /// every message known (so a file need not be in time order).
    whole_file: bool,
    warnings: Vec<String>,
    /// Warnings listed so far (taken or not), at most [`MAX_WARNINGS`].
    warnings_listed: usize,
    drops: AssemblerDrops,
}

impl std::fmt::Debug for Assembler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Assembler")
            .field("name", &self.name)
            .field("pending", &self.pending.len())
            .field("poses", &self.poses.len())
            .field("envs", &self.envs.len())
            .field("drops", &self.drops)
            .finish_non_exhaustive()
    }
}

impl Assembler {
    pub fn new(name: impl Into<String>, max_pending: usize) -> Self {
        Self {
            name: name.into(),
            camera: None,
            refused_calibration: None,
            poses: BTreeMap::new(),
            envs: BTreeMap::new(),
            env_arrivals: 0,
            env_bytes: 0,
            env_limits: EnvironmentLimits::LIVE,
            env_dropped_since: None,
            pending: VecDeque::new(),
            max_pending: max_pending.max(1),
            response: None,
            whole_file: false,
            warnings: Vec::new(),
            warnings_listed: 0,
            drops: AssemblerDrops::default(),
        }
    }

    /// For a recording read whole: frames come out of [`Self::finish`],
    /// sorted by capture time, each resolved against all poses and
    /// environment frames of the file (within [`MAX_POSES`] and
    /// [`EnvironmentLimits::WHOLE_FILE`]).
    pub fn whole_file(name: impl Into<String>) -> Self {
        Self {
            whole_file: true,
            env_limits: EnvironmentLimits::WHOLE_FILE,
            ..Self::new(name, usize::MAX)
        }
    }

    /// The same with other environment limits (tests).
    pub fn with_environment_limits(mut self, limits: EnvironmentLimits) -> Self {
        self.env_limits = limits;
        self
    }

    /// The observation camera, once a valid calibration has arrived.
    pub fn camera(&self) -> Option<Calibration> {
        self.camera
    }

    /// Why the observation camera's calibration was refused, while no
    /// valid one has been adopted.
    pub fn refused_calibration(&self) -> Option<CameraError> {
        self.refused_calibration
    }

    /// What the bounds dropped so far.
    pub fn dropped(&self) -> AssemblerDrops {
        self.drops.clone()
    }

    /// Warnings so far (bad environment frames, refused calibrations and
    /// poses, a changed calibration, drops); at most [`MAX_WARNINGS`] over
    /// the assembler's life, then the summary line of [`Self::finish`].
    pub fn take_warnings(&mut self) -> Vec<String> {
        std::mem::take(&mut self.warnings)
    }

    fn warn(&mut self, warning: String) {
        if self.warnings_listed < MAX_WARNINGS {
            self.warnings_listed += 1;
            self.warnings.push(warning);
        } else {
            self.drops.warnings += 1;
        }
    }

    /// Takes one message; frames that became complete go to `out`.
    pub fn push(&mut self, message: Message, out: &mut Vec<AssembledFrame>) {
        match message {
            Message::CalibrationV1(c) if c.camera == CameraRole::Observation => {
                match (c.calibration.validate(), self.camera) {
                    (Err(e), _) => {
                        self.warn(format!(
                            "{}: the observation camera's calibration is refused: {e}",
                            self.name
                        ));
                        if self.camera.is_none() {
                            self.refused_calibration = Some(e);
                        }
                    }
                    (Ok(()), None) => {
                        self.camera = Some(c.calibration);
                        self.refused_calibration = None;
                    }
                    // A reconnecting agent sends it again: only a change matters.
                    (Ok(()), Some(old)) if old != c.calibration => self.warn(format!(
                        "{}: the observation camera's calibration changed mid-stream; the first one is kept",
                        self.name
                    )),
                    (Ok(()), Some(_)) => {}
                }
            }
            Message::PoseV1(p) => match check_world_from_camera_rows(&p.world_from_camera_rows) {
                Ok(()) => {
                    self.poses
                        .insert(p.capture_time_micros, p.world_from_camera());
                    if self.poses.len() > MAX_POSES {
                        self.poses.pop_first();
                        self.drops.poses += 1;
                        if self.drops.poses == 1 {
                            self.warn(format!(
                                "{}: more than {MAX_POSES} poses wait; the oldest are dropped",
                                self.name
                            ));
                        }
                    }
                }
                Err(e) => self.warn(format!(
                    "{}: pose at t = {} µs refused: world_from_camera: {e}",
                    self.name, p.capture_time_micros
                )),
            },
            Message::EnvironmentFrameV1(e) => match to_environment(&e) {
                Ok(entry) => {
                    if let Err((_, err)) = &entry {
                        self.warn(format!(
                            "{}: environment frame {}: {err}; the observations it would light are rejected",
                            self.name, e.frame_index
                        ));
                    }
                    self.insert_environment(e.capture_time_micros, entry);
                }
                Err(err) => self.warn(format!(
                    "{}: environment frame {} skipped: {err}",
                    self.name, e.frame_index
                )),
            },
            Message::ObservationFrameV1(o) => {
                let img = self.observation_image(&o);
                self.pending.push_back(Timed {
                    micros: o.capture_time_micros,
                    value: (o.frame_index, PendingImage::Radiance(img)),
                });
            }
            Message::SensorResponseV1(r) if r.camera == CameraRole::Observation => {
                match r.validate() {
                    Ok(()) => {
                        // A reconnecting agent sends it again: only a change matters.
                        if self
                            .response
                            .as_ref()
                            .is_some_and(|old| *old != r.radiance_per_code)
                        {
                            self.warn(format!(
                                "{}: the observation sensor's response changed mid-stream; frames from now on use the new one",
                                self.name
                            ));
                        }
                        self.response = Some(r.radiance_per_code);
                    }
                    Err(e) => self.warn(format!(
                        "{}: the observation sensor's response is refused: {e}",
                        self.name
                    )),
                }
            }
            Message::ObservationFrameV2(o) => {
                self.pending.push_back(Timed {
                    micros: o.capture_time_micros,
                    value: (o.frame_index, PendingImage::Codes(Box::new(o))),
                });
            }
            _ => {}
        }
        self.drain(false, out);
    }

    /// A protocol-1 observation's radiance, checked before it is made.
    fn observation_image(&self, o: &ObservationFrameV1) -> Result<RgbImage, AssemblyError> {
        o.validate().map_err(PixelsError::from)?;
        check_size(o.width, o.height).map_err(PixelsError::from)?;
        if let Some(c) = &self.camera
            && (o.width, o.height) != (c.width, c.height)
        {
            // Refused before its image is made.
            return Err(AssemblyError::size_mismatch(
                o.frame_index as usize,
                (o.width, o.height),
                c,
            ));
        }
        Ok(to_image(
            o.width,
            o.height,
            &o.pixels,
            o.exposure_scale,
            |_| true,
        )?)
    }

    fn insert_environment(&mut self, micros: u64, entry: EnvEntry) {
        self.env_bytes += env_bytes(&entry);
        self.envs.insert((micros, self.env_arrivals), entry);
        self.env_arrivals += 1;
        let limits = self.env_limits;
        while self.envs.len() > limits.frames || self.env_bytes > limits.bytes {
            let Some(((t, _), old)) = self.envs.pop_first() else {
                break;
            };
            self.env_bytes -= env_bytes(&old);
            self.env_dropped_since = Some(self.env_dropped_since.map_or(t, |d| d.min(t)));
            self.drops.environment_frames += 1;
            if self.drops.environment_frames == 1 {
                self.warn(format!(
                    "{}: more than {} environment frames or {} of them wait; the oldest are dropped",
                    self.name,
                    limits.frames,
                    bytes_text(limits.bytes)
                ));
            }
        }
    }

    /// The end of the stream: every waiting observation is resolved; then,
    /// when warnings went unlisted, one line says how many.
    pub fn finish(&mut self, out: &mut Vec<AssembledFrame>) {
        self.drain(true, out);
        if self.drops.warnings > 0 {
            self.warnings.push(format!(
                "{}: {} more warnings not listed (only the first {MAX_WARNINGS} are)",
                self.name, self.drops.warnings
            ));
        }
    }

    fn drain(&mut self, all: bool, out: &mut Vec<AssembledFrame>) {
        if self.whole_file {
            if !all {
                return;
            }
            self.pending.make_contiguous().sort_by_key(|o| o.micros);
        }
        while let Some(front) = self.pending.front() {
            let pose_after = self
                .poses
                .last_key_value()
                .is_some_and(|(&t, _)| t >= front.micros);
            if !(all || pose_after || self.pending.len() > self.max_pending) {
                break;
            }
            let o = self.pending.pop_front().expect("front exists");
            out.push(self.resolve(o));
        }
    }

    fn resolve(&mut self, o: Timed<(u32, PendingImage)>) -> AssembledFrame {
        let (index, img) = o.value;
        let index = index as usize;
        let t = o.micros;
        let frame = self.assemble(index, t, img);
        if self.whole_file {
            return (index, frame.map_err(|e| self.named(e)));
        }
        // Frames come in time order: what is older than the pair around t
        // is needed no more (a live stream would otherwise grow forever).
        if let Some((&keep, _)) = self.envs.range(..=(t, u64::MAX)).next_back() {
            let newer = self.envs.split_off(&keep);
            let older = std::mem::replace(&mut self.envs, newer);
            self.env_bytes -= older.values().map(env_bytes).sum::<usize>();
        }
        if let Some((&keep, _)) = self.poses.range(..=t).next_back() {
            self.poses = self.poses.split_off(&keep);
        }
        (index, frame.map_err(|e| self.named(e)))
    }

    fn named(&self, source: AssemblyError) -> FrameError {
        FrameError::Assembly {
            stream: self.name.clone(),
            source,
        }
    }

    /// Observation `index` at `t` µs with its environment frame and pose.
    fn assemble(
        &self,
        index: usize,
        t: u64,
        img: PendingImage,
    ) -> Result<LoadedFrame, AssemblyError> {
        let (observation, observed_region) = match img {
            PendingImage::Radiance(img) => (img?, None),
            PendingImage::Codes(codes) => self.decode_codes(index, &codes)?,
        };
        let camera = self.camera.ok_or(AssemblyError::NoCalibration { index })?;
        if (observation.width, observation.height) != (camera.width, camera.height) {
            return Err(AssemblyError::size_mismatch(
                index,
                (observation.width, observation.height),
                &camera,
            ));
        }
        let (environment, fill) = self
            .envs
            .range(..=(t, u64::MAX))
            .next_back()
            .map(|(_, e)| e.clone())
            .ok_or(match self.env_dropped_since {
                Some(d) if d <= t => AssemblyError::EnvironmentDropped {
                    index,
                    frames: self.env_limits.frames,
                    bytes: self.env_limits.bytes,
                },
                _ => AssemblyError::NoEnvironment { index },
            })?
            .map_err(|(environment, source)| AssemblyError::EnvironmentMasked {
                index,
                environment,
                source,
            })?;
        let world_from_camera =
            pose_at(&self.poses, t).ok_or(AssemblyError::NoPose { index, micros: t })?;
        Ok(LoadedFrame {
            index,
            time_secs: t as f64 * 1e-6,
            observation,
            environment,
            environment_masked_fraction: fill.masked_fraction,
            environment_extrapolated_fraction: fill.extrapolated_fraction,
            world_from_camera,
            observed_region,
        })
    }

    /// A frame of codes as radiance through the sensor response, and the
    /// region it covers (None: the whole image).
    fn decode_codes(
        &self,
        index: usize,
        codes: &rhocap_shared::wire::ObservationFrameV2,
    ) -> Result<(RgbImage, Option<PixelRegion>), AssemblyError> {
        // Its size against the camera before the image is made: a few bytes
        // of codes may declare a huge image.
        if let Some(c) = &self.camera
            && (codes.width, codes.height) != (c.width, c.height)
        {
            return Err(AssemblyError::size_mismatch(
                index,
                (codes.width, codes.height),
                c,
            ));
        }
        self.camera.ok_or(AssemblyError::NoCalibration { index })?;
        let response = self
            .response
            .as_deref()
            .ok_or(AssemblyError::NoResponse { index })?;
        let (img, region) = super::codes::decode(codes, response)
            .map_err(|source| AssemblyError::Codes { index, source })?;
        // The whole image needs no region: the default path.
        let whole = region == PixelRegion::whole(img.width, img.height);
        Ok((img, (!whole).then_some(region)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;
    use rhocap_shared::pose::rows_from_mat4;
    use rhocap_shared::wire::{
        CalibrationV1, EnvironmentFrameV1, ObservationFrameV1, PixelsV1, PoseV1,
    };

    #[test]
    fn poses_interpolate_between_their_timestamps() {
        let a = DMat4::from_translation(DVec3::ZERO);
        let b = DMat4::from_rotation_translation(
            DQuat::from_rotation_y(1.0),
            DVec3::new(2.0, 0.0, 0.0),
        );
        let poses = BTreeMap::from([(100, a), (300, b)]);
        let m = pose_at(&poses, 200).unwrap();
        let (_, r, t) = m.to_scale_rotation_translation();
        assert!((t - DVec3::new(1.0, 0.0, 0.0)).length() < 1e-12);
        // angle_between goes through acos: ~1e-8 resolution near 0.
        assert!(r.angle_between(DQuat::from_rotation_y(0.5)).abs() < 1e-6);
        assert_eq!(pose_at(&poses, 300), Some(b));
        assert_eq!(pose_at(&poses, 50), None);
        assert_eq!(pose_at(&poses, 400), None);
    }

    fn pose(t: u64, x: f64) -> Message {
        Message::PoseV1(PoseV1 {
            capture_time_micros: t,
            world_from_camera_rows: rows_from_mat4(&DMat4::from_translation(DVec3::new(
                x, 0.0, 0.0,
            ))),
            reprojection_error_px: 0.0,
            markers_used: 0,
        })
    }

    fn obs(i: u32, t: u64, w: u32) -> Message {
        Message::ObservationFrameV1(ObservationFrameV1 {
            frame_index: i,
            capture_time_micros: t,
            width: w,
            height: 1,
            pixels: PixelsV1::F32 {
                values: vec![1.0; w as usize * 3],
            },
            exposure_scale: 1.0,
        })
    }

    fn env(t: u64) -> Message {
        Message::EnvironmentFrameV1(EnvironmentFrameV1 {
            frame_index: 0,
            capture_time_micros: t,
            width: 2,
            height: 1,
            pixels: PixelsV1::F32 {
                values: vec![t as f32; 6],
            },
            exposure_scale: 1.0,
            valid_mask: None,
        })
    }

    fn calibration() -> Message {
        Message::CalibrationV1(CalibrationV1 {
            camera: CameraRole::Observation,
            calibration: Calibration::pinhole(2, 1, 2.0, 2.0, 1.0, 0.5),
            world_from_camera_rows: None,
        })
    }

    fn codes(i: u32, t: u64, region: PixelRegion, codes: &[u16]) -> Message {
        use rhocap_shared::codes::{codes_to_le_bytes, row_delta_encode};
        let mut c = codes.to_vec();
        row_delta_encode(&mut c, region.width as usize, 1);
        Message::ObservationFrameV2(rhocap_shared::wire::ObservationFrameV2 {
            frame_index: i,
            capture_time_micros: t,
            width: 2,
            height: 1,
            region,
            channels: 1,
            codes: rhocap_shared::wire::CodesV1::RowDeltaZstd {
                bytes: zstd::bulk::compress(&codes_to_le_bytes(&c), 1).unwrap(),
            },
            radiance_scale: 0.5,
        })
    }

    fn response(table: &[f32]) -> Message {
        Message::SensorResponseV1(rhocap_shared::wire::SensorResponseV1 {
            camera: CameraRole::Observation,
            radiance_per_code: table.to_vec(),
        })
    }

    #[test]
    fn frames_of_codes_become_radiance_through_the_sensor_response() {
        let mut a = Assembler::new("test", 4);
        let mut out = Vec::new();
        let whole = PixelRegion::whole(2, 1);
        let right = PixelRegion {
            x: 1,
            y: 0,
            width: 1,
            height: 1,
        };
        // A frame of codes before the response cannot be decoded; after it,
        // code c reads table[c] × the frame's scale.
        for m in [
            calibration(),
            env(0),
            pose(0, 0.0),
            codes(1, 0, whole, &[1, 2]),
            response(&[0.0, 2.0, 4.0, 6.0]),
            codes(2, 0, whole, &[1, 3]),
            codes(3, 0, right, &[2]),
            codes(4, 0, whole, &[1, 9]),
        ] {
            a.push(m, &mut out);
        }
        a.finish(&mut out);
        let by_index: BTreeMap<usize, _> = out.into_iter().collect();
        assert!(
            by_index[&1]
                .as_ref()
                .unwrap_err()
                .to_string()
                .contains("before any sensor response"),
            "{:?}",
            by_index[&1]
        );
        let f = by_index[&2].as_ref().unwrap();
        assert_eq!(f.observation.pixels, vec![[1.0; 3], [3.0; 3]]);
        assert_eq!(f.observed_region, None, "the whole image needs no region");
        let f = by_index[&3].as_ref().unwrap();
        assert_eq!(f.observation.pixels, vec![[0.0; 3], [2.0; 3]]);
        assert_eq!(f.observed_region, Some(right));
        let e = by_index[&4].as_ref().unwrap_err().to_string();
        assert!(
            e.contains("frame 4") && e.contains("code 9 is beyond"),
            "{e}"
        );
        // A bad response is refused and named; the good one stays.
        let mut a = Assembler::new("test", 4);
        a.push(response(&[0.0, f32::NAN]), &mut Vec::new());
        assert!(a.take_warnings()[0].contains("sensor's response is refused"));
    }

    #[test]
    fn an_observation_waits_for_the_pose_after_it_then_interpolates() {
        let mut a = Assembler::new("test", 4);
        let mut out = Vec::new();
        for m in [calibration(), env(0), pose(0, 0.0), obs(7, 500, 2)] {
            a.push(m, &mut out);
        }
        assert!(out.is_empty(), "the pose at 1000 µs is not there yet");
        a.push(pose(1000, 2.0), &mut out);
        assert_eq!(out.len(), 1);
        let (index, f) = out.pop().unwrap();
        let f = f.unwrap();
        assert_eq!(index, 7);
        assert!((f.world_from_camera.w_axis.x - 1.0).abs() < 1e-12);
        assert_eq!(f.time_secs, 500e-6);
    }

    #[test]
    fn bad_messages_become_rejections_naming_the_frame() {
        let mut a = Assembler::new("live:peer", 1);
        let mut out = Vec::new();
        // Before any calibration, environment or pose.
        a.push(obs(1, 10, 2), &mut out);
        a.finish(&mut out);
        let e = out.pop().unwrap().1.unwrap_err().to_string();
        assert!(
            e.starts_with("live:peer: frame 1: no observation camera calibration"),
            "{e}"
        );
        for m in [calibration(), pose(0, 0.0)] {
            a.push(m, &mut out);
        }
        // Wrong size; then inconsistent pixel count; then no environment.
        a.push(obs(2, 0, 3), &mut out);
        let e = out.pop().unwrap().1.unwrap_err().to_string();
        assert!(e.contains("frame 2: observation 3×1 differs"), "{e}");
        let mut bad = obs(3, 0, 2);
        if let Message::ObservationFrameV1(o) = &mut bad {
            o.width = 1_000_000;
        }
        a.push(bad, &mut out);
        assert!(
            out.pop()
                .unwrap()
                .1
                .unwrap_err()
                .to_string()
                .contains("pixel values")
        );
        a.push(obs(4, 0, 2), &mut out);
        assert!(
            out.pop()
                .unwrap()
                .1
                .unwrap_err()
                .to_string()
                .contains("no environment frame")
        );
        // A bad environment frame is a warning, not a panic.
        let mut e = env(0);
        if let Message::EnvironmentFrameV1(f) = &mut e {
            f.exposure_scale = f32::NAN;
        }
        a.push(e, &mut out);
        assert_eq!(a.take_warnings().len(), 1);
    }

    #[test]
    fn a_masked_environment_is_filled_and_its_share_goes_with_the_frame() {
        // 4×2: the bottom row unseen and NaN, one top texel unseen too.
        let masked = |bad: usize| {
            let mut values = vec![2.0f32; 4 * 2 * 3];
            let mut valid = vec![true; 8];
            for i in [1, 4, 5, 6, 7] {
                values[3 * i..3 * i + 3].fill(f32::NAN);
                valid[i] = false;
            }
            values[3 * bad] = f32::NAN;
            Message::EnvironmentFrameV1(EnvironmentFrameV1 {
                frame_index: 3,
                capture_time_micros: 0,
                width: 4,
                height: 2,
                pixels: PixelsV1::F32 { values },
                exposure_scale: 1.0,
                valid_mask: Some(rhocap_shared::wire::pack_mask(&valid)),
            })
        };
        let mut a = Assembler::new("test", 4);
        let mut out = Vec::new();
        // A NaN where the mask says valid is refused, naming the frame.
        a.push(masked(2), &mut out);
        let w = a.take_warnings();
        assert!(
            w.len() == 1 && w[0].contains("environment frame 3 skipped") && w[0].contains("NaN"),
            "{w:?}"
        );
        // NaNs under the mask are not light: filled from the band.
        for m in [masked(5), calibration(), pose(0, 0.0), obs(1, 0, 2)] {
            a.push(m, &mut out);
        }
        assert!(a.take_warnings().is_empty());
        let f = out.pop().unwrap().1.unwrap();
        assert!(f.environment.pixels.iter().all(|p| *p == [2.0; 3]));
        // One of the four top texels (a quarter of the upper half), and
        // the lower half, which is extrapolated.
        assert!((f.environment_masked_fraction - (0.5 + 0.5 / 4.0)).abs() < 1e-12);
        assert!((f.environment_extrapolated_fraction - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_long_stream_keeps_only_what_later_frames_need() {
        let mut a = Assembler::new("test", 4);
        let mut out = Vec::new();
        a.push(calibration(), &mut out);
        for i in 0..100u64 {
            for m in [pose(i * 10, 0.0), env(i * 10), obs(i as u32, i * 10, 2)] {
                a.push(m, &mut out);
            }
        }
        assert_eq!(out.len(), 100);
        assert!(out.iter().all(|(_, f)| f.is_ok()));
        // Each frame got its own environment.
        let f = out[42].1.as_ref().unwrap();
        assert_eq!(f.environment.pixels[0][0], 420.0);
        assert!(a.envs.len() <= 2 && a.poses.len() <= 2);
    }

    #[test]
    fn a_whole_file_is_resolved_in_time_order_at_the_end() {
        let mut a = Assembler::whole_file("file");
        let mut out = Vec::new();
        for m in [
            calibration(),
            obs(2, 20, 2),
            pose(30, 0.0),
            obs(1, 10, 2),
            env(5),
            pose(0, 0.0),
        ] {
            a.push(m, &mut out);
        }
        assert!(out.is_empty());
        a.finish(&mut out);
        let order: Vec<usize> = out
            .iter()
            .map(|(i, f)| {
                assert!(f.is_ok(), "{f:?}");
                *i
            })
            .collect();
        assert_eq!(order, [1, 2]);
    }

    /// The bounds, one case each: what is pushed (after a calibration), and
    /// what is kept, dropped and warned. No case depends on timing: 100 000
    /// poses in decreasing time order took 111 s with a sorted `Vec`.
    #[test]
    fn memory_is_bounded_whatever_arrives() {
        struct Case {
            what: &'static str,
            whole_file: bool,
            limits: Option<EnvironmentLimits>,
            messages: fn() -> Vec<Message>,
            kept: (usize, usize),
            drops: AssemblerDrops,
            warnings: &'static [&'static str],
        }
        let cases = [
            Case {
                what: "100 000 poses in decreasing time order",
                whole_file: true,
                limits: None,
                messages: || (0..100_000u64).rev().map(|t| pose(t, 0.0)).collect(),
                kept: (100_000, 0),
                drops: AssemblerDrops::default(),
                warnings: &[],
            },
            Case {
                what: "poses beyond the cap: the oldest go",
                whole_file: false,
                limits: None,
                messages: || {
                    (0..MAX_POSES as u64 + 10)
                        .map(|t| pose(1_000_000 + t, 0.0))
                        .collect()
                },
                kept: (MAX_POSES, 0),
                drops: AssemblerDrops {
                    poses: 10,
                    ..AssemblerDrops::default()
                },
                warnings: &["test: more than 262144 poses wait; the oldest are dropped"],
            },
            Case {
                what: "environment frames ahead of every observation (live)",
                whole_file: false,
                limits: None,
                messages: || (0..200).map(|i| env(1_000_000 + i)).collect(),
                kept: (0, EnvironmentLimits::LIVE.frames),
                drops: AssemblerDrops {
                    environment_frames: 200 - EnvironmentLimits::LIVE.frames as u64,
                    ..AssemblerDrops::default()
                },
                warnings: &[
                    "test: more than 64 environment frames or 256 MiB of them wait; the oldest are dropped",
                ],
            },
            Case {
                what: "environment bytes (a 2×1 map is 24 bytes)",
                whole_file: true,
                limits: Some(EnvironmentLimits {
                    frames: 100,
                    bytes: 10 * 24,
                }),
                messages: || (0..30).map(env).collect(),
                kept: (0, 10),
                drops: AssemblerDrops {
                    environment_frames: 20,
                    ..AssemblerDrops::default()
                },
                warnings: &[
                    "test: more than 100 environment frames or 240 bytes of them wait; the oldest are dropped",
                ],
            },
            Case {
                what: "warnings: the first 100, then a count",
                whole_file: false,
                limits: None,
                messages: || {
                    (0..250)
                        .map(|i| {
                            let mut e = env(i);
                            if let Message::EnvironmentFrameV1(f) = &mut e {
                                f.frame_index = i as u32;
                                f.exposure_scale = f32::NAN;
                            }
                            e
                        })
                        .collect()
                },
                kept: (0, 0),
                drops: AssemblerDrops {
                    warnings: 150,
                    ..AssemblerDrops::default()
                },
                warnings: &[],
            },
        ];
        for case in cases {
            let mut a = if case.whole_file {
                Assembler::whole_file("test")
            } else {
                Assembler::new("test", 4)
            };
            if let Some(limits) = case.limits {
                a = a.with_environment_limits(limits);
            }
            let mut out = Vec::new();
            a.push(calibration(), &mut out);
            for m in (case.messages)() {
                a.push(m, &mut out);
            }
            assert_eq!((a.poses.len(), a.envs.len()), case.kept, "{}", case.what);
            assert_eq!(a.dropped(), case.drops, "{}", case.what);
            let warnings = a.take_warnings();
            if case.drops.warnings > 0 {
                assert_eq!(warnings.len(), MAX_WARNINGS, "{}", case.what);
                assert!(
                    warnings[99].starts_with("test: environment frame 99 skipped"),
                    "{}",
                    warnings[99]
                );
                a.finish(&mut out);
                assert_eq!(
                    a.take_warnings(),
                    ["test: 150 more warnings not listed (only the first 100 are)"],
                    "{}",
                    case.what
                );
            } else {
                assert_eq!(warnings, case.warnings, "{}", case.what);
            }
        }
    }

    /// Poses arriving in any order interpolate as in time order; a pose at
    /// a time already held replaces it.
    #[test]
    fn poses_in_any_order_give_the_same_frames() {
        let run = |order: &[u64]| {
            let mut a = Assembler::whole_file("file");
            let mut out = Vec::new();
            for m in [calibration(), env(0), obs(1, 250, 2), obs(2, 600, 2)] {
                a.push(m, &mut out);
            }
            for &t in order {
                a.push(pose(t * 100, t as f64), &mut out);
            }
            a.finish(&mut out);
            out.into_iter()
                .map(|(_, f)| f.unwrap().world_from_camera.w_axis.x)
                .collect::<Vec<_>>()
        };
        let sorted = run(&[0, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(sorted, [2.5, 6.0]);
        assert_eq!(run(&[7, 6, 5, 4, 3, 2, 1, 0]), sorted);
        assert_eq!(run(&[3, 0, 7, 1, 6, 2, 5, 4, 6]), sorted);
    }

    /// In a whole file, an observation whose environment frame a bound
    /// dropped is rejected saying so; the later ones are paired as before.
    #[test]
    fn an_observation_whose_environment_was_dropped_says_so() {
        let mut a = Assembler::whole_file("file").with_environment_limits(EnvironmentLimits {
            frames: 2,
            bytes: 1 << 30,
        });
        let mut out = Vec::new();
        for m in [calibration(), pose(0, 0.0), pose(100, 0.0)] {
            a.push(m, &mut out);
        }
        for t in [0, 10, 20, 30] {
            a.push(env(t), &mut out);
            a.push(obs(t as u32, t + 5, 2), &mut out);
        }
        a.finish(&mut out);
        let got: Vec<String> = out
            .iter()
            .map(|(i, f)| match f {
                Ok(f) => format!("{i}: environment {}", f.environment.pixels[0][0]),
                Err(e) => format!("{i}: {e}"),
            })
            .collect();
        assert_eq!(
            got,
            [
                "0: file: frame 0: its environment frame was dropped (more than 2 environment \
                 frames or 1024 MiB of them waited)",
                "10: file: frame 10: its environment frame was dropped (more than 2 environment \
                 frames or 1024 MiB of them waited)",
                "20: environment 20",
                "30: environment 30",
            ]
        );
        assert_eq!(a.dropped().environment_frames, 2);
    }
}
