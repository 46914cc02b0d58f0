//! The live link as a frame source: the link (TCP listener, loopback by
//! default, or a serial device) is read on its own thread ([`link`]); its
//! envelopes become frames through the same [`Assembler`] a recording uses,
//! and those frames feed the ordinary pipeline as a [`FrameSource`] whose
//! iterator waits on the link ([`LiveFrames`]). `rhocap live` itself (its
//! flags, snapshots at an interval, the link key, the report) is in
//! `cli::live`.

pub mod link;

use crate::ingest::assembler::{AssembledFrame, Assembler};
use link::{LinkCounters, LinkEvent, MAX_PEER_NAME_CHARS, peer_text};
use rhocap_shared::wire::Message;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Where `rhocap live` listens when neither --tcp nor --serial is given.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:7077";

/// Observations that may wait for the pose after them.
pub const MAX_PENDING_OBSERVATIONS: usize = 8;

/// The frames of a live link, for the pipeline.
pub struct LiveFrames {
    rx: Receiver<LinkEvent>,
    assembler: Assembler,
    ready: VecDeque<AssembledFrame>,
    stop: Arc<AtomicBool>,
    idle_timeout: Option<Duration>,
    last_event: Instant,
    done: bool,
    counters: Arc<Mutex<LinkCounters>>,
}

impl std::fmt::Debug for LiveFrames {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveFrames")
            .field("ready", &self.ready.len())
            .field("done", &self.done)
            .finish_non_exhaustive()
    }
}

impl LiveFrames {
    /// Frames from the link's events `rx`, named `name` in warnings;
    /// ends at `stop`, after `idle_timeout` without an event, or with the
    /// link.
    pub fn new(
        rx: Receiver<LinkEvent>,
        name: String,
        stop: Arc<AtomicBool>,
        idle_timeout: Option<Duration>,
        counters: Arc<Mutex<LinkCounters>>,
    ) -> Self {
        Self {
            rx,
            assembler: Assembler::new(name, MAX_PENDING_OBSERVATIONS),
            ready: VecDeque::new(),
            stop,
            idle_timeout,
            last_event: Instant::now(),
            done: false,
            counters,
        }
    }

    /// The observation camera, once its calibration has arrived.
    pub fn camera(&self) -> Option<rhocap_shared::camera::Calibration> {
        self.assembler.camera()
    }

    fn end(&mut self, why: String) {
        let mut out = Vec::new();
        self.assembler.finish(&mut out);
        self.ready.extend(out);
        self.collect_assembler_news();
        self.counters.lock().unwrap().ended.get_or_insert(why);
        self.done = true;
    }

    /// The assembler's warnings and drop counts, into the link's counters.
    fn collect_assembler_news(&mut self) {
        let w = self.assembler.take_warnings();
        let mut c = self.counters.lock().unwrap();
        for w in w {
            c.warn(w);
        }
        c.assembler_drops = self.assembler.dropped();
    }

    /// Takes in one event (or notices the end); false when there is no more.
    pub fn step(&mut self) -> bool {
        if self.done {
            return false;
        }
        if self.stop.load(Ordering::Relaxed) {
            self.end("stopped (Ctrl-C)".into());
            return true;
        }
        match self.rx.recv_timeout(Duration::from_millis(100)) {
            Ok(LinkEvent::Message(env)) => {
                self.last_event = Instant::now();
                let mut c = self.counters.lock().unwrap();
                if let Some(h) = env.message.hello() {
                    c.agent_name = Some(peer_text(&h.agent_name, MAX_PEER_NAME_CHARS));
                    return true;
                }
                match env.message {
                    Message::LinkStatsV1(s) => c.agent = Some(s),
                    Message::ErrorV1(e) => {
                        if let Some(e) = c.agent_error(&e.to_string()) {
                            eprintln!("rhocap live: the agent reports: {e}");
                        }
                    }
                    Message::ByeV1 => {
                        drop(c);
                        self.end("the agent said goodbye".into());
                        return true;
                    }
                    m => {
                        drop(c);
                        let mut out = Vec::new();
                        self.assembler.push(m, &mut out);
                        self.ready.extend(out);
                        self.collect_assembler_news();
                    }
                }
            }
            Ok(LinkEvent::Closed(why)) => {
                self.last_event = Instant::now();
                eprintln!("rhocap live: link closed ({why}); waiting for the agent to reconnect");
            }
            Err(RecvTimeoutError::Timeout) => {
                if let Some(t) = self.idle_timeout
                    && self.last_event.elapsed() >= t
                {
                    self.end(format!("nothing arrived for {:.0} s", t.as_secs_f64()));
                }
            }
            Err(RecvTimeoutError::Disconnected) => self.end("the link ended".into()),
        }
        true
    }
}

impl Iterator for LiveFrames {
    type Item = AssembledFrame;
    fn next(&mut self) -> Option<AssembledFrame> {
        loop {
            if let Some(f) = self.ready.pop_front() {
                return Some(f);
            }
            if !self.step() {
                return None;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{self, Backend, FrameSource, RunOptions};
    use crate::recon::Settings;
    /// Light frames from the future pile up no further than the assembler's
    /// cap, and what it let go reaches the link's counters (live.json).
    #[test]
    fn what_the_assembler_drops_is_counted_in_the_link_counters() {
        use crate::ingest::assembler::EnvironmentLimits;
        use rhocap_shared::wire::{Envelope, EnvironmentFrameV1, PixelsV1};
        let (tx, rx) = std::sync::mpsc::sync_channel(4);
        let counters = Arc::new(Mutex::new(LinkCounters::default()));
        let mut frames = LiveFrames {
            rx,
            assembler: Assembler::new("live", MAX_PENDING_OBSERVATIONS),
            ready: VecDeque::new(),
            stop: Arc::new(AtomicBool::new(false)),
            idle_timeout: None,
            last_event: Instant::now(),
            done: false,
            counters: counters.clone(),
        };
        let extra = 6;
        let sender = std::thread::spawn(move || {
            for i in 0..EnvironmentLimits::LIVE.frames + extra {
                let m = Message::EnvironmentFrameV1(EnvironmentFrameV1 {
                    frame_index: i as u32,
                    capture_time_micros: 1_000_000_000 + i as u64,
                    width: 4,
                    height: 2,
                    pixels: PixelsV1::F32 {
                        values: vec![1.0; 24],
                    },
                    exposure_scale: 1.0,
                    valid_mask: None,
                });
                tx.send(LinkEvent::Message(Box::new(Envelope::new(i as u32, m))))
                    .unwrap();
            }
        });
        // No observation ever comes: the link ends, nothing is fused.
        assert!(frames.next().is_none());
        sender.join().unwrap();
        let c = counters.lock().unwrap();
        assert_eq!(c.assembler_drops.environment_frames, extra as u64, "{c:?}");
        assert_eq!(c.ended.as_deref(), Some("the link ended"));
    }

    /// Whatever a well-framed but ill-meant stream carries, the pipeline
    /// runs to its end: bad frames are rejections and warnings.
    #[test]
    fn hostile_messages_never_panic_the_pipeline() {
        use rhocap_shared::camera::Calibration;
        use rhocap_shared::pose::rows_from_mat4;
        use rhocap_shared::wire::{
            CalibrationV1, CameraRole, EnvironmentFrameV1, ObservationFrameV1, PixelsV1, PoseV1,
        };
        let f16 = |v: f32, n: usize| PixelsV1::F16 {
            values: vec![half::f16::from_f32(v); n],
        };
        let env = |t: u64, w: u32, h: u32, pixels: PixelsV1, scale: f32| {
            Message::EnvironmentFrameV1(EnvironmentFrameV1 {
                frame_index: t as u32,
                capture_time_micros: t,
                width: w,
                height: h,
                pixels,
                exposure_scale: scale,
                valid_mask: None,
            })
        };
        let obs = |t: u64, w: u32, pixels: PixelsV1| {
            Message::ObservationFrameV1(ObservationFrameV1 {
                frame_index: t as u32,
                capture_time_micros: t,
                width: w,
                height: w,
                pixels,
                exposure_scale: 1.0,
            })
        };
        let pose = |t: u64| {
            Message::PoseV1(PoseV1 {
                capture_time_micros: t,
                world_from_camera_rows: rows_from_mat4(&glam::DMat4::from_translation(
                    glam::DVec3::new(0.0, 0.0, 3.0),
                )),
                reprojection_error_px: 0.0,
                markers_used: 0,
            })
        };
        let n = 16 * 16 * 3;
        let mut messages = vec![Message::CalibrationV1(CalibrationV1 {
            camera: CameraRole::Observation,
            calibration: Calibration::pinhole(16, 16, 16.0, 16.0, 8.0, 8.0),
            world_from_camera_rows: None,
        })];
        let cases: Vec<(Message, Message)> = vec![
            (env(0, 8, 4, f16(1.0, 96), 1.0), obs(0, 16, f16(0.2, n))),
            (env(1, 2, 1, f16(1.0, 6), 1.0), obs(1, 16, f16(0.2, n))),
            (env(2, 3, 1, f16(1.0, 9), 1.0), obs(2, 16, f16(f32::NAN, n))),
            (
                env(3, 8, 4, f16(60000.0, 96), 1e38),
                obs(3, 16, f16(-1.0, n)),
            ),
            (
                env(4, 8, 4, f16(f32::INFINITY, 96), 1.0),
                obs(4, 8, f16(0.2, 192)),
            ),
            (
                env(5, 8, 4, f16(0.0, 96), 1.0),
                obs(5, 16, f16(f32::INFINITY, n)),
            ),
            (env(6, 8, 4, f16(1.0, 95), 1.0), obs(6, 16, f16(0.2, n))),
        ];
        for (t, (e, o)) in cases.into_iter().enumerate() {
            messages.extend([pose(t as u64), e, o]);
        }
        let mut a = Assembler::new("hostile", 4);
        let mut frames = Vec::new();
        for m in messages {
            a.push(m, &mut frames);
        }
        a.finish(&mut frames);
        let warnings = a.take_warnings();
        assert_eq!(warnings.len(), 4, "{warnings:#?}");
        let rejected = frames.iter().filter(|f| f.1.is_err()).count();
        assert_eq!(rejected, 4, "{frames:?}");
        let source = FrameSource {
            name: "hostile".into(),
            camera: a.camera().unwrap(),
            world_from_environment: glam::DMat3::IDENTITY,
            frames: Box::new(frames.into_iter()),
            expected: 0,
            rejected: Vec::new(),
            warnings,
            truth: None,
            patches: None,
        };
        let options = RunOptions {
            backend: Some(Backend::Cpu),
            atlas_size: Some(16),
            settings: Settings {
                lights: 4,
                ..Settings::default()
            },
            max_frames: None,
            replica: true,
            setup: Default::default(),
        };
        let mesh = crate::scene::shapes::uv_sphere(8);
        let outcome = pipeline::reconstruct(
            &mesh,
            source,
            &options,
            &mut pipeline::Quiet,
            &AtomicBool::new(false),
        )
        .unwrap();
        assert_eq!(outcome.report.frames_read, 3);
        assert_eq!(outcome.report.frames_rejected.len(), 4);
    }
}
