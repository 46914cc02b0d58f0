//! `calibrate placement --rig` on rendered fisheye images of a table's
//! markers: the rig file that had no placement gets the light camera's
//! rotation, keeps its comments, and loads as `stream --rig` reads it.

use glam::{DMat3, DMat4, DQuat, DVec3};
use rhocap_agent::calibrate::board::grid_layout;
use rhocap_agent::calibrate::image::write_gray_png;
use rhocap_agent::calibrate::synthetic::render_markers;
use rhocap_agent::calibrate::{Intrinsics, LensModel};
use rhocap_agent::rig::Rig;
use rhocap_shared::wire::CameraRole;
use std::path::{Path, PathBuf};

fn agent(args: &[&dyn AsRef<std::ffi::OsStr>]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_rhocap-agent"))
        .args(args)
        .output()
        .expect("the agent runs")
}

fn rig_text(placement: &str) -> String {
    format!(
        r#"format = "rhocap-rig/1"
markers = "table.json"   # the markers the observation camera is tracked by

# The fisheye, looking down at the table for now.
[[cameras]]
source = "v4l2:/dev/video0"
role = "light"
pixel_format = "Y12"
calibration = "light.json"
response = "log:12:0.001:1e9"
{placement}fov_deg = 190
"#
    )
}

/// The rotation the images are rendered with.
fn truth() -> DMat3 {
    DMat3::from_rotation_z(0.7) * DMat3::from_rotation_x(0.4)
}

/// In `d`: the light camera's calibration (a 190° fisheye, 800 × 800),
/// the table's markers (3 × 2 tags of 8 cm) and three images of them from
/// 0.35 m above, rotated by [`truth`]; the images' folder.
fn scene(d: &Path) -> PathBuf {
    let camera = Intrinsics {
        model: LensModel::OpenCvFisheye,
        fx: 240.0,
        fy: 240.0,
        cx: 400.0,
        cy: 400.0,
        distortion: [0.02, -0.005, 1e-3, -1e-4],
    }
    .calibration(800, 800);
    std::fs::write(
        d.join("light.json"),
        serde_json::to_string(&camera).unwrap(),
    )
    .unwrap();
    let layout = grid_layout(3, 2, 0, 0.08, 0.11);
    std::fs::write(
        d.join("table.json"),
        serde_json::to_string(&layout).unwrap(),
    )
    .unwrap();
    let r = truth();
    let world_from_camera = DMat4::from_cols(
        r.x_axis.extend(0.0),
        r.y_axis.extend(0.0),
        r.z_axis.extend(0.0),
        DVec3::new(0.03, -0.02, 0.35).extend(1.0),
    );
    let images = d.join("images");
    std::fs::create_dir(&images).unwrap();
    let codes = render_markers(&camera, &layout, &world_from_camera);
    for i in 0..3 {
        write_gray_png(
            &images.join(format!("light{i}.png")),
            800,
            800,
            &codes,
            false,
        )
        .unwrap();
    }
    images
}

fn angle_deg(a: DMat3, b: DMat3) -> f64 {
    DQuat::from_mat3(&a)
        .angle_between(DQuat::from_mat3(&b))
        .to_degrees()
}

#[test]
fn the_light_camera_s_rotation_goes_into_the_rig_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let images = scene(d);
    let rig = d.join("rig.toml");
    std::fs::write(&rig, rig_text("")).unwrap();
    // Without a placement the rig does not load: what the command is for.
    let e = Rig::load(&rig).unwrap_err().to_string();
    assert!(e.contains("cameras[0].world_from_camera: missing"), "{e}");
    let report = d.join("placement.json");
    let o = agent(&[
        &"calibrate",
        &"placement",
        &"--rig",
        &rig,
        &"--images",
        &images,
        &"--report",
        &report,
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("light camera placed by 6 markers"),
        "{stdout}"
    );
    assert!(stdout.contains("wrote world_from_camera into"), "{stdout}");
    assert!(!stderr.contains("warning"), "{stderr}");

    let loaded = Rig::load(&rig).unwrap();
    let got = loaded
        .camera(CameraRole::Light)
        .unwrap()
        .world_from_camera
        .unwrap();
    let angle = angle_deg(got, truth());
    eprintln!("{stdout}placement {angle:.4}° from the truth");
    // The issue's bound; measured 0.10° (the detector's corner bias on a
    // fisheye, see the unit test).
    assert!(angle < 0.2, "{angle}°");
    let text = std::fs::read_to_string(&rig).unwrap();
    assert!(
        text.contains("# The fisheye, looking down at the table for now."),
        "{text}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(json["views"].as_array().unwrap().len(), 3);
}

#[test]
fn without_a_rig_it_prints_the_line_and_missing_inputs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let images = scene(d);
    let o = agent(&[
        &"calibrate",
        &"placement",
        &"--calibration",
        &d.join("light.json"),
        &"--layout",
        &d.join("table.json"),
        &"--images",
        &images,
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let line = stdout
        .lines()
        .skip_while(|l| !l.starts_with("world_from_camera = "))
        .take(3)
        .collect::<Vec<_>>()
        .join("\n");
    let value: toml::Table = line.parse().unwrap_or_else(|e| panic!("{line}: {e}"));
    let rows: Vec<Vec<f64>> = value["world_from_camera"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_float().unwrap())
                .collect()
        })
        .collect();
    let m = DMat3::from_cols_array_2d(&[
        [rows[0][0], rows[1][0], rows[2][0]],
        [rows[0][1], rows[1][1], rows[2][1]],
        [rows[0][2], rows[1][2], rows[2][2]],
    ]);
    assert!(angle_deg(m, truth()) < 0.2, "{line}");

    let o = agent(&[&"calibrate", &"placement", &images.join("light0.png")]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("give --calibration (no --rig)"), "{stderr}");
    let rig = d.join("rig.toml");
    std::fs::write(
        &rig,
        rig_text("").replace("calibration = \"light.json\"\n", ""),
    )
    .unwrap();
    let o = agent(&[
        &"calibrate",
        &"placement",
        &"--rig",
        &rig,
        &images.join("light0.png"),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("rig.toml's light camera has no calibration"),
        "{stderr}"
    );
}
