//! Live streaming, hardware in the loop: a synthetic capture recorded as the
//! agent's stream, played by the real `rhocap-agent` (replay source) over
//! loopback TCP or a PTY pair into the real `rhocap live`, with faults on
//! the way. The atlases are held to the thresholds of the `rhocap eval`
//! test in cli.rs (checker scene, 64² atlas: MAE below 0.05) and, where
//! nothing was lost, to the offline reconstruction of the same recording.

mod common;

use common::*;
use rhocap_hil_tests::{
    ProxyFaults, PtyFaults, PtyLine, Running, TcpProxy, args, run, start_live_tcp,
};
use std::ffi::OsString;
use std::time::Duration;

#[test]
fn live_over_loopback_tcp_matches_the_offline_reconstruction() {
    let s = scene(6);
    let out = s.dir.join("live");
    let (got, agent_rec) = (s.dir.join("got.rhorec"), s.dir.join("agent.rhorec"));
    let mut extra = live_args(&s, &out);
    let glb = out.join("model.glb");
    extra.extend([
        "--record".into(),
        got.clone().into(),
        "--write-every".into(),
        "2".into(),
        "--export".into(),
        glb.clone().into(),
    ]);
    let (live, port) = start_live_tcp(&refs(&extra));
    let a = agent(
        &s,
        &["--tcp", &format!("127.0.0.1:{port}")],
        &[&LOSSLESS[..], &["--record", agent_rec.to_str().unwrap()]].concat(),
    );
    let (_, agent_err) = finish_ok(a, "agent");
    assert!(
        agent_err.contains("0 dropped") && agent_err.contains("0 superseded"),
        "{agent_err}"
    );
    let (stdout, stderr) = finish_ok(live, "rhocap live");
    assert!(stdout.contains("6 frames read, 0 rejected"), "{stdout}");
    assert!(stdout.contains("ended: the agent said goodbye"), "{stdout}");
    // Written at the interval (frames 2, 4, 6) and at the end.
    assert_eq!(stderr.matches("wrote the atlases").count(), 3, "{stderr}");
    let (mae, coverage) = accuracy(&out, &s.cap);
    assert!(
        mae < MAX_MAE && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
    // The stream carried everything: the same atlas as offline.
    let offline = offline_mae(&s);
    assert!(
        (mae - offline).abs() < 1e-6,
        "live {mae} vs offline {offline}"
    );
    let l = json(&out.join("live.json"));
    assert_eq!(l["frames_corrupt"], 0);
    assert_eq!(l["messages_missing"], 0);
    assert_eq!(l["agent"]["observation_frames_dropped"], 0);
    assert_eq!(l["agent_name"], "rhocap-agent");
    // --export at the end: the glb's texture is the live atlas (albedo.png
    // beside it byte for byte; export.rs validates such files).
    let glb_bytes = std::fs::read(&glb).expect("--export wrote the glb");
    assert!(stdout.contains("exported"), "{stdout}");
    let (doc, bin) = rhocap_host::output::gltf::read_glb(&glb_bytes).unwrap();
    let view = doc["images"][0]["bufferView"].as_u64().unwrap() as usize;
    assert_eq!(
        rhocap_host::output::gltf::view_bytes(&doc, &bin, view).unwrap(),
        &std::fs::read(out.join("albedo.png")).unwrap()[..]
    );
    // Both recordings replay offline to the same result.
    for rec in [&got, &agent_rec] {
        let o = s.dir.join(format!(
            "replayed-{}",
            rec.file_name().unwrap().to_string_lossy()
        ));
        run(
            "rhocap",
            args![
                "reconstruct",
                rec,
                "--mesh",
                s.cap.join("mesh.obj"),
                "--out",
                o,
                "--backend",
                "cpu",
                "--atlas-size",
                "64"
            ],
            true,
        );
        assert_eq!(
            json(&o.join("report.json"))["frames_read"],
            6,
            "{}",
            rec.display()
        );
        assert!((accuracy(&o, &s.cap).0 - mae).abs() < 1e-6);
    }
}

#[test]
fn live_over_a_pty_pair_matches_the_offline_reconstruction() {
    let s = scene(6);
    let out = s.dir.join("live");
    let line = PtyLine::start(&[]);
    let mut a: Vec<OsString> = ["live", "--serial", &line.host_path, "--baud", "921600"]
        .map(OsString::from)
        .to_vec();
    a.extend(live_args(&s, &out));
    let live = Running::start("rhocap", &refs(&a));
    live.wait_for_line("agent connected", WAIT);
    let ag = agent(
        &s,
        &["--serial", &line.agent_path, "--baud", "921600"],
        &LOSSLESS,
    );
    let (_, agent_err) = finish_ok(ag, "agent");
    assert!(
        agent_err.contains("0 dropped") && agent_err.contains("0 superseded"),
        "{agent_err}"
    );
    let (stdout, _) = finish_ok(live, "rhocap live");
    assert!(stdout.contains("6 frames read, 0 rejected"), "{stdout}");
    let (mae, coverage) = accuracy(&out, &s.cap);
    assert!(
        mae < MAX_MAE && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
    assert!((mae - offline_mae(&s)).abs() < 1e-6);
}

#[test]
fn live_corrupt_bytes_on_the_serial_line_are_counted_and_skipped() {
    let s = scene(8);
    let out = s.dir.join("live");
    // Three damaged bytes well inside the stream (it is ~4 MB): each costs
    // the frame it falls in, and nothing else.
    let size = std::fs::metadata(&s.rec).unwrap().len() as usize;
    let line = PtyLine::start(&[size / 4, size / 2, size * 3 / 4]);
    let mut a: Vec<OsString> = ["live", "--serial", &line.host_path]
        .map(OsString::from)
        .to_vec();
    a.extend(live_args(&s, &out));
    let live = Running::start("rhocap", &refs(&a));
    live.wait_for_line("agent connected", WAIT);
    let ag = agent(&s, &["--serial", &line.agent_path], &LOSSLESS);
    finish_ok(ag, "agent");
    let (stdout, _) = finish_ok(live, "rhocap live");
    assert_eq!(line.damaged.load(std::sync::atomic::Ordering::SeqCst), 3);
    let l = json(&out.join("live.json"));
    assert_eq!(l["frames_corrupt"], 3, "{l}");
    assert_eq!(l["messages_missing"], 3, "{l}");
    let r = json(&out.join("report.json"));
    let read = r["frames_read"].as_u64().unwrap();
    assert!((5..8).contains(&read), "{read} frames read\n{stdout}");
    let (mae, coverage) = accuracy(&out, &s.cap);
    assert!(
        mae < MAX_MAE && coverage > 0.95,
        "MAE {mae}, coverage {coverage}"
    );
}

#[test]
fn live_link_cut_mid_frame_then_the_agent_reconnects() {
    let s = scene(6);
    let out = s.dir.join("live");
    let (live, port) = start_live_tcp(&refs(&live_args(&s, &out)));
    // Cut inside the second observation frame (frames are ~0.5 MB).
    let size = std::fs::metadata(&s.rec).unwrap().len() as usize;
    // The agent's second connection reaches the host only once the host has
    // read the first to its end: accepted together, which handshake ended
    // first would be a race, and taken while the first still held bytes, it
    // would replace it unread (whether the cut was mid-frame, unknown).
    let proxy = TcpProxy::start(
        port,
        ProxyFaults {
            cut_first_after_bytes: Some(size / 4 + 1234),
            hold_second: true,
            ..ProxyFaults::default()
        },
    );
    let ag = agent(
        &s,
        &["--tcp", &format!("127.0.0.1:{}", proxy.port)],
        &LOSSLESS,
    );
    live.wait_for_line("waiting for the agent to reconnect", WAIT);
    proxy.release_second();
    let (_, agent_err) = finish_ok(ag, "agent");
    let (stdout, stderr) = finish_ok(live, "rhocap live");
    let l = json(&out.join("live.json"));
    // Everything both sides said, for any assertion that fails.
    let told = format!("agent:\n{agent_err}\nhost:\n{stderr}\nlink: {l}");
    assert!(
        agent_err.contains("link lost") && agent_err.contains("connected again"),
        "{told}"
    );
    assert!(agent_err.contains("1 reconnects"), "{told}");
    assert!(
        stderr.contains("waiting for the agent to reconnect"),
        "{told}"
    );
    assert_eq!(
        proxy.connections.load(std::sync::atomic::Ordering::SeqCst),
        2,
        "{told}"
    );
    assert_eq!(l["connections"], 2, "{told}");
    assert_eq!(l["connections_cut_mid_frame"], 1, "{told}");
    assert_eq!(l["agent"]["reconnects"], 1, "{told}");
    let read = json(&out.join("report.json"))["frames_read"]
        .as_u64()
        .unwrap();
    // Lost: the frame cut, and what the agent wrote before it noticed.
    eprintln!("{read} of 6 frames read; link {l}");
    assert!(read >= 3, "{read} frames read\n{stdout}");
    let (mae, coverage) = accuracy(&out, &s.cap);
    assert!(
        mae < MAX_MAE && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
}

#[test]
fn live_slow_host_back_pressure_drops_observations_and_memory_stays_bounded() {
    let s = scene(12);
    let out = s.dir.join("live");
    // 12 frames of ~0.5 MB at 4× speed (20 frames/s, ~10 MB/s) into a host
    // that takes 1 MB/s.
    let line = PtyLine::start_with(&[], Some(1e6));
    let mut a: Vec<OsString> = ["live", "--serial", &line.host_path]
        .map(OsString::from)
        .to_vec();
    a.extend(live_args(&s, &out));
    let live = Running::start("rhocap", &refs(&a));
    live.wait_for_line("agent connected", WAIT);
    let ag = agent(
        &s,
        &["--serial", &line.agent_path],
        &[
            "--pace",
            "timestamps",
            "--speed",
            "4",
            "--queue-frames",
            "2",
        ],
    );
    let mut peak_rss_kib = 0;
    while ag.child.id() > 0 {
        match ag.rss_kib() {
            Some(k) => peak_rss_kib = peak_rss_kib.max(k),
            None => break,
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let (_, agent_err) = finish_ok(ag, "agent");
    // The agent's own bound: 2 observation + 4 light frames waiting.
    let queued: usize = agent_err
        .split("at most ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no queue peak in {agent_err}"));
    assert!(queued <= 6, "{agent_err}");
    // Far below the 6 MB of frames the replay holds, on top of the program.
    assert!(
        peak_rss_kib < 64 * 1024,
        "agent RSS peaked at {peak_rss_kib} kB"
    );
    let (stdout, _) = finish_ok(live, "rhocap live");
    let l = json(&out.join("live.json"));
    let dropped = l["agent"]["observation_frames_dropped"].as_u64().unwrap();
    assert!(dropped > 0, "{l}");
    assert!(
        agent_err.contains(&format!("{dropped} dropped")),
        "{agent_err}"
    );
    assert!(
        stdout.contains(&format!("agent: {dropped} observation frames dropped")),
        "{stdout}"
    );
    let read = json(&out.join("report.json"))["frames_read"]
        .as_u64()
        .unwrap();
    eprintln!(
        "{read} frames fused, {dropped} dropped, agent RSS peak {peak_rss_kib} kB, at most {queued} frames queued"
    );
    assert_eq!(
        read + dropped,
        12,
        "every frame was either fused or counted as dropped"
    );
    assert!(
        json(&out.join("report.json"))["estimated_texels"]
            .as_u64()
            .unwrap()
            > 0
    );
}

#[test]
fn live_camera_that_disappears_is_a_clear_error_and_what_was_sent_is_kept() {
    let s = scene(6);
    let out = s.dir.join("live");
    // The camera goes away mid-stream: the replayed file ends inside a frame.
    let bytes = std::fs::read(&s.rec).unwrap();
    std::fs::write(&s.rec, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let (live, port) = start_live_tcp(&refs(&live_args(&s, &out)));
    let ag = agent(&s, &["--tcp", &format!("127.0.0.1:{port}")], &LOSSLESS);
    let (status, _, agent_err) = ag.finish(WAIT);
    assert!(!status.success());
    assert!(
        agent_err.contains("the camera disappeared after") && agent_err.contains("ends mid-frame"),
        "{agent_err}"
    );
    assert!(
        agent_err.contains("everything captured before was sent"),
        "{agent_err}"
    );
    let (stdout, stderr) = finish_ok(live, "rhocap live");
    assert!(
        stderr.contains("the agent reports") && stderr.contains("CameraLost"),
        "{stderr}"
    );
    let r = json(&out.join("report.json"));
    let read = r["frames_read"].as_u64().unwrap();
    assert!((2..6).contains(&read), "{read}\n{stdout}");
    assert!(r["estimated_texels"].as_u64().unwrap() > 0);
    let warnings = r["warnings"].to_string();
    assert!(warnings.contains("disappeared"), "{warnings}");
}

#[test]
fn live_without_an_agent_ends_at_the_idle_timeout_with_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = dir.path().join("m.obj");
    std::fs::write(
        &mesh,
        "v 0 0 0\nv 1 0 0\nv 1 0 -1\nvt 0 0\nvt 1 0\nvt 1 1\nf 1/1 2/2 3/3\n",
    )
    .unwrap();
    let (live, _) = start_live_tcp(args![
        "--mesh",
        mesh,
        "--out",
        dir.path().join("o"),
        "--idle-timeout-secs",
        "0.5"
    ]);
    let (status, _, stderr) = live.finish(WAIT);
    assert!(!status.success());
    assert!(
        stderr.contains("ended before the observation camera's calibration arrived")
            && stderr.contains("nothing arrived for"),
        "{stderr}"
    );
}

#[test]
fn the_agent_says_plainly_that_there_is_no_v4l2_device() {
    let o = run(
        "rhocap-agent",
        args![
            "stream",
            "--source",
            "v4l2:/dev/video0",
            "--tcp",
            "127.0.0.1:9"
        ],
        false,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no V4L2 device /dev/video0"), "{err}");
}

#[test]
fn live_on_the_gpu_backend_meets_the_threshold() {
    let s = scene(6);
    let out = s.dir.join("live");
    let mut a = live_args(&s, &out);
    // live_args names the CPU backend; the GPU (lavapipe in CI) instead.
    let i = a.iter().position(|x| x == "cpu").unwrap();
    a[i] = "gpu".into();
    let (live, port) = start_live_tcp(&refs(&a));
    let ag = agent(&s, &["--tcp", &format!("127.0.0.1:{port}")], &LOSSLESS);
    finish_ok(ag, "agent");
    let (stdout, _) = finish_ok(live, "rhocap live");
    assert!(stdout.starts_with("gpu backend: 6 frames read"), "{stdout}");
    assert!(out.join("replica.png").exists());
    let (mae, coverage) = accuracy(&out, &s.cap);
    assert!(
        mae < MAX_MAE && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
}

#[test]
fn live_ctrl_c_writes_what_was_fused() {
    let s = scene(6);
    let out = s.dir.join("live");
    let (live, port) = start_live_tcp(&refs(&live_args(&s, &out)));
    // Real time: 0.2 s a frame, so Ctrl-C lands mid-stream.
    let ag = agent(
        &s,
        &["--tcp", &format!("127.0.0.1:{port}")],
        &["--pace", "timestamps", "--retry-secs", "2"],
    );
    live.wait_for_line("frame 2 ", WAIT);
    let killed = std::process::Command::new("kill")
        .args(["-INT", &live.child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let (stdout, _) = finish_ok(live, "rhocap live");
    assert!(stdout.contains("ended: stopped (Ctrl-C)"), "{stdout}");
    let r = json(&out.join("report.json"));
    assert_eq!(r["interrupted"], true);
    let read = r["frames_read"].as_u64().unwrap();
    assert!((2..6).contains(&read), "{read}");
    assert!(r["estimated_texels"].as_u64().unwrap() > 0);
    assert!(out.join("albedo.exr").exists());
    // The agent, its host gone, gives up on the link and says so.
    let (status, _, agent_err) = ag.finish(WAIT);
    assert!(!status.success());
    assert!(agent_err.contains("giving up"), "{agent_err}");
}

/// Stream offsets (as in the recording, after its header) of the middle of
/// each observation frame: the only frames over 100 kB.
fn observation_middles(rec: &std::path::Path) -> Vec<usize> {
    let bytes = std::fs::read(rec).unwrap();
    let body = &bytes[rhocap_shared::recording::RECORDING_HEADER_LEN..];
    let mut middles = Vec::new();
    let mut start = 0;
    for (i, b) in body.iter().enumerate() {
        if *b == 0 {
            if i - start > 100_000 {
                middles.push((start + i) / 2);
            }
            start = i + 1;
        }
    }
    middles
}

/// The frames `rhocap live` fused, by index, from its progress lines.
fn fused_frames(stderr: &str) -> Vec<usize> {
    stderr
        .lines()
        .filter(|l| l.starts_with("frame ") && !l.contains("skipped"))
        .filter_map(|l| l.split("(#").nth(1)?.split(')').next()?.parse().ok())
        .collect()
}

#[test]
fn live_serial_adapter_unplugged_mid_stream_then_the_agent_reconnects() {
    let s = scene(12);
    // Inside the fourth observation frame (each ~0.5 MB; the agent's stream
    // differs from the recording by a few hundred bytes of handshake and
    // counters): that frame is cut in flight.
    let cut = observation_middles(&s.rec)[3];
    let line = PtyLine::start_faulty(PtyFaults {
        unplug_after_bytes: Some(cut),
        unplugged_for: Duration::from_millis(800),
        ..PtyFaults::default()
    });
    let out = s.dir.join("live");
    let mut a: Vec<OsString> = ["live", "--serial", &line.host_path]
        .map(OsString::from)
        .to_vec();
    a.extend(live_args(&s, &out));
    let live = Running::start("rhocap", &refs(&a));
    live.wait_for_line("agent connected", WAIT);
    // Real time at 2× (a frame every 0.1 s): frames keep coming while the
    // line is down, and a short queue sheds them.
    let ag = agent(
        &s,
        &["--serial", &line.agent_path],
        &[
            "--pace",
            "timestamps",
            "--speed",
            "2",
            "--queue-frames",
            "2",
        ],
    );
    let (_, agent_err) = finish_ok(ag, "agent");
    assert_eq!(line.unplugged.load(std::sync::atomic::Ordering::SeqCst), 1);
    assert!(
        agent_err.contains("link lost") && agent_err.contains("connected again"),
        "{agent_err}"
    );
    assert!(agent_err.contains("1 reconnects"), "{agent_err}");
    let (stdout, stderr) = finish_ok(live, "rhocap live");
    let l = json(&out.join("live.json"));
    eprintln!("link {l}");
    // The host's end never closed: one connection, one reconnect by the agent.
    assert_eq!(l["connections"], 1, "{l}");
    assert_eq!(l["agent"]["reconnects"], 1, "{l}");
    // The frame cut mid-way is the one damaged frame (its start, ended by
    // the reconnect's flush byte).
    assert_eq!(l["frames_corrupt"], 1, "{l}");
    let dropped = l["agent"]["observation_frames_dropped"].as_u64().unwrap();
    assert!(
        dropped > 0,
        "the queue shed nothing while the line was down: {l}"
    );
    let missing = l["messages_missing"].as_u64().unwrap();
    let read = json(&out.join("report.json"))["frames_read"]
        .as_u64()
        .unwrap();
    let fused = fused_frames(&stderr);
    eprintln!(
        "{read} frames fused {fused:?}; {dropped} dropped by the agent; {missing} messages missing by sequence number"
    );
    assert_eq!(fused.len() as u64, read, "{stderr}");
    // Every frame was fused, dropped by the agent (its counters), or lost
    // with what the line buffered when it was pulled (a PTY holds up to
    // 640 kB, more than the rest of the frame being written; the host
    // counts that as a sequence gap). The write the unplugging failed is
    // sent again, so at most that one frame is lost.
    let lost = 12 - read - dropped;
    assert!(lost <= 1 && lost <= missing, "{lost} lost\n{l}\n{stdout}");
    // What arrived before the cut is all in the atlas.
    for f in 0..3 {
        assert!(fused.contains(&f), "frame {f} not fused: {fused:?}");
    }
    let (mae, coverage) = accuracy(&out, &s.cap);
    eprintln!("MAE {mae}, coverage {coverage}");
    assert!(
        mae < MAX_MAE && coverage > 0.95,
        "MAE {mae}, coverage {coverage}"
    );
}

/// Blocks until the host closes `s` (it refused the connection).
fn closed_by_host(mut s: std::net::TcpStream) {
    use std::io::Read as _;
    s.set_read_timeout(Some(WAIT)).unwrap();
    let mut buf = [0u8; 64];
    while let Ok(n) = s.read(&mut buf) {
        if n == 0 {
            break;
        }
    }
}

#[test]
fn live_encrypted_link_serves_the_agent_past_a_silent_client_and_a_stranger() {
    use rhocap_shared::secure::{Initiator, KEY_FILE_TAG, LinkKey};
    use std::io::Write as _;
    let s = scene(6);
    let out = s.dir.join("live");
    let key = s.dir.join("link.key");
    let mut extra = live_args(&s, &out);
    extra.extend(["--key".into(), key.clone().into(), "--pair".into()]);
    let (live, port) = start_live_tcp(&refs(&extra));
    // Pairing wrote the key, for its owner's eyes only.
    let text = std::fs::read_to_string(&key).unwrap();
    assert!(text.starts_with(KEY_FILE_TAG), "{text}");
    use std::os::unix::fs::PermissionsExt as _;
    assert_eq!(
        std::fs::metadata(&key).unwrap().permissions().mode() & 0o777,
        0o600
    );
    // Connects first and says nothing, for the whole session.
    let silent = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    // Someone with another key: refused at the handshake.
    let mut stranger = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    let (_, init) = Initiator::start(&LinkKey::generate().unwrap()).unwrap();
    stranger.write_all(&init).unwrap();
    closed_by_host(stranger);
    let a = agent(
        &s,
        &[
            "--tcp",
            &format!("127.0.0.1:{port}"),
            "--key",
            key.to_str().unwrap(),
        ],
        &LOSSLESS,
    );
    let (_, agent_err) = finish_ok(a, "agent");
    assert!(agent_err.contains("(encrypted): connected"), "{agent_err}");
    let (stdout, _) = finish_ok(live, "rhocap live");
    assert!(stdout.contains("6 frames read, 0 rejected"), "{stdout}");
    assert!(stdout.contains("ended: the agent said goodbye"), "{stdout}");
    assert!(stdout.contains("link (encrypted)"), "{stdout}");
    // Encryption changes nothing of what arrives.
    let (mae, _) = accuracy(&out, &s.cap);
    let offline = offline_mae(&s);
    assert!(
        (mae - offline).abs() < 1e-6,
        "live {mae} vs offline {offline}"
    );
    let l = json(&out.join("live.json"));
    assert_eq!(l["encrypted"], true);
    assert_eq!(l["connections"], 1, "{l}");
    assert_eq!(l["handshakes_failed"], 1, "{l}");
    assert_eq!(l["messages_missing"], 0, "{l}");
    assert!(l["session_id"].is_u64(), "{l}");
    drop(silent);

    // Beyond loopback only with a key; pairing never replaces a key.
    let refused = |extra: &[&str], why: &str| {
        let mut a: Vec<OsString> = ["live"].map(OsString::from).to_vec();
        a.extend(extra.iter().map(OsString::from));
        a.extend(live_args(&s, &s.dir.join("refused")));
        let o = run("rhocap", &refs(&a), false);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(why), "{extra:?}: {err}");
    };
    refused(&["--tcp", "0.0.0.0:0"], "needs an authenticated link");
    refused(
        &["--key", key.to_str().unwrap(), "--pair"],
        "never replaces a file",
    );
    assert_eq!(std::fs::read_to_string(&key).unwrap(), text);
}

#[test]
fn live_encrypted_over_a_pty_pair_matches_offline_and_damage_costs_records() {
    let s = scene(8);
    let key = s.dir.join("link.key");
    let run_line = |damage: &[usize], out: &std::path::Path| {
        let line = PtyLine::start(damage);
        let mut a: Vec<OsString> = ["live", "--serial", &line.host_path, "--baud", "921600"]
            .map(OsString::from)
            .to_vec();
        a.extend(live_args(&s, out));
        a.extend(["--key".into(), key.clone().into()]);
        if !key.exists() {
            a.push("--pair".into());
        }
        let live = Running::start("rhocap", &refs(&a));
        live.wait_for_line("agent connected", WAIT);
        let ag = agent(
            &s,
            &[
                "--serial",
                &line.agent_path,
                "--baud",
                "921600",
                "--key",
                key.to_str().unwrap(),
            ],
            &LOSSLESS,
        );
        finish_ok(ag, "agent");
        let (stdout, _) = finish_ok(live, "rhocap live");
        (
            stdout,
            line.damaged.load(std::sync::atomic::Ordering::SeqCst),
        )
    };
    let clean = s.dir.join("clean");
    let (stdout, _) = run_line(&[], &clean);
    assert!(stdout.contains("8 frames read, 0 rejected"), "{stdout}");
    let l = json(&clean.join("live.json"));
    assert_eq!(l["encrypted"], true);
    assert_eq!(
        (
            l["records_rejected"].as_u64(),
            l["messages_missing"].as_u64()
        ),
        (Some(0), Some(0)),
        "{l}"
    );
    let (mae, _) = accuracy(&clean, &s.cap);
    assert!((mae - offline_mae(&s)).abs() < 1e-6, "{mae}");
    // Three damaged bytes: each costs the record it falls in (at most 64 KiB
    // of the stream, so at most the frames in it), and the session goes on.
    let damaged = s.dir.join("damaged");
    let size = std::fs::metadata(&s.rec).unwrap().len() as usize;
    let (stdout, n) = run_line(&[size / 4, size / 2, size * 3 / 4], &damaged);
    assert_eq!(n, 3);
    let l = json(&damaged.join("live.json"));
    assert_eq!(l["records_rejected"], 3, "{l}");
    let read = json(&damaged.join("report.json"))["frames_read"]
        .as_u64()
        .unwrap();
    assert!((5..8).contains(&read), "{read} frames read\n{stdout}");
    let (mae, coverage) = accuracy(&damaged, &s.cap);
    assert!(
        mae < MAX_MAE && coverage > 0.95,
        "MAE {mae}, coverage {coverage}"
    );
}

#[test]
fn live_encrypted_link_holds_the_agents_stream_through_a_flood() {
    use rhocap_hil_tests::flood::{Flood, FloodOptions};
    let s = scene(6);
    let out = s.dir.join("live");
    let key = s.dir.join("link.key");
    let mut extra = live_args(&s, &out);
    extra.extend(["--key".into(), key.clone().into(), "--pair".into()]);
    let (live, port) = start_live_tcp(&refs(&extra));
    // Silent (more than the host's handshake slots), noisy, wrong-key and
    // stranger clients, before and during the stream.
    let flood = Flood::start(FloodOptions {
        address: ([127, 0, 0, 1], port).into(),
        silent: 80,
        pause: Duration::from_millis(5),
        duration: WAIT,
        seed: 11,
    });
    let a = agent(
        &s,
        &[
            "--tcp",
            &format!("127.0.0.1:{port}"),
            "--key",
            key.to_str().unwrap(),
        ],
        &LOSSLESS,
    );
    let (_, agent_err) = finish_ok(a, "agent");
    let (stdout, _) = finish_ok(live, "rhocap live");
    drop(flood);
    assert!(stdout.contains("6 frames read, 0 rejected"), "{stdout}");
    let (mae, _) = accuracy(&out, &s.cap);
    assert!((mae - offline_mae(&s)).abs() < 1e-6, "{mae}");
    let l = json(&out.join("live.json"));
    // Every message the agent sent arrived, and nothing else.
    let sent: u64 = agent_err
        .split(" messages sent")
        .next()
        .and_then(|t| t.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count in {agent_err}"));
    assert_eq!(l["messages"], sent, "{l}");
    assert_eq!(l["connections"], 1, "{l}");
    assert_eq!(l["strangers_refused"], 0, "{l}");
    assert_eq!(l["agent_name"], "rhocap-agent", "{l}");
}
