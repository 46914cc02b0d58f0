//! `rhocap live`: reconstruct while the agent streams. The frames come
//! from [`crate::live::LiveFrames`]; here are the flags, the atlases
//! written at an interval (through the pipeline's snapshot hook) and at the
//! end (the agent's goodbye, Ctrl-C, or an idle link), the link key and
//! the report. What arrives can be recorded for `rhocap reconstruct`.

use crate::live::link::{self, LinkCounters, LinkInput, StreamDecoder};
use crate::live::{DEFAULT_LISTEN, LiveFrames};
use crate::pipeline::{self, Backend, FrameSource, Progress, RunOptions};
use crate::recon::{Atlases, FrameStats};
use anyhow::Context as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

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
    pub texture: super::TextureArgs,
    #[command(flatten)]
    pub recon: super::ReconArgs,
    #[command(flatten)]
    pub view: super::ViewArgs,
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
    place("uncertainty_statistical.exr", &|p| {
        Ok(atlases.statistical_uncertainty.write_exr(p)?)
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
    // Filming goes on while the accurate rungs are traced.
    args.recon.run_options(
        Some(args.atlas_size),
        None,
        crate::recon::prepare::SetupMode::Background,
    )
}

/// Runs `rhocap live` to the end of the stream: open the link, wait for
/// the observation camera, reconstruct (with the window if asked), then
/// fold the link's account into the report and write everything.
pub fn run(args: &LiveArgs) -> anyhow::Result<()> {
    let options = run_options(args)?;
    let mesh = crate::scene::Mesh::load_obj(&args.mesh)?;
    let Link {
        name,
        stop,
        counters,
        mut frames,
    } = open_link(args)?;
    let camera = observation_camera(&mut frames, &name, &counters)?;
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
    let (mut outcome, view) = super::reconstruct_with_view(
        &args.view,
        format!("rhocap live: {name}"),
        &mesh,
        source,
        &options,
        &mut progress,
        &stop,
        Some(link_status(counters.clone())),
    )?;
    let account = close_account(&stop, &counters, &mut outcome.report);
    let (written, live_json) = write_results(&args.out, &outcome, &account.counters)?;
    say_summary(args, &outcome.report, &account, &written, &live_json)?;
    if let Some(glb) = &args.export {
        super::export_outcome(glb, &args.out, &mesh, &outcome.atlases, &args.texture)?;
    }
    if let Some(view) = view {
        let r = &outcome.report;
        view.finish(
            format!(
                "{} frames, coverage {:.1} %; ended: {}",
                r.frames_read,
                r.coverage * 100.0,
                account.counters.ended.as_deref().unwrap_or("?")
            ),
            &outcome,
        )?;
    }
    Ok(())
}

/// The link as the run holds it: its receiving thread runs on its own and
/// shares the stop flag and the counters.
struct Link {
    name: String,
    stop: Arc<AtomicBool>,
    counters: Arc<Mutex<LinkCounters>>,
    frames: LiveFrames,
}

/// Opens the link (recording it if asked) and starts its receiving thread.
fn open_link(args: &LiveArgs) -> anyhow::Result<Link> {
    let key = link_key(args)?;
    let input = link_input(args, key.is_some())?;
    let name = format!("live {}", input.describe());
    // Tests and scripts read the port from this line.
    eprintln!("rhocap live: listening on {}", input.describe());
    let mut decoder = StreamDecoder::new(args.max_frame_mib.max(1) << 20);
    if let Some(path) = &args.record {
        decoder
            .record_to(path)
            .with_context(|| format!("{}: cannot record", path.display()))?;
    }
    let stop = super::stop_on_ctrl_c();
    let counters = Arc::new(Mutex::new(LinkCounters::default()));
    let (tx, rx) = std::sync::mpsc::sync_channel(link::CHANNEL_DEPTH);
    {
        let (counters, stop) = (counters.clone(), stop.clone());
        std::thread::Builder::new()
            .name("rhocap-link".into())
            .spawn(move || link::receive(input, decoder, tx, counters, stop, key))?;
    }
    let frames = LiveFrames::new(
        rx,
        name.clone(),
        stop.clone(),
        args.idle_timeout_secs
            .map(|s| Duration::from_secs_f64(s.max(0.0))),
        counters.clone(),
    );
    Ok(Link {
        name,
        stop,
        counters,
        frames,
    })
}

/// The link's counters at the end, and its lines for the summary.
struct LinkAccount {
    counters: LinkCounters,
    link_line: String,
    agent_line: Option<String>,
}

/// Notes how the stream ended and folds the link's account into `report`.
fn close_account(
    stop: &AtomicBool,
    counters: &Mutex<LinkCounters>,
    report: &mut crate::pipeline::Report,
) -> LinkAccount {
    let interrupted = stop.load(Ordering::Relaxed);
    if interrupted {
        // The pipeline sees Ctrl-C before it asks the link for more.
        counters
            .lock()
            .unwrap()
            .ended
            .get_or_insert_with(|| "stopped (Ctrl-C)".into());
    }
    let c = counters.lock().unwrap().clone();
    report.interrupted = interrupted;
    let (link_line, agent_line) = add_link_account(report, &c);
    LinkAccount {
        counters: c,
        link_line,
        agent_line,
    }
}

/// The outcome's files and, beside them, the link's counters (`live.json`).
fn write_results(
    out: &Path,
    outcome: &pipeline::Outcome,
    c: &LinkCounters,
) -> anyhow::Result<(crate::output::Written, PathBuf)> {
    let written = crate::output::write_outcome(out, outcome)?;
    let live_json = out.join("live.json");
    std::fs::write(
        &live_json,
        serde_json::to_string_pretty(c).expect("counters serialise") + "\n",
    )
    .with_context(|| format!("{}: cannot write", live_json.display()))?;
    Ok((written, live_json))
}

/// The run's summary on stdout.
fn say_summary(
    args: &LiveArgs,
    r: &crate::pipeline::Report,
    account: &LinkAccount,
    written: &crate::output::Written,
    live_json: &Path,
) -> anyhow::Result<()> {
    let c = &account.counters;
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
    crate::say!("{}", account.link_line);
    if let Some(a) = &account.agent_line {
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
    Ok(())
}

/// The serial device, or a TCP listener; beyond loopback only with a key.
fn link_input(args: &LiveArgs, keyed: bool) -> anyhow::Result<LinkInput> {
    if let Some(path) = &args.serial {
        return Ok(LinkInput::Serial {
            path: path.clone(),
            baud: args.baud,
        });
    }
    let address = args.tcp.as_deref().unwrap_or(DEFAULT_LISTEN);
    let listener = std::net::TcpListener::bind(address)
        .with_context(|| format!("cannot listen on {address}"))?;
    let local = listener.local_addr()?;
    if !keyed && !local.ip().is_loopback() {
        anyhow::bail!(
            "listening on {local} (beyond loopback) needs an authenticated link: \
             --key FILE (make one with --key FILE --pair, and give the agent the same file)"
        );
    }
    listener.set_nonblocking(true)?;
    Ok(LinkInput::Tcp(listener))
}

/// The pipeline needs the observation camera before the first frame.
fn observation_camera(
    frames: &mut LiveFrames,
    name: &str,
    counters: &Mutex<LinkCounters>,
) -> anyhow::Result<rhocap_shared::camera::Calibration> {
    loop {
        if let Some(c) = frames.camera() {
            return Ok(c);
        }
        if !frames.step() {
            let c = counters.lock().unwrap();
            anyhow::bail!(
                "{name}: the stream ended before the observation camera's calibration arrived ({})",
                c.ended.as_deref().unwrap_or("no agent")
            );
        }
    }
}

/// The window's link lines, read from the counters when it redraws.
fn link_status(counters: Arc<Mutex<LinkCounters>>) -> crate::view::LinkStatus {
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
}

/// The link's warnings, the agent's errors and a line each for the link's
/// and the agent's counters go into the report; the two lines are returned
/// to be printed.
fn add_link_account(r: &mut crate::pipeline::Report, c: &LinkCounters) -> (String, Option<String>) {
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
    (link_line, agent_line)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_every_parses_frames_and_seconds() {
        assert_eq!("10".parse::<WriteEvery>(), Ok(WriteEvery::Frames(10)));
        assert_eq!("2.5s".parse::<WriteEvery>(), Ok(WriteEvery::Secs(2.5)));
        for bad in ["0", "0s", "-1s", "x", "s"] {
            assert!(bad.parse::<WriteEvery>().is_err(), "{bad}");
        }
    }
}
