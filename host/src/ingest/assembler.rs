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
//! Messages are trusted no further than their validation: a bad frame
//! becomes a rejection naming the source and frame, never a panic.

use super::capture::LoadedFrame;
use crate::image::RgbImage;
use crate::lighting::mask::{MaskError, MaskFill, fill_masked};
use glam::{DMat4, DQuat};
use rhocap_shared::camera::Calibration;
use rhocap_shared::wire::{CameraRole, EnvironmentFrameV1, Message, PixelsV1};
use std::collections::VecDeque;
use std::sync::Arc;

/// A frame for the pipeline: (index, the frame or why it is unusable).
pub type AssembledFrame = (usize, Result<LoadedFrame, String>);

struct Timed<T> {
    micros: u64,
    value: T,
}

/// Interpolates a pose to time `t` between the poses around it.
fn pose_at(poses: &[Timed<DMat4>], t: u64) -> Option<DMat4> {
    let i = poses.partition_point(|p| p.micros <= t);
    let before = i.checked_sub(1).map(|k| &poses[k]);
    let after = poses.get(i);
    match (before, after) {
        (Some(b), _) if b.micros == t => Some(b.value),
        (Some(b), Some(a)) => {
            let s = (t - b.micros) as f64 / (a.micros - b.micros) as f64;
            let (_, rb, tb) = b.value.to_scale_rotation_translation();
            let (_, ra, ta) = a.value.to_scale_rotation_translation();
            Some(DMat4::from_rotation_translation(
                DQuat::slerp(rb, ra, s),
                tb.lerp(ta, s),
            ))
        }
        _ => None,
    }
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
) -> Result<RgbImage, String> {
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
        return Err(format!(
            "pixel ({}, {}) channel {} is {x}, not a finite non-negative radiance",
            px % width as usize,
            px / width as usize,
            i % 3
        ));
    }
    Ok(RgbImage::from_fn(width, height, |c, r| {
        let i = ((r * width + c) * 3) as usize;
        [v[i], v[i + 1], v[i + 2]]
    }))
}

/// A usable environment frame, or one the light camera saw nothing of.
type EnvEntry = Result<(Arc<RgbImage>, MaskFill), (u32, MaskError)>;

/// An environment frame's map with its mask applied.
fn to_environment(e: &EnvironmentFrameV1) -> Result<EnvEntry, String> {
    e.validate().map_err(|err| err.to_string())?;
    if e.width != 2 * e.height {
        return Err(format!(
            "{}×{} is not a 2:1 lat-long map",
            e.width, e.height
        ));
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

/// Builds frames from messages in stream order.
pub struct Assembler {
    /// Names the stream in rejections and warnings.
    name: String,
    camera: Option<Calibration>,
    poses: Vec<Timed<DMat4>>,
    envs: Vec<Timed<EnvEntry>>,
    pending: VecDeque<Timed<(u32, Result<RgbImage, String>)>>,
    max_pending: usize,
    /// A file: resolve nothing before the end, then in time order with
    /// every message known (so a file need not be in time order).
    whole_file: bool,
    warnings: Vec<String>,
}

impl std::fmt::Debug for Assembler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Assembler")
            .field("name", &self.name)
            .field("pending", &self.pending.len())
            .finish_non_exhaustive()
    }
}

impl Assembler {
    pub fn new(name: impl Into<String>, max_pending: usize) -> Self {
        Self {
            name: name.into(),
            camera: None,
            poses: Vec::new(),
            envs: Vec::new(),
            pending: VecDeque::new(),
            max_pending: max_pending.max(1),
            whole_file: false,
            warnings: Vec::new(),
        }
    }

    /// For a recording read whole: frames come out of [`Self::finish`],
    /// sorted by capture time, each resolved against all poses and
    /// environment frames of the file.
    pub fn whole_file(name: impl Into<String>) -> Self {
        Self {
            whole_file: true,
            ..Self::new(name, usize::MAX)
        }
    }

    /// The observation camera, once its calibration has arrived.
    pub fn camera(&self) -> Option<Calibration> {
        self.camera
    }

    /// Warnings so far (bad environment frames, a changed calibration).
    pub fn take_warnings(&mut self) -> Vec<String> {
        std::mem::take(&mut self.warnings)
    }

    /// Takes one message; frames that became complete go to `out`.
    pub fn push(&mut self, message: Message, out: &mut Vec<AssembledFrame>) {
        match message {
            Message::CalibrationV1(c) if c.camera == CameraRole::Observation => {
                match self.camera {
                    None => self.camera = Some(c.calibration),
                    // A reconnecting agent sends it again: only a change matters.
                    Some(old) if old != c.calibration => self.warnings.push(format!(
                        "{}: the observation camera's calibration changed mid-stream; the first one is kept",
                        self.name
                    )),
                    Some(_) => {}
                }
            }
            Message::PoseV1(p) => {
                let i = self
                    .poses
                    .partition_point(|q| q.micros <= p.capture_time_micros);
                self.poses.insert(
                    i,
                    Timed {
                        micros: p.capture_time_micros,
                        value: p.world_from_camera(),
                    },
                );
            }
            Message::EnvironmentFrameV1(e) => match to_environment(&e) {
                Ok(entry) => {
                    if let Err((_, err)) = &entry {
                        self.warnings.push(format!(
                            "{}: environment frame {}: {err}; the observations it would light are rejected",
                            self.name, e.frame_index
                        ));
                    }
                    let i = self
                        .envs
                        .partition_point(|q| q.micros <= e.capture_time_micros);
                    self.envs.insert(
                        i,
                        Timed {
                            micros: e.capture_time_micros,
                            value: entry,
                        },
                    );
                }
                Err(err) => self.warnings.push(format!(
                    "{}: environment frame {} skipped: {err}",
                    self.name, e.frame_index
                )),
            },
            Message::ObservationFrameV1(o) => {
                let img = o.validate().map_err(|e| e.to_string()).and_then(|()| {
                    to_image(o.width, o.height, &o.pixels, o.exposure_scale, |_| true)
                });
                self.pending.push_back(Timed {
                    micros: o.capture_time_micros,
                    value: (o.frame_index, img),
                });
            }
            _ => {}
        }
        self.drain(false, out);
    }

    /// The end of the stream: every waiting observation is resolved.
    pub fn finish(&mut self, out: &mut Vec<AssembledFrame>) {
        self.drain(true, out);
    }

    fn drain(&mut self, all: bool, out: &mut Vec<AssembledFrame>) {
        if self.whole_file {
            if !all {
                return;
            }
            self.pending.make_contiguous().sort_by_key(|o| o.micros);
        }
        while let Some(front) = self.pending.front() {
            let pose_after = self.poses.last().is_some_and(|p| p.micros >= front.micros);
            if !(all || pose_after || self.pending.len() > self.max_pending) {
                break;
            }
            let o = self.pending.pop_front().expect("front exists");
            out.push(self.resolve(o));
        }
    }

    fn resolve(&mut self, o: Timed<(u32, Result<RgbImage, String>)>) -> AssembledFrame {
        let (index, img) = o.value;
        let index = index as usize;
        let t = o.micros;
        let frame = (|| {
            let observation = img?;
            let camera = self.camera.ok_or_else(|| {
                format!("frame {index}: no observation camera calibration before it")
            })?;
            if (observation.width, observation.height) != (camera.width, camera.height) {
                return Err(format!(
                    "frame {index}: observation {}×{} differs from the camera's {}×{}",
                    observation.width, observation.height, camera.width, camera.height
                ));
            }
            let k = self.envs.partition_point(|e| e.micros <= t);
            let (environment, fill) = k
                .checked_sub(1)
                .map(|k| self.envs[k].value.clone())
                .ok_or_else(|| format!("frame {index}: no environment frame at or before it"))?
                .map_err(|(j, err)| format!("frame {index}: its environment frame {j}: {err}"))?;
            let world_from_camera = pose_at(&self.poses, t)
                .ok_or_else(|| format!("frame {index}: no pose around t = {t} µs"))?;
            Ok(LoadedFrame {
                index,
                time_secs: t as f64 * 1e-6,
                observation,
                environment,
                environment_masked_fraction: fill.masked_fraction,
                environment_extrapolated_fraction: fill.extrapolated_fraction,
                world_from_camera,
            })
        })();
        if self.whole_file {
            return (index, frame.map_err(|e| format!("{}: {e}", self.name)));
        }
        // Frames come in time order: what is older than the pair around t
        // is needed no more (a live stream would otherwise grow forever).
        let k = self.envs.partition_point(|e| e.micros <= t);
        if k > 1 {
            self.envs.drain(..k - 1);
        }
        let k = self.poses.partition_point(|p| p.micros <= t);
        if k > 1 {
            self.poses.drain(..k - 1);
        }
        (index, frame.map_err(|e| format!("{}: {e}", self.name)))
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
        let poses = [
            Timed {
                micros: 100,
                value: a,
            },
            Timed {
                micros: 300,
                value: b,
            },
        ];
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
        let e = out.pop().unwrap().1.unwrap_err();
        assert!(
            e.starts_with("live:peer: frame 1: no observation camera calibration"),
            "{e}"
        );
        for m in [calibration(), pose(0, 0.0)] {
            a.push(m, &mut out);
        }
        // Wrong size; then inconsistent pixel count; then no environment.
        a.push(obs(2, 0, 3), &mut out);
        let e = out.pop().unwrap().1.unwrap_err();
        assert!(e.contains("frame 2: observation 3×1 differs"), "{e}");
        let mut bad = obs(3, 0, 2);
        if let Message::ObservationFrameV1(o) = &mut bad {
            o.width = 1_000_000;
        }
        a.push(bad, &mut out);
        assert!(out.pop().unwrap().1.unwrap_err().contains("pixel values"));
        a.push(obs(4, 0, 2), &mut out);
        assert!(
            out.pop()
                .unwrap()
                .1
                .unwrap_err()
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
}
