//! GenICam cameras through Aravis 0.8 (the device part behind the `aravis`
//! feature; apt libaravis-dev). `aravis:fake` is Aravis's in-process fake
//! camera, a complete GenICam device model (registers, XML, streaming);
//! `aravis:ID` opens a real device (or `arv-fake-gv-camera-0.8`) by id.
//!
//! Aravis objects are GLib objects that must stay on one thread: a grab
//! thread owns the camera and hands frames over a short channel.

use super::{CameraInfo, CameraSource, ExposureSetting, SourceError};

/// Opens a GenICam device (`fake` or an Aravis device id) for one camera;
/// `pixel_format` is a GenICam name (`Mono8`, `Mono12`, `Mono16`, …). With
/// [`ExposureSetting::PerFrame`], every frame carries the camera's
/// `ExposureTime` and `Gain`, read after the frame arrives.
pub fn open(
    device: &str,
    camera: CameraInfo,
    pixel_format: Option<&str>,
    exposure: Option<ExposureSetting>,
) -> Result<Box<dyn CameraSource>, SourceError> {
    let gain_unit = match exposure {
        Some(ExposureSetting::PerFrame { gain_unit, .. }) => Some(gain_unit),
        _ => None,
    };
    open_device(device, camera, pixel_format, gain_unit)
}

#[cfg(not(feature = "aravis"))]
fn open_device(
    device: &str,
    _camera: CameraInfo,
    _pixel_format: Option<&str>,
    _per_frame: Option<super::GainUnit>,
) -> Result<Box<dyn CameraSource>, SourceError> {
    Err(SourceError::NotBuilt {
        what: format!("GenICam device {device}"),
        feature: "aravis",
    })
}

#[cfg(feature = "aravis")]
fn open_device(
    device: &str,
    camera: CameraInfo,
    pixel_format: Option<&str>,
    per_frame: Option<super::GainUnit>,
) -> Result<Box<dyn CameraSource>, SourceError> {
    Ok(Box::new(device::AravisSource::open_with_exposure(
        device,
        camera,
        pixel_format,
        per_frame,
    )?))
}

/// Frames that never arrived between frame ids `last` and `id`. Ids count
/// up; going back (GigE Vision 1's 16-bit ids wrapping, a restarted
/// stream) is no loss, and neither is a jump of half the 16-bit range or
/// more: no link loses 32768 frames while frames on both sides arrive, so
/// such an id is a restart or a damaged one (an unfilled buffer's 0 once
/// made a stream whose ids were near 65404 report 65403 frames lost).
#[cfg_attr(not(feature = "aravis"), allow(dead_code))] // the grab loop's, tested either way
fn frames_lost_between(last: Option<u64>, id: u64) -> u64 {
    match last {
        Some(last) if id > last + 1 && id - last - 1 < 1 << 15 => id - last - 1,
        _ => 0,
    }
}

#[cfg(test)]
mod gap_tests {
    #[test]
    fn only_a_plausible_step_up_is_a_loss() {
        use super::frames_lost_between as lost;
        assert_eq!(lost(None, 7), 0);
        assert_eq!(lost(Some(7), 8), 0);
        assert_eq!(lost(Some(7), 10), 2);
        // A wrap, a restart, the same id again.
        assert_eq!(lost(Some(65_535), 1), 0);
        assert_eq!(lost(Some(400), 3), 0);
        assert_eq!(lost(Some(9), 9), 0);
        // An id from nowhere.
        assert_eq!(lost(Some(0), 65_404), 0);
        assert_eq!(lost(Some(1), 1 + (1 << 15)), (1 << 15) - 1);
        assert_eq!(lost(Some(0), 1 + (1 << 15)), 0);
    }
}

#[cfg(all(test, not(feature = "aravis")))]
mod tests {
    #[test]
    fn without_the_feature_the_agent_says_how_to_get_it() {
        let camera = super::CameraInfo {
            role: rhocap_shared::wire::CameraRole::Observation,
            calibration: None,
            response: None,
        };
        let Err(e) = super::open("fake", camera, None, None) else {
            panic!("opened without Aravis")
        };
        assert!(e.to_string().contains("--features aravis"), "{e}");
    }
}

#[cfg(feature = "aravis")]
mod device {
    use super::super::pixel::PixelFormat;
    use super::super::{
        CameraInfo, CameraSource, FrameExposure, FramePixels, GainUnit, RawFrame, SourceError,
        SourceItem,
    };
    use aravis::prelude::*;
    use rhocap_shared::wire::CameraRole;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

    /// How long a frame may take before the camera counts as gone.
    const FRAME_TIMEOUT_MICROS: u64 = 3_000_000;
    /// The wait for a frame goes in slices this long, so that a stopped
    /// source's thread ends (and releases the camera) within one.
    const POLL_MICROS: u64 = 100_000;

    #[derive(Debug)]
    pub struct AravisSource {
        name: String,
        cameras: Vec<CameraInfo>,
        /// None once dropping (the grab thread's send then fails).
        rx: Option<Receiver<Result<RawFrame, SourceError>>>,
        stop: Arc<AtomicBool>,
        frames: u64,
        /// The grab thread, joined on drop: it owns the camera, and a
        /// camera dropped there gives up its control channel; a process
        /// that exits with the thread still running leaves the camera
        /// controlled until its heartbeat times out, and the next program
        /// to open it gets no frames (seen: `rhocap-agent check` right
        /// after a stream).
        grab: Option<std::thread::JoinHandle<()>>,
    }

    struct Opened {
        camera: aravis::Camera,
        stream: aravis::Stream,
        format: PixelFormat,
        width: u32,
        height: u32,
    }

    /// The camera opened with its stream and buffers, not yet started.
    fn open_camera(
        name: &str,
        device: &str,
        pixel_format: Option<&str>,
    ) -> Result<Opened, SourceError> {
        let err = |what: &str, e: glib::Error| SourceError::Open {
            name: name.to_owned(),
            reason: format!("{what}: {e}"),
        };
        let camera = if device == "fake" {
            let fake = aravis::FakeDevice::new("rhocap-fake").map_err(|e| err("fake device", e))?;
            aravis::Camera::with_device(&fake).map_err(|e| err("camera", e))?
        } else {
            aravis::Camera::new(Some(device)).map_err(|e| err("camera", e))?
        };
        if let Some(pf) = pixel_format {
            let available = camera
                .dup_available_pixel_formats_as_strings()
                .map(|v| v.iter().map(|s| s.to_string()).collect::<Vec<_>>())
                .unwrap_or_default();
            camera
                .set_pixel_format_from_string(pf)
                .ok()
                .filter(|()| available.iter().any(|a| a == pf))
                .ok_or_else(|| SourceError::Format {
                    name: name.to_owned(),
                    reason: format!(
                        "pixel format {pf} is not offered (the device offers {})",
                        available.join(", ")
                    ),
                })?;
        }
        let pfnc = camera
            .pixel_format()
            .map_err(|e| err("pixel format", e))?
            .raw();
        let format = PixelFormat::from_pfnc(pfnc).ok_or_else(|| SourceError::Format {
            name: name.to_owned(),
            reason: format!(
                "GenICam pixel format {:#010x} ({}) is not one the agent reads (Mono8, Mono12, Mono12Packed, Mono16, RGB8, RGB12)",
                pfnc,
                camera.pixel_format_as_string().map(|s| s.to_string()).unwrap_or_default()
            ),
        })?;
        let (_, _, width, height) = camera.region().map_err(|e| err("region", e))?;
        let payload = camera.payload().map_err(|e| err("payload", e))? as usize;
        let stream = camera.create_stream().map_err(|e| err("stream", e))?;
        for _ in 0..4 {
            stream.push_buffer(aravis::Buffer::new_allocate(payload));
        }
        Ok(Opened {
            camera,
            stream,
            format,
            width: width.max(0) as u32,
            height: height.max(0) as u32,
        })
    }

    /// `ExposureTime` (µs) and `Gain` as a factor.
    fn read_exposure(camera: &aravis::Camera, unit: GainUnit) -> Result<FrameExposure, String> {
        let exposure_micros = camera
            .exposure_time()
            .map_err(|e| format!("ExposureTime: {e}"))?;
        let gain = camera.gain().map_err(|e| format!("Gain: {e}"))?;
        let e = FrameExposure {
            exposure_micros,
            gain: unit.factor(gain),
        };
        e.radiance_scale().map(|_| e).ok_or_else(|| {
            format!("ExposureTime {exposure_micros} µs, Gain {gain}: not a positive exposure")
        })
    }

    /// Opens the camera and, with `per_frame`, reads its exposure once,
    /// then starts it: a camera that cannot report its exposure is
    /// refused at open, not at the first frame, and the reading at open
    /// never comes after a frame (where it would pass for that frame's).
    fn open_for_grab(
        name: &str,
        device: &str,
        pixel_format: Option<&str>,
        per_frame: Option<GainUnit>,
    ) -> Result<(Opened, Option<FrameExposure>), SourceError> {
        let o = open_camera(name, device, pixel_format)?;
        let first = per_frame
            .map(|unit| read_exposure(&o.camera, unit))
            .transpose()
            .map_err(|reason| SourceError::Exposure {
                name: name.to_owned(),
                reason,
            })?;
        o.camera
            .start_acquisition()
            .map_err(|e| SourceError::Open {
                name: name.to_owned(),
                reason: format!("start acquisition: {e}"),
            })?;
        Ok((o, first))
    }

    /// The grab thread's side of the channel and what its frames carry.
    struct Grab {
        name: String,
        role: CameraRole,
        per_frame: Option<GainUnit>,
        stop: Arc<AtomicBool>,
        tx: SyncSender<Result<RawFrame, SourceError>>,
    }

    impl Grab {
        /// Hands frames over until stopped, the receiver goes or the camera
        /// is lost.
        fn run(&self, o: &Opened, mut last_exposure: Option<FrameExposure>) {
            let mut frames = 0u64;
            let mut failed_in_a_row = 0;
            let mut last_id: Option<u64> = None;
            'frames: while !self.stop.load(Ordering::Relaxed) {
                let mut waited = 0;
                let buf = loop {
                    if let Some(b) = o.stream.timeout_pop_buffer(POLL_MICROS) {
                        break b;
                    }
                    waited += POLL_MICROS;
                    if self.stop.load(Ordering::Relaxed) {
                        break 'frames;
                    }
                    if waited >= FRAME_TIMEOUT_MICROS {
                        self.lost(
                            frames,
                            format!("no frame within {} s", FRAME_TIMEOUT_MICROS / 1_000_000),
                        );
                        break 'frames;
                    }
                };
                let status = buf.status();
                let id = buf.frame_id();
                if status == aravis::BufferStatus::Cleared {
                    // Handed back unfilled (the stream starting or
                    // stopping): no frame was in it, so none was damaged.
                    tracing::debug!("{}: an unfilled buffer came back", self.name);
                    o.stream.push_buffer(buf);
                    continue;
                }
                self.note_gap(&mut last_id, status, id);
                if status != aravis::BufferStatus::Success {
                    // A damaged frame (lost packets): said, then the next one.
                    tracing::warn!(
                        "{}: frame {id} arrived damaged ({status:?}); skipped",
                        self.name
                    );
                    failed_in_a_row += 1;
                    o.stream.push_buffer(buf);
                    if failed_in_a_row > 10 {
                        self.lost(
                            frames,
                            format!("ten damaged frames in a row (the last: {status:?})"),
                        );
                        break;
                    }
                    continue;
                }
                failed_in_a_row = 0;
                // Read after the frame (no chunk data): an auto-exposure
                // change may land one frame late.
                if let Some(unit) = self.per_frame {
                    match read_exposure(&o.camera, unit) {
                        Ok(e) => last_exposure = Some(e),
                        Err(e) => tracing::warn!(
                            "{}: frame {id}: {e}; the last exposure is used",
                            self.name
                        ),
                    }
                }
                let frame = self.frame(o, &buf, last_exposure);
                o.stream.push_buffer(buf);
                frames += 1;
                if self.tx.send(Ok(frame)).is_err() {
                    break;
                }
            }
            let _ = o.camera.stop_acquisition();
        }

        /// A frame that lost every packet leaves no buffer, only a gap in
        /// the ids ([`frames_lost_between`]). A buffer the stream cleared
        /// was never filled: its id (0) says nothing about a gap.
        fn note_gap(&self, last_id: &mut Option<u64>, status: aravis::BufferStatus, id: u64) {
            if status == aravis::BufferStatus::Cleared {
                return;
            }
            let lost = super::frames_lost_between(*last_id, id);
            if lost > 0 {
                tracing::warn!(
                    "{}: {lost} frames never arrived (before frame {id})",
                    self.name,
                );
            }
            *last_id = Some(id);
        }

        fn frame(
            &self,
            o: &Opened,
            buf: &aravis::Buffer,
            exposure: Option<FrameExposure>,
        ) -> RawFrame {
            // Device timestamps may be absent (0): the host clock then.
            let ns = match buf.timestamp() {
                0 => buf.system_timestamp(),
                t => t,
            };
            RawFrame {
                role: self.role,
                frame_index: buf.frame_id() as u32,
                capture_time_micros: ns / 1000,
                exposure,
                width: o.width,
                height: o.height,
                pixels: FramePixels::Codes {
                    format: o.format,
                    stride_bytes: o.format.row_bytes(o.width),
                    bytes: buf.image_data(),
                },
            }
        }

        fn lost(&self, frames: u64, reason: String) {
            let _ = self.tx.send(Err(SourceError::Lost {
                name: self.name.clone(),
                frames,
                reason,
            }));
        }
    }

    impl AravisSource {
        /// Without exposure readings (the tests' way in).
        #[cfg(test)]
        pub fn open(
            device: &str,
            camera: CameraInfo,
            pixel_format: Option<&str>,
        ) -> Result<Self, SourceError> {
            Self::open_with_exposure(device, camera, pixel_format, None)
        }

        /// With `per_frame`, every frame carries the camera's exposure.
        pub fn open_with_exposure(
            device: &str,
            camera: CameraInfo,
            pixel_format: Option<&str>,
            per_frame: Option<GainUnit>,
        ) -> Result<Self, SourceError> {
            let name = format!("aravis:{device}");
            let stop = Arc::new(AtomicBool::new(false));
            let (tx, rx) = sync_channel(2);
            let (ready_tx, ready_rx) = sync_channel(1);
            let grab = Grab {
                name: name.clone(),
                role: camera.role,
                per_frame,
                stop: stop.clone(),
                tx,
            };
            let (device, pixel_format) = (device.to_owned(), pixel_format.map(str::to_owned));
            let grab = std::thread::Builder::new()
                .name("rhocap-aravis".into())
                .spawn(move || {
                    // The camera is opened on the thread that keeps it.
                    match open_for_grab(&grab.name, &device, pixel_format.as_deref(), per_frame) {
                        Ok((o, first)) => {
                            let _ = ready_tx.send(Ok(()));
                            grab.run(&o, first);
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                        }
                    }
                })
                .map_err(|e| SourceError::Open {
                    name: name.clone(),
                    reason: e.to_string(),
                })?;
            ready_rx.recv().map_err(|_| SourceError::Open {
                name: name.clone(),
                reason: "the grab thread ended".into(),
            })??;
            Ok(Self {
                name,
                cameras: vec![camera],
                rx: Some(rx),
                stop,
                frames: 0,
                grab: Some(grab),
            })
        }
    }

    impl Drop for AravisSource {
        fn drop(&mut self) {
            self.stop.store(true, Ordering::Relaxed);
            // The receiver first: a thread blocked handing a frame over
            // is let go.
            self.rx = None;
            if let Some(grab) = self.grab.take() {
                let _ = grab.join();
            }
        }
    }

    impl CameraSource for AravisSource {
        fn name(&self) -> &str {
            &self.name
        }

        fn cameras(&self) -> &[CameraInfo] {
            &self.cameras
        }

        fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError> {
            let Some(rx) = &self.rx else {
                return Ok(None);
            };
            match rx.recv() {
                Ok(Ok(frame)) => {
                    self.frames += 1;
                    Ok(Some(SourceItem::Frame(frame)))
                }
                Ok(Err(e)) => Err(e),
                Err(_) => Err(SourceError::Lost {
                    name: self.name.clone(),
                    frames: self.frames,
                    reason: "the grab thread ended".into(),
                }),
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use crate::linearise::Response;
        use crate::process::{FrameProcessor, LightMapOptions, ProcessOptions};
        use rhocap_shared::wire::{CameraRole, Message};

        fn observation(response: Response) -> CameraInfo {
            CameraInfo {
                role: CameraRole::Observation,
                calibration: None,
                response: Some(response),
            }
        }

        #[test]
        fn the_fake_genicam_camera_streams_frames_the_agent_linearises() {
            for (pf, bits) in [("Mono8", 8u8), ("Mono16", 16)] {
                let info = observation(Response::Linear {
                    bits,
                    black: 0,
                    scale: 1.0,
                });
                let mut s = AravisSource::open("fake", info.clone(), Some(pf)).unwrap();
                let p =
                    FrameProcessor::new(&[info], &ProcessOptions::f16(LightMapOptions::default()))
                        .unwrap();
                let mut last_time = 0;
                for i in 0..3 {
                    let Some(SourceItem::Frame(f)) = s.next_item().unwrap() else {
                        panic!("no frame")
                    };
                    assert!(f.capture_time_micros >= last_time, "{pf}: time goes back");
                    last_time = f.capture_time_micros;
                    assert!(f.width > 0 && f.height > 0);
                    let Message::ObservationFrameV1(o) = p.process(f).unwrap() else {
                        panic!("not an observation")
                    };
                    o.validate().unwrap();
                    // The fake's test pattern is not flat.
                    let r = o.pixels.to_radiance(o.exposure_scale);
                    let (lo, hi) = r
                        .iter()
                        .fold((f32::MAX, 0f32), |(a, b), v| (a.min(*v), b.max(*v)));
                    assert!(hi > lo, "{pf} frame {i}: flat {lo}..{hi}");
                }
            }
        }

        #[test]
        fn a_pixel_format_the_device_lacks_is_named_with_what_it_offers() {
            let info = observation(Response::Linear {
                bits: 8,
                black: 0,
                scale: 1.0,
            });
            let e = AravisSource::open("fake", info, Some("Mono12")).unwrap_err();
            let text = e.to_string();
            assert!(
                text.contains("Mono12 is not offered") && text.contains("Mono8"),
                "{text}"
            );
        }

        #[test]
        fn the_fake_genicam_camera_streams_over_the_link_until_stopped() {
            use crate::link::stream::{StreamOptions, stream};
            use crate::link::transport::MemoryTransport;
            use rhocap_shared::framing::{FrameDecoder, decode_envelope};
            let info = observation(Response::Linear {
                bits: 8,
                black: 0,
                scale: 1.0,
            });
            let source = Box::new(AravisSource::open("fake", info, Some("Mono8")).unwrap());
            let mut t = MemoryTransport::default();
            let stop = AtomicBool::new(false);
            let summary = std::thread::scope(|scope| {
                scope.spawn(|| {
                    std::thread::sleep(std::time::Duration::from_millis(400));
                    stop.store(true, Ordering::Relaxed);
                });
                stream(source, &mut t, &StreamOptions::default(), &stop).unwrap()
            });
            assert!(summary.source_error.is_none());
            let bytes = t.with(|s| s.connections[0].clone());
            let mut dec = FrameDecoder::new(64 << 20);
            let mut observations = 0;
            let mut last = None;
            dec.push(&bytes, |f| {
                let m = decode_envelope(f.unwrap()).unwrap().message;
                // Codes by default (protocol 4).
                if let Message::ObservationFrameV2(o) = &m {
                    o.validate().unwrap();
                    observations += 1;
                }
                assert!(!matches!(m, Message::ObservationFrameV1(_)));
                last = Some(m);
            });
            assert!(observations >= 2, "{observations} frames in 0.4 s");
            assert_eq!(last, Some(Message::ByeV1));
            assert_eq!(
                summary.stats.observation_frames_captured,
                observations + summary.stats.observation_frames_dropped
            );
        }

        struct Killed(std::process::Child);
        impl Drop for Killed {
            fn drop(&mut self) {
                let _ = self.0.kill();
                let _ = self.0.wait();
            }
        }

        /// Starts `arv-fake-gv-camera-0.8` on 127.0.0.1 and opens it.
        fn gige_fake(
            extra: &[&std::ffi::OsStr],
            info: &CameraInfo,
            pixel_format: &str,
        ) -> (Killed, AravisSource) {
            let fake = Killed(
                std::process::Command::new("arv-fake-gv-camera-0.8")
                    .args(["-i", "127.0.0.1"])
                    .args(extra)
                    .stdout(std::process::Stdio::null())
                    .stderr(std::process::Stdio::null())
                    .spawn()
                    .expect(
                        "arv-fake-gv-camera-0.8 (apt aravis-tools; scripts/setup.sh installs it)",
                    ),
            );
            // The fake answers once it has bound its port.
            let t0 = std::time::Instant::now();
            loop {
                match AravisSource::open("127.0.0.1", info.clone(), Some(pixel_format)) {
                    Ok(s) => return (fake, s),
                    Err(e) if t0.elapsed().as_secs() >= 10 => {
                        panic!("the GigE Vision fake does not answer on 127.0.0.1: {e}")
                    }
                    Err(_) => std::thread::sleep(std::time::Duration::from_millis(100)),
                }
            }
        }

        /// Aravis's GigE Vision fake camera as a separate process on
        /// 127.0.0.1: discovery, GVCP control and GVSP streaming for real.
        fn stock_gige_fake_streams_mono16() {
            let info = observation(Response::Linear {
                bits: 16,
                black: 0,
                scale: 1.0,
            });
            let (_fake, mut s) = gige_fake(&[], &info, "Mono16");
            let p = FrameProcessor::new(&[info], &ProcessOptions::f16(LightMapOptions::default()))
                .unwrap();
            for _ in 0..3 {
                let Some(SourceItem::Frame(f)) = s.next_item().unwrap() else {
                    panic!("no frame")
                };
                let Message::ObservationFrameV1(o) = p.process(f).unwrap() else {
                    panic!("not an observation")
                };
                o.validate().unwrap();
                let r = o.pixels.to_radiance(o.exposure_scale);
                assert!(r.iter().any(|v| *v > 0.0), "an empty frame");
            }
        }

        /// The stock fake XML has no Mono12: extended with it, the GigE
        /// fake streams 12-bit frames (12 bits in 16) that the agent reads
        /// through the logarithmic response. (The fake's own fill pattern
        /// knows no Mono12, so the pixel values are whatever it leaves.)
        fn extended_gige_fake_streams_mono12() {
            let (xml, _) = aravis::FakeCamera::new("rhocap-xml").genicam_xml();
            let anchor = "<pValue>PixelFormatRegister</pValue>";
            assert!(xml.contains(anchor), "the fake's XML changed");
            let mono12 = "<EnumEntry Name=\"Mono12\" NameSpace=\"Standard\">\n\t\t\t<Value>17825797</Value>\n\t\t</EnumEntry>\n\t\t";
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("fake-mono12.xml");
            std::fs::write(&path, xml.replacen(anchor, &format!("{mono12}{anchor}"), 1)).unwrap();
            let info = observation(Response::Log(rhocap_shared::radiance::LogResponse {
                min_radiance: 1e-3,
                max_radiance: 1e9,
                bits: 12,
            }));
            let (_fake, mut s) = gige_fake(&["-g".as_ref(), path.as_os_str()], &info, "Mono12");
            let p = FrameProcessor::new(&[info], &ProcessOptions::f16(LightMapOptions::default()))
                .unwrap();
            for _ in 0..3 {
                let Some(SourceItem::Frame(f)) = s.next_item().unwrap() else {
                    panic!("no frame")
                };
                let FramePixels::Codes { format, bytes, .. } = &f.pixels else {
                    panic!("codes expected")
                };
                assert_eq!(*format, PixelFormat::Y12);
                assert_eq!(bytes.len(), (f.width * f.height * 2) as usize);
                let Message::ObservationFrameV1(o) = p.process(f).unwrap() else {
                    panic!("not an observation")
                };
                o.validate().unwrap();
                let r = o.pixels.to_radiance(o.exposure_scale);
                // Every code maps into the response's range.
                assert!(
                    r.iter().all(|v| (9e-4..=1.001e9).contains(v)),
                    "out of range"
                );
            }
        }

        /// One test, so that only one fake holds the GigE Vision control
        /// port (3956) on 127.0.0.1 at a time.
        #[test]
        fn gige_vision_fakes_on_loopback_stream_16_and_12_bit_frames() {
            stock_gige_fake_streams_mono16();
            extended_gige_fake_streams_mono12();
        }
    }
}
