//! The whole rig from its own images, hardware in the loop: nothing the
//! test knows about the cameras reaches the agent or the host except
//! through the calibration commands (issue 14's end-to-end synthetic rig).
//!
//! - **The cameras**, two GigE Vision fakes (`rhocap-gige-scene`) on
//!   loopback: the observation camera (640×480) on auto-exposure (each
//!   frame at ×2, ×0.5 or ×2 of the reference exposure, and 6, 0 or 3 dB
//!   of gain) and reading 1.3×
//!   the light camera's radiance; the light camera an 800×800 200°
//!   `OPENCV_FISHEYE` with distortion, tilted 30° from straight up.
//! - **Step 1, intrinsics:** 20 rendered images of an AprilTag board for
//!   each camera through its true lens → `rhocap-agent calibrate
//!   intrinsics` (OPENCV for the observation camera, OPENCV_FISHEYE for the
//!   light camera) → the rig's calibration files.
//! - **Step 4, placement:** three images of a marker sheet held in the
//!   world's frame in front of the light camera → `rhocap-agent calibrate
//!   placement --rig` writes its rotation into the rig file.
//! - **Step 6, radiometric match:** the ColorChecker filmed through the
//!   rig into `rhocap live --record` → `rhocap calibrate-gain` of that
//!   recording with the chart's mesh and patch layout → gain.json.
//! - **Step 7:** a concave object with its markers filmed through the same
//!   rig into `rhocap live --gain gain.json` → the atlas, checked against
//!   the truth with the foundation's threshold.
//!
//! The fakes render with the true lenses and placement; the agent and the
//! host see only the calibrated ones. Each step's own bound is checked on
//! the way (focal lengths within 0.3 %, principal point within 0.5 px,
//! RMS ≤ 0.3 px, rotation within 0.2°, gain within 1 %).
//!
//! Why 2 fps for the observation camera: the agent reads a frame's
//! exposure from the device after the frame arrives, and it must do so
//! before the fake sets the next frame's (see genicam.rs's auto-exposure
//! test). Timing-free otherwise: the take is counted by what the host
//! fused, and the environment is static, so which light frame an
//! observation pairs with does not matter.

mod common;

use common::rig::{RigRun, serve, stream_rig};
use common::*;
use glam::{DMat3, DMat4, DQuat, DVec3};
use rhocap_agent::calibrate::board::grid_layout;
use rhocap_agent::calibrate::file::read_calibration;
use rhocap_agent::calibrate::image::write_gray_png;
use rhocap_agent::calibrate::synthetic::{PoseSampler, board_poses, render_markers, render_view};
use rhocap_agent::calibrate::{Intrinsics, LensModel};
use rhocap_agent::pose::layout::MarkerLayout;
use rhocap_agent::rig::Rig;
use rhocap_hil_tests::{args, device_binary, run};
use rhocap_shared::camera::Calibration;
use rhocap_shared::wire::{CameraRole, Message};
use std::ffi::OsStr;
use std::path::{Path, PathBuf};

const FRAMES: usize = 12;
const OBSERVATION_FPS: &str = "2";
const LIGHT_FPS: &str = "5";
/// The observation camera against the light camera.
const GAIN: f64 = 1.3;
const EXPOSURES_MICROS: &str = "2000000,500000,2000000";
const GAINS_DB: &str = "6,0,3";
/// Where the light camera points: its axis (−z) 30° from straight up.
const LIGHT_AXIS_ANGLE: [f64; 4] = [1.0, 0.0, 0.0, 120.0];
const LIGHT_FOV_DEG: f64 = 200.0;
const LIGHT_SIZE: u32 = 800;
/// Board images per camera.
const VIEWS: usize = 20;

/// The light camera's true lens: equidistant with distortion, the 200°
/// circle (r ≈ 380 px) inside the frame.
fn light_lens() -> Intrinsics {
    Intrinsics {
        model: LensModel::OpenCvFisheye,
        fx: 222.0,
        fy: 221.5,
        cx: 401.0,
        cy: 398.5,
        distortion: [-0.01, 0.001, 0.0, 0.0],
    }
}

fn world_from_light_camera() -> DMat3 {
    let [x, y, z, degrees] = LIGHT_AXIS_ANGLE;
    DMat3::from_axis_angle(DVec3::new(x, y, z).normalize(), degrees.to_radians())
}

/// 7 × 5 tags of 5 cm every 6.5 cm, ids from 100 (none of the scenes').
fn board() -> MarkerLayout {
    grid_layout(7, 5, 100, 0.05, 0.065)
}

/// The recording's observation calibration: the synthesizer's pinhole.
fn recorded_camera(rec: &Path) -> Calibration {
    rhocap_hil_tests::recorded_messages(rec)
        .into_iter()
        .find_map(|m| match m {
            Message::CalibrationV1(c) if c.camera == CameraRole::Observation => Some(c.calibration),
            _ => None,
        })
        .expect("the recording has the observation camera's calibration")
}

/// Renders [`VIEWS`] images of the board through `lens` into `dir`.
fn shoot_board(dir: &Path, lens: &Intrinsics, width: u32, height: u32, sampler: &PoseSampler) {
    std::fs::create_dir_all(dir).unwrap();
    let layout = board();
    let truth = lens.calibration(width, height);
    for (i, pose) in board_poses(&truth, &layout, sampler, VIEWS, 7)
        .iter()
        .enumerate()
    {
        let codes = render_view(lens, width, height, &layout, pose);
        write_gray_png(
            &dir.join(format!("board{i:02}.png")),
            width,
            height,
            &codes,
            false,
        )
        .unwrap();
    }
}

fn agent(args: &[&OsStr]) -> (String, String) {
    let o = std::process::Command::new(device_binary("rhocap-agent"))
        .args(args)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    );
    assert!(
        o.status.success(),
        "rhocap-agent {args:?}:\n{stdout}\n{stderr}"
    );
    (stdout, stderr)
}

/// `rhocap-agent calibrate intrinsics` of `images` into `out`; checked
/// against the lens the images were rendered through.
fn calibrate_intrinsics(images: &Path, model: &str, out: &Path, truth: &Intrinsics) -> String {
    let layout = images.join("../board.json");
    std::fs::write(&layout, serde_json::to_string(&board()).unwrap()).unwrap();
    let (stdout, _) = agent(args![
        "calibrate",
        "intrinsics",
        "--layout",
        layout,
        "--model",
        model,
        "--out",
        out,
        "--images",
        images
    ]);
    let c = read_calibration(out).unwrap();
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
    let rms = file["calibration_report"]["rms_reprojection_px"]
        .as_f64()
        .unwrap();
    let line = format!(
        "{model}: fl_x {:.3} ({}), fl_y {:.3} ({}), cx {:.3} ({}), cy {:.3} ({}), RMS {rms:.3} px",
        c.fl_x, truth.fx, c.fl_y, truth.fy, c.cx, truth.cx, c.cy, truth.cy
    );
    assert!(
        (c.fl_x / truth.fx - 1.0).abs() < 0.003
            && (c.fl_y / truth.fy - 1.0).abs() < 0.003
            && (c.cx - truth.cx).abs() < 0.5
            && (c.cy - truth.cy).abs() < 0.5
            && rms <= 0.3,
        "{line}\n{stdout}"
    );
    line
}

/// A 3 × 2 sheet of 8 cm tags held in the world 0.35 m in front of the
/// light camera, facing it, and three images of it through the true lens.
fn shoot_placement_sheet(dir: &Path) -> PathBuf {
    let rotation = world_from_light_camera();
    let world_from_camera = DMat4::from_cols(
        rotation.x_axis.extend(0.0),
        rotation.y_axis.extend(0.0),
        rotation.z_axis.extend(0.0),
        DVec3::new(0.1, 0.6, -0.2).extend(1.0),
    );
    let world_from_sheet =
        world_from_camera * DMat4::from_translation(DVec3::new(0.03, -0.02, -0.35));
    let mut sheet = grid_layout(3, 2, 0, 0.08, 0.11);
    for m in &mut sheet.markers {
        m.world_from_marker_rows =
            rhocap_shared::pose::rows_from_mat4(&(world_from_sheet * m.world_from_marker()));
    }
    std::fs::write(
        dir.join("sheet.json"),
        serde_json::to_string(&sheet).unwrap(),
    )
    .unwrap();
    let images = dir.join("placement");
    std::fs::create_dir_all(&images).unwrap();
    let calibration = light_lens().calibration(LIGHT_SIZE, LIGHT_SIZE);
    let codes = render_markers(&calibration, &sheet, &world_from_camera);
    for i in 0..3 {
        write_gray_png(
            &images.join(format!("sheet{i}.png")),
            LIGHT_SIZE,
            LIGHT_SIZE,
            &codes,
            false,
        )
        .unwrap();
    }
    images
}

/// The rig as a new user writes it before step 4: both cameras, their
/// calibrated lenses, the observation camera's exposure read per frame,
/// the light camera's field but not yet where it points.
fn rig_text(markers: &Path) -> String {
    common::rig::rig_text(
        markers,
        None,
        LIGHT_FOV_DEG,
        Some(r#"{ mode = "per-frame", gain = 1.0 }"#),
    )
}

/// The two fakes filming scene `s` (the light camera through its true
/// lens and placement), streamed through `rig` into `rhocap live` with
/// `extra` host arguments, recorded; the host's recording.
fn film(s: &Scene, rig: &Path, light_lens_json: &Path, out: &Path, extra: &[&str]) -> PathBuf {
    let observation = serve(
        &s.rec,
        FRAMES,
        OBSERVATION_FPS,
        args![
            "--exposures-micros",
            EXPOSURES_MICROS,
            "--gains-db",
            GAINS_DB
        ],
    );
    let axis_angle = LIGHT_AXIS_ANGLE.map(|v| v.to_string()).join(",");
    let light = serve(
        &s.rec,
        FRAMES,
        LIGHT_FPS,
        args![
            "--address",
            "127.0.0.2",
            "--light",
            light_lens_json,
            "--world-from-camera-axis-angle",
            axis_angle,
            "--fov-deg",
            LIGHT_FOV_DEG.to_string()
        ],
    );
    let got = out.with_extension("rhorec");
    let mut host_args = live_args(s, out);
    host_args.extend(["--record".into(), got.clone().into()]);
    host_args.extend(extra.iter().map(Into::into));
    let RigRun {
        host_stdout,
        agent_err,
        ..
    } = stream_rig(rig, &s.mesh, &host_args, FRAMES);
    drop((observation, light));
    assert!(
        agent_err.contains(
            "streaming merge(aravis:127.0.0.2 (Light camera) + aravis:127.0.0.1 (Observation camera))"
        ),
        "{agent_err}"
    );
    assert!(
        host_stdout.contains("ended: the agent said goodbye"),
        "{host_stdout}"
    );
    got
}

fn angle_deg(a: DMat3, b: DMat3) -> f64 {
    DQuat::from_mat3(&a)
        .angle_between(DQuat::from_mat3(&b))
        .to_degrees()
}

#[test]
fn a_rig_calibrated_from_its_own_images_gives_an_absolute_atlas() {
    let t0 = std::time::Instant::now();
    let gain = GAIN.to_string();
    let rig_scene = |scene: &str, extra: &[&str]| {
        let mut a = vec![
            "--image-width",
            "640",
            "--image-height",
            "480",
            "--focal-px",
            "600",
            "--markers",
            "--env-turns",
            "0",
            "--observation-gain",
            &gain,
        ];
        a.extend(extra);
        Scene::new(scene, FRAMES as u32, &a)
    };
    let chart = rig_scene("checker", &[]);
    // Light does bounce between the object's parts.
    let object = rig_scene("concave", &["--interreflection"]);
    let d = &chart.dir;

    // Step 1: each camera's intrinsics from its own board images.
    let pinhole = recorded_camera(&chart.rec);
    let observation_lens = Intrinsics {
        model: LensModel::OpenCv,
        fx: pinhole.fl_x,
        fy: pinhole.fl_y,
        cx: pinhole.cx,
        cy: pinhole.cy,
        distortion: [0.0; 4],
    };
    shoot_board(
        &d.join("obs-shots"),
        &observation_lens,
        pinhole.width,
        pinhole.height,
        &PoseSampler::default(),
    );
    let obs_line = calibrate_intrinsics(
        &d.join("obs-shots"),
        "opencv",
        &d.join("observation-camera.json"),
        &observation_lens,
    );
    shoot_board(
        &d.join("light-shots"),
        &light_lens(),
        LIGHT_SIZE,
        LIGHT_SIZE,
        &PoseSampler {
            max_centre_angle: 1.0,
            distance_m: (0.25, 0.5),
            ..PoseSampler::default()
        },
    );
    let light_line = calibrate_intrinsics(
        &d.join("light-shots"),
        "opencv-fisheye",
        &d.join("light-camera.json"),
        &light_lens(),
    );
    // The fake light camera films through the true lens.
    let true_light = d.join("true-light-lens.json");
    std::fs::write(
        &true_light,
        serde_json::to_string(&light_lens().calibration(LIGHT_SIZE, LIGHT_SIZE)).unwrap(),
    )
    .unwrap();

    // Steps 3 and 4: the rig without a placement, then the placement.
    let rig = d.join("rig.toml");
    std::fs::write(&rig, rig_text(&chart.cap.join("markers.json"))).unwrap();
    let e = Rig::load(&rig).unwrap_err().to_string();
    assert!(e.contains("world_from_camera: missing"), "{e}");
    let sheet_images = shoot_placement_sheet(d);
    let (placement_out, _) = agent(args![
        "calibrate",
        "placement",
        "--rig",
        rig,
        "--layout",
        d.join("sheet.json"),
        "--images",
        sheet_images
    ]);
    let placed = Rig::load(&rig)
        .unwrap()
        .camera(CameraRole::Light)
        .unwrap()
        .world_from_camera
        .unwrap();
    let placement_deg = angle_deg(placed, world_from_light_camera());
    assert!(placement_deg < 0.2, "{placement_deg}°\n{placement_out}");

    // Step 6: the chart through the rig, and the gain from its recording.
    let chart_rec = film(&chart, &rig, &true_light, &d.join("chart"), &[]);
    let gain_json = d.join("gain.json");
    run(
        "rhocap",
        args![
            "calibrate-gain",
            chart_rec,
            "--mesh",
            chart.mesh,
            "--patch-layout",
            chart.cap.join("patches.json"),
            "--target",
            "colorchecker",
            "--backend",
            "cpu",
            "--atlas-size",
            "64",
            "--out",
            gain_json
        ],
        true,
    );
    let gain_file = json(&gain_json);
    let gains: Vec<f64> = (0..3)
        .map(|c| gain_file["gain"][c].as_f64().unwrap())
        .collect();

    // Step 7: the object through the same rig (its own table of markers),
    // with the gain.
    let object_rig = object.dir.join("rig.toml");
    let text = std::fs::read_to_string(&rig).unwrap().replace(
        &chart.cap.join("markers.json").display().to_string(),
        &object.cap.join("markers.json").display().to_string(),
    );
    std::fs::write(&object_rig, text).unwrap();
    for f in ["light-camera.json", "observation-camera.json"] {
        std::fs::copy(d.join(f), object.dir.join(f)).unwrap();
    }
    let out = object.dir.join("live");
    let got = film(
        &object,
        &object_rig,
        &true_light,
        &out,
        &["--gain", gain_json.to_str().unwrap()],
    );
    let (mae, coverage) = accuracy(&out, &object.cap);
    let report = json(&out.join("report.json"));
    // The same recording without the gain: what the match is worth.
    let unmatched = object.dir.join("unmatched");
    reconstruct_offline(&object, &got, &unmatched);
    let (unmatched_mae, _) = accuracy(&unmatched, &object.cap);

    eprintln!(
        "a rig from its own images, {:.1} s:\n  {obs_line}\n  {light_line}\n  placement {placement_deg:.3}° from the truth\n  \
         gain {:.4} {:.4} {:.4} (truth {GAIN})\n  object: MAE {mae:.4}, coverage {coverage:.3}; without the gain MAE {unmatched_mae:.4}",
        t0.elapsed().as_secs_f64(),
        gains[0],
        gains[1],
        gains[2],
    );
    for (c, g) in gains.iter().enumerate() {
        assert!((g / GAIN - 1.0).abs() < 0.01, "channel {c}: gain {g}");
    }
    assert_eq!(
        report["radiometry"]["rho"], "absolute",
        "{}",
        report["radiometry"]
    );
    assert!(
        mae < MAX_MAE && coverage > 0.85,
        "MAE {mae}, coverage {coverage}"
    );
    assert!(
        unmatched_mae > 2.0 * mae,
        "without the gain MAE {unmatched_mae}, with it {mae}"
    );
}
