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

use super::assembler::Assembler;
use super::capture::{Capture, EnvCache};
use super::source::{FrameSource, Rejection};
use crate::image::RgbImage;
use glam::DMat3;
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
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Format {
        path: PathBuf,
        #[source]
        source: rhocap_shared::recording::RecordingError,
    },
    #[error("{path}: the recording has no observation camera calibration")]
    NoCalibration { path: PathBuf },
    /// Its only observation calibrations were refused ([`Calibration::validate`]).
    ///
    /// [`Calibration::validate`]: rhocap_shared::camera::Calibration::validate
    #[error("{path}: the observation camera's calibration is refused: {source}")]
    BadCalibration {
        path: PathBuf,
        #[source]
        source: rhocap_shared::camera::CameraError,
    },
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
    let io = |source: std::io::Error| RecordingFileError::Io {
        path: path.to_owned(),
        source,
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

/// Reads a recording into a frame source. A recording cut mid-frame gives
/// every complete frame before the cut, with a warning naming the cut.
pub fn recording_source(
    path: &Path,
    max_frames: Option<usize>,
) -> Result<FrameSource<'static>, RecordingFileError> {
    let io = |source: std::io::Error| RecordingFileError::Io {
        path: path.to_owned(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut decoder = RecordingDecoder::new(MAX_FRAME_BYTES);
    let name = path.display().to_string();
    let mut assembler = Assembler::whole_file(name.clone());
    let mut frames = Vec::new();
    let mut warnings = Vec::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        decoder
            .push(&buf[..n], |msg| match msg {
                Ok(env) => assembler.push(env.message, &mut frames),
                Err(e) => warnings.push(format!("{name}: undecodable message skipped: {e}")),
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
    assembler.finish(&mut frames);
    warnings.extend(assembler.take_warnings());
    if summary.truncated_bytes > 0 {
        warnings.push(format!("{name}: cut mid-frame ({} bytes of an incomplete frame at the end); every complete frame before the cut is used", summary.truncated_bytes));
    }
    if summary.frames.frames_corrupt > 0 {
        warnings.push(format!(
            "{name}: {} corrupt frames skipped",
            summary.frames.frames_corrupt
        ));
    }
    let camera = assembler.camera().ok_or_else(|| {
        let path = path.to_owned();
        match assembler.refused_calibration() {
            Some(source) => RecordingFileError::BadCalibration { path, source },
            None => RecordingFileError::NoCalibration { path },
        }
    })?;
    frames.truncate(max_frames.unwrap_or(usize::MAX));
    let expected = frames.len();
    Ok(FrameSource {
        name,
        camera,
        world_from_environment: DMat3::IDENTITY,
        frames: Box::new(frames.into_iter()),
        expected,
        rejected: Vec::<Rejection>::new(),
        warnings,
        truth: None,
        patches: None,
    })
}
