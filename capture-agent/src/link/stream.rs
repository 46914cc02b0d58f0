//! Streaming: a camera source on one thread, the link on another, a
//! bounded [`SendQueue`] between them.
//!
//! Every (re)connection starts with a flush byte, the handshake
//! ([`HelloV2`] with the protocol version and this run's session id, the
//! same on every reconnect, so the host knows its agent), the calibrations, the latest
//! light frame (a new host connection needs one before any observation is
//! usable) and the counters; then the message whose write the link cut,
//! if any, and messages in queue order. Sequence numbers run on across
//! reconnects and are used up by successful writes only, so a gap on the
//! host is a message the link took and lost. When the link fails the
//! agent reconnects with exponential backoff while capture goes on (the
//! queue sheds load), and gives up only when the link stays down for
//! `retry_for`.

use super::budget::RateBudget;
use super::queue::{Popped, QueueLimits, SendQueue};
use super::transport::{LinkWriter, Transport};
use crate::linearise::Response;
use crate::pose::detect::DetectError;
use crate::pose::{PoseTracker, TrackOutcome, TrackerOptions, TrackerStats};
use crate::process::{
    FrameProcessor, LightMapOptions, ProcessError, ProcessOptions, Processed, RegionOptions,
    WireFormat,
};
use crate::source::{CameraSource, SourceItem};
use rhocap_shared::camera::Calibration;
use rhocap_shared::framing::encode_envelope;
use rhocap_shared::recording::recording_header;
use rhocap_shared::wire::{
    CameraRole, Capabilities, Envelope, ErrorCode, HelloV2, LinkStatsV1, Message, PROTOCOL_VERSION,
    WireError,
};
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Frames whose pose was rejected that get a warning of their own.
const MAX_POSE_WARNINGS: u64 = 5;

/// Largest framed payload the agent sends (a 2048² RGB f16 frame fits).
pub const MAX_FRAME_BYTES: u32 = 32 << 20;

#[derive(Clone, Debug)]
pub struct StreamOptions {
    pub agent_name: String,
    pub limits: QueueLimits,
    pub light: LightMapOptions,
    /// How observation frames of codes go out (codes by default).
    pub wire: WireFormat,
    /// The object's bounds: only the pixels it can project into are sent
    /// (frames of codes); `None`: whole frames.
    pub region: Option<RegionOptions>,
    /// Also write every captured message (before any drop) to this recording.
    pub record: Option<PathBuf>,
    /// The link's rate budget in bits per second of capture time
    /// ([`RateBudget`]); `None`: frames are dropped only when the link
    /// falls behind.
    pub max_bits_per_sec: Option<f64>,
    /// Give up when the link stays down this long.
    pub retry_for: Duration,
    pub backoff_initial: Duration,
    pub backoff_max: Duration,
    /// How often the counters go to the host.
    pub stats_interval: Duration,
    /// Poses from markers in the observation frames; a source's own poses
    /// (a replay's) are then left out.
    pub markers: Option<TrackerOptions>,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            agent_name: "rhocap-agent".into(),
            limits: QueueLimits::default(),
            light: LightMapOptions::default(),
            wire: WireFormat::default(),
            region: None,
            record: None,
            max_bits_per_sec: None,
            retry_for: Duration::from_secs(60),
            backoff_initial: Duration::from_millis(50),
            backoff_max: Duration::from_secs(2),
            stats_interval: Duration::from_secs(1),
            markers: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error(transparent)]
    Process(#[from] ProcessError),
    #[error("{link}: the link stayed down for {secs:.0} s, giving up: {reason}")]
    LinkGaveUp {
        link: String,
        secs: f64,
        reason: String,
    },
    // The cause is the source, not in the text: main prints the chain.
    #[error("{path}: cannot record")]
    Record {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Markers were asked for, but the source has no calibrated
    /// observation camera to find them with.
    #[error(
        "marker tracking: {source_name}: needs the observation camera's calibration (--calibration)"
    )]
    MarkersNeedCalibration { source_name: String },
    /// Markers were asked for, but the observation camera's frames are a
    /// recording's codes, which go out undecoded.
    #[error(
        "marker tracking: {source_name}: its observation frames are recorded sensor codes, re-sent as recorded without being decoded, so no marker can be found in them; leave out --markers (the recording's own poses are replayed)"
    )]
    MarkersOnRecordedCodes { source_name: String },
    #[error("marker tracking")]
    Markers(#[source] DetectError),
}

/// How a stream went.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StreamSummary {
    pub stats: LinkStatsV1,
    /// Of `stats.observation_frames_dropped`, those shed by the rate
    /// budget, and the budget in Mbit/s; `None` without one.
    pub over_budget: Option<(u64, f64)>,
    /// Most frames that waited in the queue at once (the memory bound).
    pub peak_queued_frames: usize,
    /// The source's error when the camera went away mid-stream.
    pub source_error: Option<String>,
    /// Frames that could not be processed (named in warnings on stderr).
    pub frames_failed: u64,
    /// Messages written to `--record`.
    pub recorded_messages: u64,
    /// Marker tracking's counters, when it ran.
    pub tracking: Option<TrackerStats>,
}

impl StreamSummary {
    /// One line for stderr at the end.
    pub fn line(&self) -> String {
        let s = &self.stats;
        let budget = self.over_budget.map_or(String::new(), |(shed, mbit)| {
            format!(" ({shed} over the {mbit} Mbit/s budget)")
        });
        format!(
            "{} messages sent; observation frames: {} captured, {} dropped{budget}; light frames: {} captured, {} superseded; {} reconnects; at most {} frames queued",
            s.messages_sent,
            s.observation_frames_captured,
            s.observation_frames_dropped,
            s.light_frames_captured,
            s.light_frames_superseded,
            s.reconnects,
            self.peak_queued_frames
        )
    }
}

fn capabilities(source: &dyn CameraSource, recording: bool) -> Capabilities {
    let has = |r: CameraRole| source.cameras().iter().any(|c| c.role == r);
    Capabilities {
        light_camera: has(CameraRole::Light),
        observation_camera: has(CameraRole::Observation),
        // From the source (a replay) or from markers in the observation frames.
        pose: has(CameraRole::Observation),
        f16_frames: true,
        recording,
    }
}

/// Writes captured messages to a recording file beside the link.
struct Recorder {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    seq: u32,
}

impl Recorder {
    fn create(path: &PathBuf, preamble: &[Message]) -> Result<Self, StreamError> {
        let err = |source: std::io::Error| StreamError::Record {
            path: path.clone(),
            source,
        };
        let file = std::fs::File::create(path).map_err(err)?;
        let mut r = Self {
            path: path.clone(),
            out: std::io::BufWriter::new(file),
            seq: 0,
        };
        r.out.write_all(&recording_header()).map_err(err)?;
        for m in preamble {
            r.write(m.clone()).map_err(err)?;
        }
        Ok(r)
    }

    fn write(&mut self, message: Message) -> std::io::Result<()> {
        self.out
            .write_all(&encode_envelope(&Envelope::new(self.seq, message)))?;
        self.seq += 1;
        Ok(())
    }
}

/// A fresh id for this run's session: random, not secret (std's hasher keys come from the
/// system's random source).
fn new_session_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    h.finish()
}

/// The observation camera's calibration and the tracker's settings, when
/// markers are asked for. The tracker itself is made on the capture thread
/// (its detector holds C state that stays there).
fn marker_tracking(
    source: &dyn CameraSource,
    options: &StreamOptions,
) -> Result<Option<(Calibration, TrackerOptions)>, StreamError> {
    let Some(o) = &options.markers else {
        return Ok(None);
    };
    let observation = source
        .cameras()
        .iter()
        .find(|c| c.role == CameraRole::Observation);
    if let Some(c) = observation
        && matches!(c.response, Some(Response::Recorded { .. }))
    {
        return Err(StreamError::MarkersOnRecordedCodes {
            source_name: source.name().to_owned(),
        });
    }
    let camera = observation
        .and_then(|c| c.calibration)
        .ok_or_else(|| StreamError::MarkersNeedCalibration {
            source_name: source.name().to_owned(),
        })?
        .calibration;
    // Checked here so a bad detector setting fails before the link opens.
    PoseTracker::new(camera, o.clone()).map_err(StreamError::Markers)?;
    Ok(Some((camera, o.clone())))
}

/// What every (re)connection starts with: the handshake, then each
/// camera's calibration and, when its frames go out as codes, its sensor
/// response right after it (the host decodes no code before it).
fn preamble(
    source: &dyn CameraSource,
    processor: &FrameProcessor,
    options: &StreamOptions,
) -> Vec<Message> {
    let hello = Message::HelloV2(HelloV2 {
        protocol_version: PROTOCOL_VERSION,
        agent_name: options.agent_name.clone(),
        capabilities: capabilities(source, options.record.is_some()),
        max_frame_bytes: MAX_FRAME_BYTES,
        session_id: Some(new_session_id()),
    });
    let mut preamble = vec![hello];
    for c in source.cameras() {
        preamble.extend(c.calibration.map(Message::CalibrationV1));
        preamble.extend(
            processor
                .sensor_response(c.role)
                .map(Message::SensorResponseV1),
        );
    }
    preamble
}

/// Streams `source` over `transport` until the source ends (or `stop` is
/// set), then sends the counters and a goodbye.
pub fn stream(
    mut source: Box<dyn CameraSource>,
    transport: &mut dyn Transport,
    options: &StreamOptions,
    stop: &AtomicBool,
) -> Result<StreamSummary, StreamError> {
    let processor = FrameProcessor::new(
        source.cameras(),
        &ProcessOptions {
            light: options.light,
            wire: options.wire,
            region: options.region,
        },
    )?;
    let tracking = marker_tracking(source.as_ref(), options)?;
    let preamble = preamble(source.as_ref(), &processor, options);
    let recorder = options
        .record
        .as_ref()
        .map(|p| Recorder::create(p, &preamble))
        .transpose()?;
    let queue = Arc::new(SendQueue::new(options.limits));

    std::thread::scope(|scope| {
        let capture = {
            let queue = queue.clone();
            let processor = &processor;
            scope.spawn(move || {
                let tracker = tracking.map(|(camera, o)| {
                    PoseTracker::new(camera, o).expect("the same settings worked above")
                });
                let capture = Capture {
                    source_name: source.name().to_owned(),
                    processor,
                    tracker,
                    outbox: Outbox {
                        queue: &queue,
                        recorder,
                        recorded: 0,
                    },
                    last_pose: None,
                    failed: 0,
                    source_error: None,
                };
                let outcome = capture.run(source.as_mut(), stop);
                queue.close();
                outcome
            })
        };
        let sent = send_loop(transport, &queue, &preamble, options);
        // The sender only returns early when the link is given up: stop capture too.
        stop.store(true, Ordering::Relaxed);
        let outcome = capture.join().expect("the capture thread does not panic");
        let sent = sent?;
        let queued = queue.stats();
        Ok(StreamSummary {
            stats: LinkStatsV1 {
                messages_sent: sent.messages,
                reconnects: sent.reconnects,
                observation_frames_dropped: queued.observation_frames_dropped
                    + sent.budget.as_ref().map_or(0, |b| b.shed),
                ..queued
            },
            over_budget: sent.budget.map(|b| (b.shed, b.mbit_per_sec())),
            peak_queued_frames: queue.peak_frames(),
            source_error: outcome.source_error,
            frames_failed: outcome.failed,
            recorded_messages: outcome.recorded,
            tracking: outcome.tracking,
        })
    })
}

/// Where the capture thread's messages go: the recording (if any, before
/// any drop) and the send queue.
struct Outbox<'a> {
    queue: &'a SendQueue,
    recorder: Option<Recorder>,
    recorded: u64,
}

impl Outbox<'_> {
    fn send(&mut self, message: Message) {
        if let Some(r) = &mut self.recorder {
            match r.write(message.clone()) {
                Ok(()) => self.recorded += 1,
                Err(e) => {
                    tracing::warn!("{}: recording stopped: {e}", r.path.display());
                    // A failed recording does not stop the stream.
                    self.recorder = None;
                }
            }
        }
        self.queue.push(message);
    }

    /// Ends the recording with a goodbye.
    fn finish(self) {
        if let Some(mut r) = self.recorder {
            let ok = r.write(Message::ByeV1).and_then(|()| r.out.flush());
            if let Err(e) = ok {
                tracing::warn!("{}: {e}", r.path.display());
            }
        }
    }
}

/// What the capture thread hands back.
struct CaptureOutcome {
    failed: u64,
    recorded: u64,
    source_error: Option<String>,
    tracking: Option<TrackerStats>,
}

/// The capture thread: source → processing (→ marker tracking) → outbox.
struct Capture<'a> {
    source_name: String,
    processor: &'a FrameProcessor,
    tracker: Option<PoseTracker>,
    outbox: Outbox<'a>,
    /// The observation camera's latest pose (markers', or the source's):
    /// it places the region of a frame without its own.
    last_pose: Option<glam::DMat4>,
    failed: u64,
    source_error: Option<String>,
}

impl Capture<'_> {
    fn run(mut self, source: &mut dyn CameraSource, stop: &AtomicBool) -> CaptureOutcome {
        while !stop.load(Ordering::Relaxed) {
            // The marker map comes from the frame's codes, made in the same
            // pass as what goes on the wire.
            let processed = match source.next_item() {
                Ok(None) => break,
                // Markers replace a source's own poses.
                Ok(Some(SourceItem::Pose(_))) if self.tracker.is_some() => continue,
                Ok(Some(SourceItem::Pose(p))) => {
                    self.last_pose = Some(p.world_from_camera());
                    self.outbox.send(Message::PoseV1(p));
                    continue;
                }
                Ok(Some(SourceItem::Frame(f))) => {
                    match self.processor.process_frame(f, self.tracker.is_some()) {
                        Ok(p) => p,
                        Err(e) => {
                            self.skip(&e);
                            continue;
                        }
                    }
                }
                Err(e) => {
                    self.outbox.send(Message::ErrorV1(WireError {
                        code: ErrorCode::CameraLost,
                        detail: e.to_string(),
                    }));
                    self.source_error = Some(e.to_string());
                    break;
                }
            };
            // Tracking runs before the message is made: the frame's own
            // pose places its region.
            self.track(&processed);
            match processed.into_message(self.last_pose.as_ref()) {
                Ok(m) => self.outbox.send(m),
                Err(e) => self.skip(&e),
            }
        }
        let Self {
            outbox,
            failed,
            source_error,
            tracker,
            ..
        } = self;
        let recorded = outbox.recorded;
        outbox.finish();
        CaptureOutcome {
            failed,
            recorded,
            source_error,
            tracking: tracker.map(|t| t.stats),
        }
    }

    fn skip(&mut self, e: &ProcessError) {
        self.failed += 1;
        tracing::warn!("{}: {e}; frame skipped", self.source_name);
    }

    /// Finds the markers in an observation frame's map; a pose found goes
    /// out first, so the host pairs the frame with it at once.
    fn track(&mut self, processed: &Processed) {
        let (Some(t), Some(gray)) = (&mut self.tracker, &processed.marker_map) else {
            return;
        };
        let source_name = &self.source_name;
        let frame_index = processed.frame_index;
        match t.track_gray(gray, processed.capture_time_micros) {
            Ok(TrackOutcome::Pose { pose, .. }) => {
                self.last_pose = Some(pose.world_from_camera());
                self.outbox.send(Message::PoseV1(pose));
            }
            // The first few say why; the summary counts them all.
            Ok(TrackOutcome::Rejected { reason }) if t.stats.rejected <= MAX_POSE_WARNINGS => {
                tracing::warn!("{source_name}: observation frame {frame_index}: no pose: {reason}")
            }
            Ok(TrackOutcome::Rejected { .. }) => {}
            Ok(TrackOutcome::NoMarkers { .. }) => {}
            Err(e) => tracing::warn!("{source_name}: observation frame {frame_index}: {e}"),
        }
    }
}

struct Link<'a> {
    transport: &'a mut dyn Transport,
    writer: Option<LinkWriter>,
    seq: u32,
    sent: u64,
    reconnects: u32,
    ever_connected: bool,
    down_since: Instant,
    last_error: String,
    /// When sending began: the counters' clock.
    t0: Instant,
    /// The latest light frame, to open the next connection with.
    last_light: Option<Message>,
    /// A frame or pose whose write the link cut: sent again after the next
    /// handshake, so that a cut costs only what the link had already taken.
    interrupted: Option<Message>,
    /// `--max-mbit`: what may go.
    budget: Option<RateBudget>,
}

/// What [`send_loop`] did.
struct Sent {
    messages: u64,
    reconnects: u32,
    budget: Option<RateBudget>,
}

impl Link<'_> {
    /// Hands the message back either way, so that one cut in flight can be
    /// sent again on the next connection. Its sequence number is only
    /// used up when the write succeeds: a gap on the host is then a
    /// message that was written and lost, not one that will come again.
    #[allow(clippy::result_large_err)]
    fn send(&mut self, message: Message) -> Result<Message, (Message, std::io::Error)> {
        self.send_within_budget(message)
            .map(|sent| sent.expect("only observation frames are shed"))
    }

    /// As [`Self::send`], but an observation frame the rate budget cannot
    /// pay for is shed: `Ok(None)`, and no sequence number is used up.
    #[allow(clippy::result_large_err)]
    fn send_within_budget(
        &mut self,
        message: Message,
    ) -> Result<Option<Message>, (Message, std::io::Error)> {
        let env = Envelope::new(self.seq, message);
        let bytes = encode_envelope(&env);
        if let Some(b) = &mut self.budget
            && !b.admit(&env.message, bytes.len())
        {
            return Ok(None);
        }
        let w = self.writer.as_mut().expect("connected");
        match w.write_all(&bytes).and_then(|()| w.flush()) {
            Ok(()) => {
                self.seq = self.seq.wrapping_add(1);
                self.sent += 1;
                Ok(Some(env.message))
            }
            Err(e) => Err((env.message, e)),
        }
    }

    /// Sends each in turn; `false` when the link was lost on one of them
    /// (the rest are not sent).
    fn send_all(&mut self, messages: impl IntoIterator<Item = Message>) -> bool {
        for m in messages {
            if let Err((_, e)) = self.send(m) {
                self.lost(&e);
                return false;
            }
        }
        true
    }

    fn lost(&mut self, e: &std::io::Error) {
        tracing::info!(
            "{}: link lost ({e}); reconnecting",
            self.transport.describe()
        );
        self.writer = None;
        self.down_since = Instant::now();
        self.last_error = e.to_string();
    }

    fn stats(&self, queue: &SendQueue) -> Message {
        let queued = queue.stats();
        Message::LinkStatsV1(LinkStatsV1 {
            capture_time_micros: self.t0.elapsed().as_micros() as u64,
            messages_sent: self.sent,
            reconnects: self.reconnects,
            observation_frames_dropped: queued.observation_frames_dropped
                + self.budget.as_ref().map_or(0, |b| b.shed),
            ..queued
        })
    }

    /// Opens the transport. A lone delimiter ends whatever partial frame
    /// the peer holds; a link that takes not even that is not open.
    fn open(&mut self) -> std::io::Result<()> {
        let w = self
            .transport
            .open()
            .and_then(|mut w| w.write_all(&[0]).map(|()| w))?;
        self.writer = Some(w);
        if self.ever_connected {
            self.reconnects += 1;
        }
        Ok(())
    }

    /// On a fresh connection: the preamble, the latest light frame, the
    /// counters, then the message a cut interrupted. `true` when all went.
    fn handshake(&mut self, queue: &SendQueue, preamble: &[Message]) -> bool {
        let mut again = preamble.to_vec();
        again.extend(self.last_light.clone());
        again.push(self.stats(queue));
        if !self.send_all(again) {
            return false;
        }
        // An observation frame cut in flight is paid for again: the
        // budget may shed it now.
        if let Some(m) = self.interrupted.take()
            && let Err((m, e)) = self.send_within_budget(m)
        {
            self.interrupted = Some(m);
            self.lost(&e);
            return false;
        }
        tracing::info!(
            "{}: connected{}",
            self.transport.describe(),
            if self.ever_connected { " again" } else { "" }
        );
        self.ever_connected = true;
        true
    }

    /// A message from the queue. The latest light frame is kept to open
    /// the next connection with; one cut in flight is thereby sent again.
    fn send_queued(&mut self, m: Message) {
        let is_light = matches!(m, Message::EnvironmentFrameV1(_));
        match self.send_within_budget(m) {
            Ok(None) => {}
            Ok(Some(m)) => {
                if is_light {
                    self.last_light = Some(m);
                }
            }
            Err((m, e)) => {
                if is_light {
                    self.last_light = Some(m);
                } else {
                    self.interrupted = Some(m);
                }
                self.lost(&e);
            }
        }
    }
}

/// Sends until the queue is closed and drained.
fn send_loop(
    transport: &mut dyn Transport,
    queue: &SendQueue,
    preamble: &[Message],
    options: &StreamOptions,
) -> Result<Sent, StreamError> {
    let mut link = Link {
        transport,
        writer: None,
        seq: 0,
        sent: 0,
        reconnects: 0,
        ever_connected: false,
        down_since: Instant::now(),
        last_error: String::new(),
        t0: Instant::now(),
        last_light: None,
        interrupted: None,
        budget: options.max_bits_per_sec.map(RateBudget::new),
    };
    let mut backoff = options.backoff_initial;
    let mut last_stats = Instant::now();
    loop {
        if link.writer.is_none() {
            match link.open() {
                Ok(()) => {
                    if link.handshake(queue, preamble) {
                        backoff = options.backoff_initial;
                    }
                }
                Err(e) => {
                    link.last_error = e.to_string();
                    if link.down_since.elapsed() >= options.retry_for {
                        return Err(StreamError::LinkGaveUp {
                            link: link.transport.describe(),
                            secs: link.down_since.elapsed().as_secs_f64(),
                            reason: link.last_error,
                        });
                    }
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(options.backoff_max);
                }
            }
            continue;
        }
        match queue.pop(Duration::from_millis(100)) {
            Popped::Message(m) => link.send_queued(m),
            Popped::Empty => {}
            Popped::Closed => {
                if link.send_all([link.stats(queue), Message::ByeV1]) {
                    return Ok(Sent {
                        messages: link.sent,
                        reconnects: link.reconnects,
                        budget: link.budget,
                    });
                }
                continue;
            }
        }
        if link.writer.is_some() && last_stats.elapsed() >= options.stats_interval {
            last_stats = Instant::now();
            let stats = link.stats(queue);
            if let Err((_, e)) = link.send(stats) {
                link.lost(&e);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::transport::MemoryTransport;
    use crate::source::{CameraInfo, FramePixels, RawFrame, SourceError};
    use rhocap_shared::camera::Calibration;
    use rhocap_shared::framing::{FrameDecoder, decode_envelope};
    use rhocap_shared::wire::{CalibrationV1, PixelsV1, PoseV1};
    use std::collections::VecDeque;

    /// A scripted source; `done` is set when it has handed out everything.
    struct ScriptSource {
        cameras: Vec<CameraInfo>,
        items: VecDeque<Result<SourceItem, SourceError>>,
        done: Arc<AtomicBool>,
    }

    impl CameraSource for ScriptSource {
        fn name(&self) -> &str {
            "script"
        }
        fn cameras(&self) -> &[CameraInfo] {
            &self.cameras
        }
        fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError> {
            match self.items.pop_front() {
                Some(i) => i.map(Some),
                None => {
                    self.done.store(true, Ordering::SeqCst);
                    Ok(None)
                }
            }
        }
    }

    fn frame(role: CameraRole, i: u32) -> SourceItem {
        SourceItem::Frame(RawFrame {
            role,
            frame_index: i,
            capture_time_micros: i as u64 * 1000,
            exposure: None,
            width: 2,
            height: 1,
            pixels: FramePixels::Radiance {
                pixels: PixelsV1::F32 {
                    values: vec![0.25; 6],
                },
                exposure_scale: 1.0,
                valid_mask: None,
            },
        })
    }

    fn script(frames: u32) -> (Box<dyn CameraSource>, Arc<AtomicBool>) {
        let mut items = VecDeque::new();
        for i in 0..frames {
            items.push_back(Ok(SourceItem::Pose(PoseV1 {
                capture_time_micros: i as u64 * 1000,
                world_from_camera_rows: [[0.0; 4]; 4],
                reprojection_error_px: 0.0,
                markers_used: 0,
            })));
            items.push_back(Ok(frame(CameraRole::Light, i)));
            items.push_back(Ok(frame(CameraRole::Observation, i)));
        }
        let done = Arc::new(AtomicBool::new(false));
        let cameras = vec![
            CameraInfo {
                role: CameraRole::Observation,
                calibration: Some(CalibrationV1 {
                    camera: CameraRole::Observation,
                    calibration: Calibration::pinhole(2, 1, 2.0, 2.0, 1.0, 0.5),
                    world_from_camera_rows: None,
                }),
                response: None,
            },
            CameraInfo {
                role: CameraRole::Light,
                calibration: None,
                response: None,
            },
        ];
        let s = ScriptSource {
            cameras,
            items,
            done: done.clone(),
        };
        (Box::new(s), done)
    }

    fn decode(bytes: &[u8]) -> (Vec<Envelope>, u64) {
        let mut dec = FrameDecoder::new(1 << 20);
        let mut out = Vec::new();
        dec.push(bytes, |f| {
            if let Ok(p) = f {
                out.push(decode_envelope(p).unwrap());
            }
        });
        (out, dec.stats().frames_corrupt)
    }

    fn kinds(envs: &[Envelope]) -> Vec<&'static str> {
        envs.iter()
            .map(|e| match &e.message {
                Message::HelloV1(_) | Message::HelloV2(_) => "hello",
                Message::CalibrationV1(_) => "calibration",
                Message::EnvironmentFrameV1(_) => "env",
                Message::ObservationFrameV1(_) => "obs",
                Message::ObservationFrameV2(_) => "obs-codes",
                Message::SensorResponseV1(_) => "response",
                Message::PoseV1(_) => "pose",
                Message::LinkStatsV1(_) => "stats",
                Message::ErrorV1(_) => "error",
                Message::ByeV1 => "bye",
            })
            .collect()
    }

    fn quick() -> StreamOptions {
        StreamOptions {
            backoff_initial: Duration::from_millis(1),
            backoff_max: Duration::from_millis(5),
            ..StreamOptions::default()
        }
    }

    #[test]
    fn a_stream_starts_with_the_handshake_and_numbers_every_message() {
        let (source, _) = script(2);
        let mut t = MemoryTransport::default();
        let s = stream(source, &mut t, &quick(), &AtomicBool::new(false)).unwrap();
        let bytes = t.with(|s| s.connections.clone());
        assert_eq!(bytes.len(), 1);
        assert_eq!(bytes[0][0], 0, "a connection opens with a flush byte");
        let (envs, corrupt) = decode(&bytes[0]);
        assert_eq!(corrupt, 0);
        let k = kinds(&envs);
        assert_eq!(k[..3], ["hello", "calibration", "stats"]);
        assert_eq!(k[k.len() - 2..], ["stats", "bye"]);
        assert_eq!(k.iter().filter(|k| **k == "obs").count(), 2);
        let Message::HelloV2(h) = &envs[0].message else {
            unreachable!()
        };
        assert_eq!(h.protocol_version, PROTOCOL_VERSION);
        assert!(h.session_id.is_some());
        assert!(h.capabilities.observation_camera && h.capabilities.f16_frames);
        for (i, e) in envs.iter().enumerate() {
            assert_eq!(e.seq, i as u32);
        }
        assert_eq!(s.stats.messages_sent, envs.len() as u64);
        let Message::LinkStatsV1(last) = &envs[envs.len() - 2].message else {
            unreachable!()
        };
        assert_eq!(last.observation_frames_captured, 2);
        assert_eq!(last.observation_frames_dropped, 0);
    }

    #[test]
    fn a_link_cut_mid_frame_reconnects_with_handshake_and_latest_light_frame() {
        let (source, _) = script(6);
        let mut t = MemoryTransport::default();
        // Refuse the first reconnect too: backoff, then success.
        t.with(|s| s.cut_after_bytes = Some(160));
        let t2 = t.clone();
        let s = std::thread::scope(|scope| {
            let h = scope.spawn(|| stream(source, &mut t, &quick(), &AtomicBool::new(false)));
            // Refusals only count once the cut happened.
            while t2.with(|s| s.cut_after_bytes.is_some()) {
                std::thread::sleep(Duration::from_millis(1));
            }
            t2.with(|s| s.refuse_opens = 1);
            h.join().unwrap().unwrap()
        });
        assert_eq!(s.stats.reconnects, 1);
        let conns = t.with(|s| s.connections.clone());
        assert_eq!(conns.len(), 2);
        let (first, _) = decode(&conns[0]);
        let (second, corrupt) = decode(&conns[1]);
        assert_eq!(corrupt, 0);
        let k = kinds(&second);
        assert_eq!(k[..2], ["hello", "calibration"]);
        // Sequence numbers run on: the gap is what the cut lost.
        assert!(second[0].seq > first.last().unwrap().seq);
        // The same session: the host tells its agent's reconnect from a stranger by it.
        let id = |e: &Envelope| e.message.hello().and_then(|h| h.session_id);
        assert!(id(&first[0]).is_some());
        assert_eq!(id(&first[0]), id(&second[0]));
        assert_eq!(*k.last().unwrap(), "bye");
        // The last light frame reaches the new connection.
        let last_env = second.iter().rev().find_map(|e| match &e.message {
            Message::EnvironmentFrameV1(f) => Some(f.frame_index),
            _ => None,
        });
        assert_eq!(last_env, Some(5));
    }

    #[test]
    fn wherever_a_cut_falls_nothing_captured_is_lost_and_no_number_skipped() {
        // One stream's bytes, to cut it inside each of its messages. No
        // periodic counters: how many a run sends would depend on its speed.
        let lossless = StreamOptions {
            limits: QueueLimits {
                max_observation_frames: 16,
                max_light_frames: 16,
                max_small_messages: 1000,
            },
            stats_interval: Duration::from_secs(3600),
            ..quick()
        };
        let (source, _) = script(6);
        let mut t = MemoryTransport::default();
        stream(source, &mut t, &lossless, &AtomicBool::new(false)).unwrap();
        let whole = t.with(|s| s.connections[0].clone());
        // The counters carry a timestamp whose varint may be a few bytes
        // shorter in another run: cut only where every run still has bytes.
        let (all, _) = decode(&whole);
        let tail = all[all.len() - 2..]
            .iter()
            .map(|e| encode_envelope(e).len())
            .sum::<usize>();
        for cut in (1..whole.len() - tail).step_by(37) {
            let (source, _) = script(6);
            let mut t = MemoryTransport::default();
            t.with(|s| s.cut_after_bytes = Some(cut));
            let s = stream(source, &mut t, &lossless, &AtomicBool::new(false)).unwrap();
            let conns = t.with(|s| s.connections.clone());
            // Flush byte, hello, calibration, counters: a cut inside them is
            // a first connection that never came up, not a reconnect. Read
            // from this run's own bytes, whose lengths are its own.
            let (first, _) = decode(&conns[0]);
            let reconnects = u32::from(first.len() >= 3);
            assert_eq!(
                (conns.len(), s.stats.reconnects),
                (2, reconnects),
                "cut at {cut}"
            );
            let envs: Vec<Envelope> = conns.iter().flat_map(|c| decode(c).0).collect();
            let mut observed: Vec<u32> = envs
                .iter()
                .filter_map(|e| match &e.message {
                    Message::ObservationFrameV1(o) => Some(o.frame_index),
                    _ => None,
                })
                .collect();
            observed.sort_unstable();
            assert_eq!(observed, [0, 1, 2, 3, 4, 5], "cut at {cut}");
            // The message cut in flight kept its number for what came next.
            for (i, e) in envs.iter().enumerate() {
                assert_eq!(e.seq, i as u32, "cut at {cut}");
            }
        }
    }

    #[test]
    fn the_rate_budget_sheds_observations_by_capture_time_and_counts_them() {
        // 40 frame pairs 1 ms apart at 80 kbit/s: the 2500-byte burst
        // holds some, and 39 ms of capture time add 390 bytes.
        let options = StreamOptions {
            limits: QueueLimits {
                max_observation_frames: 64,
                max_light_frames: 64,
                max_small_messages: 1000,
            },
            max_bits_per_sec: Some(8e4),
            // No periodic counters: their bytes would depend on the run's speed.
            stats_interval: Duration::from_secs(3600),
            ..quick()
        };
        let run = || {
            let (source, _) = script(40);
            let mut t = MemoryTransport::default();
            let s = stream(source, &mut t, &options, &AtomicBool::new(false)).unwrap();
            (s, decode(&t.with(|s| s.connections[0].clone())).0)
        };
        let (s, envs) = run();
        let sent: Vec<u32> = envs
            .iter()
            .filter_map(|e| match &e.message {
                Message::ObservationFrameV1(o) => Some(o.frame_index),
                _ => None,
            })
            .collect();
        let (shed, mbit) = s.over_budget.unwrap();
        assert!(!sent.is_empty() && shed > 0, "{sent:?}");
        assert_eq!(sent.len() as u64 + shed, 40);
        assert_eq!(s.stats.observation_frames_dropped, shed);
        // The burst went first; every light frame went.
        assert_eq!(sent, (0..sent.len() as u32).collect::<Vec<_>>());
        let lights = kinds(&envs).iter().filter(|k| **k == "env").count();
        assert_eq!(lights, 40);
        // What was shed used up no sequence number: the host sees no loss.
        for (i, e) in envs.iter().enumerate() {
            assert_eq!(e.seq, i as u32);
        }
        // The counters the host receives include the shed frames.
        let last_stats = envs.iter().rev().find_map(|e| match &e.message {
            Message::LinkStatsV1(l) => Some(l.observation_frames_dropped),
            _ => None,
        });
        assert_eq!(last_stats, Some(shed));
        assert!(
            s.line().contains(&format!(
                "{shed} dropped ({shed} over the {mbit} Mbit/s budget)"
            )),
            "{}",
            s.line()
        );
        // Capture time decides, not the run's speed: a second run sheds the same.
        let (again, _) = run();
        assert_eq!(again.over_budget, s.over_budget);
    }

    #[test]
    fn a_cut_under_a_tight_budget_sheds_or_resends_each_frame_once() {
        // A 2000-byte bucket: the preamble and a frame or two; a frame cut in
        // flight then cannot pay again after the next handshake's preamble.
        const RATE: f64 = 16e3;
        let options = StreamOptions {
            limits: QueueLimits {
                max_observation_frames: 16,
                max_light_frames: 16,
                max_small_messages: 1000,
            },
            max_bits_per_sec: Some(RATE),
            stats_interval: Duration::from_secs(3600),
            ..quick()
        };
        let (source, _) = script(6);
        let mut t = MemoryTransport::default();
        stream(source, &mut t, &options, &AtomicBool::new(false)).unwrap();
        let whole = t.with(|s| s.connections[0].len());
        let mut shed_on_resend = false;
        for cut in (1..whole).step_by(7) {
            let (source, _) = script(6);
            let mut t = MemoryTransport::default();
            t.with(|s| s.cut_after_bytes = Some(cut));
            let s = stream(source, &mut t, &options, &AtomicBool::new(false)).unwrap();
            let conns = t.with(|s| s.connections.clone());
            let mut sent: Vec<u32> = conns
                .iter()
                .flat_map(|c| decode(c).0)
                .filter_map(|e| match e.message {
                    Message::ObservationFrameV1(o) => Some(o.frame_index),
                    _ => None,
                })
                .collect();
            let shed = s.over_budget.unwrap().0;
            sent.sort_unstable();
            sent.dedup();
            // Every frame went once (whole) or was shed: none lost, none twice.
            assert_eq!(
                sent.len() as u64 + shed,
                6,
                "cut at {cut}: {sent:?}, {shed} shed"
            );
            shed_on_resend |= conns.len() > 1 && shed > 0;
        }
        assert!(shed_on_resend, "no cut made the budget shed");
    }

    #[test]
    fn a_stalled_link_never_blocks_capture_and_drops_observations() {
        let (source, done) = script(40);
        let mut t = MemoryTransport::default();
        t.set_flowing(false);
        let t2 = t.clone();
        let options = StreamOptions {
            limits: QueueLimits {
                max_observation_frames: 3,
                max_light_frames: 1,
                max_small_messages: 1000,
            },
            ..quick()
        };
        let s = std::thread::scope(|scope| {
            let h = scope.spawn(|| stream(source, &mut t, &options, &AtomicBool::new(false)));
            // Capture runs to the end while not one byte can leave.
            let t0 = Instant::now();
            while !done.load(Ordering::SeqCst) {
                assert!(t0.elapsed() < Duration::from_secs(20), "capture blocked");
                std::thread::sleep(Duration::from_millis(1));
            }
            t2.set_flowing(true);
            h.join().unwrap().unwrap()
        });
        let (envs, _) = decode(&t.with(|s| s.connections[0].clone()));
        let obs = kinds(&envs).iter().filter(|k| **k == "obs").count() as u64;
        assert!(s.stats.observation_frames_dropped > 0);
        assert_eq!(s.stats.observation_frames_dropped + obs, 40);
        assert!(s.peak_queued_frames <= 4, "{}", s.peak_queued_frames);
        let last_env = envs.iter().rev().find_map(|e| match &e.message {
            Message::EnvironmentFrameV1(f) => Some(f.frame_index),
            _ => None,
        });
        assert_eq!(
            last_env,
            Some(39),
            "the newest light frame is never dropped"
        );
        // The host is told.
        let Some(Message::LinkStatsV1(last)) = envs.iter().rev().nth(1).map(|e| &e.message) else {
            panic!("no stats before bye")
        };
        assert_eq!(
            last.observation_frames_dropped,
            s.stats.observation_frames_dropped
        );
        assert!(s.line().contains("dropped"));
    }

    #[test]
    fn a_lost_camera_is_reported_after_what_it_sent() {
        let (source, done) = script(0);
        let cameras = source.cameras().to_vec();
        let mut items: VecDeque<_> = [
            Ok(frame(CameraRole::Light, 0)),
            Ok(frame(CameraRole::Observation, 0)),
        ]
        .into();
        items.push_back(Err(SourceError::Lost {
            name: "script".into(),
            frames: 2,
            reason: "unplugged".into(),
        }));
        let source = Box::new(ScriptSource {
            cameras,
            items,
            done,
        });
        let mut t = MemoryTransport::default();
        let s = stream(source, &mut t, &quick(), &AtomicBool::new(false)).unwrap();
        let err = s.source_error.expect("the loss is reported");
        assert!(
            err.contains("disappeared after 2 frames: unplugged"),
            "{err}"
        );
        let (envs, _) = decode(&t.with(|s| s.connections[0].clone()));
        let k = kinds(&envs);
        assert_eq!(k[k.len() - 4..], ["obs", "error", "stats", "bye"]);
    }

    #[test]
    fn a_link_that_stays_down_is_given_up_with_its_name() {
        let (source, _) = script(1);
        let mut t = MemoryTransport::default();
        t.with(|s| s.refuse_opens = usize::MAX);
        let options = StreamOptions {
            retry_for: Duration::from_millis(30),
            ..quick()
        };
        let e = stream(source, &mut t, &options, &AtomicBool::new(false)).unwrap_err();
        assert!(matches!(e, StreamError::LinkGaveUp { .. }));
        assert!(
            e.to_string().starts_with("memory: the link stayed down"),
            "{e}"
        );
    }

    /// An observation camera delivering 12-bit log codes (8×6), with poses
    /// from the source before each frame.
    fn codes_script(frames: u32, pose: glam::DMat4) -> (Box<dyn CameraSource>, Arc<AtomicBool>) {
        use crate::source::pixel::PixelFormat;
        let (w, h) = (8u32, 6u32);
        let mut items = VecDeque::new();
        for i in 0..frames {
            items.push_back(Ok(SourceItem::Pose(PoseV1 {
                capture_time_micros: i as u64 * 1000,
                world_from_camera_rows: rhocap_shared::pose::rows_from_mat4(&pose),
                reprojection_error_px: 0.1,
                markers_used: 4,
            })));
            items.push_back(Ok(SourceItem::Frame(RawFrame {
                role: CameraRole::Observation,
                frame_index: i,
                capture_time_micros: i as u64 * 1000,
                exposure: None,
                width: w,
                height: h,
                pixels: FramePixels::Codes {
                    format: PixelFormat::Y12,
                    stride_bytes: w as usize * 2,
                    bytes: (0..w * h)
                        .flat_map(|k| ((k * 97 + i * 13) as u16 % 4096).to_le_bytes())
                        .collect(),
                },
            })));
        }
        let done = Arc::new(AtomicBool::new(false));
        let cameras = vec![CameraInfo {
            role: CameraRole::Observation,
            calibration: Some(CalibrationV1 {
                camera: CameraRole::Observation,
                calibration: Calibration::pinhole(w, h, 8.0, 8.0, 4.0, 3.0),
                world_from_camera_rows: None,
            }),
            response: Some(log12()),
        }];
        let s = ScriptSource {
            cameras,
            items,
            done: done.clone(),
        };
        (Box::new(s), done)
    }

    fn log12() -> crate::linearise::Response {
        crate::linearise::Response::Log(rhocap_shared::radiance::LogResponse {
            min_radiance: 1e-3,
            max_radiance: 1e9,
            bits: 12,
        })
    }

    #[test]
    fn a_codes_stream_sends_the_sensor_response_after_the_calibration_on_every_connection() {
        let table = crate::linearise::Lineariser::new(&log12())
            .unwrap()
            .table()
            .to_vec();
        let pose = rhocap_shared::pose::world_from_camera_looking_at(
            glam::DVec3::new(0.0, 0.0, 4.0),
            glam::DVec3::ZERO,
        );
        let bounds = crate::process::ObjectBounds {
            centre: glam::DVec3::ZERO,
            radius: 0.5,
        };
        // Nothing dropped, no periodic counters: every run sends the same.
        let options = StreamOptions {
            region: Some(RegionOptions {
                bounds,
                margin_px: 0,
            }),
            limits: QueueLimits {
                max_observation_frames: 16,
                max_light_frames: 16,
                max_small_messages: 1000,
            },
            stats_interval: Duration::from_secs(3600),
            ..quick()
        };
        // One whole run's length, to cut the next among its last frames.
        let (source, _) = codes_script(6, pose);
        let mut t = MemoryTransport::default();
        stream(source, &mut t, &options, &AtomicBool::new(false)).unwrap();
        let whole = t.with(|s| s.connections[0].len());
        let (source, _) = codes_script(6, pose);
        let mut t = MemoryTransport::default();
        t.with(|s| s.cut_after_bytes = Some(whole - 150));
        let dir = tempfile::tempdir().unwrap();
        let options = StreamOptions {
            record: Some(dir.path().join("rec.rhocap")),
            ..options
        };
        let s = stream(source, &mut t, &options, &AtomicBool::new(false)).unwrap();
        assert_eq!(s.frames_failed, 0);
        let conns = t.with(|s| s.connections.clone());
        assert_eq!(conns.len(), 2, "one reconnect");
        let expected_region = crate::process::projected_region(
            &Calibration::pinhole(8, 6, 8.0, 8.0, 4.0, 3.0),
            &pose,
            &bounds,
            0,
            8,
            6,
        );
        assert!(expected_region.pixels() < 48, "{expected_region:?}");
        for conn in &conns {
            let (envs, corrupt) = decode(conn);
            assert_eq!(corrupt, 0);
            let k = kinds(&envs);
            assert_eq!(
                k[..4],
                ["hello", "calibration", "response", "stats"],
                "{k:?}"
            );
            let Message::SensorResponseV1(r) = &envs[2].message else {
                unreachable!()
            };
            assert_eq!(r.camera, CameraRole::Observation);
            assert_eq!(r.radiance_per_code, table);
            for e in &envs {
                assert!(!matches!(e.message, Message::ObservationFrameV1(_)));
                if let Message::ObservationFrameV2(f) = &e.message {
                    assert_eq!((f.channels, f.region), (1, expected_region));
                }
            }
        }
        let all: Vec<Envelope> = conns.iter().flat_map(|c| decode(c).0).collect();
        let mut frames: Vec<u32> = all
            .iter()
            .filter_map(|e| match &e.message {
                Message::ObservationFrameV2(f) => Some(f.frame_index),
                _ => None,
            })
            .collect();
        frames.dedup();
        assert_eq!(frames, [0, 1, 2, 3, 4, 5]);
        // The recording holds the response too, after the calibration.
        let rec = std::fs::read(dir.path().join("rec.rhocap")).unwrap();
        let (envs, _) = decode(&rec[rhocap_shared::recording::recording_header().len()..]);
        assert_eq!(kinds(&envs)[..3], ["hello", "calibration", "response"]);

        // --wire f16: half floats and no response; no bounds: whole frames.
        let (source, _) = codes_script(2, pose);
        let mut t = MemoryTransport::default();
        let f16 = StreamOptions {
            wire: WireFormat::F16,
            ..quick()
        };
        stream(source, &mut t, &f16, &AtomicBool::new(false)).unwrap();
        let (envs, _) = decode(&t.with(|s| s.connections[0].clone()));
        let k = kinds(&envs);
        assert_eq!(k[..3], ["hello", "calibration", "stats"]);
        assert_eq!(k.iter().filter(|k| **k == "obs").count(), 2);
        assert!(!k.contains(&"response") && !k.contains(&"obs-codes"));
        let (source, _) = codes_script(2, pose);
        let mut t = MemoryTransport::default();
        stream(source, &mut t, &quick(), &AtomicBool::new(false)).unwrap();
        let (envs, _) = decode(&t.with(|s| s.connections[0].clone()));
        for e in &envs {
            if let Message::ObservationFrameV2(f) = &e.message {
                assert_eq!(f.region, rhocap_shared::codes::PixelRegion::whole(8, 6));
            }
        }
    }

    #[test]
    fn a_replayed_recording_of_codes_goes_out_as_recorded_with_its_response_on_every_connection() {
        use crate::source::replay::tests::{codes_recording, recorded_table};
        use crate::source::replay::{Pace, ReplaySource};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("codes.rhorec");
        let (file, sent) = codes_recording(6, true);
        std::fs::write(&path, file).unwrap();
        let open = || Box::new(ReplaySource::open(&path, Pace::AsFastAsPossible).unwrap());
        // Neither the wire format nor the object's bounds touch a recorded
        // frame: its codes and region go as they are.
        let options = StreamOptions {
            wire: WireFormat::F16,
            region: Some(RegionOptions {
                bounds: crate::process::ObjectBounds {
                    centre: glam::DVec3::new(0.0, 0.0, -4.0),
                    radius: 0.1,
                },
                margin_px: 0,
            }),
            limits: QueueLimits {
                max_observation_frames: 16,
                max_light_frames: 16,
                max_small_messages: 1000,
            },
            stats_interval: Duration::from_secs(3600),
            ..quick()
        };
        let mut t = MemoryTransport::default();
        stream(open(), &mut t, &options, &AtomicBool::new(false)).unwrap();
        let whole = t.with(|s| s.connections[0].len());
        // Cut among the last frames: the response opens the second connection too.
        let mut t = MemoryTransport::default();
        t.with(|s| s.cut_after_bytes = Some(whole - 200));
        let s = stream(open(), &mut t, &options, &AtomicBool::new(false)).unwrap();
        assert_eq!(s.frames_failed, 0);
        let conns = t.with(|s| s.connections.clone());
        assert_eq!(conns.len(), 2, "one reconnect");
        for conn in &conns {
            let (envs, corrupt) = decode(conn);
            assert_eq!(corrupt, 0);
            let k = kinds(&envs);
            // Then the latest light frame (after a reconnect) and the counters.
            assert_eq!(k[..3], ["hello", "calibration", "response"], "{k:?}");
            let Message::SensorResponseV1(r) = &envs[2].message else {
                unreachable!()
            };
            assert_eq!(
                (r.camera, &r.radiance_per_code),
                (CameraRole::Observation, &recorded_table())
            );
            assert!(!k.contains(&"obs"), "{k:?}");
        }
        // Every recorded frame arrived, bytes unchanged.
        let mut got: Vec<Vec<u8>> = conns
            .iter()
            .flat_map(|c| decode(c).0)
            .filter_map(|e| match e.message {
                Message::ObservationFrameV2(f) => Some(encode_envelope(&Envelope::new(
                    0,
                    Message::ObservationFrameV2(f),
                ))),
                _ => None,
            })
            .collect();
        got.dedup();
        let recorded: Vec<Vec<u8>> = sent
            .into_iter()
            .map(|f| encode_envelope(&Envelope::new(0, Message::ObservationFrameV2(f))))
            .collect();
        assert_eq!(got, recorded);

        // Markers cannot be found in codes that are never decoded: refused
        // up front, by the source's name.
        let layout = crate::pose::layout::MarkerLayout {
            family: "tag36h11".into(),
            markers: Vec::new(),
        };
        let markers = StreamOptions {
            markers: Some(crate::pose::TrackerOptions::new(layout)),
            ..quick()
        };
        let mut t = MemoryTransport::default();
        let e = stream(open(), &mut t, &markers, &AtomicBool::new(false)).unwrap_err();
        assert!(
            matches!(e, StreamError::MarkersOnRecordedCodes { .. })
                && e.to_string().contains("codes.rhorec"),
            "{e}"
        );
    }
}
