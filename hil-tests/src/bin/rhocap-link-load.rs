//! `rhocap-link-load`: how much of a real stream the link holds while a
//! hostile crowd floods the listener. Streams a synthetic checker capture
//! (`rhocap-agent --pace max`, encrypted) into `rhocap live` on loopback,
//! quiet and then under [`rhocap_hil_tests::flood`], and prints frames per
//! second, the host's peak memory and what the crowd did.
//!
//! `rhocap-link-load [FRAMES] [WIDTHxHEIGHT] [RUNS]` (default 24 320x240 2);
//! the binaries come from the same target folder as this one.

use rhocap_hil_tests::flood::{Flood, FloodOptions};
use rhocap_hil_tests::{RecordedScene, Running, start_live_tcp};
use std::ffi::OsStr;
use std::path::Path;
use std::time::{Duration, Instant};

fn vm_hwm_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// The command line: `[FRAMES] [WIDTHxHEIGHT] [RUNS]`.
struct Options {
    frames: u32,
    width: String,
    height: String,
    runs: usize,
}

impl Options {
    fn from_args() -> Self {
        let args: Vec<String> = std::env::args().skip(1).collect();
        let frames: u32 = args.first().map_or(24, |a| a.parse().expect("FRAMES"));
        let (w, h) = args
            .get(1)
            .map_or(("320", "240"), |a| a.split_once('x').expect("WIDTHxHEIGHT"));
        let runs: usize = args.get(2).map_or(2, |a| a.parse().expect("RUNS"));
        Self {
            frames,
            width: w.to_owned(),
            height: h.to_owned(),
            runs,
        }
    }
}

/// One stream into `rhocap live`, and what it took.
struct Measurement {
    seconds: f64,
    /// The host's VmHWM over the stream.
    peak_kib: u64,
    frames_read: u64,
    /// As the agent reported them ("?" where it did not).
    messages: String,
    /// The flood's tally, for a flooded run.
    crowd: Option<String>,
}

fn main() {
    let o = Options::from_args();
    let (frames, w, h) = (o.frames, &o.width, &o.height);
    let focal = (w.parse::<f64>().expect("width") * 0.9375).to_string();
    let scene = RecordedScene::checker(
        frames,
        &[
            "--image-width",
            w,
            "--image-height",
            h,
            "--focal-px",
            &focal,
        ],
    );
    let bytes = std::fs::metadata(&scene.rec).expect("the recording").len();
    let key = scene.dir.join("link.key");
    println!(
        "{frames} frames of {w}×{h} ({:.1} MB recorded), --pace max, encrypted, CPU backend, 64² atlas",
        bytes as f64 / 1e6
    );
    println!("| run | flood | frames/s | MB/s | host peak RSS | messages | crowd |");
    println!("|---|---|---|---|---|---|---|");
    for run in 0..o.runs {
        for flooded in [false, true] {
            let m = measure(&scene, &key, run, flooded);
            println!(
                "| {} | {} | {:.1} | {:.1} | {:.0} MB | {} | {} |",
                run + 1,
                if flooded { "yes" } else { "no" },
                m.frames_read as f64 / m.seconds,
                bytes as f64 / 1e6 / m.seconds,
                m.peak_kib as f64 / 1024.0,
                m.messages,
                m.crowd.unwrap_or_else(|| "—".into())
            );
        }
    }
}

/// Streams the recording once into a fresh `rhocap live`, under the flood
/// when `flooded`, watching the host's memory while the agent runs.
fn measure(scene: &RecordedScene, key: &Path, run: usize, flooded: bool) -> Measurement {
    let out = scene.dir.join(format!("live-{run}-{flooded}"));
    let (live, port) = start_live_tcp(&live_args(scene, &out, key));
    let flood = flooded.then(|| {
        let f = Flood::start(FloodOptions {
            address: ([127, 0, 0, 1], port).into(),
            silent: 100,
            pause: Duration::from_millis(2),
            duration: Duration::from_secs(600),
            seed: run as u64 + 1,
        });
        // Let the crowd fill the handshake slots first.
        std::thread::sleep(Duration::from_millis(500));
        f
    });
    let t0 = Instant::now();
    let mut agent = start_agent(scene, key, port);
    let mut peak_kib = 0;
    // VmHWM only rises: its last reading is the peak.
    while matches!(agent.child.try_wait(), Ok(None)) {
        peak_kib = peak_kib.max(vm_hwm_kib(live.child.id()).unwrap_or(0));
        std::thread::sleep(Duration::from_millis(20));
    }
    peak_kib = peak_kib.max(vm_hwm_kib(live.child.id()).unwrap_or(0));
    let (_, agent_err) = agent.finish_ok(Duration::from_secs(600), "agent");
    let (stdout, _) = live.finish_ok(Duration::from_secs(600), "rhocap live");
    let seconds = t0.elapsed().as_secs_f64();
    let crowd = flood.map(|f| {
        let line = f.counts.line();
        drop(f);
        line
    });
    Measurement {
        seconds,
        peak_kib,
        frames_read: count_before(&stdout, " frames read")
            .and_then(|n| n.parse().ok())
            .unwrap_or(0),
        messages: count_before(&agent_err, " messages sent")
            .unwrap_or("?")
            .to_string(),
        crowd,
    }
}

/// `rhocap live`'s arguments: CPU, a small atlas, the link key (paired on
/// the first run, when it does not exist yet).
fn live_args<'a>(scene: &'a RecordedScene, out: &'a Path, key: &'a Path) -> Vec<&'a OsStr> {
    let mut live_args: Vec<&OsStr> = ["--mesh".as_ref(), scene.mesh.as_os_str()].to_vec();
    live_args.extend(["--out".as_ref(), out.as_os_str()]);
    live_args.extend(
        [
            "--backend",
            "cpu",
            "--atlas-size",
            "64",
            "--idle-timeout-secs",
            "120",
            "--key",
        ]
        .map(OsStr::new),
    );
    live_args.push(key.as_os_str());
    if !key.exists() {
        live_args.push("--pair".as_ref());
    }
    live_args
}

/// The agent replaying the recording as fast as it can, with queues long
/// enough to hold it all.
fn start_agent(scene: &RecordedScene, key: &Path, port: u16) -> Running {
    let source = format!("replay:{}", scene.rec.display());
    let address = format!("127.0.0.1:{port}");
    Running::start(
        "rhocap-agent",
        &[
            "stream",
            "--source",
            &source,
            "--tcp",
            &address,
            "--key",
            key.to_str().expect("a UTF-8 path"),
            "--pace",
            "max",
            "--queue-frames",
            "1000",
            "--queue-light-frames",
            "1000",
        ]
        .map(OsStr::new),
    )
}

/// The word before the first `marker` in a program's summary ("… 24
/// frames read" → "24").
fn count_before<'a>(text: &'a str, marker: &str) -> Option<&'a str> {
    text.split(marker).next().and_then(|t| t.rsplit(' ').next())
}
