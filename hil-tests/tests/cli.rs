//! The real `rhocap`, `rhocap-tools` and `rhocap-agent` binaries, wired
//! together through files and pipes as a user would run them.

use rhocap_hil_tests::{args, binary, run};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

fn synth(scene: &str, out: &Path, atlas: u32, frames: u32) {
    let (atlas, frames) = (atlas.to_string(), frames.to_string());
    run(
        "rhocap-tools",
        args![
            "synth",
            "--scene",
            scene,
            "--out",
            out,
            "--atlas-size",
            atlas,
            "--frames",
            frames
        ],
        true,
    );
}

fn report(out: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(out.join("report.json")).expect("report.json written");
    serde_json::from_str(&text).expect("report.json is JSON")
}

#[test]
fn synth_reconstruct_eval() {
    let dir = tempfile::tempdir().unwrap();
    let (cap, out) = (dir.path().join("cap"), dir.path().join("out"));
    synth("checker", &cap, 64, 6);
    let o = run(
        "rhocap",
        args!["reconstruct", cap, "--out", out, "--backend", "cpu"],
        true,
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("6 frames read, 0 rejected"), "{stdout}");
    for f in [
        "albedo.exr",
        "uncertainty.exr",
        "confidence.exr",
        "report.json",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let r = report(&out);
    assert_eq!(r["frames_read"], 6);
    assert_eq!(r["settings"]["lights"], 64);
    assert_eq!(
        r["settings"]["atlas_size"], 64,
        "the truth's size is the default"
    );
    assert!(r["error"]["mae"].as_f64().unwrap() < 0.05, "{}", r["error"]);
    assert!(r["total_millis"]["reconstruct"].as_f64().unwrap() > 0.0);
    // Plain progress lines when stderr is not a terminal.
    assert!(String::from_utf8_lossy(&o.stderr).contains("frame 6/6"));

    // The uncertainty's calibration against the truth, in the report.
    let c = &r["uncertainty_calibration"];
    assert_eq!(
        c["samples"].as_u64().unwrap(),
        3 * r["estimated_texels"].as_u64().unwrap(),
        "{c}"
    );
    let shares =
        ["within_1_sigma", "within_2_sigma", "within_3_sigma"].map(|k| c[k].as_f64().unwrap());
    assert!(
        shares[0] <= shares[1] && shares[1] <= shares[2] && shares[2] <= 1.0,
        "{c}"
    );
    assert!(!c["bins"].as_array().unwrap().is_empty(), "{c}");

    let e = run("rhocap", args!["eval", out, cap], true);
    let table = String::from_utf8_lossy(&e.stdout);
    assert!(
        table.contains("MAE") && table.contains("19 white") && table.contains("24 black"),
        "{table}"
    );
    // The same calibration from the files, and its reliability diagram.
    assert!(
        table.contains(&format!("2σ {:.1}%", shares[1] * 100.0)),
        "{table}"
    );
    let png = std::fs::read(out.join("reliability.png")).expect("reliability.png written");
    assert_eq!(&png[1..4], b"PNG");

    // A reader that closed its end before anything was written
    // (`rhocap eval … | head -0`): a quiet, successful end, no panic.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let closed = Command::new(binary("rhocap"))
        .args([
            std::ffi::OsStr::new("eval"),
            out.as_os_str(),
            cap.as_os_str(),
        ])
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&closed.stderr);
    assert!(closed.status.success(), "{:?}: {stderr}", closed.status);
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn ctrl_c_stops_and_writes_what_it_has() {
    let dir = tempfile::tempdir().unwrap();
    let (cap, out) = (dir.path().join("cap"), dir.path().join("out"));
    synth("convex", &cap, 64, 80);
    let mut child = Command::new(binary("rhocap"))
        .args([
            std::ffi::OsStr::new("reconstruct"),
            cap.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let mut lines = stderr.lines();
    // Interrupt as soon as the first frame is through.
    for line in lines.by_ref() {
        if line.unwrap().starts_with("frame 1/80") {
            break;
        }
    }
    let killed = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    let status = child.wait().unwrap();
    assert!(status.success(), "exit {status:?}; stderr: {rest:?}");
    let r = report(&out);
    assert_eq!(r["interrupted"], true);
    let read = r["frames_read"].as_u64().unwrap();
    assert!((1..80).contains(&read), "{read} frames read");
    assert!(out.join("albedo.exr").exists());
    assert!(
        r["estimated_texels"].as_u64().unwrap() > 0,
        "what was fused is kept"
    );
}

#[test]
fn bad_frames_are_reported_and_skipped() {
    use rhocap_host::image::RgbImage;
    let dir = tempfile::tempdir().unwrap();
    let (cap, out) = (dir.path().join("cap"), dir.path().join("out"));
    synth("checker", &cap, 64, 6);
    // Frame 1: a truncated EXR. Frame 2: a NaN pixel. Frame 3: missing.
    let obs = |i: usize| cap.join(format!("obs/{i:04}.exr"));
    let bytes = std::fs::read(obs(1)).unwrap();
    std::fs::write(obs(1), &bytes[..bytes.len() / 3]).unwrap();
    let mut img = RgbImage::read_exr(&obs(2)).unwrap();
    img.pixels[7][1] = f32::NAN;
    img.write_exr(&obs(2)).unwrap();
    std::fs::remove_file(obs(3)).unwrap();
    let o = run("rhocap", args!["reconstruct", cap, "--out", out], true);
    assert!(String::from_utf8_lossy(&o.stdout).contains("3 frames read, 3 rejected"));
    let r = report(&out);
    let rejected = r["frames_rejected"].as_array().unwrap();
    assert_eq!(rejected.len(), 3);
    for (entry, (frame, file)) in
        rejected
            .iter()
            .zip([(1, "0001.exr"), (2, "0002.exr"), (3, "0003.exr")])
    {
        assert_eq!(entry["frame"], frame);
        let reason = entry["reason"].as_str().unwrap();
        assert!(reason.contains(file), "{reason}");
    }
    assert!(
        rejected[1]["reason"].as_str().unwrap().contains("NaN"),
        "{}",
        rejected[1]
    );
    assert!(
        r["estimated_texels"].as_u64().unwrap() > 0,
        "the good frames still count"
    );
}

#[test]
fn a_mesh_without_uvs_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let (cap, out) = (dir.path().join("cap"), dir.path().join("out"));
    synth("checker", &cap, 32, 2);
    std::fs::write(
        cap.join("mesh.obj"),
        "v 0 0 0\nv 1 0 0\nv 1 0 -1\nf 1 2 3\n",
    )
    .unwrap();
    let o = run("rhocap", args!["reconstruct", cap, "--out", out], false);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("mesh.obj:4") && err.contains("texture coordinates"),
        "{err}"
    );
}

#[test]
fn synth_refuses_a_rate_or_a_colour_matrix_that_is_none_and_says_which() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cap");
    for (flag, value, says) in [
        ("--fps", "0", "--fps must be a positive number"),
        ("--fps", "nan", "--fps must be a positive number"),
        (
            "--camera-colour-matrix",
            "1,0,0,0,1",
            "nine numbers, row by row (got 5)",
        ),
    ] {
        let o = run(
            "rhocap-tools",
            args![
                "synth", "--scene", "convex", "--out", out, "--frames", "1", flag, value
            ],
            false,
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{flag} {value}: {err}");
        assert!(!out.join("capture.json").exists());
    }
}

#[test]
fn the_agent_refuses_a_rate_that_is_none_and_a_simulated_sensor_on_a_camera() {
    for (extra, says) in [
        (
            &["--source", "replay:never.rhorec", "--max-mbit", "0"][..],
            "--max-mbit must be a positive number",
        ),
        (
            &["--source", "replay:never.rhorec", "--max-mbit", "nan"][..],
            "--max-mbit must be a positive number",
        ),
        (
            &[
                "--source",
                "v4l2:/dev/video63",
                "--simulate-sensor",
                "rgb12",
            ][..],
            "--simulate-sensor films a recording (replay:FILE); v4l2:/dev/video63 is a camera",
        ),
    ] {
        let mut a: Vec<&str> = vec!["stream", "--tcp", "127.0.0.1:9"];
        a.extend(extra);
        let a: Vec<&std::ffi::OsStr> = a.iter().map(std::ffi::OsStr::new).collect();
        let o = run("rhocap-agent", &a, false);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{extra:?}: {err}");
    }
}

#[test]
fn a_missing_capture_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let o = run(
        "rhocap",
        args![
            "reconstruct",
            dir.path().join("nope"),
            "--out",
            dir.path().join("o")
        ],
        false,
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("capture.json"));
}

#[test]
fn the_agent_handshake_decodes_on_the_host_side() {
    use rhocap_shared::framing::{FrameDecoder, decode_envelope};
    use rhocap_shared::wire::{Message, PROTOCOL_VERSION};
    let o = run("rhocap-agent", args!["hello", "--name", "board-7"], true);
    let mut decoder = FrameDecoder::new(1 << 20);
    let mut got = Vec::new();
    decoder.push(&o.stdout, |frame| {
        got.push(decode_envelope(frame.unwrap()).unwrap())
    });
    assert_eq!(got.len(), 1);
    match &got[0].message {
        Message::HelloV2(h) => {
            assert_eq!(h.protocol_version, PROTOCOL_VERSION);
            assert_eq!(h.agent_name, "board-7");
        }
        m => panic!("expected a hello, got {m:?}"),
    }
}

#[test]
fn no_gpu_adapter_means_a_clear_message_and_the_cpu() {
    let dir = tempfile::tempdir().unwrap();
    let (cap, out) = (dir.path().join("cap"), dir.path().join("out"));
    synth("checker", &cap, 32, 2);
    // This build has no GL backend: asking for GL leaves no adapter at all.
    let reconstruct = |extra: &[&str]| {
        Command::new(binary("rhocap"))
            .args([
                std::ffi::OsStr::new("reconstruct"),
                cap.as_os_str(),
                "--out".as_ref(),
                out.as_os_str(),
            ])
            .args(extra)
            .env("WGPU_BACKEND", "gl")
            .output()
            .unwrap()
    };
    let auto = reconstruct(&[]);
    assert!(
        auto.status.success(),
        "{}",
        String::from_utf8_lossy(&auto.stderr)
    );
    assert!(
        String::from_utf8_lossy(&auto.stderr).contains("no GPU adapter"),
        "{}",
        String::from_utf8_lossy(&auto.stderr)
    );
    assert_eq!(report(&out)["backend"], "cpu");
    let forced = reconstruct(&["--backend", "gpu"]);
    assert!(!forced.status.success());
    let err = String::from_utf8_lossy(&forced.stderr);
    assert!(
        err.contains("no GPU adapter") && err.contains("--backend cpu"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn gpu_backend_writes_a_replica() {
    let dir = tempfile::tempdir().unwrap();
    let (cap, out) = (dir.path().join("cap"), dir.path().join("out"));
    synth("convex", &cap, 64, 4);
    // As a user runs it: no XDG_RUNTIME_DIR, and no noise about it.
    let o = std::process::Command::new(rhocap_hil_tests::binary("rhocap"))
        .args(args!["reconstruct", cap, "--out", out, "--backend", "gpu"])
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(!stderr.contains("XDG_RUNTIME_DIR"), "{stderr}");
    assert!(String::from_utf8_lossy(&o.stdout).contains("gpu backend on"));
    assert!(out.join("replica.png").exists() && out.join("replica.exr").exists());
    let r = report(&out);
    assert_eq!(r["backend"], "gpu");
    assert!(r["adapter"].as_str().is_some());
    assert!(r["texel_totals"]["fused"].as_u64().unwrap() > 0);
}

#[test]
fn a_recorded_stream_replays_through_rhocap_reconstruct() {
    let dir = tempfile::tempdir().unwrap();
    let (cap, out, rec) = (
        dir.path().join("cap"),
        dir.path().join("out"),
        dir.path().join("s.rhorec"),
    );
    synth("checker", &cap, 64, 4);
    let o = run("rhocap", args!["record", cap, "--out", rec], true);
    assert!(String::from_utf8_lossy(&o.stdout).contains("4 frames"));
    let e = run("rhocap", args!["reconstruct", rec, "--out", out], false);
    assert!(String::from_utf8_lossy(&e.stderr).contains("needs --mesh"));
    run(
        "rhocap",
        args![
            "reconstruct",
            rec,
            "--out",
            out,
            "--mesh",
            cap.join("mesh.obj"),
            "--backend",
            "cpu",
            "--atlas-size",
            "64"
        ],
        true,
    );
    let r = report(&out);
    assert_eq!(r["frames_read"], 4);
    assert!(r["estimated_texels"].as_u64().unwrap() > 0);
}
