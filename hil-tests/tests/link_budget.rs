//! The link budget at rig scale, hardware in the loop: 1280×1024
//! observation frames at 30 fps and light frames at 10 fps, filmed by the
//! agent's simulated 12-bit RGB camera (`--simulate-sensor rgb12`: codes on
//! the wire, `--object-bounds` regions, per-frame auto-exposure), through
//! a TCP relay that holds the rate to 100 and then 20 Mbit/s, into the
//! real `rhocap live`.
//!
//! Nothing here depends on timing: the agent's rate budget (`--max-mbit`)
//! decides by capture time which frames go, and its queues are longer than
//! the replay, so a slow host or a loaded machine only makes the run
//! longer. The relay's own limit makes the link really that slow.

mod common;

use common::*;
use rhocap_hil_tests::{ProxyFaults, TcpProxy, recorded_messages, start_live_tcp, write_recording};
use rhocap_host::image::RgbaImage;
use rhocap_shared::framing::encode_envelope;
use rhocap_shared::wire::{Envelope, Message};
use std::ffi::OsString;
use std::path::Path;

const FRAMES: u32 = 30;
const FPS: f64 = 30.0;
/// A light frame for every third observation frame: 10 fps.
const LIGHT_EVERY: u32 = 3;
/// The checker board's bounding sphere (its mesh spans ±0.6 × ±0.2 × ±0.35 m).
const BOUNDS: &str = "0,0,0,0.72";
/// The agent's rate budget holds a quarter second's burst (`link::budget`).
const BURST_SECONDS: f64 = 0.25;

/// The scene at rig scale, its recording with light frames thinned to 10 fps.
fn rig_scene() -> (Scene, std::path::PathBuf) {
    let s = Scene::checker(
        FRAMES,
        &[
            "--image-width",
            "1280",
            "--image-height",
            "1024",
            // A wide lens: the board's bounding sphere is about a tenth
            // of the frame, the share an RGB stream at 30 fps can fill
            // within 100 Mbit/s (README, "A link's rate").
            "--focal-px",
            "450",
            "--fps",
            "30",
            "--shot-noise-photons",
            "5000",
        ],
    );
    let mut lights = 0;
    let thinned: Vec<Message> = recorded_messages(&s.rec)
        .into_iter()
        .filter(|m| match m {
            Message::EnvironmentFrameV1(_) => {
                lights += 1;
                (lights - 1) % LIGHT_EVERY == 0
            }
            _ => true,
        })
        .collect();
    let rec = s.dir.join("rig.rhorec");
    write_recording(&rec, &thinned);
    (s, rec)
}

/// What one stream through the relay gave.
struct Streamed {
    out: std::path::PathBuf,
    got: std::path::PathBuf,
    agent_err: String,
    host_out: String,
    relay_bytes: usize,
}

fn stream_at(s: &Scene, rec: &Path, mbit: u32) -> Streamed {
    let out = s.dir.join(format!("live-{mbit}"));
    let got = s.dir.join(format!("got-{mbit}.rhorec"));
    let mut live_args = live_args(s, &out);
    live_args.extend(["--record".into(), got.clone().into()]);
    let (live, port) = start_live_tcp(&refs(&live_args));
    let relay = TcpProxy::start(
        port,
        ProxyFaults {
            bytes_per_sec: Some(f64::from(mbit) * 1e6 / 8.0),
            ..ProxyFaults::default()
        },
    );
    let source = format!("replay:{}", rec.display());
    let tcp = format!("127.0.0.1:{}", relay.port);
    let max_mbit = mbit.to_string();
    let agent: Vec<OsString> = [
        "stream",
        "--source",
        &source,
        "--simulate-sensor",
        "rgb12",
        "--object-bounds",
        BOUNDS,
        "--tcp",
        &tcp,
        "--max-mbit",
        &max_mbit,
        "--pace",
        "timestamps",
        // Longer than the replay: only the budget drops.
        "--queue-frames",
        "64",
        "--queue-light-frames",
        "64",
    ]
    .map(OsString::from)
    .to_vec();
    let a = rhocap_hil_tests::Running::start("rhocap-agent", &refs(&agent));
    let (_, agent_err) = finish_ok(a, "agent");
    let (host_out, _) = finish_ok(live, "rhocap live");
    Streamed {
        out,
        got,
        agent_err,
        host_out,
        relay_bytes: relay.carried.load(std::sync::atomic::Ordering::SeqCst),
    }
}

/// Mean |Δρ| between two output folders' atlases over the texels both
/// estimated, and whether they estimated the same texels.
fn atlas_difference(a: &Path, b: &Path) -> (f64, bool) {
    let read = |d: &Path| RgbaImage::read_exr(&d.join("albedo.exr")).unwrap();
    let (a, b) = (read(a), read(b));
    let (mut sum, mut n, mut same) = (0.0, 0usize, true);
    for row in 0..a.height {
        for col in 0..a.width {
            let (p, q) = (a.get(col, row), b.get(col, row));
            same &= (p[3] > 0.0) == (q[3] > 0.0);
            if p[3] > 0.0 && q[3] > 0.0 {
                sum += (0..3).map(|c| (p[c] - q[c]).abs() as f64).sum::<f64>() / 3.0;
                n += 1;
            }
        }
    }
    (sum / n.max(1) as f64, same && n > 0)
}

/// What the host received: (observation frames of codes with their framed
/// bytes and capture times, framed bytes of everything, capture span µs).
fn received(got: &Path) -> (Vec<(usize, u64)>, usize, u64) {
    let messages = recorded_messages(got);
    let mut frames = Vec::new();
    let (mut total, mut first, mut last) = (0, u64::MAX, 0);
    for (i, m) in messages.iter().enumerate() {
        let bytes = encode_envelope(&Envelope::new(i as u32, m.clone())).len();
        total += bytes;
        if let Message::ObservationFrameV2(f) = m {
            assert!(
                f.region.pixels() < (f.width * f.height) as usize,
                "frame {}: the region is the whole image",
                f.frame_index
            );
            assert_eq!((f.width, f.height, f.channels), (1280, 1024, 3));
            frames.push((bytes, f.capture_time_micros));
            first = first.min(f.capture_time_micros);
            last = last.max(f.capture_time_micros);
        }
    }
    (frames, total, last.saturating_sub(first))
}

#[test]
fn a_megapixel_stream_at_30_fps_fits_100_mbit_and_sheds_frames_at_20() {
    let (s, rec) = rig_scene();
    for mbit in [100u32, 20] {
        let r = stream_at(&s, &rec, mbit);
        let report = json(&r.out.join("report.json"));
        let read = report["frames_read"].as_u64().unwrap();
        let l = json(&r.out.join("live.json"));
        let dropped = l["agent"]["observation_frames_dropped"].as_u64().unwrap();
        assert_eq!(l["frames_corrupt"], 0, "{l}");
        assert_eq!(l["messages_missing"], 0, "shed frames are no loss: {l}");
        assert_eq!(read + dropped, u64::from(FRAMES), "{l}");
        // The host's recording holds what went over the relay.
        let (frames, total, span_micros) = received(&r.got);
        assert_eq!(frames.len() as u64, read);
        let largest = frames.iter().map(|f| f.0).max().unwrap();
        assert!(largest < 1 << 20, "a frame of {largest} bytes");
        // The stream kept to the budget over its capture time: the rate,
        // one burst, and one frame of debt at most.
        let seconds = span_micros as f64 * 1e-6 + 1.0 / FPS;
        let rate = f64::from(mbit) * 1e6 / 8.0;
        let allowed = rate * (seconds + BURST_SECONDS) + largest as f64;
        assert!(
            (total as f64) < allowed,
            "{total} bytes over {seconds} s at {mbit} Mbit/s"
        );
        // Offline vs live: the host's recording reconstructs to the same atlas.
        let offline = s.dir.join(format!("offline-{mbit}"));
        reconstruct_offline(&s, &r.got, &offline);
        let (diff, same_texels) = atlas_difference(&r.out, &offline);
        assert!(same_texels && diff < 1e-4, "mean |Δρ| {diff}");
        let (mae, coverage) = accuracy(&r.out, &s.cap);
        assert!(
            mae < MAX_MAE && coverage > 0.99,
            "MAE {mae}, coverage {coverage}"
        );
        let mean_frame = frames.iter().map(|f| f.0).sum::<usize>() / frames.len();
        eprintln!(
            "{mbit} Mbit/s: {read} frames fused, {dropped} dropped; observation frames {mean_frame} B on average, {largest} B at most; {total} B in all ({} B through the relay); MAE {mae:.4}, offline vs live {diff:.1e}",
            r.relay_bytes
        );
        if mbit == 100 {
            // The capture's 30 frames per second (synth --fps 30).
            let expected = (f64::from(FRAMES - 1) / FPS * 1e6) as u64;
            assert!(span_micros.abs_diff(expected) <= 2, "{span_micros} µs");
            // All of it, within the rate itself (not only the burst).
            assert!(
                (total as f64) < rate * seconds,
                "{total} bytes in {seconds} s"
            );
            assert_eq!(dropped, 0, "{}", r.agent_err);
            assert!(
                r.agent_err
                    .contains("0 dropped (0 over the 100 Mbit/s budget)"),
                "{}",
                r.agent_err
            );
        } else {
            // 30 fps of these frames is more than 20 Mbit/s: the agent sheds and says so.
            assert!(dropped > 0, "{}", r.agent_err);
            assert!(
                r.agent_err.contains(&format!(
                    "{dropped} dropped ({dropped} over the 20 Mbit/s budget)"
                )),
                "{}",
                r.agent_err
            );
            assert!(
                r.host_out
                    .contains(&format!("agent: {dropped} observation frames dropped")),
                "{}",
                r.host_out
            );
        }
    }
}
