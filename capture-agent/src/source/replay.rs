//! Replay of a recording file as a camera source: the frames and poses
//! it holds, at their capture timestamps (optionally sped up) or as fast
//! as the agent takes them.
//!
//! The file is read in chunks, never whole, so a long recording costs the
//! board no more memory than a live camera. Its handshake and goodbye are
//! not replayed (the agent sends its own); calibrations become the
//! source's cameras. A file cut mid-frame is a camera that disappeared:
//! everything before the cut is delivered first.

use super::{CameraInfo, CameraSource, FramePixels, RawFrame, SourceError, SourceItem};
use rhocap_shared::recording::RecordingDecoder;
use rhocap_shared::wire::{CameraRole, Message};
use std::collections::VecDeque;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Largest frame a replayed recording may hold (as the host's reader).
pub const MAX_FRAME_BYTES: usize = 256 << 20;

/// How fast a replay plays.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pace {
    /// At the recorded capture times, `speed` times faster (1 = real time).
    Timestamps { speed: f64 },
    /// No waiting between frames.
    AsFastAsPossible,
}

#[derive(Debug)]
pub struct ReplaySource {
    name: String,
    path: PathBuf,
    file: std::fs::File,
    decoder: Option<RecordingDecoder>,
    cameras: Vec<CameraInfo>,
    pending: VecDeque<SourceItem>,
    pace: Pace,
    /// (first capture time, wall clock then): the replay's time origin.
    origin: Option<(u64, Instant)>,
    frames: u64,
    corrupt_frames: u64,
}

impl ReplaySource {
    /// Opens a recording and reads on until its first frame, so that the
    /// calibrations it carries are known.
    pub fn open(path: &Path, pace: Pace) -> Result<Self, SourceError> {
        let name = format!("replay:{}", path.display());
        let file = std::fs::File::open(path).map_err(|e| SourceError::Open {
            name: name.clone(),
            reason: e.to_string(),
        })?;
        let mut s = Self {
            name,
            path: path.to_owned(),
            file,
            decoder: Some(RecordingDecoder::new(MAX_FRAME_BYTES)),
            cameras: Vec::new(),
            pending: VecDeque::new(),
            pace,
            origin: None,
            frames: 0,
            corrupt_frames: 0,
        };
        while !s.pending.iter().any(|i| matches!(i, SourceItem::Frame(_))) {
            if !s.read_chunk()? {
                break;
            }
        }
        if !s
            .cameras
            .iter()
            .any(|c| c.role == CameraRole::Observation && c.calibration.is_some())
        {
            return Err(SourceError::Format {
                name: s.name.clone(),
                reason:
                    "the recording has no observation camera calibration before its first frame"
                        .into(),
            });
        }
        // Frames arrive as radiance; a replayed light camera sends lat-long maps.
        if !s.cameras.iter().any(|c| c.role == CameraRole::Light) {
            s.cameras.push(CameraInfo {
                role: CameraRole::Light,
                calibration: None,
                response: None,
            });
        }
        Ok(s)
    }

    /// Frames in the file that were damaged and skipped.
    pub fn corrupt_frames(&self) -> u64 {
        self.corrupt_frames
    }

    /// Reads and decodes one chunk; false at the end of the file.
    fn read_chunk(&mut self) -> Result<bool, SourceError> {
        let Some(decoder) = self.decoder.as_mut() else {
            return Ok(false);
        };
        let mut buf = vec![0u8; 1 << 16];
        let n = self.file.read(&mut buf).map_err(|e| SourceError::Lost {
            name: self.name.clone(),
            frames: self.frames,
            reason: e.to_string(),
        })?;
        if n == 0 {
            let summary = self
                .decoder
                .take()
                .expect("checked above")
                .finish()
                .map_err(|e| SourceError::Format {
                    name: self.name.clone(),
                    reason: e.to_string(),
                })?;
            if summary.truncated_bytes > 0 {
                return Err(SourceError::Lost {
                    name: self.name.clone(),
                    frames: self.frames,
                    reason: format!(
                        "{} ends mid-frame ({} bytes of an incomplete frame)",
                        self.path.display(),
                        summary.truncated_bytes
                    ),
                });
            }
            return Ok(false);
        }
        let (cameras, pending, corrupt) = (
            &mut self.cameras,
            &mut self.pending,
            &mut self.corrupt_frames,
        );
        let mut first_codes_frame = None;
        decoder
            .push(&buf[..n], |m| match m {
                Ok(env) => match env.message {
                    Message::CalibrationV1(c) => {
                        cameras.retain(|k| k.role != c.camera);
                        cameras.push(CameraInfo {
                            role: c.camera,
                            calibration: Some(c),
                            response: None,
                        });
                    }
                    Message::PoseV1(p) => pending.push_back(SourceItem::Pose(p)),
                    Message::EnvironmentFrameV1(e) => {
                        pending.push_back(SourceItem::Frame(RawFrame {
                            role: CameraRole::Light,
                            frame_index: e.frame_index,
                            capture_time_micros: e.capture_time_micros,
                            exposure: None,
                            width: e.width,
                            height: e.height,
                            pixels: FramePixels::Radiance {
                                pixels: e.pixels,
                                exposure_scale: e.exposure_scale,
                                valid_mask: e.valid_mask,
                            },
                        }))
                    }
                    Message::ObservationFrameV1(o) => {
                        pending.push_back(SourceItem::Frame(RawFrame {
                            role: CameraRole::Observation,
                            frame_index: o.frame_index,
                            capture_time_micros: o.capture_time_micros,
                            exposure: None,
                            width: o.width,
                            height: o.height,
                            pixels: FramePixels::Radiance {
                                pixels: o.pixels,
                                exposure_scale: o.exposure_scale,
                                valid_mask: None,
                            },
                        }))
                    }
                    // Frames of sensor codes need their sensor response and
                    // a region: not re-sent by a replay (yet). Refused by
                    // name below, not dropped in silence.
                    Message::ObservationFrameV2(o) => {
                        first_codes_frame.get_or_insert(o.frame_index);
                    }
                    // Handshakes, goodbyes, stats and errors of the recorded
                    // session are not this session's.
                    _ => {}
                },
                Err(_) => *corrupt += 1,
            })
            .map_err(|e| SourceError::Format {
                name: self.name.clone(),
                reason: e.to_string(),
            })?;
        if let Some(index) = first_codes_frame {
            return Err(SourceError::Format {
                name: self.name.clone(),
                reason: format!(
                    "observation frame {index} is sensor codes (protocol 4, a device stream recorded with --wire codes), which a replay cannot re-send; reconstruct the file on the host instead (rhocap reconstruct {} --mesh MESH.obj)",
                    self.path.display()
                ),
            });
        }
        Ok(true)
    }

    fn wait_for(&mut self, capture_time_micros: u64) {
        let Pace::Timestamps { speed } = self.pace else {
            return;
        };
        let (t0, wall0) = *self
            .origin
            .get_or_insert((capture_time_micros, Instant::now()));
        let due = Duration::from_secs_f64(
            capture_time_micros.saturating_sub(t0) as f64 * 1e-6 / speed.max(1e-6),
        );
        if let Some(wait) = due.checked_sub(wall0.elapsed()) {
            std::thread::sleep(wait);
        }
    }
}

impl CameraSource for ReplaySource {
    fn name(&self) -> &str {
        &self.name
    }

    fn cameras(&self) -> &[CameraInfo] {
        &self.cameras
    }

    fn yields_poses(&self) -> bool {
        true
    }

    fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError> {
        loop {
            if let Some(item) = self.pending.pop_front() {
                let t = match &item {
                    SourceItem::Frame(f) => {
                        self.frames += 1;
                        f.capture_time_micros
                    }
                    SourceItem::Pose(p) => p.capture_time_micros,
                };
                self.wait_for(t);
                return Ok(Some(item));
            }
            if !self.read_chunk()? {
                return Ok(None);
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rhocap_shared::camera::Calibration;
    use rhocap_shared::framing::encode_envelope;
    use rhocap_shared::recording::recording_header;
    use rhocap_shared::wire::{
        CalibrationV1, Envelope, EnvironmentFrameV1, ObservationFrameV1, PixelsV1, PoseV1,
    };

    /// A small recording: calibration, then per frame a pose, an
    /// environment and an observation, `dt_micros` apart.
    pub(crate) fn recording(frames: u32, dt_micros: u64) -> Vec<u8> {
        let mut file = recording_header().to_vec();
        let mut seq = 0;
        let mut put = |file: &mut Vec<u8>, m: Message| {
            file.extend(encode_envelope(&Envelope::new(seq, m)));
            seq += 1;
        };
        put(
            &mut file,
            Message::CalibrationV1(CalibrationV1 {
                camera: CameraRole::Observation,
                calibration: Calibration::pinhole(4, 2, 4.0, 4.0, 2.0, 1.0),
                world_from_camera_rows: None,
            }),
        );
        let px = |n: usize| PixelsV1::F16 {
            values: vec![half::f16::from_f32(0.5); n],
        };
        for i in 0..frames {
            let t = 1_000 + i as u64 * dt_micros;
            put(
                &mut file,
                Message::PoseV1(PoseV1 {
                    capture_time_micros: t,
                    world_from_camera_rows: rhocap_shared::pose::rows_from_mat4(
                        &glam::DMat4::IDENTITY,
                    ),
                    reprojection_error_px: 0.0,
                    markers_used: 0,
                }),
            );
            put(
                &mut file,
                Message::EnvironmentFrameV1(EnvironmentFrameV1 {
                    frame_index: i,
                    capture_time_micros: t,
                    width: 8,
                    height: 4,
                    pixels: px(8 * 4 * 3),
                    exposure_scale: 1.0,
                    valid_mask: None,
                }),
            );
            put(
                &mut file,
                Message::ObservationFrameV1(ObservationFrameV1 {
                    frame_index: i,
                    capture_time_micros: t,
                    width: 4,
                    height: 2,
                    pixels: px(4 * 2 * 3),
                    exposure_scale: 2.0,
                }),
            );
        }
        put(&mut file, Message::ByeV1);
        file
    }

    fn drain(s: &mut ReplaySource) -> (Vec<SourceItem>, Option<SourceError>) {
        let mut items = Vec::new();
        loop {
            match s.next_item() {
                Ok(Some(i)) => items.push(i),
                Ok(None) => return (items, None),
                Err(e) => return (items, Some(e)),
            }
        }
    }

    #[test]
    fn a_recording_replays_its_cameras_frames_and_poses() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.rhorec");
        std::fs::write(&path, recording(3, 10_000)).unwrap();
        let mut s = ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap();
        let roles: Vec<_> = s.cameras().iter().map(|c| c.role).collect();
        assert_eq!(roles, [CameraRole::Observation, CameraRole::Light]);
        let (items, err) = drain(&mut s);
        assert!(err.is_none());
        assert_eq!(items.len(), 9);
        let frames: Vec<_> = items
            .iter()
            .filter_map(|i| match i {
                SourceItem::Frame(f) => Some((f.role, f.frame_index, f.capture_time_micros)),
                _ => None,
            })
            .collect();
        assert_eq!(frames[4], (CameraRole::Light, 2, 21_000));
        assert_eq!(frames[5], (CameraRole::Observation, 2, 21_000));
        assert!(matches!(&items[0], SourceItem::Pose(p) if p.capture_time_micros == 1_000));
    }

    #[test]
    fn timestamps_pace_the_replay() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.rhorec");
        // 4 frames 50 ms apart at speed 2: the last is due 75 ms in.
        std::fs::write(&path, recording(4, 50_000)).unwrap();
        let t0 = Instant::now();
        let mut s = ReplaySource::open(&path, Pace::Timestamps { speed: 2.0 }).unwrap();
        let (items, _) = drain(&mut s);
        assert_eq!(items.len(), 12);
        assert!(
            t0.elapsed() >= Duration::from_millis(75),
            "{:?}",
            t0.elapsed()
        );
    }

    #[test]
    fn a_cut_file_is_a_lost_camera_after_what_it_holds() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.rhorec");
        let full = recording(3, 10_000);
        std::fs::write(&path, &full[..full.len() * 2 / 3]).unwrap();
        let mut s = ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap();
        let (items, err) = drain(&mut s);
        assert!(!items.is_empty());
        let e = err.expect("the cut is reported");
        assert!(matches!(e, SourceError::Lost { .. }), "{e}");
        assert!(e.to_string().contains("disappeared") && e.to_string().contains("mid-frame"));
        // No calibration at all: refused up front, naming the file.
        std::fs::write(&path, recording_header()).unwrap();
        let e = ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap_err();
        assert!(e.to_string().contains("r.rhorec") && e.to_string().contains("calibration"));
    }

    #[test]
    fn a_recording_of_sensor_codes_is_refused_by_name_not_dropped() {
        use rhocap_shared::codes::PixelRegion;
        use rhocap_shared::wire::{CodesV1, ObservationFrameV2};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("codes.rhorec");
        let mut file = recording(1, 10_000);
        file.extend(encode_envelope(&Envelope::new(
            99,
            Message::ObservationFrameV2(ObservationFrameV2 {
                frame_index: 7,
                capture_time_micros: 20_000,
                width: 4,
                height: 2,
                region: PixelRegion::whole(4, 2),
                channels: 1,
                codes: CodesV1::U16 { bytes: vec![0; 16] },
                radiance_scale: 1.0,
            }),
        )));
        std::fs::write(&path, file).unwrap();
        let e = match ReplaySource::open(&path, Pace::AsFastAsPossible) {
            Err(e) => e,
            Ok(mut s) => drain(&mut s).1.expect("the codes frame is refused"),
        };
        let text = e.to_string();
        assert!(
            text.contains("codes.rhorec")
                && text.contains("observation frame 7 is sensor codes")
                && text.contains("rhocap reconstruct"),
            "{text}"
        );
    }
}
