//! What the HIL tests share: a synthetic scene recorded as the agent's
//! stream, the real binaries' arguments, and the accuracy of their output.

// Each test file uses a different part of it.
#![allow(dead_code)]

pub mod rig;

use rhocap_hil_tests::{Running, args, run};
use std::ffi::{OsStr, OsString};
use std::path::Path;
use std::time::Duration;

pub const WAIT: Duration = Duration::from_secs(120);

/// The `rhocap eval` test's threshold for the checker scene at 64².
pub const MAX_MAE: f64 = 0.05;

/// Replay as fast as it reads, with queues longer than the replay, so that
/// nothing is dropped however slow the link (the drops have their own test).
pub const LOSSLESS: [&str; 6] = [
    "--pace",
    "max",
    "--queue-frames",
    "16",
    "--queue-light-frames",
    "16",
];

pub use rhocap_hil_tests::{RecordedScene as Scene, accuracy};

pub fn scene(frames: u32) -> Scene {
    Scene::checker(frames, &[])
}

pub fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("JSON")
}

pub fn offline_mae(s: &Scene) -> f64 {
    let out = s.dir.join("offline");
    reconstruct_offline(s, &s.rec, &out);
    accuracy(&out, &s.cap).0
}

/// `rhocap reconstruct` of recording `rec` of scene `s` into `out`, as
/// `live_args` reconstructs live (CPU backend, 64² atlas).
pub fn reconstruct_offline(s: &Scene, rec: &Path, out: &Path) {
    run(
        "rhocap",
        args![
            "reconstruct",
            rec,
            "--mesh",
            s.cap.join("mesh.obj"),
            "--out",
            out,
            "--backend",
            "cpu",
            "--atlas-size",
            "64"
        ],
        true,
    );
}

/// `rhocap live` arguments shared by every test (CPU backend: deterministic).
pub fn live_args(s: &Scene, out: &Path) -> Vec<OsString> {
    let mut v: Vec<OsString> = ["--mesh"].map(OsString::from).to_vec();
    v.push(s.mesh.clone().into());
    v.push("--out".into());
    v.push(out.into());
    for a in [
        "--backend",
        "cpu",
        "--atlas-size",
        "64",
        "--idle-timeout-secs",
        "60",
    ] {
        v.push(a.into());
    }
    v
}

pub fn refs(v: &[OsString]) -> Vec<&OsStr> {
    v.iter().map(OsString::as_os_str).collect()
}

pub fn agent(s: &Scene, link: &[&str], extra: &[&str]) -> Running {
    let source = format!("replay:{}", s.rec.display());
    let mut a: Vec<&std::ffi::OsStr> =
        vec!["stream".as_ref(), "--source".as_ref(), source.as_ref()];
    a.extend(link.iter().map(std::ffi::OsStr::new));
    a.extend(extra.iter().map(std::ffi::OsStr::new));
    Running::start("rhocap-agent", &a)
}

pub fn finish_ok(r: Running, what: &str) -> (String, String) {
    r.finish_ok(WAIT, what)
}

/// The poses a recording carries, in order.
pub fn poses_in(recording: &Path) -> Vec<rhocap_shared::wire::PoseV1> {
    let bytes = std::fs::read(recording).unwrap();
    let mut poses = Vec::new();
    let mut decoder = rhocap_shared::recording::RecordingDecoder::new(64 << 20);
    decoder
        .push(&bytes, |m| {
            if let Ok(e) = m
                && let rhocap_shared::wire::Message::PoseV1(p) = e.message
            {
                poses.push(p);
            }
        })
        .unwrap();
    poses
}

/// The observation frames of codes (protocol 4) a recording carries, in
/// order; and how many observation frames of half floats it has.
#[allow(dead_code)] // not every test binary that includes `common` reads them
pub fn code_frames_in(recording: &Path) -> (Vec<rhocap_shared::wire::ObservationFrameV2>, usize) {
    use rhocap_shared::wire::Message;
    let bytes = std::fs::read(recording).unwrap();
    let (mut v2, mut v1) = (Vec::new(), 0);
    let mut decoder = rhocap_shared::recording::RecordingDecoder::new(64 << 20);
    decoder
        .push(&bytes, |m| match m.map(|e| e.message) {
            Ok(Message::ObservationFrameV2(f)) => v2.push(f),
            Ok(Message::ObservationFrameV1(_)) => v1 += 1,
            _ => {}
        })
        .unwrap();
    (v2, v1)
}

/// Mean |Δρ| between two outputs' `albedo.exr`, over every texel's RGB (a
/// texel neither estimates, NaN in both, counts as equal; in one only, as
/// infinitely different).
pub fn albedo_difference(a: &Path, b: &Path) -> f64 {
    use rhocap_host::image::RgbaImage;
    let read = |out: &Path| {
        let path = out.join("albedo.exr");
        RgbaImage::read_exr(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    };
    let (a, b) = (read(a), read(b));
    assert_eq!((a.width, a.height), (b.width, b.height), "atlas sizes");
    let mut sum = 0.0;
    for (p, q) in a.pixels.iter().zip(&b.pixels) {
        for c in 0..3 {
            let (x, y) = (p[c] as f64, q[c] as f64);
            sum += match (x.is_nan(), y.is_nan()) {
                (true, true) => 0.0,
                (false, false) => (x - y).abs(),
                _ => f64::INFINITY,
            };
        }
    }
    sum / (a.pixels.len() * 3) as f64
}
