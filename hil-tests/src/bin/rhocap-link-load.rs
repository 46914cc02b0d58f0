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

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let frames: u32 = args.first().map_or(24, |a| a.parse().expect("FRAMES"));
    let (w, h) = args
        .get(1)
        .map_or(("320", "240"), |a| a.split_once('x').expect("WIDTHxHEIGHT"));
    let runs: usize = args.get(2).map_or(2, |a| a.parse().expect("RUNS"));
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
    for run in 0..runs {
        for flooded in [false, true] {
            let out = scene.dir.join(format!("live-{run}-{flooded}"));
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
            let (live, port) = start_live_tcp(&live_args);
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
            let source = format!("replay:{}", scene.rec.display());
            let address = format!("127.0.0.1:{port}");
            let t0 = Instant::now();
            let agent = Running::start(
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
            );
            let mut agent = agent;
            let mut peak = 0;
            // VmHWM only rises: its last reading is the peak.
            while matches!(agent.child.try_wait(), Ok(None)) {
                peak = peak.max(vm_hwm_kib(live.child.id()).unwrap_or(0));
                std::thread::sleep(Duration::from_millis(20));
            }
            peak = peak.max(vm_hwm_kib(live.child.id()).unwrap_or(0));
            let (_, agent_err) = agent.finish_ok(Duration::from_secs(600), "agent");
            let (stdout, _) = live.finish_ok(Duration::from_secs(600), "rhocap live");
            let secs = t0.elapsed().as_secs_f64();
            let crowd = flood.map(|f| {
                let line = f.counts.line();
                drop(f);
                line
            });
            let read: u64 = stdout
                .split(" frames read")
                .next()
                .and_then(|t| t.rsplit(' ').next())
                .and_then(|n| n.parse().ok())
                .unwrap_or(0);
            let messages = agent_err
                .split(" messages sent")
                .next()
                .and_then(|t| t.rsplit(' ').next())
                .unwrap_or("?")
                .to_string();
            println!(
                "| {} | {} | {:.1} | {:.1} | {:.0} MB | {messages} | {} |",
                run + 1,
                if flooded { "yes" } else { "no" },
                read as f64 / secs,
                bytes as f64 / 1e6 / secs,
                peak as f64 / 1024.0,
                crowd.unwrap_or_else(|| "—".into())
            );
        }
    }
}
