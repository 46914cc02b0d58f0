//! Marker tracking, hardware in the loop: a synthetic colour chart with
//! AprilTags printed around it (`rhocap-tools synth --markers`), recorded,
//! played by the real agent, which finds the tags in every observation
//! frame and sends its own poses (the recording's true poses are left
//! out), into the real `rhocap live`. The poses are held against the
//! truth and the atlas against the capture's ground truth.

mod common;

use common::{Scene, WAIT, accuracy, finish_ok, poses_in};
use rhocap_hil_tests::{Running, args, run, start_live_tcp};
use std::ffi::OsStr;
use std::path::Path;

const FRAMES: u32 = 24;

/// The chart at 64², filmed at 640×480 (tags of 0.1 m need the pixels).
fn chart_with_markers() -> Scene {
    Scene::checker(
        FRAMES,
        &[
            "--image-width",
            "640",
            "--image-height",
            "480",
            "--focal-px",
            "600",
            "--markers",
        ],
    )
}

/// The capture's true camera poses, by capture time (µs).
fn true_poses(cap: &Path) -> Vec<(u64, [[f64; 4]; 4])> {
    let text = std::fs::read_to_string(cap.join("capture.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let t = (f["time_secs"].as_f64().unwrap() * 1e6).round() as u64;
            let rows: [[f64; 4]; 4] =
                serde_json::from_value(f["transform_matrix"].clone()).unwrap();
            (t, rows)
        })
        .collect()
}

fn live(s: &Scene, out: &Path, got: &Path) -> (Running, u16) {
    start_live_tcp(&[
        OsStr::new("--mesh"),
        s.mesh.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
        OsStr::new("--backend"),
        OsStr::new("cpu"),
        OsStr::new("--atlas-size"),
        OsStr::new("64"),
        OsStr::new("--record"),
        got.as_os_str(),
        OsStr::new("--idle-timeout-secs"),
        OsStr::new("60"),
    ])
}

fn agent(s: &Scene, port: u16, layout: &Path, extra: &[&str]) -> Running {
    let (source, tcp) = (
        format!("replay:{}", s.rec.display()),
        format!("127.0.0.1:{port}"),
    );
    let mut a: Vec<&OsStr> = args![
        "stream",
        "--source",
        source,
        "--tcp",
        tcp,
        "--pace",
        "max",
        "--queue-frames",
        "32",
        "--queue-light-frames",
        "32",
        "--markers",
        layout,
        // Full-resolution quads: the chart's far tags are small and
        // foreshortened (decimation 2 loses them and the pose with them).
        "--marker-decimate",
        "1"
    ]
    .to_vec();
    a.extend(extra.iter().map(OsStr::new));
    Running::start("rhocap-agent", &a)
}

#[test]
fn marker_poses_match_the_truth_and_the_atlas_meets_the_threshold() {
    let s = chart_with_markers();
    let (out, got) = (s.dir.join("live"), s.dir.join("got.rhorec"));
    let (host, port) = live(&s, &out, &got);
    let (_, agent_err) = finish_ok(agent(&s, port, &s.cap.join("markers.json"), &[]), "agent");
    assert!(
        agent_err.contains(&format!("marker poses: {FRAMES} of {FRAMES} frames")),
        "{agent_err}"
    );
    let (stdout, _) = finish_ok(host, "rhocap live");
    assert!(
        stdout.contains(&format!("{FRAMES} frames read, 0 rejected")),
        "{stdout}"
    );

    // The host received the agent's poses, one per frame at its capture time.
    let poses = poses_in(&got);
    let truth = true_poses(&s.cap);
    assert_eq!(poses.len(), truth.len());
    let (mut worst_deg, mut worst_m, mut worst_px) = (0f64, 0f64, 0f32);
    let mut markers_used = Vec::new();
    for (p, (t, rows)) in poses.iter().zip(&truth) {
        assert_eq!(p.capture_time_micros, *t);
        assert!(p.markers_used >= 3, "{p:?}");
        markers_used.push(p.markers_used);
        let (got, want) = (
            p.world_from_camera(),
            rhocap_shared::pose::mat4_from_rows(*rows),
        );
        let deg = glam::DQuat::from_mat4(&got)
            .angle_between(glam::DQuat::from_mat4(&want))
            .to_degrees();
        worst_deg = worst_deg.max(deg);
        worst_m = worst_m.max((got.w_axis - want.w_axis).truncate().length());
        worst_px = worst_px.max(p.reprojection_error_px);
    }
    eprintln!(
        "marker poses: worst {worst_deg:.3}°, {:.1} mm, {worst_px:.2} px RMS",
        worst_m * 1e3
    );
    assert!(
        worst_deg < 0.2 && worst_m < 0.005 && worst_px < 0.6,
        "worst {worst_deg:.3}°, {:.1} mm, {worst_px:.2} px",
        worst_m * 1e3
    );

    // Measured: worst 0.084°, 2.0 mm, 0.39 px; at least 3 markers a frame.
    // The true poses give MAE 0.0030 on these frames; the tracked ones
    // 0.0043 (at decimation 2: 0.0095, with 1-marker frames 1.4° off).
    let (mae, coverage) = accuracy(&out, &s.cap);
    assert!(
        mae < 0.008 && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
}

#[test]
fn frames_without_a_trusted_pose_are_rejected_by_name() {
    let s = chart_with_markers();
    // A layout of ids that are not printed: nothing to track.
    let text = std::fs::read_to_string(s.cap.join("markers.json")).unwrap();
    let mut layout: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (i, m) in layout["markers"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .enumerate()
    {
        m["id"] = (100 + i).into();
    }
    let other = s.dir.join("other.json");
    std::fs::write(&other, layout.to_string()).unwrap();
    let (out, got) = (s.dir.join("live"), s.dir.join("got.rhorec"));
    let (host, port) = live(&s, &out, &got);
    let (_, agent_err) = finish_ok(agent(&s, port, &other, &[]), "agent");
    assert!(
        agent_err.contains(&format!("marker poses: 0 of {FRAMES} frames"))
            && agent_err.contains(&format!("{FRAMES} without markers")),
        "{agent_err}"
    );
    let (status, stdout, stderr) = host.finish(WAIT);
    assert!(poses_in(&got).is_empty());
    assert!(
        stdout.contains(&format!("0 frames read, {FRAMES} rejected"))
            && stderr.contains("frame 0: no pose around t = 0 µs"),
        "{status:?}\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );

    // The printed tags, but a reprojection limit no fit meets (measured
    // 0.33–0.39 px): every pose is refused, the first few with the reason.
    let (out, got) = (s.dir.join("strict"), s.dir.join("strict.rhorec"));
    let (host, port) = live(&s, &out, &got);
    let (_, agent_err) = finish_ok(
        agent(
            &s,
            port,
            &s.cap.join("markers.json"),
            &["--max-reprojection-px", "0.05"],
        ),
        "agent",
    );
    assert!(
        agent_err.contains(&format!("0 without markers, {FRAMES} rejected")),
        "{agent_err}"
    );
    let warned = agent_err.matches("no pose: reprojection error").count();
    assert!((1..=6).contains(&warned), "{warned} warnings:\n{agent_err}");
    let (stdout, _) = host.finish_ok(WAIT, "rhocap live");
    assert!(poses_in(&got).is_empty());
    assert!(
        stdout.contains(&format!("0 frames read, {FRAMES} rejected")),
        "{stdout}"
    );
}

#[test]
fn a_bad_layout_is_refused_before_the_link_opens() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("markers.json");
    std::fs::write(
        &bad,
        r#"{"family":"tag36h11","markers":[{"id":1,"size_m":0}]}"#,
    )
    .unwrap();
    let rec = dir.path().join("none.rhorec");
    let o = run(
        "rhocap-agent",
        args![
            "stream",
            "--source",
            format!("replay:{}", rec.display()),
            "--tcp",
            "127.0.0.1:9",
            "--markers",
            bad
        ],
        false,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&bad.display().to_string()) && err.contains("world_from_marker_rows"),
        "{err}"
    );
}

#[test]
fn the_agent_benchmark_prints_its_table_with_marker_tracking() {
    // A smoke run: the figures are for people; that the rendered tags are
    // found and the pose fits is not a matter of timing.
    let o = run(
        "rhocap-agent",
        args![
            "bench",
            "--width",
            "640",
            "--height",
            "480",
            "--frames",
            "1",
            "--link-secs",
            "0.1"
        ],
        true,
    );
    let table = String::from_utf8_lossy(&o.stdout);
    for row in [
        "max code → exposure scale",
        "codes → RGB half floats",
        "FrameProcessor::process, observation (end to end)",
        "agent ms per megapixel (unpack + linearise + output):",
        "lat-long",
        "tcp loopback",
        "pty serial line",
        "MB/s",
        "markers: codes → 8-bit log map",
        "markers: AprilTag detection, decimation 2",
        "markers: AprilTag detection, decimation 1",
        "markers: SQPnP + reprojection refinement",
        // At 640×480 decimation 2 loses the far tags (6 of 8 measured).
        "8 at 1, of 8; pose",
    ] {
        assert!(table.contains(row), "{row} missing:\n{table}");
    }
}
