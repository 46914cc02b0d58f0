//! Recordings: the agent's framed message stream saved to a file (format
//! in `rhocap_shared::recording`), written from a capture folder and read
//! back as a frame source for `rhocap reconstruct`.
//!
//! A recording carries the observation camera's calibration, poses with
//! capture timestamps, environment frames and observation frames, each
//! with its own timestamp. Each observation frame is paired with the
//! latest environment frame at or before it and with the pose interpolated
//! to its capture time (translation linear, rotation slerp): tracking and
//! frames do not arrive in lockstep on a real rig.

use super::capture::{Capture, EnvCache, LoadedFrame};
use crate::image::RgbImage;
use crate::pipeline::{FrameSource, Rejection};
use glam::{DMat3, DMat4, DQuat};
use rhocap_shared::camera::Calibration;
use rhocap_shared::framing::encode_envelope;
use rhocap_shared::pose::rows_from_mat4;
use rhocap_shared::recording::{RecordingDecoder, recording_header};
use rhocap_shared::wire::{
    CalibrationV1, CameraRole, Capabilities, Envelope, EnvironmentFrameV1, HelloV1, Message,
    ObservationFrameV1, PROTOCOL_VERSION, PixelsV1, PoseV1,
};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Largest frame a recording may hold (a 4K RGB f32 frame fits).
pub const MAX_FRAME_BYTES: usize = 256 << 20;

#[derive(Debug, thiserror::Error)]
pub enum RecordingFileError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{path}: {source}")]
    Format {
        path: PathBuf,
        #[source]
        source: rhocap_shared::recording::RecordingError,
    },
    #[error("{path}: the recording has no observation camera calibration")]
    NoCalibration { path: PathBuf },
    #[error(transparent)]
    Capture(#[from] super::capture::CaptureError),
}

fn micros(secs: f64) -> u64 {
    (secs.max(0.0) * 1e6).round() as u64
}

fn pixels(img: &RgbImage) -> (PixelsV1, f32) {
    let flat: Vec<f32> = img.pixels.iter().flat_map(|p| *p).collect();
    let (values, scale) = rhocap_shared::radiance::encode_f16_scaled(&flat);
    (PixelsV1::F16 { values }, scale)
}

/// Writes every frame of a capture folder as a recording (half floats with
/// a per-frame exposure scale, as the agent sends them). Returns the frames
/// written; bad frames are skipped as the reader would skip them.
pub fn write_recording(capture: &Capture, path: &Path) -> Result<usize, RecordingFileError> {
    let io = |e: std::io::Error| RecordingFileError::Io {
        path: path.to_owned(),
        reason: e.to_string(),
    };
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    out.write_all(&recording_header()).map_err(io)?;
    let mut seq = 0u32;
    let mut send = |out: &mut std::io::BufWriter<std::fs::File>,
                    message: Message|
     -> Result<(), RecordingFileError> {
        out.write_all(&encode_envelope(&Envelope::new(seq, message)))
            .map_err(io)?;
        seq += 1;
        Ok(())
    };
    send(
        &mut out,
        Message::HelloV1(HelloV1 {
            protocol_version: PROTOCOL_VERSION,
            agent_name: "rhocap capture export".into(),
            capabilities: Capabilities {
                observation_camera: true,
                light_camera: true,
                pose: true,
                f16_frames: true,
                recording: true,
            },
            max_frame_bytes: MAX_FRAME_BYTES as u32,
        }),
    )?;
    send(
        &mut out,
        Message::CalibrationV1(CalibrationV1 {
            camera: CameraRole::Observation,
            calibration: capture.observation_camera,
            world_from_camera_rows: None,
        }),
    )?;
    let mut cache = EnvCache::default();
    let mut written = 0;
    for entry in &capture.frames {
        let Ok(f) = capture.load_frame(entry, &mut cache) else {
            continue;
        };
        let t = micros(f.time_secs);
        send(
            &mut out,
            Message::PoseV1(PoseV1 {
                capture_time_micros: t,
                world_from_camera_rows: rows_from_mat4(&f.world_from_camera),
                reprojection_error_px: 0.0,
                markers_used: 0,
            }),
        )?;
        // The environment is rotated into the object frame before it goes
        // on the link, as the agent does.
        let env = rotate_environment(&f.environment, capture.world_from_environment);
        let (px, scale) = pixels(&env);
        send(
            &mut out,
            Message::EnvironmentFrameV1(EnvironmentFrameV1 {
                frame_index: entry.index as u32,
                capture_time_micros: t,
                width: env.width,
                height: env.height,
                pixels: px,
                exposure_scale: scale,
                valid_mask: None,
            }),
        )?;
        let (px, scale) = pixels(&f.observation);
        send(
            &mut out,
            Message::ObservationFrameV1(ObservationFrameV1 {
                frame_index: entry.index as u32,
                capture_time_micros: t,
                width: f.observation.width,
                height: f.observation.height,
                pixels: px,
                exposure_scale: scale,
            }),
        )?;
        written += 1;
    }
    send(&mut out, Message::ByeV1)?;
    out.flush().map_err(io)?;
    Ok(written)
}

/// A lat-long map resampled (nearest texel) so that its directions are
/// world directions: identity rotations are returned as they are.
fn rotate_environment(env: &Arc<RgbImage>, world_from_environment: DMat3) -> RgbImage {
    if world_from_environment.abs_diff_eq(DMat3::IDENTITY, 1e-12) {
        return env.as_ref().clone();
    }
    let e = crate::lighting::Environment::new(env.clone(), world_from_environment);
    RgbImage::from_fn(env.width, env.height, |c, r| {
        e.radiance(rhocap_shared::envmap::texel_direction(
            c, r, env.width, env.height,
        ))
        .map(|v| v as f32)
    })
}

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

/// Reads a recording into a frame source. A recording cut mid-frame gives
/// every complete frame before the cut, with a warning naming the cut.
pub fn recording_source(
    path: &Path,
    max_frames: Option<usize>,
) -> Result<FrameSource<'static>, RecordingFileError> {
    let io = |e: std::io::Error| RecordingFileError::Io {
        path: path.to_owned(),
        reason: e.to_string(),
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut decoder = RecordingDecoder::new(MAX_FRAME_BYTES);
    let mut camera: Option<Calibration> = None;
    let mut poses: Vec<Timed<DMat4>> = Vec::new();
    let mut envs: Vec<Timed<Arc<RgbImage>>> = Vec::new();
    let mut observations: Vec<Timed<(u32, Result<RgbImage, String>)>> = Vec::new();
    let mut warnings = Vec::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        decoder
            .push(&buf[..n], |msg| match msg {
                Ok(env) => match env.message {
                    Message::CalibrationV1(c) if c.camera == CameraRole::Observation => {
                        camera = Some(c.calibration)
                    }
                    Message::PoseV1(p) => poses.push(Timed {
                        micros: p.capture_time_micros,
                        value: p.world_from_camera(),
                    }),
                    Message::EnvironmentFrameV1(e) => {
                        if e.validate().is_ok() {
                            let v = e.pixels.to_radiance(e.exposure_scale);
                            let img = RgbImage::from_fn(e.width, e.height, |c, r| {
                                let i = ((r * e.width + c) * 3) as usize;
                                [v[i], v[i + 1], v[i + 2]]
                            });
                            envs.push(Timed {
                                micros: e.capture_time_micros,
                                value: Arc::new(img),
                            });
                        }
                    }
                    Message::ObservationFrameV1(o) => {
                        let img = o.validate().map_err(|e| e.to_string()).map(|()| {
                            let v = o.pixels.to_radiance(o.exposure_scale);
                            RgbImage::from_fn(o.width, o.height, |c, r| {
                                let i = ((r * o.width + c) * 3) as usize;
                                [v[i], v[i + 1], v[i + 2]]
                            })
                        });
                        observations.push(Timed {
                            micros: o.capture_time_micros,
                            value: (o.frame_index, img),
                        });
                    }
                    _ => {}
                },
                Err(e) => warnings.push(format!(
                    "{}: undecodable message skipped: {e}",
                    path.display()
                )),
            })
            .map_err(|source| RecordingFileError::Format {
                path: path.to_owned(),
                source,
            })?;
    }
    let summary = decoder
        .finish()
        .map_err(|source| RecordingFileError::Format {
            path: path.to_owned(),
            source,
        })?;
    if summary.truncated_bytes > 0 {
        warnings.push(format!("{}: cut mid-frame ({} bytes of an incomplete frame at the end); every complete frame before the cut is used", path.display(), summary.truncated_bytes));
    }
    if summary.frames.frames_corrupt > 0 {
        warnings.push(format!(
            "{}: {} corrupt frames skipped",
            path.display(),
            summary.frames.frames_corrupt
        ));
    }
    let camera = camera.ok_or_else(|| RecordingFileError::NoCalibration {
        path: path.to_owned(),
    })?;
    poses.sort_by_key(|p| p.micros);
    envs.sort_by_key(|e| e.micros);
    observations.sort_by_key(|o| o.micros);
    observations.truncate(max_frames.unwrap_or(usize::MAX));
    let expected = observations.len();
    let name = path.display().to_string();
    let frames = observations.into_iter().map(move |o| {
        let (index, img) = o.value;
        let index = index as usize;
        let frame = (|| {
            let observation = img?;
            if (observation.width, observation.height) != (camera.width, camera.height) {
                return Err(format!(
                    "frame {index}: observation {}×{} differs from the camera's {}×{}",
                    observation.width, observation.height, camera.width, camera.height
                ));
            }
            let k = envs.partition_point(|e| e.micros <= o.micros);
            let env = envs
                .get(k.saturating_sub(1))
                .ok_or_else(|| format!("frame {index}: no environment frame in the recording"))?;
            let world_from_camera = pose_at(&poses, o.micros)
                .ok_or_else(|| format!("frame {index}: no pose around t = {} µs", o.micros))?;
            Ok(LoadedFrame {
                index,
                time_secs: o.micros as f64 * 1e-6,
                observation,
                environment: env.value.clone(),
                world_from_camera,
            })
        })();
        (index, frame.map_err(|e| format!("{name}: {e}")))
    });
    Ok(FrameSource {
        name: path.display().to_string(),
        camera,
        world_from_environment: DMat3::IDENTITY,
        frames: Box::new(frames),
        expected,
        rejected: Vec::<Rejection>::new(),
        warnings,
        truth: None,
        patches: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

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
}
