//! `calibrate intrinsics` on rendered images of a board: the library on
//! the detector's corners, and the binary on PNG files read back through
//! the reader `stream --calibration` uses.

use rhocap_agent::calibrate::board::{Board, BoardDetector, BoardView, grid_layout};
use rhocap_agent::calibrate::file::{read_calibration, read_calibration_file};
use rhocap_agent::calibrate::image::write_gray_png;
use rhocap_agent::calibrate::rectified::calibrate_rectified;
use rhocap_agent::calibrate::synthetic::{PoseSampler, board_poses, render_view};
use rhocap_agent::calibrate::{
    CalibrateOptions, CalibrationResult, Intrinsics, LensModel, calibrate,
};
use rhocap_agent::pose::detect::Gray8;
use rhocap_agent::pose::layout::MarkerLayout;
use std::path::Path;

/// 7 × 5 tags of 5 cm every 6.5 cm.
fn board() -> MarkerLayout {
    grid_layout(7, 5, 0, 0.05, 0.065)
}

const WIDTH: u32 = 640;
const HEIGHT: u32 = 512;

/// A lens with real barrel distortion (k1 = −0.2).
fn opencv_camera() -> Intrinsics {
    Intrinsics {
        model: LensModel::OpenCv,
        fx: 520.0,
        fy: 515.0,
        cx: 323.5,
        cy: 250.0,
        distortion: [-0.2, 0.05, 1e-3, -5e-4],
    }
}

/// A wide fisheye: the image's corners are 94° off axis.
fn fisheye_camera() -> Intrinsics {
    Intrinsics {
        model: LensModel::OpenCvFisheye,
        fx: 250.0,
        fy: 249.0,
        cx: 318.0,
        cy: 258.0,
        distortion: [0.04, -0.01, 2e-3, -2e-4],
    }
}

/// Boards up to 57° off axis, nearer, for the fisheye.
fn fisheye_sampler() -> PoseSampler {
    PoseSampler {
        max_centre_angle: 1.0,
        distance_m: (0.25, 0.5),
        ..PoseSampler::default()
    }
}

/// `count` views rendered as 8-bit images.
fn rendered(camera: &Intrinsics, sampler: &PoseSampler, count: usize, seed: u64) -> Vec<Vec<u16>> {
    let layout = board();
    let truth = camera.calibration(WIDTH, HEIGHT);
    board_poses(&truth, &layout, sampler, count, seed)
        .iter()
        .map(|pose| render_view(camera, WIDTH, HEIGHT, &layout, pose))
        .collect()
}

fn detected(images: &[Vec<u16>]) -> Vec<BoardView> {
    let mut detector = BoardDetector::new(Board::from_layout(&board()).unwrap(), 1).unwrap();
    images
        .iter()
        .enumerate()
        .map(|(i, codes)| {
            let gray = Gray8 {
                width: WIDTH,
                height: HEIGHT,
                pixels: codes.iter().map(|&c| c as u8).collect(),
            };
            detector.detect(&format!("view{i:02}.png"), &gray).unwrap()
        })
        .collect()
}

fn check(
    truth: &Intrinsics,
    r: &CalibrationResult,
    focal_fraction: f64,
    centre_px: f64,
    rms_px: f64,
) {
    let c = &r.calibration;
    let report = &r.report;
    let line = format!(
        "{}: fl_x {:.3} (truth {}), fl_y {:.3} ({}), cx {:.3} ({}), cy {:.3} ({}), RMS {:.4} px, \
         {:?}",
        report.model,
        c.fl_x,
        truth.fx,
        c.fl_y,
        truth.fy,
        c.cx,
        truth.cx,
        c.cy,
        truth.cy,
        report.rms_reprojection_px,
        c.model
    );
    eprintln!("{line}");
    assert!(
        (c.fl_x - truth.fx).abs() <= focal_fraction * truth.fx
            && (c.fl_y - truth.fy).abs() <= focal_fraction * truth.fy
            && (c.cx - truth.cx).abs() <= centre_px
            && (c.cy - truth.cy).abs() <= centre_px
            && report.rms_reprojection_px < rms_px,
        "{line}"
    );
}

/// Measured on these 20 views: fl_x 519.752 (−0.048 %), fl_y 514.741
/// (−0.050 %), cx 323.551 (+0.05 px), cy 249.827 (−0.17 px), RMS 0.090 px.
#[test]
fn rendered_board_gives_an_opencv_camera() {
    let truth = opencv_camera();
    let views = detected(&rendered(&truth, &PoseSampler::default(), 20, 1));
    let r = calibrate(&views, &CalibrateOptions::new(LensModel::OpenCv)).unwrap();
    assert_eq!(r.report.views, 20);
    check(&truth, &r, 0.0015, 0.5, 0.15);
}

/// Measured on these 20 views: fl_x 249.483 (−0.21 %), fl_y 248.477
/// (−0.21 %), cx 317.995 (−0.005 px), cy 257.942 (−0.06 px), RMS 0.094 px.
/// The focal lengths' bias (ten of their standard deviations) is the
/// detector's: it fits straight lines to the tags' edges, which the
/// fisheye curves. Against the true projections its corners on these
/// views are 0.22 px RMS off, on average 0.16 px away from the image
/// centre (the OPENCV views': 0.10 px RMS, 0.04 px).
#[test]
fn rendered_board_gives_a_fisheye_camera() {
    let truth = fisheye_camera();
    let views = detected(&rendered(&truth, &fisheye_sampler(), 20, 1));
    let r = calibrate(&views, &CalibrateOptions::new(LensModel::OpenCvFisheye)).unwrap();
    assert_eq!(r.report.views, 20);
    check(&truth, &r, 0.003, 0.5, 0.15);
}

/// The same views with their corners found again in rectified images
/// (what `calibrate intrinsics` does after the first fit): the bias of
/// the straight-line fits is gone. Measured: fl_x 249.964 (−0.014 %),
/// fl_y 248.951 (−0.020 %), cx 317.998, cy 257.992, RMS 0.094 → 0.084 →
/// 0.082 px over the two rounds.
#[test]
fn corners_found_again_in_rectified_images_take_the_fisheye_s_bias_off() {
    let truth = fisheye_camera();
    let images: Vec<Gray8> = rendered(&truth, &fisheye_sampler(), 20, 1)
        .into_iter()
        .map(|codes| Gray8 {
            width: WIDTH,
            height: HEIGHT,
            pixels: codes.iter().map(|&c| c as u8).collect(),
        })
        .collect();
    let mut detector = BoardDetector::new(Board::from_layout(&board()).unwrap(), 1).unwrap();
    let views: Vec<BoardView> = images
        .iter()
        .enumerate()
        .map(|(i, g)| detector.detect(&format!("view{i:02}.png"), g).unwrap())
        .collect();
    let options = CalibrateOptions::new(LensModel::OpenCvFisheye);
    let first = calibrate(&views, &options).unwrap();
    let first_rms = first.report.rms_reprojection_px;
    let r = calibrate_rectified(&mut detector, &images, &views, first, &options).unwrap();
    eprintln!(
        "rectified rounds: RMS {first_rms:.4} → {:?}",
        r.report.rectified_rounds_rms_px
    );
    assert!(!r.report.rectified_rounds_rms_px.is_empty());
    assert_eq!(r.report.views, 20);
    check(&truth, &r, 0.0005, 0.2, 0.1);
}

fn agent(args: &[&dyn AsRef<std::ffi::OsStr>]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_rhocap-agent"))
        .args(args.iter().map(|a| a.as_ref()))
        .output()
        .unwrap()
}

fn write_layout(path: &Path) {
    std::fs::write(path, serde_json::to_string_pretty(&board()).unwrap()).unwrap();
}

/// The binary on PNG files (8-bit, and 16-bit of 12-bit codes), its JSON
/// read back by `stream --calibration`'s reader, and its refusals.
#[test]
fn the_command_calibrates_from_png_files() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("images");
    std::fs::create_dir(&images).unwrap();
    let layout = dir.path().join("board.json");
    write_layout(&layout);
    let truth = opencv_camera();
    for (i, codes) in rendered(&truth, &PoseSampler::default(), 16, 2)
        .iter()
        .enumerate()
    {
        let path = images.join(format!("view{i:02}.png"));
        if i % 2 == 0 {
            write_gray_png(&path, WIDTH, HEIGHT, codes, false).unwrap();
        } else {
            let twelve: Vec<u16> = codes.iter().map(|&c| c * 16).collect();
            write_gray_png(&path, WIDTH, HEIGHT, &twelve, true).unwrap();
        }
    }
    let out = dir.path().join("calibration.json");
    let o = agent(&[
        &"calibrate",
        &"intrinsics",
        &"--layout",
        &layout,
        &"--model",
        &"opencv",
        &"--out",
        &out,
        &"--images",
        &images,
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("RMS reprojection"), "{stdout}");
    let calibration = read_calibration(&out).unwrap();
    let file = read_calibration_file(&out).unwrap();
    assert_eq!(file.calibration, calibration);
    assert_eq!(file.calibration_report.images.len(), 16);
    assert!(
        file.calibration_report.images[0]
            .file
            .ends_with("view00.png")
    );
    let r = CalibrationResult {
        calibration,
        report: file.calibration_report,
        poses: Vec::new(),
    };
    check(&truth, &r, 0.005, 1.0, 0.3);
    assert!(r.calibration.validate().is_ok());

    // Three images: too few, the reason says how many.
    let few: Vec<_> = (0..3)
        .map(|i| images.join(format!("view{i:02}.png")))
        .collect();
    let o = agent(&[
        &"calibrate",
        &"intrinsics",
        &"--layout",
        &layout,
        &"--model",
        &"opencv-fisheye",
        &"--out",
        &out,
        &few[0],
        &few[1],
        &few[2],
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains("error: 3 usable views of the board, at least 4 needed"),
        "{stderr}"
    );
    // An image that is not a PNG is named.
    let junk = images.join("zz-junk.png");
    std::fs::write(&junk, b"not an image").unwrap();
    let o = agent(&[
        &"calibrate",
        &"intrinsics",
        &"--layout",
        &layout,
        &"--model",
        &"opencv",
        &"--out",
        &out,
        &"--images",
        &images,
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains(&format!("{}: not a readable PNG", junk.display())),
        "{stderr}"
    );
    // A missing one too.
    let o = agent(&[
        &"calibrate",
        &"intrinsics",
        &"--layout",
        &layout,
        &"--model",
        &"opencv",
        &"--out",
        &out,
        &dir.path().join("missing.png"),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("missing.png: cannot read"), "{stderr}");
}
