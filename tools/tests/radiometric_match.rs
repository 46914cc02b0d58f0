//! The radiometric match (issue 14) through the command line, in process:
//! a rig whose observation camera reads 1.3× the light camera's radiance
//! (`SynthOptions::observation_gain`) films the ColorChecker;
//! `rhocap calibrate-gain` recovers the gain from it, and `--gain` on
//! another scene filmed by the same rig brings its atlas back within the
//! foundation's threshold. CPU backend, small atlases, few frames.

use rhocap_host::cli::{Cli, run};
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::path::{Path, PathBuf};

const GAIN: f64 = 1.3;

/// The same rig (the observation camera 1.3× the light camera) filming `scene`.
fn film(scene: SceneKind, atlas_size: u32, frames: u32, dir: &Path) -> PathBuf {
    film_mixed(scene, atlas_size, frames, dir, None)
}

/// As [`film`], both cameras seeing colour through `mixing` where given.
fn film_mixed(
    scene: SceneKind,
    atlas_size: u32,
    frames: u32,
    dir: &Path,
    mixing: Option<[[f64; 3]; 3]>,
) -> PathBuf {
    let out = dir.join(format!(
        "{scene:?}{}",
        if mixing.is_some() { "-mixed" } else { "" }
    ));
    let opts = SynthOptions {
        atlas_size,
        frames,
        observation_gain: GAIN,
        camera_colour_matrix: mixing,
        ..SynthOptions::new(scene)
    };
    synthesize(&opts, &out).unwrap();
    out
}

/// `rhocap calibrate-gain CHART --target colorchecker` on the CPU into `gain`.
fn calibrate(chart: &Path, gain: &Path, extra: &[&str]) {
    let mut args = vec![
        "calibrate-gain",
        s(chart),
        "--target",
        "colorchecker",
        "--backend",
        "cpu",
        "--out",
        s(gain),
    ];
    args.extend(extra);
    rhocap(&args).unwrap();
}

/// `rhocap reconstruct CAPTURE` on the CPU into `out`; its report.
fn reconstruct(capture: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "reconstruct",
        s(capture),
        "--out",
        s(out),
        "--backend",
        "cpu",
    ];
    args.extend(extra);
    rhocap(&args).unwrap();
    json(&out.join("report.json"))
}

/// `rhocap ARGS…` as the binary runs it.
fn rhocap(args: &[&str]) -> anyhow::Result<()> {
    use clap::Parser as _;
    run(Cli::try_parse_from(
        std::iter::once("rhocap").chain(args.iter().copied()),
    )?)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The checker filmed by the mismatched rig, and the gain file measured from it.
fn calibrated(dir: &Path) -> (PathBuf, serde_json::Value) {
    let chart = film(SceneKind::Checker, 96, 8, dir);
    let gain = dir.join("gain.json");
    calibrate(&chart, &gain, &[]);
    let file = json(&gain);
    (gain, file)
}

#[test]
fn the_gain_is_recovered_from_the_colour_checker_within_1_percent() {
    let dir = tempfile::tempdir().unwrap();
    let (_, file) = calibrated(dir.path());
    assert_eq!(file["format"], "rhocap-gain/1");
    assert_eq!(file["target"]["kind"], "colorchecker");
    assert!(file["capture"].as_str().unwrap().ends_with("Checker"));
    for c in 0..3 {
        let g = file["gain"][c].as_f64().unwrap();
        let used = file["patches_used"][c].as_u64().unwrap();
        let spread = file["spread"][c].as_f64().unwrap();
        eprintln!("channel {c}: gain {g:.4} ± {spread:.4}, {used} patches");
        assert!((g / GAIN - 1.0).abs() < 0.01, "channel {c}: gain {g}");
        // The white patch (0.9 × 1.3 is clamped) and the black one are left out.
        assert!((15..24).contains(&used), "channel {c}: {used} patches");
    }
    let patches = file["patches"].as_array().unwrap();
    assert_eq!(patches.len(), 24);
    let white = patches
        .iter()
        .find(|p| p["name"] == "19 white 9.5 (.05 D)")
        .unwrap();
    assert!(
        white["left_out"][0]
            .as_str()
            .unwrap()
            .contains("near the clamp"),
        "{white}"
    );
}

/// The chart filmed through a rig arrives as a recording, which has no
/// capture.json: its mesh and the synthesizer's patches.json give the same
/// gain as the capture folder (the recording's frames are the wire's half
/// floats: within 0.1 %).
#[test]
fn a_recording_of_the_chart_with_its_patch_layout_gives_the_folder_s_gain() {
    let dir = tempfile::tempdir().unwrap();
    let (_, folder) = calibrated(dir.path());
    let chart = dir.path().join("Checker");
    let rec = dir.path().join("chart.rhorec");
    rhocap(&["record", s(&chart), "--out", s(&rec)]).unwrap();
    let gain = dir.path().join("from-recording.json");
    let mesh = chart.join("mesh.obj");
    let layout = chart.join("patches.json");
    calibrate(
        &rec,
        &gain,
        &["--mesh", s(&mesh), "--patch-layout", s(&layout)],
    );
    let file = json(&gain);
    assert_eq!(file["capture"].as_str().unwrap(), s(&rec));
    for c in 0..3 {
        let (a, b) = (
            file["gain"][c].as_f64().unwrap(),
            folder["gain"][c].as_f64().unwrap(),
        );
        eprintln!("channel {c}: gain {a:.5} from the recording, {b:.5} from the folder");
        assert!((a / b - 1.0).abs() < 1e-3, "channel {c}: {a} against {b}");
        assert_eq!(file["patches_used"][c], folder["patches_used"][c]);
    }

    // What a recording needs, and a layout that cannot be used, named.
    let err = |extra: &[&str]| {
        let mut args = vec![
            "calibrate-gain",
            s(&rec),
            "--target",
            "colorchecker",
            "--backend",
            "cpu",
            "--out",
            "never.json",
        ];
        args.extend(extra);
        format!("{:#}", rhocap(&args).unwrap_err())
    };
    let e = err(&["--patch-layout", s(&layout)]);
    assert!(e.contains(s(&rec)) && e.contains("--mesh"), "{e}");
    let e = err(&["--mesh", s(&mesh)]);
    assert!(
        e.contains(&format!("{}: no patches", s(&rec))) && e.contains("--patch-layout"),
        "{e}"
    );
    let check_layout = |text: &str, says: &[&str]| {
        let bad = dir.path().join("bad-patches.json");
        std::fs::write(&bad, text).unwrap();
        let e = err(&["--mesh", s(&mesh), "--patch-layout", s(&bad)]);
        assert!(
            e.contains(s(&bad)) && says.iter().all(|w| e.contains(w)),
            "{text}: {e}"
        );
    };
    check_layout(
        r#"{"format": "rhocap-patches/1", "patches": [{"name": "01 dark skin", "uv_rect": [0.5, 0, 0.2, 1]}]}"#,
        &["patches[0].uv_rect", "u0 < u1"],
    );
    check_layout(
        r#"{"format": "rhocap-patches/1", "patches": [
            {"name": "a", "uv_rect": [0, 0, 0.1, 0.1]}, {"name": "a", "uv_rect": [0.2, 0, 0.3, 0.1]}]}"#,
        &["patches[1].name", "patches[0]"],
    );
    check_layout(
        r#"{"format": "rhocap-patches/9", "patches": []}"#,
        &["format", "rhocap-patches/1"],
    );
    check_layout(r#"{"patches": "#, &["not a rhocap-patches/1 patch layout"]);
}

#[test]
fn a_grey_card_gives_the_gain_from_one_patch() {
    let dir = tempfile::tempdir().unwrap();
    let chart = film(SceneKind::Checker, 64, 4, dir.path());
    // Neutral 5's green, taken as a grey card's reflectance.
    let rho = rhocap_host::eval::radiometry::chart_reflectance("neutral 5 (.70 D)").unwrap()[1];
    let gain = dir.path().join("grey.json");
    rhocap(&[
        "calibrate-gain",
        s(&chart),
        "--target",
        &format!("grey:{rho}"),
        "--patches",
        "neutral 5 (.70 D)",
        "--backend",
        "cpu",
        "--out",
        s(&gain),
    ])
    .unwrap();
    let file = json(&gain);
    assert_eq!(file["patches"].as_array().unwrap().len(), 1);
    let g = file["gain"][1].as_f64().unwrap();
    eprintln!("grey card (ρ {rho}): green gain {g:.4}");
    assert!((g / GAIN - 1.0).abs() < 0.01, "green gain {g}");
}

#[test]
fn with_the_gain_applied_another_scene_meets_the_foundation_threshold() {
    let dir = tempfile::tempdir().unwrap();
    let (gain, _) = calibrated(dir.path());
    // Another scene under another light (the sphere at dawn), same rig.
    let sphere = film(SceneKind::Convex, 64, 8, dir.path());
    let relative = reconstruct(&sphere, &dir.path().join("relative"), &[]);
    let absolute = reconstruct(&sphere, &dir.path().join("absolute"), &["--gain", s(&gain)]);
    let mae = |r: &serde_json::Value| r["error"]["mae"].as_f64().unwrap();
    eprintln!(
        "sphere MAE without the gain {:.4}, with it {:.4}",
        mae(&relative),
        mae(&absolute)
    );
    // end_to_end.rs holds the sphere to 0.01.
    assert!(
        mae(&relative) > 0.05,
        "MAE without the gain {}",
        mae(&relative)
    );
    assert!(
        mae(&absolute) <= 0.01,
        "MAE with the gain {}",
        mae(&absolute)
    );
    assert_eq!(relative["radiometry"]["rho"], "relative");
    assert!(
        relative["warnings"].to_string().contains("ρ is relative"),
        "{}",
        relative["warnings"]
    );
    assert_eq!(absolute["radiometry"]["rho"], "absolute");
    assert_eq!(absolute["radiometry"]["gain_file"], s(&gain));
    assert!(!absolute["warnings"].to_string().contains("ρ is relative"));
}

/// Both cameras of one model: each sees this mixing of linear sRGB (rows
/// sum to 1, so grey stays grey), beside the 1.3× gain.
const MIXING: [[f64; 3]; 3] = [[0.80, 0.15, 0.05], [0.10, 0.80, 0.10], [0.05, 0.15, 0.80]];

#[test]
fn a_colour_matrix_shared_by_both_cameras_undoes_their_mixing() {
    let dir = tempfile::tempdir().unwrap();
    let chart = film_mixed(SceneKind::Checker, 96, 8, dir.path(), Some(MIXING));
    let (gain_alone, with_matrix) = (dir.path().join("gain.json"), dir.path().join("matrix.json"));
    calibrate(&chart, &gain_alone, &[]);
    calibrate(&chart, &with_matrix, &["--colour-matrix"]);
    let file = json(&with_matrix);
    assert_eq!(file["format"], "rhocap-gain/2");
    let m = glam::DMat3::from_cols_array_2d(&MIXING).transpose();
    let c: Vec<f64> = file["colour_matrix"]["camera_to_srgb"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    let c = glam::DMat3::from_cols_slice(&c).transpose();
    // C · M is the identity to within what the reconstruction's error leaves.
    let off = (c * m - glam::DMat3::IDENTITY)
        .to_cols_array()
        .iter()
        .fold(0f64, |a, v| a.max(v.abs()));
    let g: Vec<f64> = (0..3).map(|i| file["gain"][i].as_f64().unwrap()).collect();
    eprintln!(
        "C·M − I at most {off:.4}; gain {g:?}; chart RMS {:.4} → {:.4}",
        file["colour_matrix"]["rms_before"], file["colour_matrix"]["rms_after"]
    );
    assert!(off < 0.01, "C·M − I at most {off}");
    assert!(g.iter().all(|g| (g / GAIN - 1.0).abs() < 0.02), "{g:?}");
    // Another scene under another light (the sphere at dawn), same rig.
    let sphere = film_mixed(SceneKind::Convex, 64, 8, dir.path(), Some(MIXING));
    let alone = reconstruct(
        &sphere,
        &dir.path().join("gain-alone"),
        &["--gain", s(&gain_alone)],
    );
    let matched = reconstruct(
        &sphere,
        &dir.path().join("with-matrix"),
        &["--gain", s(&with_matrix)],
    );
    let mae = |r: &serde_json::Value| r["error"]["mae"].as_f64().unwrap();
    eprintln!(
        "sphere MAE with the gain alone {:.4}, with the colour matrix {:.4}",
        mae(&alone),
        mae(&matched)
    );
    assert!(
        mae(&alone) > 0.02,
        "MAE with the gain alone {}",
        mae(&alone)
    );
    // end_to_end.rs holds the sphere to 0.01.
    assert!(
        mae(&matched) <= 0.01,
        "MAE with the matrix {}",
        mae(&matched)
    );
    assert_eq!(
        matched["radiometry"]["camera_to_srgb"],
        file["colour_matrix"]["camera_to_srgb"]
    );
    // A grey card cannot give colours.
    let e = format!(
        "{:#}",
        rhocap(&[
            "calibrate-gain",
            s(&chart),
            "--target",
            "grey:0.2",
            "--colour-matrix",
            "--backend",
            "cpu",
            "--out",
            s(&dir.path().join("never.json")),
        ])
        .unwrap_err()
    );
    assert!(e.contains("needs the ColorChecker"), "{e}");
}

#[test]
fn errors_name_the_capture_the_target_or_the_gain_file() {
    let dir = tempfile::tempdir().unwrap();
    let sphere = dir.path().join("sphere");
    let opts = SynthOptions {
        atlas_size: 16,
        frames: 1,
        ..SynthOptions::new(SceneKind::Convex)
    };
    synthesize(&opts, &sphere).unwrap();
    let err = |args: &[&str]| format!("{:#}", rhocap(args).unwrap_err());
    let calibrate = |target: &str| {
        err(&[
            "calibrate-gain",
            s(&sphere),
            "--target",
            target,
            "--backend",
            "cpu",
            "--out",
            s(&dir.path().join("never.json")),
        ])
    };
    // A capture that lists no patches.
    let e = calibrate("colorchecker");
    assert!(
        e.contains(&format!("{}: no patches", s(&sphere)))
            && e.contains("rhocap_synth.patches")
            && e.contains("--patch-layout"),
        "{e}"
    );
    // A grey card's reflectance outside (0, 1].
    for bad in ["grey:1.5", "grey:0", "grey:x"] {
        let e = calibrate(bad);
        assert!(e.contains(bad) && e.contains("(0, 1]"), "{bad}: {e}");
    }
    assert!(!dir.path().join("never.json").exists());
    // Gain files that cannot be used: missing, not JSON of the format, a
    // gain that is not positive.
    let reconstruct = |gain: &Path| {
        err(&[
            "reconstruct",
            s(&sphere),
            "--out",
            s(&dir.path().join("out")),
            "--backend",
            "cpu",
            "--gain",
            s(gain),
        ])
    };
    let missing = dir.path().join("missing.json");
    let e = reconstruct(&missing);
    assert!(e.contains(s(&missing)) && e.contains("cannot read"), "{e}");
    let no_gain = dir.path().join("no-gain.json");
    std::fs::write(&no_gain, r#"{"format": "rhocap-gain/1", "capture": "c"}"#).unwrap();
    let e = reconstruct(&no_gain);
    assert!(e.contains(s(&no_gain)) && e.contains("`target`"), "{e}");
    let negative = dir.path().join("negative.json");
    std::fs::write(
        &negative,
        r#"{"format": "rhocap-gain/1", "capture": "c", "target": {"kind": "colorchecker"},
            "method": "m", "gain": [1.0, -2.0, 1.0], "spread": [0, 0, 0],
            "patches_used": [3, 3, 3], "patches": []}"#,
    )
    .unwrap();
    let e = reconstruct(&negative);
    assert!(
        e.contains(s(&negative)) && e.contains("gain[1] = -2"),
        "{e}"
    );
    // The synthesizer refuses a gain that is no gain.
    let e = synthesize(
        &SynthOptions {
            observation_gain: 0.0,
            ..opts
        },
        &dir.path().join("zero"),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("--observation-gain"), "{e}");
}
