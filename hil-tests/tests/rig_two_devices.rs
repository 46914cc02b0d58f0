//! A whole rig of GenICam devices, hardware in the loop: two GigE Vision
//! cameras on loopback (`rhocap-gige-scene`, Aravis's GigE Vision fake
//! filling its frames from a recording), the observation camera on
//! 127.0.0.1 filming the checker chart with its AprilTags, the light
//! camera on 127.0.0.2 filming the recording's environment through a 200°
//! fisheye tilted like the chart. A rig file names both (`aravis:`
//! sources, RGB12, calibrations, the log response, the light camera's
//! placement and field, the marker layout); `rhocap-agent stream --rig`
//! grabs both through Aravis, reparametrises the fisheye into lat-long
//! maps, tracks the markers for every pose and streams to the real
//! `rhocap live`: no recording in the agent at all.
//!
//! Both cameras stamp frames with the machine's clock, as two
//! PTP-synchronised cameras of a rig do, and the environment is static, so
//! which light frame an observation is paired with does not matter and
//! nothing here depends on how the two streams interleave. The cameras
//! film on after their take (the last frame again); the test waits until
//! the host has fused as many frames as the take has, then stops the
//! agent, and counts what arrived: GVSP is UDP, and a frame a loaded
//! machine loses is named by the agent and replaced by a later one.
//!
//! Needs the binaries built with Aravis in target/devices (see
//! `device_binary`; scripts/test.sh builds them).

mod common;

use common::rig::{self, RigRun, fused, stream_rig};
use common::*;
use glam::{DMat3, DVec3};
use rhocap_hil_tests::{Running, device_binary, fisheye};
use rhocap_shared::camera::{Calibration, CameraModel};
use rhocap_shared::envmap;
use rhocap_shared::wire::{CameraRole, EnvironmentFrameV1, Message};
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Frames in the take (each camera's).
const FRAMES: usize = 12;
/// Both cameras' rate: low enough that a loaded 2-core machine keeps up
/// with marker tracking and the CPU reconstruction.
const FPS: &str = "5";
/// The light camera's rotation in the world, as the rig file says it: its
/// axis (−z) along the chart's normal, 30° from straight up towards +z.
const LIGHT_AXIS_ANGLE: [f64; 4] = [1.0, 0.0, 0.0, 120.0];
/// Its lens: 200°, so it sees the chart's whole hemisphere and 10° more.
const LIGHT_FOV_DEG: f64 = 200.0;
/// The agent's lat-long maps (its default width); the recording's are
/// 128×64, so a light frame of this size is the agent's reparam's.
const LAT_LONG: (u32, u32) = (256, 128);
const MINUTE_MICROS: u64 = 60_000_000;

/// A 400×400 equidistant fisheye with a little distortion, the 200°
/// circle (r ≈ 190 px) inside the frame.
fn light_calibration() -> Calibration {
    Calibration {
        model: CameraModel::OpenCvFisheye {
            k1: -0.01,
            k2: 0.001,
            k3: 0.0,
            k4: 0.0,
        },
        width: 400,
        height: 400,
        fl_x: 111.0,
        fl_y: 111.0,
        cx: 200.0,
        cy: 200.0,
    }
}

fn world_from_light_camera() -> DMat3 {
    let [x, y, z, degrees] = LIGHT_AXIS_ANGLE;
    DMat3::from_axis_angle(DVec3::new(x, y, z).normalize(), degrees.to_radians())
}

/// The recording's observation calibration and its first environment
/// frame (the environment is static: every frame is this one).
fn recorded_camera_and_environment(rec: &Path) -> (Calibration, EnvironmentFrameV1) {
    let (mut calibration, mut environment) = (None, None);
    for m in rhocap_hil_tests::recorded_messages(rec) {
        match m {
            Message::CalibrationV1(c) if c.camera == CameraRole::Observation => {
                calibration.get_or_insert(c.calibration);
            }
            Message::EnvironmentFrameV1(e) => {
                environment.get_or_insert(e);
            }
            _ => {}
        }
    }
    (
        calibration.expect("the recording has the observation camera's calibration"),
        environment.expect("the recording has environment frames"),
    )
}

fn write_json(path: &Path, calibration: &Calibration) {
    std::fs::write(path, serde_json::to_string(calibration).unwrap()).unwrap();
}

/// `rhocap-gige-scene` serving the take (`extra`: address, role).
fn serve(s: &Scene, extra: &[&OsStr]) -> Running {
    rig::serve(&s.rec, FRAMES, FPS, extra)
}

/// The rig, the light camera placed as the fake films it.
fn write_rig(dir: &Path, markers: &Path) -> PathBuf {
    let path = dir.join("rig.toml");
    let text = rig::rig_text(markers, Some(LIGHT_AXIS_ANGLE), LIGHT_FOV_DEG, None);
    std::fs::write(&path, text).unwrap();
    path
}

/// Which lat-long texels the light camera sees: within half its field of
/// its axis and imaged inside the frame (what the agent's reparam masks).
fn expected_mask(camera: &Calibration, world_from_camera: DMat3) -> Vec<bool> {
    let (w, h) = LAT_LONG;
    let cos_limit = (LIGHT_FOV_DEG / 2.0).to_radians().cos();
    let (iw, ih) = (camera.width as f64, camera.height as f64);
    let mut mask = Vec::new();
    for row in 0..h {
        for col in 0..w {
            let d = world_from_camera.transpose() * envmap::texel_direction(col, row, w, h);
            mask.push(
                -d.z >= cos_limit
                    && camera.project(d).is_some_and(|p| {
                        p.x >= 0.5 && p.y >= 0.5 && p.x <= iw - 0.5 && p.y <= ih - 0.5
                    }),
            );
        }
    }
    mask
}

/// How a received lat-long map compares with the recorded environment
/// inside its mask: (Σ received / Σ recorded, weighted by solid angle; the
/// median relative difference per texel).
fn against_recorded(got: &EnvironmentFrameV1, recorded: &EnvironmentFrameV1) -> (f64, f64) {
    let want = recorded.pixels.to_radiance(recorded.exposure_scale);
    let have = got.pixels.to_radiance(got.exposure_scale);
    let (mut sum_got, mut sum_want, mut relative) = (0.0, 0.0, Vec::new());
    for row in 0..got.height {
        let solid_angle = envmap::texel_solid_angle(row, got.width, got.height);
        for col in 0..got.width {
            if !got.is_texel_valid(col, row) {
                continue;
            }
            let i = (row * got.width + col) as usize * 3;
            let d = envmap::texel_direction(col, row, got.width, got.height);
            let w = fisheye::sample(&want, recorded.width, recorded.height, d);
            let g: f64 = have[i..i + 3].iter().map(|v| *v as f64).sum();
            let w: f64 = w.iter().map(|v| *v as f64).sum();
            sum_got += g * solid_angle;
            sum_want += w * solid_angle;
            relative.push((g - w).abs() / w.max(1e-6));
        }
    }
    relative.sort_by(f64::total_cmp);
    (sum_got / sum_want, relative[relative.len() / 2])
}

#[test]
fn two_genicam_cameras_of_a_rig_file_stream_through_the_agent_into_an_atlas() {
    let t0 = Instant::now();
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
            "--env-turns",
            "0",
        ],
    );
    let (observation_camera, recorded_env) = recorded_camera_and_environment(&s.rec);
    let light_camera = light_calibration();
    write_json(&s.dir.join("observation-camera.json"), &observation_camera);
    let light_json = s.dir.join("light-camera.json");
    write_json(&light_json, &light_camera);
    let rig = write_rig(&s.dir, &s.cap.join("markers.json"));

    let observation = serve(&s, &[]);
    let axis_angle = LIGHT_AXIS_ANGLE.map(|v| v.to_string()).join(",");
    let fov = LIGHT_FOV_DEG.to_string();
    let light = serve(
        &s,
        &[
            "--address".as_ref(),
            "127.0.0.2".as_ref(),
            "--light".as_ref(),
            light_json.as_os_str(),
            "--world-from-camera-axis-angle".as_ref(),
            axis_angle.as_ref(),
            "--fov-deg".as_ref(),
            fov.as_ref(),
        ],
    );

    let (out, got) = (s.dir.join("live"), s.dir.join("got.rhorec"));
    let mut host_args = live_args(&s, &out);
    host_args.extend(["--record".into(), got.clone().into()]);
    let RigRun {
        host_stdout: stdout,
        host_err,
        agent_err,
        started_micros,
        stopped_micros,
    } = stream_rig(&rig, &s.mesh, &host_args, FRAMES);

    // Both cameras from their devices, nothing from a recording.
    assert!(
        agent_err.contains(
            "streaming merge(aravis:127.0.0.2 (Light camera) + aravis:127.0.0.1 (Observation camera))"
        ) && !agent_err.contains("replay:"),
        "{agent_err}"
    );
    // Frames a loaded machine lost on the way (GVSP is UDP), as the agent
    // names them: reported, not asserted on.
    let losses: Vec<&str> = agent_err
        .lines()
        .filter(|l| l.contains("arrived damaged") || l.contains("never arrived"))
        .collect();
    // An observation before the light camera's first frame has nothing to
    // pair with: the one rejection a start can cause.
    let report = json(&out.join("report.json"));
    let rejections = report["frames_rejected"].as_array().unwrap();
    assert!(
        rejections.iter().all(|r| r["reason"]
            .as_str()
            .unwrap()
            .contains("no environment frame at or before it")),
        "{rejections:?}"
    );
    let fused_frames = report["frames_read"].as_u64().unwrap() as usize;
    assert!(
        fused_frames >= FRAMES && fused_frames == fused(&host_err),
        "{fused_frames} frames read\n{host_err}"
    );
    assert!(
        stdout.contains(&format!(
            "{fused_frames} frames read, {} rejected",
            rejections.len()
        )),
        "{stdout}"
    );
    assert!(stdout.contains("ended: the agent said goodbye"), "{stdout}");

    // Every pose is the tracker's (the recording's have no markers).
    let poses = poses_in(&got);
    let (frames, half_float_frames) = code_frames_in(&got);
    assert_eq!(half_float_frames, 0);
    assert_eq!(poses.len(), frames.len());
    assert!(
        poses
            .iter()
            .all(|p| p.markers_used >= 3 && p.reprojection_error_px > 0.0),
        "{poses:?}"
    );

    // Every light frame the host got is the agent's reparam of the light
    // device's fisheye: the agent's lat-long size (not the recording's
    // 128×64), masked as the lens's field through the calibration and
    // placement, stamped by the camera's clock during this run, as many as
    // the agent sent, and holding the recorded environment where it sees.
    let light_frames: Vec<EnvironmentFrameV1> = rhocap_hil_tests::recorded_messages(&got)
        .into_iter()
        .filter_map(|m| match m {
            Message::EnvironmentFrameV1(e) => Some(e),
            _ => None,
        })
        .collect();
    let (captured, superseded) = light_frame_counts(&agent_err);
    assert!(
        !light_frames.is_empty() && light_frames.len() == captured - superseded,
        "{} light frames in the host's recording; the agent: {captured} captured, {superseded} superseded",
        light_frames.len()
    );
    let mask = expected_mask(&light_camera, world_from_light_camera());
    let seen_share = mask.iter().filter(|&&v| v).count() as f64 / mask.len() as f64;
    let mut worst = (1.0f64, 0.0f64);
    for e in &light_frames {
        assert_eq!(
            (e.width, e.height),
            LAT_LONG,
            "light frame {}",
            e.frame_index
        );
        let valid: Vec<bool> = (0..e.height)
            .flat_map(|r| (0..e.width).map(move |c| (c, r)))
            .map(|(c, r)| e.is_texel_valid(c, r))
            .collect();
        assert!(
            e.valid_mask.is_some() && valid == mask,
            "light frame {}: not masked as the lens's field",
            e.frame_index
        );
        // Within a minute of this run (the recording's times are 0 to
        // 2.2 s); the margin is for the clock being set meanwhile.
        assert!(
            (started_micros - MINUTE_MICROS..=stopped_micros + MINUTE_MICROS)
                .contains(&e.capture_time_micros),
            "light frame {} at {} µs: not filmed during this run ({started_micros}..{stopped_micros})",
            e.frame_index,
            e.capture_time_micros
        );
        let (ratio, median) = against_recorded(e, &recorded_env);
        if (ratio - 1.0).abs() > (worst.0 - 1.0).abs() {
            worst.0 = ratio;
        }
        worst.1 = worst.1.max(median);
    }

    let (mae, coverage) = accuracy(&out, &s.cap);
    // Offline from what the host received: the same atlas.
    let replayed = s.dir.join("replayed");
    rhocap_hil_tests::run(
        "rhocap",
        rhocap_hil_tests::args![
            "reconstruct",
            got,
            "--mesh",
            s.mesh,
            "--out",
            replayed,
            "--backend",
            "cpu",
            "--atlas-size",
            "64"
        ],
        true,
    );
    let difference = albedo_difference(&out, &replayed);

    // The rig checked while both cameras film on: both fine.
    let check = std::process::Command::new(device_binary("rhocap-agent"))
        .args(["check", "--rig"])
        .arg(&rig)
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&check.stdout);
    assert!(
        check.status.success()
            && report.contains("cameras[0]: light camera, aravis:127.0.0.2")
            && report.contains("cameras[1]: observation camera, aravis:127.0.0.1")
            && report.contains("looks along world (0.000, 0.866, 0.500)")
            && report.contains("every camera is ready")
            && !report.contains("WRONG"),
        "{report}\n{}",
        String::from_utf8_lossy(&check.stderr)
    );
    assert!(
        report.contains(&format!(
            "{LIGHT_FOV_DEG}°: the lat-long map sees {:.1} % of the sphere",
            seen_share * 100.0
        )),
        "{report}"
    );
    drop((observation, light));

    eprintln!(
        "two GenICam devices: {} frames fused ({} rejected), {} light frames; \
         MAE {mae:.5}, coverage {coverage:.4}; offline from the host's recording: mean |Δρ| {difference:.1e}; \
         light frames against the recorded environment: energy ×{:.4}, median |Δ| {:.2} %; {:.1} s",
        fused_frames,
        rejections.len(),
        light_frames.len(),
        worst.0,
        worst.1 * 100.0,
        t0.elapsed().as_secs_f64()
    );
    for l in &losses {
        eprintln!("  lost on the way: {l}");
    }
    assert!(
        mae < MAX_MAE && coverage > 0.99,
        "MAE {mae}, coverage {coverage}"
    );
    assert!(
        difference < 1e-6,
        "mean |Δρ| {difference} between live and offline"
    );
    assert!(
        // Measured ×0.9998 and 0.06 %: the codes' half step (0.34 %) and
        // two bilinear resamplings.
        (worst.0 - 1.0).abs() < 0.01 && worst.1 < 0.01,
        "light frames against the recorded environment: energy ×{}, median relative difference {}",
        worst.0,
        worst.1
    );
}

/// The agent's "light frames: N captured, S superseded".
fn light_frame_counts(agent_err: &str) -> (usize, usize) {
    let numbers = agent_err
        .lines()
        .find_map(|l| l.split_once("light frames: ")?.1.split_once(" superseded"))
        .map(|(counts, _)| {
            counts
                .split(|c: char| !c.is_ascii_digit())
                .filter(|n| !n.is_empty())
                .map(|n| n.parse::<usize>().unwrap())
                .collect::<Vec<_>>()
        });
    match numbers.as_deref() {
        Some([captured, superseded]) => (*captured, *superseded),
        _ => panic!("no light frame counts in:\n{agent_err}"),
    }
}
