//! The rig file: every bad field named (one table of cases), a rig of two
//! replayed cameras streamed with each camera's own calibration and role,
//! and `rhocap-agent check` on replay rigs. No device is needed.

use rhocap_agent::link::queue::QueueLimits;
use rhocap_agent::link::stream::{StreamOptions, stream};
use rhocap_agent::link::transport::MemoryTransport;
use rhocap_agent::rig::Rig;
use rhocap_agent::source::replay::Pace;
use rhocap_agent::source::{ExposureSetting, FrameExposure, GainUnit};
use rhocap_shared::camera::{Calibration, CameraModel};
use rhocap_shared::framing::{FrameDecoder, decode_envelope, encode_envelope};
use rhocap_shared::recording::recording_header;
use rhocap_shared::wire::{
    CalibrationV1, CameraRole, Envelope, EnvironmentFrameV1, Message, ObservationFrameV1, PixelsV1,
    PoseV1,
};
use std::path::Path;
use std::sync::atomic::AtomicBool;

/// A recording of `frames` frames: poses, `light` sized lat-long maps of
/// radiance `level`, observations of the calibration's size.
fn recording(obs: Calibration, light: (u32, u32), level: f32, frames: u32) -> Vec<u8> {
    let mut file = recording_header().to_vec();
    let mut seq = 0;
    let mut put = |m: Message| {
        file.extend(encode_envelope(&Envelope::new(seq, m)));
        seq += 1;
    };
    put(Message::CalibrationV1(CalibrationV1 {
        camera: CameraRole::Observation,
        calibration: obs,
        world_from_camera_rows: None,
    }));
    let px = |n: u32| PixelsV1::F16 {
        values: vec![half::f16::from_f32(level); n as usize * 3],
    };
    for i in 0..frames {
        let t = 1_000 + i as u64 * 10_000;
        put(Message::PoseV1(PoseV1 {
            capture_time_micros: t,
            world_from_camera_rows: rhocap_shared::pose::rows_from_mat4(&glam::DMat4::IDENTITY),
            reprojection_error_px: 0.0,
            markers_used: 0,
        }));
        put(Message::EnvironmentFrameV1(EnvironmentFrameV1 {
            frame_index: i,
            capture_time_micros: t,
            width: light.0,
            height: light.1,
            pixels: px(light.0 * light.1),
            exposure_scale: 1.0,
            valid_mask: None,
        }));
        put(Message::ObservationFrameV1(ObservationFrameV1 {
            frame_index: i,
            capture_time_micros: t,
            width: obs.width,
            height: obs.height,
            pixels: px(obs.width * obs.height),
            exposure_scale: 1.0,
        }));
    }
    put(Message::ByeV1);
    file
}

const FRAMES: u32 = 5;

fn recorded_obs() -> Calibration {
    Calibration::pinhole(8, 6, 8.0, 8.0, 4.0, 3.0)
}

/// The rig's own calibration of the observation camera: the recording's
/// size, another focal length (so the test can tell whose was sent).
fn rig_obs() -> Calibration {
    Calibration::pinhole(8, 6, 7.0, 7.0, 4.0, 3.0)
}

fn fisheye() -> Calibration {
    Calibration {
        model: CameraModel::OpenCvFisheye {
            k1: 0.0,
            k2: 0.0,
            k3: 0.0,
            k4: 0.0,
        },
        width: 64,
        height: 64,
        fl_x: 20.0,
        fl_y: 20.0,
        cx: 32.0,
        cy: 32.0,
    }
}

/// A folder with two recordings (the light one's maps are 16×8, the other's
/// 8×4 and darker), calibrations and a key file.
fn folder() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(
        d.join("light.rhorec"),
        recording(
            Calibration::pinhole(4, 2, 4.0, 4.0, 2.0, 1.0),
            (16, 8),
            2.0,
            FRAMES,
        ),
    )
    .unwrap();
    std::fs::write(
        d.join("obs.rhorec"),
        recording(recorded_obs(), (8, 4), 0.5, FRAMES),
    )
    .unwrap();
    let json = |c: &Calibration| serde_json::to_string(c).unwrap();
    std::fs::write(d.join("obs.json"), json(&rig_obs())).unwrap();
    std::fs::write(
        d.join("big.json"),
        json(&Calibration::pinhole(16, 12, 14.0, 14.0, 8.0, 6.0)),
    )
    .unwrap();
    std::fs::write(d.join("fisheye.json"), json(&fisheye())).unwrap();
    std::fs::write(d.join("broken.json"), "{ \"model\": ").unwrap();
    dir
}

/// The two replayed cameras, the observation one calibrated by the rig.
const GOOD: &str = r#"
format = "rhocap-rig/1"

[[cameras]]
source = "replay:light.rhorec"
role = "light"

[[cameras]]
source = "replay:obs.rhorec"
role = "observation"
calibration = "obs.json"
"#;

/// A device light camera, everything it needs, and a device observation camera.
const DEVICES: &str = r#"
format = "rhocap-rig/1"

[[cameras]]
source = "v4l2:/dev/video0"
role = "light"
pixel_format = "Y12"
calibration = "fisheye.json"
response = "log:12:0.001:1e9"
world_from_camera = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
fov_deg = 190
exposure = { mode = "per-frame", gain = 1.5 }

[[cameras]]
source = "aravis:fake"
role = "observation"
pixel_format = "Mono12"
calibration = "obs.json"
response = "linear:12:64:1"
exposure = { mode = "fixed", exposure_micros = 10000, gain = 2 }
"#;

fn write_rig(dir: &Path, text: &str) -> std::path::PathBuf {
    let path = dir.join("rig.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// `text` is refused, naming `rig.toml`, the field and the reason.
fn check(dir: &Path, text: &str, field: &str, reason: &str) {
    let path = write_rig(dir, text);
    let e = match Rig::load(&path) {
        Ok(_) => panic!("accepted; expected {field}: {reason}\n{text}"),
        Err(e) => e,
    };
    assert_eq!(e.field, field, "{e}\n{text}");
    let message = e.to_string();
    let prefix = if field.is_empty() {
        format!("{}: ", path.display())
    } else {
        format!("{}: {field}: ", path.display())
    };
    assert!(message.starts_with(&prefix), "{message}\nexpected {prefix}");
    assert!(message.contains(reason), "{message}\nexpected …{reason}…");
}

/// `DEVICES` with one line replaced.
fn devices_with(from: &str, to: &str) -> String {
    assert!(DEVICES.contains(from), "{from}");
    DEVICES.replacen(from, to, 1)
}

/// `GOOD` with a top-level key (before the tables, where TOML puts it).
fn top_level(line: &str) -> String {
    good_with(
        "format = \"rhocap-rig/1\"\n",
        &format!("format = \"rhocap-rig/1\"\n{line}\n"),
    )
}

fn good_with(from: &str, to: &str) -> String {
    assert!(GOOD.contains(from), "{from}");
    GOOD.replacen(from, to, 1)
}

#[test]
fn every_bad_field_is_named_with_the_file() {
    let dir = folder();
    let d = dir.path();
    let cases: Vec<(String, &str, &str)> = vec![
        (
            GOOD.replace("rhocap-rig/1", "rhocap-rig/2"),
            "format",
            "\"rhocap-rig/2\" is not a format this agent reads (it reads \"rhocap-rig/1\")",
        ),
        (
            GOOD.replace("format = \"rhocap-rig/1\"", ""),
            "format",
            "missing",
        ),
        (
            GOOD.replace("format = \"rhocap-rig/1\"", "format = 1"),
            "format",
            "found an integer",
        ),
        (top_level("camras = 1"), "camras", "unknown field"),
        ("format = \"rhocap-rig/1\"\n".into(), "cameras", "missing"),
        (
            "format = \"rhocap-rig/1\"\ncameras = []\n".into(),
            "cameras",
            "empty",
        ),
        (
            GOOD.replace("[[cameras]]\nsource", "[[cameras]]\nsorce"),
            "cameras[0].sorce",
            "unknown field",
        ),
        (
            good_with("replay:light.rhorec", "usb:/dev/x"),
            "cameras[0].source",
            "expected replay:FILE",
        ),
        (
            good_with("replay:light.rhorec", "replay:gone.rhorec"),
            "cameras[0].source",
            "gone.rhorec: no such file",
        ),
        (
            good_with("role = \"light\"", "role = \"sun\""),
            "cameras[0].role",
            "\"sun\": expected \"light\" or \"observation\"",
        ),
        (
            good_with("role = \"light\"", ""),
            "cameras[0].role",
            "missing",
        ),
        (
            good_with("role = \"light\"", "role = \"observation\""),
            "cameras[1].role",
            "cameras[0] is the observation camera already",
        ),
        (
            good_with("obs.json", "nope.json"),
            "cameras[1].calibration",
            "nope.json: no such file",
        ),
        (
            good_with("obs.json", "broken.json"),
            "cameras[1].calibration",
            "not a calibration",
        ),
        (
            good_with("calibration = \"obs.json\"", "calibration = 3"),
            "cameras[1].calibration",
            "expected a string, found an integer",
        ),
        (
            good_with(
                "role = \"light\"",
                "role = \"light\"\nexposure = { mode = \"fixed\", exposure_micros = 100 }",
            ),
            "cameras[0].exposure",
            "radiance already",
        ),
        (
            good_with(
                "role = \"observation\"",
                "role = \"observation\"\nresponse = \"linear:8:0:1\"",
            ),
            "cameras[1].response",
            "radiance already",
        ),
        (
            good_with(
                "role = \"observation\"",
                "role = \"observation\"\npixel_format = \"Mono8\"",
            ),
            "cameras[1].pixel_format",
            "radiance already",
        ),
        (
            good_with("role = \"light\"", "role = \"light\"\nfov_deg = 190"),
            "cameras[0].fov_deg",
            "lat-long maps already",
        ),
        (
            good_with(
                "role = \"observation\"",
                "role = \"observation\"\nfov_deg = 190",
            ),
            "cameras[1].fov_deg",
            "only the light camera",
        ),
        (
            devices_with("calibration = \"obs.json\"\n", ""),
            "cameras[1].calibration",
            "a device camera needs its calibration",
        ),
        (
            devices_with("response = \"linear:12:64:1\"\n", ""),
            "cameras[1].response",
            "missing",
        ),
        (
            devices_with("linear:12:64:1", "linear:12:64"),
            "cameras[1].response",
            "expected log:BITS:MIN:MAX",
        ),
        (
            devices_with("mode = \"fixed\"", "mode = \"auto\""),
            "cameras[1].exposure.mode",
            "\"auto\": expected \"fixed\" or \"per-frame\"",
        ),
        (
            devices_with("exposure_micros = 10000, ", ""),
            "cameras[1].exposure.exposure_micros",
            "missing",
        ),
        (
            devices_with("gain = 2", "gain = -2"),
            "cameras[1].exposure.gain",
            "-2: must be positive",
        ),
        (
            devices_with("gain = 2", "gain = 2, iso = 100"),
            "cameras[1].exposure.iso",
            "unknown field",
        ),
        (
            devices_with("gain = 1.5", "gain_unit = \"percent\""),
            "cameras[0].exposure.gain_unit",
            "expected \"db\" or \"factor\"",
        ),
        (
            devices_with(
                "exposure = { mode = \"fixed\", exposure_micros = 10000, gain = 2 }",
                "exposure = \"auto\"",
            ),
            "cameras[1].exposure",
            "expected a table",
        ),
        (
            devices_with("[0, 1, 0]]", "[0, 2, 0]]"),
            "cameras[0].world_from_camera",
            "is not a rotation",
        ),
        (
            devices_with(
                "[[1, 0, 0], [0, 0, -1], [0, 1, 0]]",
                "[[1, 0, 0], [0, 0, -1]]",
            ),
            "cameras[0].world_from_camera",
            "expected 3 rows of 3 numbers",
        ),
        (
            devices_with(
                "fov_deg = 190",
                "fov_deg = 190\nworld_from_camera_axis_angle = [1, 0, 0, 90]",
            ),
            "cameras[0].world_from_camera_axis_angle",
            "not both",
        ),
        (
            devices_with(
                "world_from_camera = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]",
                "world_from_camera_axis_angle = [0, 0, 0, 90]",
            ),
            "cameras[0].world_from_camera_axis_angle",
            "the axis must not be zero",
        ),
        (
            devices_with(
                "world_from_camera = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]\n",
                "",
            ),
            "cameras[0].world_from_camera",
            "missing",
        ),
        (
            devices_with("fov_deg = 190\n", ""),
            "cameras[0].fov_deg",
            "missing",
        ),
        (
            devices_with("fov_deg = 190", "fov_deg = 0"),
            "cameras[0].fov_deg",
            "above 0 and at most 360",
        ),
        (
            devices_with("fov_deg = 190", "fov_deg = \"wide\""),
            "cameras[0].fov_deg",
            "expected a number, found a string",
        ),
        (
            devices_with("pixel_format = \"Y12\"", "pixel_format = \"MJPG\""),
            "cameras[0].pixel_format",
            "expected a V4L2 fourcc",
        ),
        (
            top_level("markers = \"markers.json\""),
            "markers",
            "cannot read",
        ),
        (
            format!("{GOOD}\n[link]\ntcp = \"127.0.0.1:9\"\nserial = \"/dev/ttyUSB0\"\n"),
            "link.serial",
            "not both",
        ),
        (
            format!("{GOOD}\n[link]\nkey = \"link.key\"\n"),
            "link",
            "name the host",
        ),
        (
            format!("{GOOD}\n[link]\ntcp = \"127.0.0.1:9\"\nkey = \"link.key\"\n"),
            "link.key",
            "link.key",
        ),
        (
            format!("{GOOD}\n[link]\ntcp = \"127.0.0.1:9\"\nbaud = 9600\n"),
            "link.baud",
            "only with link.serial",
        ),
        (format!("{GOOD}\n[[cameras]\n"), "", "not TOML"),
    ];
    for (text, field, reason) in &cases {
        check(d, text, field, reason);
    }
}

#[test]
fn a_device_rig_reads_with_each_cameras_own_settings() {
    let dir = folder();
    let rig = Rig::load(&write_rig(dir.path(), DEVICES)).unwrap();
    let [light, obs] = &rig.cameras[..] else {
        panic!("{:?}", rig.cameras)
    };
    assert_eq!(
        (light.role, obs.role),
        (CameraRole::Light, CameraRole::Observation)
    );
    // Relative paths are the rig's folder's.
    assert_eq!(
        light.calibration.as_ref().unwrap().0,
        dir.path().join("fisheye.json")
    );
    assert_eq!(obs.calibration.as_ref().unwrap().1, rig_obs());
    assert_eq!(
        light.exposure,
        Some(ExposureSetting::PerFrame {
            gain_unit: GainUnit::Decibel,
            gain: 1.5
        })
    );
    assert_eq!(
        obs.exposure,
        Some(ExposureSetting::Fixed(FrameExposure {
            exposure_micros: 10_000.0,
            gain: 2.0
        }))
    );
    // The light camera's placement goes out with its calibration.
    let info = light.camera_info();
    let w = info.calibration.unwrap().world_from_camera().unwrap();
    let axis = w.transform_vector3(glam::DVec3::NEG_Z);
    assert!(
        (axis - glam::DVec3::new(0.0, 1.0, 0.0)).length() < 1e-12,
        "{axis}"
    );
    assert!(
        obs.camera_info()
            .calibration
            .unwrap()
            .world_from_camera_rows
            .is_none()
    );
    // The field of view replaces the fixed 95° from the axis.
    let o = rig.light_options(256);
    assert!((o.half_fov_radians - 95f64.to_radians()).abs() < 1e-12);
    let o = Rig::load(&write_rig(
        dir.path(),
        &devices_with("fov_deg = 190", "fov_deg = 120"),
    ))
    .unwrap()
    .light_options(256);
    assert!((o.half_fov_radians - 60f64.to_radians()).abs() < 1e-12);
    // The axis-angle form gives the same rotation as the matrix.
    let aa = Rig::load(&write_rig(
        dir.path(),
        &devices_with(
            "world_from_camera = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]",
            "world_from_camera_axis_angle = [1, 0, 0, 90]",
        ),
    ))
    .unwrap();
    let d = aa.cameras[0].world_from_camera.unwrap() - light.world_from_camera.unwrap();
    assert!(d.to_cols_array().iter().all(|x| x.abs() < 1e-12), "{d:?}");
}

#[test]
fn a_rig_of_two_replays_streams_each_cameras_own_frames_and_calibration() {
    let dir = folder();
    let rig = Rig::load(&write_rig(dir.path(), GOOD)).unwrap();
    let source = rig.open(Pace::AsFastAsPossible).unwrap();
    let mut t = MemoryTransport::default();
    // Queues longer than the replay: the replay runs as fast as it reads,
    // and nothing may be shed however the threads are scheduled.
    let options = StreamOptions {
        limits: QueueLimits {
            max_observation_frames: 4 * FRAMES as usize,
            max_light_frames: 4 * FRAMES as usize,
            ..QueueLimits::default()
        },
        ..StreamOptions::default()
    };
    let summary = stream(source, &mut t, &options, &AtomicBool::new(false)).unwrap();
    assert!(summary.source_error.is_none(), "{:?}", summary.source_error);
    let bytes = t.with(|s| s.connections[0].clone());
    let mut dec = FrameDecoder::new(64 << 20);
    let (mut calibrations, mut light, mut obs, mut poses) = (Vec::new(), 0, 0, 0);
    dec.push(&bytes, |f| {
        match decode_envelope(f.unwrap()).unwrap().message {
            Message::CalibrationV1(c) => calibrations.push(c),
            Message::EnvironmentFrameV1(e) => {
                // The light recording's maps (16×8, radiance 2), not the other's.
                assert_eq!((e.width, e.height), (16, 8));
                assert_eq!(e.pixels.to_radiance(e.exposure_scale)[0], 2.0);
                light += 1;
            }
            Message::ObservationFrameV1(o) => {
                assert_eq!((o.width, o.height), (8, 6));
                assert_eq!(o.pixels.to_radiance(o.exposure_scale)[0], 0.5);
                obs += 1;
            }
            Message::PoseV1(_) => poses += 1,
            _ => {}
        }
    });
    // The observation camera's calibration is the rig's, not the recording's.
    assert_eq!(
        calibrations,
        vec![CalibrationV1 {
            camera: CameraRole::Observation,
            calibration: rig_obs(),
            world_from_camera_rows: None,
        }]
    );
    assert_eq!((light, obs, poses), (FRAMES, FRAMES, FRAMES));
}

fn agent(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_rhocap-agent"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn check_reports_a_good_replay_rig_and_exits_zero() {
    let dir = folder();
    let rig = write_rig(dir.path(), GOOD);
    let out = agent(&["check", "--rig", rig.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for line in [
        "cameras[0]: light camera, replay:",
        "cameras[1]: observation camera, replay:",
        "16×8 lat-long map",
        "8×6, as the calibration",
        "every camera is ready",
    ] {
        assert!(stdout.contains(line), "no {line:?} in\n{stdout}");
    }
    assert!(!stdout.contains("WRONG"), "{stdout}");
}

#[test]
fn check_names_a_calibration_whose_size_is_not_the_frames() {
    let dir = folder();
    let rig = write_rig(dir.path(), &good_with("obs.json", "big.json"));
    let out = agent(&["check", "--rig", rig.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stdout}\n{stderr}");
    let wrong = format!("{}: cameras[1].calibration: ", rig.display());
    let line = stdout
        .lines()
        .find(|l| l.contains("WRONG"))
        .unwrap_or_else(|| panic!("no problem in\n{stdout}"));
    assert!(
        line.contains(&wrong) && line.contains("16×12, but the frames are 8×6"),
        "{line}"
    );
    assert_eq!(stdout.matches("WRONG").count(), 1, "{stdout}");
    assert!(stderr.contains("1 problem"), "{stderr}");
}

#[test]
fn check_refuses_a_bad_rig_file_by_field() {
    let dir = folder();
    let rig = write_rig(dir.path(), &good_with("obs.json", "nope.json"));
    let out = agent(&["check", "--rig", rig.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!("{}: cameras[1].calibration: ", rig.display()))
            && stderr.contains("no such file"),
        "{stderr}"
    );
}

#[test]
fn stream_refuses_a_flag_the_rig_also_says() {
    let dir = folder();
    let rig = write_rig(
        dir.path(),
        &format!("{GOOD}\n[link]\ntcp = \"127.0.0.1:9\"\n"),
    );
    let rig = rig.to_str().unwrap();
    // Per-camera flags never go with a rig (clap refuses, exit 2).
    for flags in [
        &["--source", "replay:x.rhorec"][..],
        &["--calibration", "obs.json"],
        &["--response", "linear:8:0:1"],
        &["--role", "light"],
        &["--pixel-format", "Mono8"],
    ] {
        let mut args = vec!["stream", "--rig", rig];
        args.extend_from_slice(flags);
        let out = agent(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flags:?}: {stderr}");
        assert!(
            stderr.contains("cannot be used with"),
            "{flags:?}: {stderr}"
        );
    }
    // The link, when the rig names it.
    let out = agent(&["stream", "--rig", rig, "--tcp", "127.0.0.1:9"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("--tcp: the rig file") && stderr.contains("names the link"),
        "{stderr}"
    );
}
