//! One set of rules at every entrance. A capture folder, a recording and the
//! live link (its assembler) are given the same bad calibrations and poses,
//! and each case is run through the CPU backend on a small scene (a sphere
//! filmed three times): the bad item is named and skipped, the run goes on
//! and fuses the good frames. The capture folder's own entrances — paths
//! and EXR headers — are tested the same way.

use super::assembler::Assembler;
use super::capture::{CaptureWriter, read_capture};
use super::recording::recording_source;
use crate::image::RgbImage;
use crate::pipeline::{self, Backend, FrameSource, Quiet, RunOptions};
use crate::recon::Settings;
use glam::{DMat3, DMat4, DVec3};
use rhocap_shared::camera::Calibration;
use rhocap_shared::framing::encode_envelope;
use rhocap_shared::pose::{check_world_from_camera_rows, rows_from_mat4};
use rhocap_shared::recording::recording_header;
use rhocap_shared::wire::{
    CalibrationV1, CameraRole, Envelope, EnvironmentFrameV1, Message, ObservationFrameV1, PixelsV1,
    PoseV1,
};
use serde_json::{Value, json};
use std::path::Path;
use std::sync::atomic::AtomicBool;

/// Capture times of the three frames (µs).
const TIMES: [u64; 3] = [0, 100_000, 200_000];

fn camera() -> Calibration {
    Calibration::pinhole(16, 16, 16.0, 16.0, 8.0, 8.0)
}

fn pose(i: usize) -> DMat4 {
    rhocap_shared::pose::world_from_camera_looking_at(
        DVec3::new(0.5 * i as f64, 0.3, 3.0),
        DVec3::ZERO,
    )
}

fn observation() -> RgbImage {
    RgbImage::from_fn(16, 16, |_, _| [0.5; 3])
}

fn environment() -> RgbImage {
    RgbImage::from_fn(8, 4, |_, _| [1.0; 3])
}

fn options() -> RunOptions {
    RunOptions {
        backend: Some(Backend::Cpu),
        atlas_size: Some(16),
        settings: Settings {
            lights: 4,
            ..Settings::default()
        },
        max_frames: None,
        replica: false,
        setup: Default::default(),
    }
}

/// A run as text: its error, or the frames read (and that texels were
/// fused), the rejections and the warnings; `tmp` shown as `$TMP`.
fn outcome(result: Result<pipeline::Outcome, String>, tmp: &Path) -> String {
    let text = match result {
        Err(e) => format!("error: {e}"),
        Ok(o) => {
            let r = &o.report;
            let mut s = format!(
                "read {}{}",
                r.frames_read,
                if r.estimated_texels > 0 {
                    ", fused"
                } else {
                    ""
                }
            );
            for j in &r.frames_rejected {
                s.push_str(&format!("\nrejected {}: {}", j.frame, j.reason));
            }
            // Every run without --gain notes that ρ is relative; what is
            // compared here is what the entrances warn of.
            let relative = crate::output::report::RELATIVE_RHO_WARNING;
            for w in r.warnings.iter().filter(|w| *w != relative) {
                s.push_str(&format!("\nwarning: {w}"));
            }
            s
        }
    };
    let resolved = tmp.canonicalize().unwrap();
    text.replace(&resolved.display().to_string(), "$TMP")
        .replace(&tmp.display().to_string(), "$TMP")
}

// ---------------------------------------------------------------------------
// A capture folder

/// Writes the scene as `TMP/capture` (mesh, one environment, three frames),
/// lets `edit` change capture.json, and reconstructs it. `TMP/outside` holds
/// a valid observation and mesh, for paths that lead out of the folder.
fn run_capture(edit: impl FnOnce(&Path, &mut Value)) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("capture");
    let outside = tmp.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    observation().write_exr(&outside.join("obs.exr")).unwrap();
    let mesh = crate::scene::shapes::uv_sphere(8);
    mesh.write_obj(&outside.join("mesh.obj")).unwrap();
    let mut w = CaptureWriter::create(&dir, "mesh.obj", &camera(), DMat3::IDENTITY).unwrap();
    mesh.write_obj(&dir.join("mesh.obj")).unwrap();
    w.set_default_environment(&environment()).unwrap();
    for (i, t) in TIMES.iter().enumerate() {
        w.add_frame(*t as f64 * 1e-6, &observation(), None, &pose(i))
            .unwrap();
    }
    let json_path = w.finish().unwrap();
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    edit(&dir, &mut v);
    std::fs::write(&json_path, v.to_string()).unwrap();
    let result = read_capture(&dir).map_err(|e| e.to_string()).and_then(|c| {
        pipeline::reconstruct_capture(&c, &options(), &mut Quiet, &AtomicBool::new(false))
            .map_err(|e| e.to_string())
    });
    outcome(result, tmp.path())
}

// ---------------------------------------------------------------------------
// A recording and the live link

/// The scene's messages as the agent sends them: the calibration, then per
/// frame its pose, environment and observation.
fn messages(calibration: Calibration) -> Vec<Message> {
    let mut out = vec![Message::CalibrationV1(CalibrationV1 {
        camera: CameraRole::Observation,
        calibration,
        world_from_camera_rows: None,
    })];
    let flat = |img: &RgbImage| PixelsV1::F32 {
        values: img.pixels.iter().flatten().copied().collect(),
    };
    for (i, &t) in TIMES.iter().enumerate() {
        out.push(Message::PoseV1(PoseV1 {
            capture_time_micros: t,
            world_from_camera_rows: rows_from_mat4(&pose(i)),
            reprojection_error_px: 0.0,
            markers_used: 0,
        }));
        out.push(Message::EnvironmentFrameV1(EnvironmentFrameV1 {
            frame_index: i as u32,
            capture_time_micros: t,
            width: 8,
            height: 4,
            pixels: flat(&environment()),
            exposure_scale: 1.0,
            valid_mask: None,
        }));
        out.push(Message::ObservationFrameV1(ObservationFrameV1 {
            frame_index: i as u32,
            capture_time_micros: t,
            width: 16,
            height: 16,
            pixels: flat(&observation()),
            exposure_scale: 1.0,
        }));
    }
    out
}

#[derive(Clone, Copy, Debug)]
enum Entrance {
    /// A recording file (`TMP/rec.bin`), read whole.
    Recording,
    /// The live link's assembler, named `live`.
    Live,
}

/// Feeds `messages` through `entrance` and reconstructs what comes out.
fn run_messages(entrance: Entrance, messages: Vec<Message>) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let mesh = crate::scene::shapes::uv_sphere(8);
    let run = |source: FrameSource<'_>| {
        pipeline::reconstruct(
            &mesh,
            source,
            &options(),
            &mut Quiet,
            &AtomicBool::new(false),
        )
        .map_err(|e| e.to_string())
    };
    let result = match entrance {
        Entrance::Recording => {
            let path = tmp.path().join("rec.bin");
            let mut bytes = recording_header().to_vec();
            for (seq, m) in messages.into_iter().enumerate() {
                bytes.extend(encode_envelope(&Envelope::new(seq as u32, m)));
            }
            std::fs::write(&path, bytes).unwrap();
            recording_source(&path, None)
                .map_err(|e| e.to_string())
                .and_then(run)
        }
        Entrance::Live => {
            let mut a = Assembler::new("live", 8);
            let mut frames = Vec::new();
            for m in messages {
                a.push(m, &mut frames);
            }
            a.finish(&mut frames);
            let warnings = a.take_warnings();
            match a.camera() {
                None => Err(format!("no camera; warnings: {warnings:?}")),
                Some(camera) => run(FrameSource {
                    name: "live".into(),
                    camera,
                    world_from_environment: DMat3::IDENTITY,
                    expected: frames.len(),
                    frames: Box::new(frames.into_iter()),
                    rejected: Vec::new(),
                    warnings,
                    truth: None,
                    patches: None,
                }),
            }
        }
    };
    outcome(result, tmp.path())
}

fn assert_lines(got: &str, expect: &str, case: &str) {
    let expect = expect
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join("\n");
    assert_eq!(got, expect, "\ncase: {case}\nactual:\n{got}");
}

// ---------------------------------------------------------------------------
// The rules

/// Calibrations every entrance refuses, the tester's crashes first (a
/// focal length of 0 or subnormal made the CPU backend index with its
/// empty-pixel sentinel). The expected reason is `validate`'s, whose
/// messages `shared::camera`'s tests pin down.
type CalibrationEdit = fn(&mut Calibration);
const BAD_CALIBRATIONS: &[(&str, CalibrationEdit)] = &[
    ("fl_x = 0", |c| c.fl_x = 0.0),
    ("fl_y = 0", |c| c.fl_y = 0.0),
    ("fl_x = 1e-320", |c| c.fl_x = 1e-320),
    ("fl_y = 5e-324", |c| c.fl_y = 5e-324),
    ("fl_x < 0", |c| c.fl_x = -16.0),
    ("fl_x = NaN", |c| c.fl_x = f64::NAN),
    ("fl_y = ∞", |c| c.fl_y = f64::INFINITY),
    ("fl_x = 1e300", |c| c.fl_x = 1e300),
    ("cx = NaN", |c| c.cx = f64::NAN),
    ("cy far outside", |c| c.cy = -1e6),
    ("too large", |c| (c.width, c.height) = (100_000, 100_000)),
];

#[test]
fn bad_calibrations_are_refused_at_every_entrance() {
    for &(case, edit) in BAD_CALIBRATIONS {
        let mut bad = camera();
        edit(&mut bad);
        let why = bad.validate().unwrap_err().to_string();
        // JSON has no NaN or ∞: those reach only the binary entrances.
        if [bad.fl_x, bad.fl_y, bad.cx, bad.cy]
            .iter()
            .all(|x| x.is_finite())
        {
            let got = run_capture(|_, v| {
                let c = &mut v["observation_camera"];
                c["w"] = json!(bad.width);
                c["h"] = json!(bad.height);
                c["fl_x"] = json!(bad.fl_x);
                c["fl_y"] = json!(bad.fl_y);
                c["cx"] = json!(bad.cx);
                c["cy"] = json!(bad.cy);
            });
            assert_lines(
                &got,
                &format!("error: $TMP/capture/capture.json: observation_camera: {why}"),
                case,
            );
        }
        // A recording whose only calibration is bad has no camera: an error
        // naming the file and why.
        assert_lines(
            &run_messages(Entrance::Recording, messages(bad)),
            &format!("error: $TMP/rec.bin: the observation camera's calibration is refused: {why}"),
            case,
        );
        // Refused, not adopted: a good one after it is, and the run goes on.
        for (entrance, name) in [
            (Entrance::Recording, "$TMP/rec.bin"),
            (Entrance::Live, "live"),
        ] {
            let mut m = messages(camera());
            m.insert(
                0,
                Message::CalibrationV1(CalibrationV1 {
                    camera: CameraRole::Observation,
                    calibration: bad,
                    world_from_camera_rows: None,
                }),
            );
            assert_lines(
                &run_messages(entrance, m),
                &format!(
                    "read 3, fused
                     warning: {name}: the observation camera's calibration is refused: {why}"
                ),
                case,
            );
        }
        // After a good one, a bad one does not replace it.
        let mut m = messages(camera());
        m.insert(
            1,
            Message::CalibrationV1(CalibrationV1 {
                camera: CameraRole::Observation,
                calibration: bad,
                world_from_camera_rows: None,
            }),
        );
        assert_lines(
            &run_messages(Entrance::Live, m),
            &format!(
                "read 3, fused
                 warning: live: the observation camera's calibration is refused: {why}"
            ),
            case,
        );
    }
}

/// Poses every entrance refuses (the reason is the shared rule's).
type PoseEdit = fn(&mut [[f64; 4]; 4]);
const BAD_POSES: &[(&str, PoseEdit)] = &[
    ("scaled", |m| {
        for row in &mut m[..3] {
            for x in &mut row[..3] {
                *x *= 2.0;
            }
        }
    }),
    ("mirrored", |m| {
        for row in &mut m[..3] {
            row[0] = -row[0];
        }
    }),
    ("sheared", |m| m[0][1] += 1e-3),
    ("last row", |m| m[3] = [0.0, 0.0, 1.0, 1.0]),
    ("NaN", |m| m[1][3] = f64::NAN),
    ("∞", |m| m[2][2] = f64::INFINITY),
];

#[test]
fn bad_poses_are_refused_at_every_entrance() {
    for &(case, edit) in BAD_POSES {
        let mut bad = rows_from_mat4(&pose(1));
        edit(&mut bad);
        let why = check_world_from_camera_rows(&bad).unwrap_err().to_string();
        if bad.iter().flatten().all(|x| x.is_finite()) {
            let got = run_capture(|_, v| v["frames"][1]["transform_matrix"] = json!(bad));
            assert_lines(
                &got,
                &format!(
                    "read 2, fused
                     rejected 1: capture.json: frames[1].transform_matrix: {why}"
                ),
                case,
            );
        }
        // The frame's pose is refused; the frame is posed from the poses
        // around it.
        for (entrance, name) in [
            (Entrance::Recording, "$TMP/rec.bin"),
            (Entrance::Live, "live"),
        ] {
            let mut m = messages(camera());
            for message in &mut m {
                if let Message::PoseV1(p) = message
                    && p.capture_time_micros == TIMES[1]
                {
                    p.world_from_camera_rows = bad;
                }
            }
            assert_lines(
                &run_messages(entrance, m),
                &format!(
                    "read 3, fused
                     warning: {name}: pose at t = 100000 µs refused: world_from_camera: {why}"
                ),
                case,
            );
        }
    }
}

/// Observation frames whose size is not the camera's are refused before
/// their image is made; the others are fused.
#[test]
fn frames_of_another_size_are_rejections_at_every_entrance() {
    type Edit = fn(&mut ObservationFrameV1);
    let cases: &[(Edit, &str)] = &[
        (
            |o| {
                (o.width, o.height) = (32, 8);
            },
            "frame 1: observation 32×8 differs from the camera's 16×16",
        ),
        (
            |o| {
                (o.width, o.height) = (30_000, 30_000);
            },
            "$WIRE",
        ),
    ];
    for &(edit, expect) in cases {
        let mut m = messages(camera());
        let mut why = String::new();
        for message in &mut m {
            if let Message::ObservationFrameV1(o) = message
                && o.frame_index == 1
            {
                edit(o);
                why = o
                    .validate()
                    .err()
                    .map(|e| e.to_string())
                    .unwrap_or_default();
            }
        }
        let expect = expect.replace("$WIRE", &why);
        for (entrance, name) in [
            (Entrance::Recording, "$TMP/rec.bin"),
            (Entrance::Live, "live"),
        ] {
            assert_lines(
                &run_messages(entrance, m.clone()),
                &format!("read 2, fused\nrejected 1: {name}: {expect}"),
                &expect,
            );
        }
    }
}

/// Every path in capture.json stays in the capture folder: absolute paths,
/// `..` out of it and symbolic links out of it are refused naming the field
/// (a frame's images: the frame is rejected, the rest fused).
#[test]
fn capture_paths_stay_in_the_folder() {
    #[cfg(unix)]
    fn link(target: &str, dir: &Path, name: &str) {
        std::os::unix::fs::symlink(target, dir.join(name)).unwrap();
    }
    #[cfg(not(unix))]
    fn link(_: &str, _: &Path, _: &str) {}
    type Edit = fn(&Path, &mut Value);
    let mut cases: Vec<(Edit, &str)> = vec![
        (
            |_, v| v["mesh"] = json!("/dev/zero"),
            r#"error: $TMP/capture/capture.json: mesh: "/dev/zero" is an absolute path (paths are relative to the capture folder)"#,
        ),
        (
            |_, v| v["mesh"] = json!("../outside/mesh.obj"),
            r#"error: $TMP/capture/capture.json: mesh: "../outside/mesh.obj" leaves the capture folder"#,
        ),
        (
            |_, v| v["mesh"] = json!("obs/../../outside/mesh.obj"),
            r#"error: $TMP/capture/capture.json: mesh: "obs/../../outside/mesh.obj" leaves the capture folder"#,
        ),
        (
            |_, v| v["environment"]["image"] = json!("/etc/passwd"),
            r#"error: $TMP/capture/capture.json: environment.image: "/etc/passwd" is an absolute path (paths are relative to the capture folder)"#,
        ),
        (
            |_, v| v["ground_truth"] = json!({"albedo": "../../etc/shadow"}),
            r#"error: $TMP/capture/capture.json: ground_truth.albedo: "../../etc/shadow" leaves the capture folder"#,
        ),
        (
            |_, v| v["frames"][1]["observation"] = json!("/etc/shadow"),
            r#"read 2, fused
            rejected 1: capture.json: frames[1].observation: "/etc/shadow" is an absolute path (paths are relative to the capture folder)"#,
        ),
        (
            |_, v| v["frames"][1]["environment"] = json!("../outside/obs.exr"),
            r#"read 2, fused
            rejected 1: capture.json: frames[1].environment: "../outside/obs.exr" leaves the capture folder"#,
        ),
        // Inside the folder, however spelt: fine.
        (
            |_, v| v["frames"][1]["observation"] = json!("./obs/../obs/0001.exr"),
            "read 3, fused",
        ),
    ];
    if cfg!(unix) {
        cases.extend([
            (
                (|dir: &Path, v: &mut Value| {
                    link("/dev/zero", dir, "zero.obj");
                    v["mesh"] = json!("zero.obj");
                }) as Edit,
                r#"error: $TMP/capture/capture.json: mesh: "zero.obj" resolves to /dev/zero, outside the capture folder"#,
            ),
            (
                |dir, v| {
                    link("../outside", dir, "elsewhere");
                    v["frames"][1]["observation"] = json!("elsewhere/obs.exr");
                },
                r#"read 2, fused
                rejected 1: capture.json: frames[1].observation: "elsewhere/obs.exr" resolves to $TMP/outside/obs.exr, outside the capture folder"#,
            ),
            (
                |dir, v| {
                    link("../../outside/obs.exr", dir, "obs/link.exr");
                    v["frames"][1]["observation"] = json!("obs/link.exr");
                },
                r#"read 2, fused
                rejected 1: capture.json: frames[1].observation: "obs/link.exr" resolves to $TMP/outside/obs.exr, outside the capture folder"#,
            ),
            // A link inside the folder is followed.
            (
                |dir, v| {
                    link("0001.exr", dir, "obs/same.exr");
                    v["frames"][1]["observation"] = json!("obs/same.exr");
                },
                "read 3, fused",
            ),
        ]);
    }
    for (edit, expect) in cases {
        assert_lines(&run_capture(edit), expect, expect);
    }
}

/// The tester's EXRs: a few hundred bytes whose header declares a huge
/// image. Checked from the header, before anything is allocated: the frame
/// is rejected naming the file, the run goes on.
#[test]
fn huge_exr_headers_are_rejections_and_the_run_goes_on() {
    let cap = "more than an image may have (16384 per side, 134217728 in all)";
    let cases: &[(&str, u32, u32, &str)] = &[
        ("observation", 30_000, 30_000, "frames[1].observation"),
        ("observation", 60_000, 60_000, "frames[1].observation"),
        ("observation", 1_000_000_000, 1, "frames[1].observation"),
        ("environment", 60_000, 30_000, "environment"),
        ("environment", 1_000_000_000, 1, "environment"),
    ];
    for &(key, w, h, field) in cases {
        let got = run_capture(|dir, v| {
            crate::image::tests::write_exr_declaring(&dir.join("huge.exr"), w, h);
            v["frames"][1][key] = json!("huge.exr");
        });
        assert_lines(
            &got,
            &format!(
                "read 2, fused
                 rejected 1: frame 1 ($TMP/capture/huge.exr): {field}: the header declares \
                 {w}x{h} pixels, {cap}"
            ),
            &got,
        );
    }
    // Within the caps but not the camera's size, or not 2:1: refused from
    // the header as well.
    let got = run_capture(|dir, v| {
        crate::image::tests::write_exr_declaring(&dir.join("big.exr"), 16_384, 8_192);
        v["frames"][1]["observation"] = json!("big.exr");
    });
    assert_lines(
        &got,
        "read 2, fused
         rejected 1: frame 1 ($TMP/capture/big.exr): frames[1].observation: image is 16384x8192, \
         but observation_camera is 16x16",
        &got,
    );
    let got = run_capture(|dir, v| {
        crate::image::tests::write_exr_declaring(&dir.join("tall.exr"), 8_192, 16_384);
        v["frames"][1]["environment"] = json!("tall.exr");
    });
    assert_lines(
        &got,
        "read 2, fused
         rejected 1: frame 1 ($TMP/capture/tall.exr): environment: image is 8192x16384, but an \
         equirectangular environment must have W = 2H",
        &got,
    );
}
