//! Test fixtures shared by the reader's and the loader's tests.

use std::path::Path;

use glam::DVec3;

use crate::image::RgbImage;

use super::{CAPTURE_FILE, EnvCache, read_capture};

/// A 4×3 pinhole camera, as JSON.
pub(super) const CAM: &str =
    r#"{"camera_model":"PINHOLE","w":4,"h":3,"fl_x":4.0,"fl_y":4.0,"cx":2.0,"cy":1.5}"#;
/// The usual top-level keys.
pub(super) const HEAD: &str =
    r#""format":"rhocap-capture","version":1,"mesh":"mesh.obj","observation_camera":$CAM"#;
/// A camera at z = 2.
pub(super) const M: &str = "[[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]]";

/// Writes the fixture images every case may name:
/// `obs/0000..0002.exr` (4×3, valid), `obs/small.exr` (2×2), `obs/nan.exr`
/// (NaN at col 2, row 1), `obs/neg.exr` (−0.25 at col 1, row 2),
/// `obs/garbage.exr` (not an EXR), `env/0000.exr` (8×4), `env/wide.exr` (6×4).
pub(super) fn write_fixtures(dir: &Path) {
    std::fs::create_dir_all(dir.join("obs")).unwrap();
    std::fs::create_dir_all(dir.join("env")).unwrap();
    let obs = |c: u32, r: u32| [c as f32 * 0.25, r as f32 * 0.5, 1.0];
    for i in 0..3 {
        RgbImage::from_fn(4, 3, obs)
            .write_exr(&dir.join(format!("obs/{i:04}.exr")))
            .unwrap();
    }
    RgbImage::new(2, 2)
        .write_exr(&dir.join("obs/small.exr"))
        .unwrap();
    let mut nan = RgbImage::from_fn(4, 3, obs);
    nan.pixels[4 + 2][1] = f32::NAN;
    nan.write_exr(&dir.join("obs/nan.exr")).unwrap();
    let mut neg = RgbImage::from_fn(4, 3, obs);
    neg.pixels[2 * 4 + 1][0] = -0.25;
    neg.write_exr(&dir.join("obs/neg.exr")).unwrap();
    std::fs::write(dir.join("obs/garbage.exr"), "not an exr").unwrap();
    RgbImage::from_fn(8, 4, |c, r| [c as f32, r as f32, 2.0])
        .write_exr(&dir.join("env/0000.exr"))
        .unwrap();
    RgbImage::new(6, 4)
        .write_exr(&dir.join("env/wide.exr"))
        .unwrap();
}

/// Writes `json` (with `$HEAD`, `$CAM` and `$M` expanded; nothing at all
/// when empty) as capture.json next to the fixtures, reads it, loads every
/// accepted frame, and compares a text rendering of the outcome (the
/// folder shown as `$DIR`) with `expect`.
pub(super) fn check(json: &str, expect: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write_fixtures(dir);
    if !json.is_empty() {
        let json = json
            .replace("$HEAD", HEAD)
            .replace("$CAM", CAM)
            .replace("$M", M);
        std::fs::write(dir.join(CAPTURE_FILE), json).unwrap();
    }
    let mut out = String::new();
    match read_capture(dir) {
        Err(e) => out.push_str(&format!("error: {e}\n")),
        Ok(capture) => {
            let mut cache = EnvCache::default();
            for entry in &capture.frames {
                match capture.load_frame(entry, &mut cache) {
                    Ok(f) => out.push_str(&format!(
                        "frame {} t={} at {}: ok\n",
                        f.index,
                        f.time_secs,
                        f.world_from_camera.transform_point3(DVec3::ZERO)
                    )),
                    Err(e) => out.push_str(&format!("load error: {e}\n")),
                }
            }
            for r in &capture.rejected {
                out.push_str(&format!("rejected {}: {}\n", r.index, r.reason));
            }
            for w in &capture.warnings {
                out.push_str(&format!("warning: {w}\n"));
            }
        }
    }
    let out = out.replace(&dir.display().to_string(), "$DIR");
    let expect = expect
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join("\n");
    assert_eq!(out.trim(), expect, "\nactual:\n{out}");
}
