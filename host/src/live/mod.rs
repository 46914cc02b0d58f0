//! `rhocap live`: reconstruct while the agent streams.
//!
//! The link (TCP listener, loopback by default, or a serial device) is read
//! on its own thread ([`link`]); its envelopes become frames through the
//! same [`Assembler`] a recording uses, and those frames feed the ordinary
//! pipeline as a [`FrameSource`] whose iterator waits on the link. The
//! atlases and the replica are written at an interval (through the
//! pipeline's snapshot hook) and at the end: the agent's goodbye, Ctrl-C,
//! or an idle link. What arrives can be recorded for `rhocap reconstruct`.

pub mod link;

use crate::ingest::assembler::{AssembledFrame, Assembler};
use crate::pipeline::{self, Backend, FrameSource, Progress, RunOptions};
use crate::recon::{Atlases, FrameStats};
use anyhow::Context as _;
use link::{LinkCounters, LinkEvent, LinkInput, MAX_PEER_NAME_CHARS, StreamDecoder, peer_text};
use rhocap_shared::wire::Message;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Where `rhocap live` listens when neither --tcp nor --serial is given.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:7077";

/// Observations that may wait for the pose after them.
const MAX_PENDING_OBSERVATIONS: usize = 8;

/// `--write-every`: a number of frames, or seconds with an `s`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum WriteEvery {
    Frames(usize),
    Secs(f64),
}

impl std::str::FromStr for WriteEvery {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("`{s}`: expected a number of frames (10) or seconds (5s)");
        match s.strip_suffix('s') {
            Some(secs) => {
                let v: f64 = secs.parse().map_err(|_| bad())?;
                (v.is_finite() && v > 0.0)
                    .then_some(Self::Secs(v))
                    .ok_or_else(bad)
            }
            None => {
                let n: usize = s.parse().map_err(|_| bad())?;
                (n > 0).then_some(Self::Frames(n)).ok_or_else(bad)
            }
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct LiveArgs {
    /// Listen for the agent here [default: 127.0.0.1:7077 unless --serial];
    /// port 0 picks a free one (printed on stderr).
    #[arg(long, value_name = "HOST:PORT", conflicts_with = "serial")]
    pub tcp: Option<String>,
    /// Read the agent from a serial device instead.
    #[arg(long, value_name = "DEV")]
    pub serial: Option<String>,
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// The object's mesh (OBJ).
    #[arg(long)]
    pub mesh: PathBuf,
    /// Output folder (albedo.exr, …, report.json, live.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Atlas width and height in texels.
    #[arg(long, default_value_t = 512)]
    pub atlas_size: u32,
    /// Write the atlases (and replica) every N frames, or every N seconds with `Ns`
    /// (checked as frames are fused).
    #[arg(long)]
    pub write_every: Option<WriteEvery>,
    /// Record the received stream to this file (replay: rhocap reconstruct FILE --mesh M).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// End when nothing arrives for this many seconds [default: wait].
    #[arg(long)]
    pub idle_timeout_secs: Option<f64>,
    /// Refuse frames larger than this (MiB).
    #[arg(long, default_value_t = 64)]
    pub max_frame_mib: usize,
    /// Authenticate and encrypt the link with this key file (Noise, pre-shared key);
    /// required to listen beyond loopback. The agent needs the same file (`--key`).
    #[arg(long, value_name = "FILE")]
    pub key: Option<PathBuf>,
    /// Pairing: write a new key to --key FILE (it must not exist yet), then listen.
    #[arg(long, requires = "key")]
    pub pair: bool,
    /// At the end, also export the result as a glTF binary to this file (and OUT/albedo.png).
    #[arg(long, value_name = "GLB")]
    pub export: Option<PathBuf>,
    #[command(flatten)]
    pub texture: crate::cli::TextureArgs,
    #[command(flatten)]
    pub recon: crate::cli::ReconArgs,
    #[command(flatten)]
    pub view: crate::cli::ViewArgs,
}

/// The frames of a live link, for the pipeline.
struct LiveFrames {
    rx: Receiver<LinkEvent>,
    assembler: Assembler,
    ready: VecDeque<AssembledFrame>,
    stop: Arc<AtomicBool>,
    idle_timeout: Option<Duration>,
    last_event: Instant,
    done: bool,
    counters: Arc<Mutex<LinkCounters>>,
}

impl LiveFrames {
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
    fn step(&mut self) -> bool {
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

/// Progress lines, plus the atlases written at the interval.
struct LiveProgress {
    out: PathBuf,
    every: Option<WriteEvery>,
    last_write: Instant,
    snapshots: usize,
}

impl Progress for LiveProgress {
    fn start(&mut self, _: usize) {}
    fn frame(&mut self, done: usize, index: usize, stats: Result<&FrameStats, &str>) {
        match stats {
            Ok(s) => eprintln!(
                "frame {done} (#{index}): {} observed, {} fused, {} withheld, {} lights",
                s.observed,
                s.fused,
                s.withheld_low_irradiance + s.withheld_implausible,
                s.lights
            ),
            Err(e) => eprintln!("frame {done} (#{index}) skipped: {e}"),
        }
    }
    fn finish(&mut self) {}
    fn snapshot_due(&mut self, frames_read: usize) -> bool {
        match self.every {
            None => false,
            Some(WriteEvery::Frames(n)) => frames_read.is_multiple_of(n),
            Some(WriteEvery::Secs(s)) => self.last_write.elapsed().as_secs_f64() >= s,
        }
    }
    fn snapshot(&mut self, s: &pipeline::Snapshot<'_>) {
        self.last_write = Instant::now();
        match write_snapshot(&self.out, s.atlases, s.replica) {
            Ok(()) => {
                self.snapshots += 1;
                eprintln!(
                    "rhocap live: wrote the atlases to {} (snapshot {})",
                    self.out.display(),
                    self.snapshots
                );
            }
            // A full disk mid-session should not end the session.
            Err(e) => eprintln!("rhocap live: warning: snapshot not written: {e:#}"),
        }
    }
}

/// Writes each file beside its final name and renames it, so a reader
/// never sees half an atlas.
fn write_snapshot(
    out: &Path,
    atlases: &Atlases,
    replica: Option<&crate::image::RgbImage>,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let place = |name: &str, write: &dyn Fn(&Path) -> anyhow::Result<()>| {
        let tmp = out.join(format!(".{name}.partial"));
        write(&tmp)?;
        std::fs::rename(&tmp, out.join(name))
            .with_context(|| format!("{}: cannot rename into place", tmp.display()))
    };
    place("albedo.exr", &|p| Ok(atlases.albedo.write_exr(p)?))?;
    place("uncertainty.exr", &|p| {
        Ok(atlases.uncertainty.write_exr(p)?)
    })?;
    place("confidence.exr", &|p| {
        Ok(atlases.confidence.write_exr(p)?)
    })?;
    if let Some(img) = replica {
        place("replica.exr", &|p| Ok(img.write_exr(p)?))?;
        place("replica.png", &|p| {
            crate::render::write_png(p, img.width, img.height, &crate::render::tone_map(img))
                .with_context(|| format!("{}: cannot write", p.display()))
        })?;
    }
    Ok(())
}

/// The link key from --key, made first with --pair.
fn link_key(args: &LiveArgs) -> anyhow::Result<Option<rhocap_shared::secure::LinkKey>> {
    use rhocap_shared::secure::LinkKey;
    let Some(path) = &args.key else {
        return Ok(None);
    };
    if args.pair {
        let key = LinkKey::generate().map_err(|e| anyhow::anyhow!("{e}"))?;
        write_new_key_file(path, &key)?;
        eprintln!(
            "rhocap live: paired: wrote a new link key to {}; copy it to the agent's board and run \
             rhocap-agent stream --key FILE …",
            path.display()
        );
        return Ok(Some(key));
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the link key", path.display()))?;
    let key = LinkKey::parse(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(Some(key))
}

/// A key file readable by its owner only, never over an existing file.
fn write_new_key_file(path: &Path, key: &rhocap_shared::secure::LinkKey) -> anyhow::Result<()> {
    use std::io::Write as _;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    let mut f = options.open(path).with_context(|| {
        format!(
            "{}: cannot create the link key (--pair makes a new one and never replaces a file)",
            path.display()
        )
    })?;
    f.write_all(key.to_text().as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(())
}

fn run_options(args: &LiveArgs) -> anyhow::Result<RunOptions> {
    args.recon.run_options(Some(args.atlas_size), None)
}

/// Runs `rhocap live` to the end of the stream.
pub fn run(args: &LiveArgs) -> anyhow::Result<()> {
    let options = run_options(args)?;
    let mesh = crate::scene::Mesh::load_obj(&args.mesh)?;
    let key = link_key(args)?;
    let input = match &args.serial {
        Some(path) => LinkInput::Serial {
            path: path.clone(),
            baud: args.baud,
        },
        None => {
            let address = args.tcp.as_deref().unwrap_or(DEFAULT_LISTEN);
            let listener = std::net::TcpListener::bind(address)
                .with_context(|| format!("cannot listen on {address}"))?;
            let local = listener.local_addr()?;
            if key.is_none() && !local.ip().is_loopback() {
                anyhow::bail!(
                    "listening on {local} (beyond loopback) needs an authenticated link: \
                     --key FILE (make one with --key FILE --pair, and give the agent the same file)"
                );
            }
            listener.set_nonblocking(true)?;
            LinkInput::Tcp(listener)
        }
    };
    let name = format!("live {}", input.describe());
    // Tests and scripts read the port from this line.
    eprintln!("rhocap live: listening on {}", input.describe());
    let mut decoder = StreamDecoder::new(args.max_frame_mib.max(1) << 20);
    if let Some(path) = &args.record {
        decoder
            .record_to(path)
            .with_context(|| format!("{}: cannot record", path.display()))?;
    }
    let stop = crate::cli::stop_on_ctrl_c();
    let counters = Arc::new(Mutex::new(LinkCounters::default()));
    let (tx, rx) = std::sync::mpsc::sync_channel(link::CHANNEL_DEPTH);
    {
        let (counters, stop) = (counters.clone(), stop.clone());
        std::thread::Builder::new()
            .name("rhocap-link".into())
            .spawn(move || link::receive(input, decoder, tx, counters, stop, key))?;
    }
    let mut frames = LiveFrames {
        rx,
        assembler: Assembler::new(name.clone(), MAX_PENDING_OBSERVATIONS),
        ready: VecDeque::new(),
        stop: stop.clone(),
        idle_timeout: args
            .idle_timeout_secs
            .map(|s| Duration::from_secs_f64(s.max(0.0))),
        last_event: Instant::now(),
        done: false,
        counters: counters.clone(),
    };
    // The pipeline needs the observation camera before the first frame.
    let camera = loop {
        if let Some(c) = frames.assembler.camera() {
            break c;
        }
        if !frames.step() {
            let c = counters.lock().unwrap();
            anyhow::bail!(
                "{name}: the stream ended before the observation camera's calibration arrived ({})",
                c.ended.as_deref().unwrap_or("no agent")
            );
        }
    };
    let source = FrameSource {
        name: name.clone(),
        camera,
        world_from_environment: glam::DMat3::IDENTITY,
        frames: Box::new(frames),
        expected: 0,
        rejected: Vec::new(),
        warnings: Vec::new(),
        truth: None,
        patches: None,
    };
    let mut progress = LiveProgress {
        out: args.out.clone(),
        every: args.write_every,
        last_write: Instant::now(),
        snapshots: 0,
    };
    let link_status: Arc<dyn Fn() -> Vec<(String, String)> + Send + Sync> = {
        let counters = counters.clone();
        Arc::new(move || {
            let c = counters.lock().unwrap().clone();
            let mut items = vec![
                ("link: connections".into(), c.connections.to_string()),
                ("messages".into(), c.messages.to_string()),
                ("corrupt".into(), c.frames_corrupt.to_string()),
                ("missing".into(), c.messages_missing.to_string()),
            ];
            if let Some(a) = c.agent {
                items.push((
                    "agent: dropped".into(),
                    format!(
                        "{} of {}",
                        a.observation_frames_dropped, a.observation_frames_captured
                    ),
                ));
                items.push(("reconnects".into(), a.reconnects.to_string()));
            }
            items
        })
    };
    let (mut outcome, view) = crate::cli::reconstruct_with_view(
        &args.view,
        format!("rhocap live: {name}"),
        &mesh,
        source,
        &options,
        &mut progress,
        &stop,
        Some(link_status),
    )?;
    if stop.load(Ordering::Relaxed) {
        // The pipeline sees Ctrl-C before it asks the link for more.
        counters
            .lock()
            .unwrap()
            .ended
            .get_or_insert_with(|| "stopped (Ctrl-C)".into());
    }
    let c = counters.lock().unwrap().clone();
    let r = &mut outcome.report;
    r.interrupted = stop.load(Ordering::Relaxed);
    r.warnings.extend(c.warnings.iter().cloned());
    r.warnings
        .extend(c.agent_errors.iter().map(|e| format!("agent: {e}")));
    if c.warnings_dropped + c.agent_errors_dropped > 0 {
        r.warnings.push(format!(
            "{} more link warnings and {} more agent errors not kept",
            c.warnings_dropped, c.agent_errors_dropped
        ));
    }
    let link_line = format!(
        "link{}: {} connections, {} messages, {} corrupt frames skipped, {} oversize refused, {} undecodable, {} missing by sequence number, {} connections cut mid-frame; refused: {} failed handshakes, {} without a hello, {} strangers' connections and {} of their messages, {} evicted while waiting",
        if c.encrypted { " (encrypted)" } else { "" },
        c.connections,
        c.messages,
        c.frames_corrupt,
        c.frames_oversize,
        c.messages_undecodable,
        c.messages_missing,
        c.connections_cut_mid_frame,
        c.handshakes_failed,
        c.connections_without_hello,
        c.strangers_refused,
        c.stranger_messages,
        c.connections_evicted
    );
    let agent_line = c.agent.map(|a| {
        format!(
            "agent: {} observation frames dropped of {} captured, {} light frames superseded, {} reconnects",
            a.observation_frames_dropped,
            a.observation_frames_captured,
            a.light_frames_superseded,
            a.reconnects
        )
    });
    r.warnings.push(link_line.clone());
    r.warnings.extend(agent_line.clone());
    let written = crate::output::write_outcome(&args.out, &outcome)?;
    let live_json = args.out.join("live.json");
    std::fs::write(
        &live_json,
        serde_json::to_string_pretty(&c).expect("counters serialise") + "\n",
    )
    .with_context(|| format!("{}: cannot write", live_json.display()))?;
    let r = &outcome.report;
    crate::say!(
        "{} backend: {} frames read, {} rejected; coverage {:.1}% ({} texels); ended: {}",
        match r.backend {
            Backend::Cpu => "cpu",
            Backend::Gpu => "gpu",
        },
        r.frames_read,
        r.frames_rejected.len(),
        r.coverage * 100.0,
        r.estimated_texels,
        c.ended.as_deref().unwrap_or("?")
    );
    crate::say!("{link_line}");
    if let Some(a) = agent_line {
        crate::say!("{a}");
    }
    if let Some(path) = &args.record {
        crate::say!(
            "recorded {} messages to {}",
            c.recorded_messages,
            path.display()
        );
    }
    crate::say!(
        "wrote {}, {}, {}",
        written.albedo.display(),
        written.report.display(),
        live_json.display()
    );
    if let Some(glb) = &args.export {
        crate::cli::export_outcome(glb, &args.out, &mesh, &outcome.atlases, &args.texture)?;
    }
    if let Some(view) = view {
        view.finish(format!(
            "{} frames, coverage {:.1} %; ended: {}",
            r.frames_read,
            r.coverage * 100.0,
            c.ended.as_deref().unwrap_or("?")
        ))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recon::Settings;

    #[test]
    fn write_every_parses_frames_and_seconds() {
        assert_eq!("10".parse::<WriteEvery>(), Ok(WriteEvery::Frames(10)));
        assert_eq!("2.5s".parse::<WriteEvery>(), Ok(WriteEvery::Secs(2.5)));
        for bad in ["0", "0s", "-1s", "x", "s"] {
            assert!(bad.parse::<WriteEvery>().is_err(), "{bad}");
        }
    }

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
