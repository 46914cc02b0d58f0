//! The fuzzing smoke (issue 12): `rhocap-tools fuzz <target>` with 10⁵
//! inputs per target, a fixed seed, in process. Each run must end without
//! a panic, under the memory bound, and with a good share of its inputs
//! past the first decoder — so the smoke cannot pass by rejecting
//! everything at the first byte.
//!
//! Below the smoke: regression tests for what the fuzzer found, each
//! through the public API.

use serde_json::Value;
use std::process::Command;

const ITERATIONS: u64 = 100_000;
const SEED: u64 = 12;
const MAX_RSS_MIB: u64 = 1024;

/// Runs the fuzz command on one target; returns its summary.
fn fuzz(target: &str) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("summary.json");
    let crashes = dir.path().join("crashes");
    let out = Command::new(env!("CARGO_BIN_EXE_rhocap-tools"))
        .args(["fuzz", target, "--iterations"])
        .arg(ITERATIONS.to_string())
        .args(["--seed", &SEED.to_string()])
        .args(["--max-rss-mib", &MAX_RSS_MIB.to_string()])
        .arg("--summary-json")
        .arg(&summary)
        .arg("--crashes")
        .arg(&crashes)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stdout}");
    assert!(
        out.status.success(),
        "rhocap-tools fuzz {target} failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(report["panics"], 0, "{stderr}");
    assert_eq!(report["within_memory_bound"], true);
    let hwm = report["vm_hwm_mib"].as_f64();
    if let Some(hwm) = hwm {
        assert!(hwm <= MAX_RSS_MIB as f64, "VmHWM {hwm} MiB");
    }
    let t = report["targets"][0].clone();
    assert_eq!(t["target"], target);
    assert_eq!(t["inputs"], ITERATIONS);
    assert_eq!(t["panics"], 0);
    t
}

fn counter(t: &Value, name: &str) -> u64 {
    t["counters"][name]
        .as_u64()
        .unwrap_or_else(|| panic!("no counter {name:?} in {t}"))
}

/// At least `share` of the inputs got past the first decoder.
fn accepted_share(t: &Value, share: f64) {
    let accepted = t["accepted"].as_u64().unwrap() as f64;
    assert!(
        accepted >= share * ITERATIONS as f64,
        "only {accepted} of {ITERATIONS} inputs accepted: {t}"
    );
}

#[test]
fn fuzz_smoke_wire() {
    let t = fuzz("wire");
    accepted_share(&t, 0.3);
    assert!(counter(&t, "messages decoded") > ITERATIONS);
    assert!(counter(&t, "messages undecodable") > 1000);
    assert!(counter(&t, "frames damaged") > 1000);
    assert!(counter(&t, "frames ok") > 10_000, "{t}");
    assert!(counter(&t, "frames rejected") > 10_000, "{t}");
}

#[test]
fn fuzz_smoke_recording() {
    let t = fuzz("recording");
    accepted_share(&t, 0.3);
    assert!(counter(&t, "headers refused") > 1000);
    assert!(counter(&t, "messages decoded") > ITERATIONS);
    assert!(counter(&t, "messages undecodable") > 1000);
    assert!(counter(&t, "sources read") > 10_000, "{t}");
    assert!(counter(&t, "sources refused") > 1000, "{t}");
    assert!(counter(&t, "frames ok") > 10_000, "{t}");
    assert!(counter(&t, "frames rejected") > 10_000, "{t}");
}

#[test]
fn fuzz_smoke_capture() {
    let t = fuzz("capture");
    accepted_share(&t, 0.1);
    assert!(counter(&t, "captures refused") > 1000);
    assert!(counter(&t, "frames loaded") > 10_000, "{t}");
    assert!(counter(&t, "frames refused") > 1000, "{t}");
    assert!(counter(&t, "meshes loaded") > 1000, "{t}");
}

#[test]
fn fuzz_smoke_calibration() {
    let t = fuzz("calibration");
    accepted_share(&t, 0.2);
    assert!(counter(&t, "refused") > 1000);
    assert!(counter(&t, "round trips") > ITERATIONS);
    assert!(counter(&t, "reconstructions") > 1000, "{t}");
    assert!(counter(&t, "texels observed") > 0, "{t}");
}

// ---------------------------------------------------------------------------
// Regressions: what the fuzzer found.

/// `fuzz calibration` at 0513b7d, seed 12, iteration 10: a subnormal focal
/// length (fl_x = 1e-320) passed `validate` and the CPU reconstruction
/// panicked (index out of bounds in scene/mesh.rs via recon/cpu/texturing.rs).
/// Such a calibration is now refused; so are zero and negative ones.
#[test]
fn a_subnormal_focal_length_is_refused() {
    use rhocap_shared::camera::{Calibration, CameraModel};
    let found = Calibration {
        model: CameraModel::OpenCvFisheye {
            k1: 0.0603,
            k2: 0.0396,
            k3: -0.0565,
            k4: -0.0852,
        },
        width: 43,
        height: 42,
        fl_x: 1e-320,
        fl_y: 161.035,
        cx: 21.419375,
        cy: 39.585,
    };
    assert!(found.validate().is_err(), "{found:?}");
    for fl in [0.0, -0.0, 1e-320, f64::MIN_POSITIVE, -1.0] {
        let pinhole = Calibration::pinhole(16, 16, fl, 16.0, 8.0, 8.0);
        assert!(pinhole.validate().is_err(), "{pinhole:?}");
        let pinhole = Calibration::pinhole(16, 16, 16.0, fl, 8.0, 8.0);
        assert!(pinhole.validate().is_err(), "{pinhole:?}");
    }
}
