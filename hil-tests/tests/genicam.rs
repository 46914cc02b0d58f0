//! GenICam, hardware in the loop: the synthetic scene filmed by a GigE
//! Vision camera on 127.0.0.1 (`rhocap-gige-scene`: Aravis's GigE Vision
//! fake, its frames filled with the recording's observations as a 12-bit
//! logarithmic RGB sensor reads them), grabbed by the real agent through
//! Aravis (GVCP control, GVSP streaming, RGB12 codes linearised through
//! the log response) and merged in capture-time order with the light
//! frames and poses of the same recording, streamed to the real `rhocap
//! live`. The atlas is held to the replay tests' thresholds (checker
//! scene, 64² atlas: MAE below 0.05, coverage above 0.99) and to the
//! offline reconstruction of the recording, which it may differ from only
//! by the sensor's quantisation.
//!
//! Needs the binaries built with Aravis in target/devices (see
//! `device_binary`; scripts/test.sh builds them).

mod common;

use common::*;
use rhocap_hil_tests::{Running, device_binary, start_live_tcp};
use rhocap_shared::wire::{CameraRole, Message};
use std::ffi::OsStr;

/// The sensor: 12-bit codes equally spaced in log radiance over twelve
/// decades (each code 0.68 % above the one before).
const RESPONSE: &str = "log:12:1e-3:1e9";

/// The observation camera's calibration from the recording, as the
/// agent's `--calibration` file.
fn write_calibration(s: &Scene) -> std::path::PathBuf {
    let bytes = std::fs::read(&s.rec).unwrap();
    let mut decoder = rhocap_shared::recording::RecordingDecoder::new(256 << 20);
    let mut calibration = None;
    decoder
        .push(&bytes, |m| {
            if let Ok(env) = m
                && let Message::CalibrationV1(c) = env.message
                && c.camera == CameraRole::Observation
            {
                calibration = Some(c.calibration);
            }
        })
        .unwrap();
    let path = s.dir.join("observation-camera.json");
    let c = calibration.expect("the recording has the observation camera's calibration");
    std::fs::write(&path, serde_json::to_string(&c).unwrap()).unwrap();
    path
}

/// `rhocap-gige-scene` serving the scene's `frames` recorded observations
/// at `fps` through the log sensor (`extra`: more of its options), once it
/// says it is serving.
fn serve_scene(s: &Scene, frames: usize, fps: u32, extra: &[&str]) -> Running {
    let fps = fps.to_string();
    let args: Vec<&OsStr> = [s.rec.as_os_str()]
        .into_iter()
        .chain(
            ["--response", RESPONSE, "--fps", &fps]
                .into_iter()
                .chain(extra.iter().copied())
                .map(OsStr::new),
        )
        .collect();
    let camera = Running::start_path(&device_binary("rhocap-gige-scene"), &args);
    camera.wait_for_line(&format!("rhocap-gige-scene: serving {frames} frames"), WAIT);
    camera
}

/// The agent built with Aravis: the GenICam camera on 127.0.0.1 as the
/// observation camera (RGB12 through the log response), merged with the
/// recording `replay`, streamed losslessly to `tcp`.
fn genicam_agent(
    calibration: &std::path::Path,
    replay: &str,
    tcp: &str,
    extra: &[&str],
) -> Running {
    let agent_args: Vec<&OsStr> = [
        "stream",
        "--source",
        "aravis:127.0.0.1",
        "--pixel-format",
        "RGB12",
        "--response",
        RESPONSE,
        "--calibration",
        calibration.to_str().unwrap(),
        "--source",
        replay,
        "--tcp",
        tcp,
    ]
    .into_iter()
    .chain(LOSSLESS)
    .chain(extra.iter().copied())
    .map(OsStr::new)
    .collect();
    Running::start_path(&device_binary("rhocap-agent"), &agent_args)
}

#[test]
fn a_genicam_camera_filming_the_scene_streams_through_the_agent_into_an_atlas() {
    let s = scene(6);
    let calibration = write_calibration(&s);
    let camera = serve_scene(&s, 6, 10, &[]);
    let out = s.dir.join("live");
    let (live, port) = start_live_tcp(&refs(&live_args(&s, &out)));
    let replay = format!("replay:{}", s.rec.display());
    let tcp = format!("127.0.0.1:{port}");
    let agent = genicam_agent(&calibration, &replay, &tcp, &[]);
    let (_, agent_err) = finish_ok(agent, "agent");
    assert!(
        agent_err.contains("streaming merge(aravis:127.0.0.1 + replay:"),
        "{agent_err}"
    );
    camera.wait_for_line("sent all 6 frames; filming the last one on", WAIT);
    // GVSP is UDP and the fake cannot resend: a frame that loses packets
    // (a receiver starved of CPU, a small socket buffer) is named by the
    // agent and skipped. Every frame sent is fused or so named.
    let vanished: usize = agent_err
        .lines()
        .filter_map(|l| {
            let (before, _) = l.split_once(" frames never arrived")?;
            before.rsplit(' ').next()?.parse::<usize>().ok()
        })
        .sum();
    let damaged = agent_err.matches("arrived damaged").count() + vanished;
    assert!(
        damaged <= 1,
        "{damaged} frames lost on loopback\n{agent_err}"
    );
    let got = 6 - damaged;
    assert!(
        agent_err.contains(&format!("observation frames: {got} captured, 0 dropped")),
        "{agent_err}"
    );
    let (stdout, _) = finish_ok(live, "rhocap live");
    assert!(
        stdout.contains(&format!("{got} frames read, 0 rejected")),
        "{stdout}"
    );
    let (mae, coverage) = accuracy(&out, &s.cap);
    let offline = offline_mae(&s);
    eprintln!(
        "GenICam-streamed atlas: MAE {mae:.7}, coverage {coverage:.4}; offline from the recording's radiance: MAE {offline:.7}"
    );
    assert!(
        mae < MAX_MAE && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
    // The 12-bit log codes cost at most half a step, ±0.34 % of radiance.
    if damaged == 0 {
        assert!(
            (mae - offline).abs() < 1e-3,
            "GenICam {mae} vs offline {offline}"
        );
    }
}

/// The whole rig without a recorded pose: the GenICam camera films the
/// chart with AprilTags around it, the agent tracks the tags in the frames
/// it grabbed (RGB12 codes, linearised) and sends its own poses; only the
/// light camera comes from the recording (its poses are left out).
#[test]
fn a_genicam_camera_tracked_by_its_markers_needs_no_recorded_pose() {
    const FRAMES: usize = 12;
    let s = Scene::checker(
        FRAMES as u32,
        &[
            "--image-width",
            "640",
            "--image-height",
            "480",
            "--focal-px",
            "600",
            "--markers",
        ],
    );
    let calibration = write_calibration(&s);
    let _camera = serve_scene(&s, FRAMES, 10, &[]);
    let (out, got) = (s.dir.join("live"), s.dir.join("got.rhorec"));
    let mut host_args = live_args(&s, &out);
    host_args.extend(["--record".into(), got.clone().into()]);
    let (live, port) = start_live_tcp(&refs(&host_args));
    let replay = format!("replay:{}", s.rec.display());
    let tcp = format!("127.0.0.1:{port}");
    let markers = s.cap.join("markers.json");
    // Only the chart's region goes on the wire: the sphere around the mesh,
    // projected under each frame's tracked pose.
    let mesh = rhocap_host::scene::Mesh::load_obj(&s.cap.join("mesh.obj")).unwrap();
    let (centre, radius) = mesh.bounding_sphere();
    let bounds = format!("{},{},{},{}", centre.x, centre.y, centre.z, radius);
    let agent = genicam_agent(
        &calibration,
        &replay,
        &tcp,
        &[
            "--markers",
            markers.to_str().unwrap(),
            "--marker-decimate",
            "1",
            "--object-bounds",
            &bounds,
        ],
    );
    let (_, agent_err) = finish_ok(agent, "agent");
    // At most one frame lost to UDP, named (as in the test above).
    let damaged =
        agent_err.matches("arrived damaged").count() + agent_err.matches("never arrived").count();
    assert!(damaged <= 1, "{agent_err}");
    let tracked = FRAMES - damaged;
    assert!(
        agent_err.contains(&format!("marker poses: {tracked} of {tracked} frames")),
        "{agent_err}"
    );
    let (stdout, _) = finish_ok(live, "rhocap live");
    // The last frame has no pose after it to wait for when its own is
    // there; every tracked frame is fused.
    assert!(
        stdout.contains(&format!("{tracked} frames read, 0 rejected")),
        "{stdout}"
    );
    // Every pose the host got is the tracker's (the recording's have no
    // markers and no reprojection error).
    let poses = poses_in(&got);
    assert_eq!(poses.len(), tracked);
    assert!(
        poses
            .iter()
            .all(|p| p.markers_used >= 3 && p.reprojection_error_px > 0.0),
        "{poses:?}"
    );
    // The frames came as sensor codes, each only its region: smaller than
    // the image, and compressed below the 2 bytes a code of the region.
    let (frames, half_float_frames) = code_frames_in(&got);
    assert_eq!((frames.len(), half_float_frames), (tracked, 0));
    let image = 640 * 480;
    for f in &frames {
        let r = f.region;
        assert!(r.fits(640, 480) && r.pixels() < image, "{r:?}");
        let rhocap_shared::wire::CodesV1::PlanarZstd { bytes } = &f.codes else {
            panic!("frame {}: codes not compressed", f.frame_index)
        };
        assert!(
            bytes.len() < r.pixels() * 3 * 2,
            "frame {}: {} bytes",
            f.frame_index,
            bytes.len()
        );
    }
    let mean_region = frames.iter().map(|f| f.region.pixels()).sum::<usize>() as f64
        / frames.len() as f64
        / image as f64;
    let (mae, coverage) = accuracy(&out, &s.cap);
    eprintln!(
        "GenICam + markers: MAE {mae:.4}, coverage {coverage:.4}; regions {:.0} % of the image",
        mean_region * 100.0
    );
    // Replayed radiance with tracked poses measured 0.0043 on 24 frames.
    assert!(
        mae < 0.01 && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
    // Offline from what the host received (codes, regions, responses): the
    // same atlas as live.
    let replayed = s.dir.join("replayed");
    rhocap_hil_tests::run(
        "rhocap",
        rhocap_hil_tests::args![
            "reconstruct",
            got,
            "--mesh",
            s.cap.join("mesh.obj"),
            "--out",
            replayed,
            "--backend",
            "cpu",
            "--atlas-size",
            "64"
        ],
        true,
    );
    let (offline, _) = accuracy(&replayed, &s.cap);
    assert!(
        (offline - mae).abs() < 1e-6,
        "offline {offline} vs live {mae}"
    );
}

/// A recording of the GenICam camera's codes, as `rhocap live --record`
/// keeps a device stream (observation frames of codes, each only its
/// region, and the sensor response), replayed by the plain agent into
/// another `rhocap live`: every frame goes out as it was recorded, and the
/// atlas is `rhocap reconstruct`'s of the same recording.
#[test]
fn a_recording_of_genicam_codes_replays_through_the_agent_as_recorded() {
    let s = scene(6);
    let calibration = write_calibration(&s);
    let _camera = serve_scene(&s, 6, 10, &[]);
    let (out, got) = (s.dir.join("live"), s.dir.join("got.rhorec"));
    let mut host_args = live_args(&s, &out);
    host_args.extend(["--record".into(), got.clone().into()]);
    let (live, port) = start_live_tcp(&refs(&host_args));
    // Regions from the recording's poses: the sphere around the mesh.
    let mesh = rhocap_host::scene::Mesh::load_obj(&s.cap.join("mesh.obj")).unwrap();
    let (centre, radius) = mesh.bounding_sphere();
    let bounds = format!("{},{},{},{}", centre.x, centre.y, centre.z, radius);
    let replay = format!("replay:{}", s.rec.display());
    let agent = genicam_agent(
        &calibration,
        &replay,
        &format!("127.0.0.1:{port}"),
        &["--object-bounds", &bounds],
    );
    finish_ok(agent, "GenICam agent");
    finish_ok(live, "rhocap live");
    let (recorded, half_float_frames) = code_frames_in(&got);
    assert!(
        !recorded.is_empty() && half_float_frames == 0,
        "{} frames of codes, {half_float_frames} of half floats",
        recorded.len()
    );
    assert!(
        recorded
            .iter()
            .all(|f| f.region.pixels() < (f.width * f.height) as usize),
        "every frame is only its region"
    );

    // The recording replayed through the agent (default build) to a host
    // that records what it receives.
    let (out2, again) = (s.dir.join("replayed-live"), s.dir.join("again.rhorec"));
    let mut host_args = live_args(&s, &out2);
    host_args.extend(["--record".into(), again.clone().into()]);
    let (live, port) = start_live_tcp(&refs(&host_args));
    let source = format!("replay:{}", got.display());
    let tcp = format!("127.0.0.1:{port}");
    let agent_args: Vec<&OsStr> = ["stream", "--source", &source, "--tcp", &tcp]
        .into_iter()
        .chain(LOSSLESS)
        .map(OsStr::new)
        .collect();
    let (_, agent_err) = finish_ok(
        Running::start("rhocap-agent", &agent_args),
        "replaying agent",
    );
    let n = recorded.len();
    assert!(
        agent_err.contains(&format!("observation frames: {n} captured, 0 dropped")),
        "{agent_err}"
    );
    let (stdout, _) = finish_ok(live, "rhocap live (replayed)");
    assert!(
        stdout.contains(&format!("{n} frames read, 0 rejected")),
        "{stdout}"
    );
    // Byte for byte what was recorded: codes, regions, scales.
    let (resent, half_float_frames) = code_frames_in(&again);
    assert_eq!(half_float_frames, 0);
    assert!(
        resent == recorded,
        "the replayed frames differ from the recorded ones"
    );

    let offline = s.dir.join("offline");
    rhocap_hil_tests::run(
        "rhocap",
        rhocap_hil_tests::args![
            "reconstruct",
            got,
            "--mesh",
            s.cap.join("mesh.obj"),
            "--out",
            offline,
            "--backend",
            "cpu",
            "--atlas-size",
            "64"
        ],
        true,
    );
    let d = albedo_difference(&out2, &offline);
    let (mae, coverage) = accuracy(&out2, &s.cap);
    eprintln!(
        "replayed codes: mean |Δρ| {d:.3e} from the offline atlas; MAE {mae:.5}, coverage {coverage:.4}"
    );
    assert!(d < 1e-6, "mean |Δρ| {d} between replayed live and offline");
    assert!(mae < MAX_MAE, "MAE {mae}");
}

/// The served exposures, µs (×2, ×0.5, ×2 of the scene's 1 s reference:
/// more of them bright, so that a stream taken as one exposure is off).
const EXPOSURES_MICROS: [u32; 3] = [2_000_000, 500_000, 2_000_000];
/// And gains, dB (×1.995, ×1, ×1.413), so that each frame's exposure times
/// gain is its own.
const GAINS_DB: [u32; 3] = [6, 0, 3];

/// The recording's observation capture times, in order.
fn observation_times(rec: &std::path::Path) -> Vec<u64> {
    let bytes = std::fs::read(rec).unwrap();
    let mut decoder = rhocap_shared::recording::RecordingDecoder::new(256 << 20);
    let mut times = Vec::new();
    decoder
        .push(&bytes, |m| {
            if let Ok(env) = m
                && let Message::ObservationFrameV1(o) = env.message
            {
                times.push(o.capture_time_micros);
            }
        })
        .unwrap();
    times
}

/// The scene served on auto-exposure, streamed by the agent (`extra`) to a
/// recording host; (the agent's stderr, frames lost, the host's output
/// folder, the host's recording). With `hold`, each frame is held until
/// the agent has read the one before's exposure and gain.
fn stream_auto_exposed(
    s: &Scene,
    calibration: &std::path::Path,
    name: &str,
    hold: bool,
    extra: &[&str],
) -> (String, usize, std::path::PathBuf, std::path::PathBuf) {
    let exposures = EXPOSURES_MICROS.map(|t| t.to_string()).join(",");
    let gains = GAINS_DB.map(|g| g.to_string()).join(",");
    // The hold, not a slow frame rate, keeps each read with its frame: at
    // 2 fps free-running, a loaded CI machine once read the next frame's
    // exposure (the fake camera cannot carry it in chunk data, as a real
    // one would).
    let mut camera_args = vec!["--exposures-micros", &exposures, "--gains-db", &gains];
    if hold {
        camera_args.push("--hold-until-read");
    }
    let camera = serve_scene(s, 6, 5, &camera_args);
    let (out, got) = (s.dir.join(name), s.dir.join(format!("{name}.rhorec")));
    let mut host_args = live_args(s, &out);
    host_args.extend(["--record".into(), got.clone().into()]);
    let (live, port) = start_live_tcp(&refs(&host_args));
    let replay = format!("replay:{}", s.rec.display());
    let agent = genicam_agent(calibration, &replay, &format!("127.0.0.1:{port}"), extra);
    let (_, agent_err) = finish_ok(agent, "agent");
    camera.wait_for_line("sent all 6 frames; filming the last one on", WAIT);
    let camera_err = camera.stderr();
    drop(camera);
    let damaged =
        agent_err.matches("arrived damaged").count() + agent_err.matches("never arrived").count();
    assert!(damaged <= 1, "{agent_err}");
    // Held, every frame went on the agent's reads, none on the timeout
    // (which only a frame the agent never got may need).
    assert_eq!(
        camera_err.contains("each frame held until its exposure is read"),
        hold,
        "{camera_err}"
    );
    if hold && damaged == 0 {
        assert!(!camera_err.contains("not read within"), "{camera_err}");
    }
    let got_frames = 6 - damaged;
    assert!(
        agent_err.contains(&format!(
            "observation frames: {got_frames} captured, 0 dropped"
        )),
        "{agent_err}"
    );
    let (stdout, _) = finish_ok(live, "rhocap live");
    assert!(
        stdout.contains(&format!("{got_frames} frames read, 0 rejected")),
        "{stdout}"
    );
    (agent_err, damaged, out, got)
}

/// An auto-exposure camera: every frame at its own exposure (×2, ×0.5, ×2
/// of the scene's) and gain (6, 0, 3 dB), its codes darker or brighter to
/// match. The agent with `--exposure per-frame` reads `ExposureTime` and
/// `Gain` after each frame (the camera holds the next frame until they are
/// read, so no scheduling decides which frame's it reads) and folds them
/// into the frame's radiance scale:
/// each scale is the one of the exposure and gain the frame was taken at,
/// and the atlas is the fixed-exposure test's. The same stream without it is far off: the exposure is used.
#[test]
fn a_genicam_camera_on_auto_exposure_streams_its_exposure_with_every_frame() {
    let s = scene(6);
    let calibration = write_calibration(&s);
    let (_, damaged, out, got) = stream_auto_exposed(
        &s,
        &calibration,
        "per-frame",
        true,
        &["--exposure", "per-frame"],
    );
    // Every frame's scale is 1 / (its exposure in seconds × gain), paired by
    // capture time with the frame the scene served at that exposure.
    let times = observation_times(&s.rec);
    let (frames, _) = code_frames_in(&got);
    assert_eq!(frames.len(), 6 - damaged);
    for f in &frames {
        let n = times
            .iter()
            .position(|&t| t == f.capture_time_micros)
            .unwrap_or_else(|| panic!("frame at {} µs: not the scene's", f.capture_time_micros));
        let gain = 10f64.powf(GAINS_DB[n % GAINS_DB.len()] as f64 / 20.0);
        let want = 1e6 / (EXPOSURES_MICROS[n % EXPOSURES_MICROS.len()] as f64 * gain);
        assert!(
            (f.radiance_scale as f64 / want - 1.0).abs() < 1e-6,
            "scene frame {n}: radiance scale {} for exposure × gain ×{}",
            f.radiance_scale,
            1.0 / want
        );
    }
    let (mae, coverage) = accuracy(&out, &s.cap);
    let offline = offline_mae(&s);

    let (_, _, control, _) = stream_auto_exposed(&s, &calibration, "fixed", false, &[]);
    let (control_mae, _) = accuracy(&control, &s.cap);
    eprintln!(
        "auto-exposed GenICam atlas: MAE {mae:.7}, coverage {coverage:.4}; offline {offline:.7}; without --exposure: MAE {control_mae:.5}"
    );
    assert!(
        mae < MAX_MAE && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
    if damaged == 0 {
        assert!(
            (mae - offline).abs() < 1e-3,
            "GenICam {mae} vs offline {offline}"
        );
    }
    assert!(
        control_mae > MAX_MAE && control_mae > 5.0 * mae,
        "without the exposure: MAE {control_mae} (with it {mae})"
    );
}
