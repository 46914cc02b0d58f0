//! Replay of a recording file as a camera source: the frames and poses
//! it holds, at their capture timestamps (optionally sped up) or as fast
//! as the agent takes them.
//!
//! The file is read in chunks, never whole, so a long recording costs the
//! board no more memory than a live camera. Its handshake and goodbye are
//! not replayed (the agent sends its own); calibrations become the
//! source's cameras. A file cut mid-frame is a camera that disappeared:
//! everything before the cut is delivered first.
//!
//! Observation frames of sensor codes (`ObservationFrameV2`, protocol 4:
//! a device stream as `rhocap live --record` or the agent's `--record`
//! kept it) are re-sent as recorded ([`FramePixels::Recorded`]), and the
//! observation camera's recorded `SensorResponseV1` becomes its response
//! ([`Response::Recorded`]), sent once per connection as a device camera's
//! is. That response must come before the recording's first frame (where
//! both writers put it): the host needs it before any code. A recording
//! that mixes frames of radiance and of codes replays each as recorded, in
//! order: the host reads either kind in one session.

use super::{CameraInfo, CameraSource, FramePixels, RawFrame, SourceError, SourceItem};
use crate::linearise::Response;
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
    /// The observation camera's recorded response (radiance per code).
    response: Option<Vec<f32>>,
    /// A frame has been decoded: a response first seen after one is too
    /// late for the handshake.
    frame_seen: bool,
    /// Why the file is not replayed beyond what is pending: reported once
    /// that is delivered (or by `open`, when it is found there).
    refused: Option<SourceError>,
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
            response: None,
            frame_seen: false,
            refused: None,
        };
        while !s.pending.iter().any(|i| matches!(i, SourceItem::Frame(_))) {
            if !s.read_chunk()? {
                break;
            }
        }
        if let Some(e) = s.refused.take() {
            return Err(e);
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
        if let Some(table) = &s.response
            && let Some(c) = s
                .cameras
                .iter_mut()
                .find(|c| c.role == CameraRole::Observation)
        {
            c.response = Some(Response::Recorded {
                radiance_per_code: table.clone(),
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
        let (cameras, pending, corrupt, response, frame_seen) = (
            &mut self.cameras,
            &mut self.pending,
            &mut self.corrupt_frames,
            &mut self.response,
            &mut self.frame_seen,
        );
        // Why the recording cannot be replayed on; nothing after it is.
        let mut refusal: Option<String> = None;
        decoder
            .push(&buf[..n], |m| {
                if refusal.is_some() {
                    return;
                }
                let frame = |role, frame_index, capture_time_micros, width, height, pixels| {
                    SourceItem::Frame(RawFrame {
                        role,
                        frame_index,
                        capture_time_micros,
                        exposure: None,
                        width,
                        height,
                        pixels,
                    })
                };
                let env = match m {
                    Ok(env) => env,
                    Err(_) => {
                        *corrupt += 1;
                        return;
                    }
                };
                match env.message {
                    Message::CalibrationV1(c) => {
                        // The camera's recorded response stays with it.
                        let kept = cameras
                            .iter()
                            .find(|k| k.role == c.camera)
                            .and_then(|k| k.response.clone());
                        cameras.retain(|k| k.role != c.camera);
                        cameras.push(CameraInfo {
                            role: c.camera,
                            calibration: Some(c),
                            response: kept,
                        });
                    }
                    Message::SensorResponseV1(r) if r.camera == CameraRole::Observation => {
                        match response.as_ref() {
                            // Every connection's handshake repeats it.
                            Some(known) if *known == r.radiance_per_code => {}
                            Some(_) => {
                                refusal = Some(format!(
                                    "the observation camera's sensor response changes at message {} (a replay sends the first one, once per connection, so the frames after it would decode wrong)",
                                    env.seq
                                ))
                            }
                            None if !*frame_seen => match r.validate() {
                                Ok(()) => *response = Some(r.radiance_per_code),
                                Err(e) => {
                                    refusal = Some(format!(
                                        "the observation camera's sensor response (SensorResponseV1, message {}): {e}",
                                        env.seq
                                    ))
                                }
                            },
                            // Too late for the handshake: a frame of codes
                            // after it is refused below.
                            None => {}
                        }
                    }
                    Message::PoseV1(p) => pending.push_back(SourceItem::Pose(p)),
                    Message::EnvironmentFrameV1(e) => {
                        *frame_seen = true;
                        pending.push_back(frame(
                            CameraRole::Light,
                            e.frame_index,
                            e.capture_time_micros,
                            e.width,
                            e.height,
                            FramePixels::Radiance {
                                pixels: e.pixels,
                                exposure_scale: e.exposure_scale,
                                valid_mask: e.valid_mask,
                            },
                        ))
                    }
                    Message::ObservationFrameV1(o) => {
                        *frame_seen = true;
                        pending.push_back(frame(
                            CameraRole::Observation,
                            o.frame_index,
                            o.capture_time_micros,
                            o.width,
                            o.height,
                            FramePixels::Radiance {
                                pixels: o.pixels,
                                exposure_scale: o.exposure_scale,
                                valid_mask: None,
                            },
                        ))
                    }
                    // Sensor codes go as recorded, beside the recorded
                    // response; without one the host could not decode
                    // them: refused by name, not dropped in silence.
                    Message::ObservationFrameV2(o) if response.is_some() => {
                        *frame_seen = true;
                        pending.push_back(frame(
                            CameraRole::Observation,
                            o.frame_index,
                            o.capture_time_micros,
                            o.width,
                            o.height,
                            FramePixels::Recorded(o),
                        ))
                    }
                    Message::ObservationFrameV2(o) => {
                        refusal = Some(format!(
                            "observation frame {} is sensor codes (protocol 4), but no sensor response (SensorResponseV1) of the observation camera comes before the recording's first frame, so the host could not decode it",
                            o.frame_index
                        ))
                    }
                    // Handshakes, goodbyes, stats and errors of the recorded
                    // session are not this session's.
                    _ => {}
                }
            })
            .map_err(|e| SourceError::Format {
                name: self.name.clone(),
                reason: e.to_string(),
            })?;
        if let Some(reason) = refusal {
            self.decoder = None;
            self.refused = Some(SourceError::Format {
                name: self.name.clone(),
                reason,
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
            if let Some(e) = self.refused.take() {
                return Err(e);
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

    /// The recorded sensor response of [`codes_recording`]: 12-bit codes.
    pub(crate) fn recorded_table() -> Vec<f32> {
        (0..4096).map(|c| 1e-3 * 1.005f32.powi(c)).collect()
    }

    /// A recording as `rhocap live --record` keeps a device stream of
    /// codes: the handshake's calibration and (when `response`) sensor
    /// response, then per frame a pose, a light frame and an observation
    /// frame of 12-bit codes (6×4, one channel, in the planar form with
    /// zstd, a 4×3 region). Returns the file and the frames it holds.
    pub(crate) fn codes_recording(
        frames: u32,
        response: bool,
    ) -> (Vec<u8>, Vec<rhocap_shared::wire::ObservationFrameV2>) {
        use rhocap_shared::codes::PixelRegion;
        use rhocap_shared::wire::{CodesV1, ObservationFrameV2, SensorResponseV1};
        let (w, h) = (6u32, 4u32);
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
                calibration: Calibration::pinhole(w, h, 6.0, 6.0, 3.0, 2.0),
                world_from_camera_rows: None,
            }),
        );
        if response {
            put(
                &mut file,
                Message::SensorResponseV1(SensorResponseV1 {
                    camera: CameraRole::Observation,
                    radiance_per_code: recorded_table(),
                }),
            );
        }
        let mut sent = Vec::new();
        for i in 0..frames {
            let t = 1_000 + i as u64 * 10_000;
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
                    pixels: PixelsV1::F16 {
                        values: vec![half::f16::from_f32(0.5); 8 * 4 * 3],
                    },
                    exposure_scale: 1.0,
                    valid_mask: None,
                }),
            );
            let codes: Vec<u16> = (0..w * h)
                .map(|k| ((k * 331 + i * 17) % 4096) as u16)
                .collect();
            let region = PixelRegion {
                x: 1,
                y: 1,
                width: 4,
                height: 3,
            };
            let bytes = crate::process::encode_region_codes(&codes, w, 1, region, 4095).unwrap();
            let frame = ObservationFrameV2 {
                frame_index: i,
                capture_time_micros: t,
                width: w,
                height: h,
                region,
                channels: 1,
                codes: CodesV1::PlanarZstd { bytes },
                radiance_scale: 0.25 + i as f32,
            };
            put(&mut file, Message::ObservationFrameV2(frame.clone()));
            sent.push(frame);
        }
        put(&mut file, Message::ByeV1);
        (file, sent)
    }

    fn codes_frames(items: &[SourceItem]) -> Vec<&rhocap_shared::wire::ObservationFrameV2> {
        items
            .iter()
            .filter_map(|i| match i {
                SourceItem::Frame(RawFrame {
                    pixels: FramePixels::Recorded(o),
                    ..
                }) => Some(o),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn a_recording_of_sensor_codes_replays_its_frames_as_recorded_with_its_response() {
        use crate::process::{FrameProcessor, LightMapOptions, ProcessOptions};
        use rhocap_shared::wire::SensorResponseV1;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("codes.rhorec");
        let (file, sent) = codes_recording(3, true);
        std::fs::write(&path, file).unwrap();
        let mut s = ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap();
        let observation = &s.cameras()[0];
        assert_eq!(observation.role, CameraRole::Observation);
        assert_eq!(
            observation.response,
            Some(Response::Recorded {
                radiance_per_code: recorded_table()
            })
        );
        let cameras = s.cameras().to_vec();
        let (items, err) = drain(&mut s);
        assert!(err.is_none(), "{err:?}");
        // Poses and light frames as before, each frame of codes in its place.
        assert_eq!(items.len(), 9);
        assert!(matches!(&items[0], SourceItem::Pose(p) if p.capture_time_micros == 1_000));
        assert_eq!(codes_frames(&items), sent.iter().collect::<Vec<_>>());
        let SourceItem::Frame(f) = &items[2] else {
            panic!("{:?}", items[2])
        };
        assert_eq!(
            (
                f.role,
                f.frame_index,
                f.capture_time_micros,
                f.width,
                f.height
            ),
            (CameraRole::Observation, 0, 1_000, 6, 4)
        );
        // Through the processor, whatever the wire format: the recorded
        // message byte for byte, the recorded response offered beside it.
        for options in [
            ProcessOptions::default(),
            ProcessOptions::f16(LightMapOptions::default()),
        ] {
            let p = FrameProcessor::new(&cameras, &options).unwrap();
            assert_eq!(
                p.sensor_response(CameraRole::Observation),
                Some(SensorResponseV1 {
                    camera: CameraRole::Observation,
                    radiance_per_code: recorded_table(),
                })
            );
            assert_eq!(p.sensor_response(CameraRole::Light), None);
            let mut out = Vec::new();
            for item in &items {
                if let SourceItem::Frame(f) = item
                    && f.role == CameraRole::Observation
                {
                    out.push(p.process(f.clone()).unwrap());
                }
            }
            let wire = |m: &Message| encode_envelope(&Envelope::new(5, m.clone()));
            let recorded: Vec<_> = sent
                .iter()
                .map(|f| wire(&Message::ObservationFrameV2(f.clone())))
                .collect();
            assert_eq!(out.iter().map(wire).collect::<Vec<_>>(), recorded);
        }
    }

    #[test]
    fn a_recording_mixing_radiance_and_codes_replays_each_as_recorded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mixed.rhorec");
        let (mut file, sent) = codes_recording(2, true);
        file.extend(encode_envelope(&Envelope::new(
            90,
            Message::ObservationFrameV1(ObservationFrameV1 {
                frame_index: 2,
                capture_time_micros: 30_000,
                width: 6,
                height: 4,
                pixels: PixelsV1::F16 {
                    values: vec![half::f16::from_f32(0.5); 6 * 4 * 3],
                },
                exposure_scale: 2.0,
            }),
        )));
        std::fs::write(&path, file).unwrap();
        let mut s = ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap();
        let (items, err) = drain(&mut s);
        assert!(err.is_none(), "{err:?}");
        assert_eq!(codes_frames(&items), sent.iter().collect::<Vec<_>>());
        let Some(SourceItem::Frame(last)) = items.last() else {
            panic!("{items:?}")
        };
        assert!(
            last.frame_index == 2 && matches!(last.pixels, FramePixels::Radiance { .. }),
            "{last:?}"
        );
    }

    #[test]
    fn a_recording_of_sensor_codes_without_its_response_is_refused_by_name() {
        use rhocap_shared::wire::SensorResponseV1;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("codes.rhorec");
        let refused = |file: Vec<u8>| -> String {
            std::fs::write(&path, file).unwrap();
            let e = match ReplaySource::open(&path, Pace::AsFastAsPossible) {
                Err(e) => e,
                Ok(mut s) => drain(&mut s).1.expect("the recording is refused"),
            };
            assert!(matches!(e, SourceError::Format { .. }), "{e:?}");
            let text = e.to_string();
            assert!(text.contains("codes.rhorec"), "{text}");
            text
        };
        // No response at all.
        let text = refused(codes_recording(2, false).0);
        assert!(
            text.contains("observation frame 0 is sensor codes")
                && text.contains("no sensor response (SensorResponseV1)"),
            "{text}"
        );
        let response = |table: Vec<f32>| {
            Message::SensorResponseV1(SensorResponseV1 {
                camera: CameraRole::Observation,
                radiance_per_code: table,
            })
        };
        let (_, frames) = codes_recording(1, true);
        let codes_frame = Message::ObservationFrameV2(frames[0].clone());
        // A response after the first frame came too late for the handshake.
        let mut late = recording(1, 10_000);
        for (i, m) in [response(recorded_table()), codes_frame.clone()]
            .into_iter()
            .enumerate()
        {
            late.extend(encode_envelope(&Envelope::new(50 + i as u32, m)));
        }
        let text = refused(late);
        assert!(
            text.contains("observation frame 0 is sensor codes"),
            "{text}"
        );
        // Found beyond the first chunks: what comes before is replayed first.
        let mut long = recording(400, 1_000);
        assert!(long.len() > 2 << 16);
        long.extend(encode_envelope(&Envelope::new(9_999, codes_frame.clone())));
        std::fs::write(&path, long).unwrap();
        let mut s = ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap();
        let (items, e) = drain(&mut s);
        assert_eq!(items.len(), 3 * 400);
        let text = e.expect("refused after its frames").to_string();
        assert!(
            text.contains("codes.rhorec") && text.contains("observation frame 0 is sensor codes"),
            "{text}"
        );
        // A second, different response: the frames after it would decode wrong.
        let (mut changed, _) = codes_recording(1, true);
        let mut other = recorded_table();
        other[7] *= 2.0;
        changed.extend(encode_envelope(&Envelope::new(60, response(other))));
        let text = refused(changed);
        assert!(
            text.contains("sensor response changes at message 60"),
            "{text}"
        );
        // The same response again (a reconnect's handshake) is fine.
        let (mut again, _) = codes_recording(1, true);
        again.extend(encode_envelope(&Envelope::new(
            60,
            response(recorded_table()),
        )));
        std::fs::write(&path, again).unwrap();
        let mut s = ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap();
        assert!(drain(&mut s).1.is_none());
        // A response that is no table of radiance.
        let mut bad = recording_header().to_vec();
        let mut table = recorded_table();
        table[3] = f32::NAN;
        for (i, m) in [response(table), codes_frame].into_iter().enumerate() {
            bad.extend(encode_envelope(&Envelope::new(i as u32, m)));
        }
        let text = refused(bad);
        assert!(
            text.contains("sensor response (SensorResponseV1, message 0)"),
            "{text}"
        );
    }
}
