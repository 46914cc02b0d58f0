//! Board corners found again in rectified images. The AprilTag detector
//! fits straight lines to a tag's edges; a fisheye (or strong barrel
//! distortion) bends them, so its corners are biased: on rendered boards
//! through a 200° fisheye the focal lengths came out 0.3–0.5 % short. Once
//! a first calibration is known, each view is resampled into a virtual
//! pinhole camera looking at the board, where the edges are straight
//! again; the tags are found there and their corners mapped back through
//! the same resampling. The mapping is only a change of pixels, so a
//! corner found in the virtual image is an exact position in the real one
//! whatever error the first calibration has left; that error only leaves
//! the edges slightly curved, less so at each round (the iterative
//! refinement of control points of Datta, Kim and Kanade, 2009).

use super::board::{BoardDetector, BoardView};
use super::model::{Intrinsics, ViewPose};
use super::{CalibrateError, CalibrateOptions, CalibrationResult, calibrate};
use crate::pose::detect::{DetectError, Gray8, MarkerDetection};
use glam::{DMat3, DVec2, DVec3};

/// Margin around the board in the virtual image, pixels.
const MARGIN_PX: f64 = 24.0;
/// The virtual image's longest side at most, pixels.
const MAX_SIDE_PX: f64 = 4096.0;
/// What pixels the lens cannot image read as (the renders' background).
const OUTSIDE: u8 = 100;

/// A pinhole camera at the real one's centre, turned to look at the board.
struct VirtualCamera {
    /// Virtual camera axes (OpenCV) to the real camera's.
    real_from_virtual: DMat3,
    focal_px: f64,
    centre_px: DVec2,
    width: u32,
    height: u32,
}

impl VirtualCamera {
    /// Looking at the centre of `board_points` (on the board plane) seen
    /// from `pose`, with the real camera's focal length on its axis, large
    /// enough to hold them all. `None` where a point is behind it.
    fn looking_at(lens: &Intrinsics, pose: &ViewPose, board_points: &[DVec2]) -> Option<Self> {
        let points: Vec<DVec3> = board_points.iter().map(|&b| pose.camera_point(b)).collect();
        let centre = points.iter().copied().sum::<DVec3>() / points.len().max(1) as f64;
        let z = centre.try_normalize()?;
        // Keep the real camera's "down" as near as the new axis allows.
        let x = DVec3::Y.cross(z).try_normalize()?;
        let y = z.cross(x);
        let real_from_virtual = DMat3::from_cols(x, y, z);
        let mut focal_px = 0.5 * (lens.fx + lens.fy);
        let virtual_from_real = real_from_virtual.transpose();
        let (mut lo, mut hi) = (DVec2::splat(f64::INFINITY), DVec2::splat(f64::NEG_INFINITY));
        for p in &points {
            let v = virtual_from_real * *p;
            if !(v.z > 1e-6 * v.length()) {
                return None;
            }
            let n = DVec2::new(v.x / v.z, v.y / v.z);
            lo = lo.min(n);
            hi = hi.max(n);
        }
        let side = (hi - lo).max_element() * focal_px;
        if side > MAX_SIDE_PX - 2.0 * MARGIN_PX {
            focal_px *= (MAX_SIDE_PX - 2.0 * MARGIN_PX) / side;
        }
        let size = (hi - lo) * focal_px + DVec2::splat(2.0 * MARGIN_PX);
        Some(Self {
            real_from_virtual,
            focal_px,
            centre_px: -lo * focal_px + DVec2::splat(MARGIN_PX),
            width: size.x.ceil() as u32,
            height: size.y.ceil() as u32,
        })
    }

    /// The real image's position of virtual position `px`.
    fn to_real(&self, lens: &Intrinsics, px: DVec2) -> Option<DVec2> {
        let n = (px - self.centre_px) / self.focal_px;
        lens.project(self.real_from_virtual * n.extend(1.0))
    }
}

/// Bilinear value at continuous position `p` (pixel (i, j) spans
/// [i, i+1) × [j, j+1)); `None` outside the image.
fn sample(image: &Gray8, p: DVec2) -> Option<f64> {
    let (x, y) = (p.x - 0.5, p.y - 0.5);
    let (w, h) = (image.width as f64, image.height as f64);
    if !(x >= 0.0 && y >= 0.0 && x <= w - 1.0 && y <= h - 1.0) {
        return None;
    }
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (x0, y0) = (x0 as usize, y0 as usize);
    let x1 = (x0 + 1).min(image.width as usize - 1);
    let y1 = (y0 + 1).min(image.height as usize - 1);
    let at = |x: usize, y: usize| f64::from(image.pixels[y * image.width as usize + x]);
    Some(
        (at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx) * (1.0 - fy)
            + (at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx) * fy,
    )
}

/// The board in `image` found again through a virtual pinhole camera
/// looking at it, under the first calibration's `lens` and the view's
/// `pose`; its corners in the real image's pixels. `None` where no virtual
/// camera holds the board (it is partly behind the camera).
pub fn rectified_view(
    detector: &mut BoardDetector,
    name: &str,
    image: &Gray8,
    lens: &Intrinsics,
    pose: &ViewPose,
) -> Result<Option<BoardView>, DetectError> {
    let Some(camera) = VirtualCamera::looking_at(lens, pose, &detector.board().all_corners())
    else {
        return Ok(None);
    };
    let mut pixels = Vec::with_capacity((camera.width * camera.height) as usize);
    for j in 0..camera.height {
        for i in 0..camera.width {
            let centre = DVec2::new(f64::from(i) + 0.5, f64::from(j) + 0.5);
            let v = camera
                .to_real(lens, centre)
                .and_then(|p| sample(image, p))
                .map_or(OUTSIDE, |v| v.round().clamp(0.0, 255.0) as u8);
            pixels.push(v);
        }
    }
    let rectified = Gray8 {
        width: camera.width,
        height: camera.height,
        pixels,
    };
    let detections: Vec<MarkerDetection> = detector
        .detect_markers(&rectified)?
        .into_iter()
        .filter_map(|d| {
            let mut corners = [DVec2::ZERO; 4];
            for (c, v) in corners.iter_mut().zip(d.corners_px) {
                *c = camera.to_real(lens, v)?;
            }
            Some(MarkerDetection {
                corners_px: corners,
                ..d
            })
        })
        .collect();
    Ok(Some(detector.board().view(
        name,
        image.width,
        image.height,
        &detections,
    )))
}

/// Rounds of re-detection after the first calibration: measured on
/// rendered fisheye boards, a third round moves nothing.
pub const ROUNDS: usize = 2;

#[derive(Debug, thiserror::Error)]
pub enum RectifyError {
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error(transparent)]
    Calibrate(#[from] CalibrateError),
}

/// [`calibrate`] again, [`ROUNDS`] times, on the corners found in each
/// view's image (`images[i]` is `views[i]`'s) rectified under the last
/// round's calibration. A round is kept only where it lowers the RMS
/// reprojection error (the report lists those rounds' RMS); a view the
/// calibration left out, or that no virtual camera holds, keeps its
/// corners.
pub fn calibrate_rectified(
    detector: &mut BoardDetector,
    images: &[Gray8],
    views: &[BoardView],
    first: CalibrationResult,
    options: &CalibrateOptions,
) -> Result<CalibrationResult, RectifyError> {
    let mut best = first;
    let mut rounds = Vec::new();
    for _ in 0..ROUNDS {
        let lens = Intrinsics::of(&best.calibration);
        let mut again = Vec::with_capacity(views.len());
        for (view, image) in views.iter().zip(images) {
            let pose = best
                .report
                .images
                .iter()
                .position(|r| r.file == view.name)
                .map(|i| best.poses[i]);
            let found = match pose {
                Some(pose) => rectified_view(detector, &view.name, image, &lens, &pose)?,
                None => None,
            };
            again.push(found.unwrap_or_else(|| view.clone()));
        }
        let next = calibrate(&again, options)?;
        if !(next.report.rms_reprojection_px < best.report.rms_reprojection_px) {
            break;
        }
        rounds.push(next.report.rms_reprojection_px);
        best = next;
    }
    best.report.rectified_rounds_rms_px = rounds;
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::board::{Board, grid_layout};
    use crate::calibrate::model::LensModel;
    use crate::calibrate::synthetic::{PoseSampler, board_poses, render_view};

    /// Through a wide fisheye, the corners found in the rectified image lie
    /// nearer the true corners than the detector's own: the bias of
    /// straight-line fits to bent edges is gone.
    #[test]
    fn rectified_corners_are_nearer_the_truth_than_the_detector_s() {
        let lens = Intrinsics {
            model: LensModel::OpenCvFisheye,
            fx: 222.0,
            fy: 221.5,
            cx: 401.0,
            cy: 398.5,
            distortion: [-0.01, 0.001, 0.0, 0.0],
        };
        let (w, h) = (800, 800);
        let layout = grid_layout(7, 5, 0, 0.05, 0.065);
        let sampler = PoseSampler {
            max_centre_angle: 1.0,
            distance_m: (0.25, 0.5),
            ..PoseSampler::default()
        };
        let mut detector = BoardDetector::new(Board::from_layout(&layout).unwrap(), 2).unwrap();
        let (mut plain, mut rectified) = (Vec::new(), Vec::new());
        for pose in board_poses(&lens.calibration(w, h), &layout, &sampler, 4, 3) {
            let gray = Gray8 {
                width: w,
                height: h,
                pixels: render_view(&lens, w, h, &layout, &pose)
                    .iter()
                    .map(|&c| c as u8)
                    .collect(),
            };
            let error = |view: &BoardView| -> Vec<f64> {
                view.points
                    .iter()
                    .map(|p| {
                        let truth = lens.project(pose.camera_point(p.board)).unwrap();
                        p.pixel.distance(truth)
                    })
                    .collect()
            };
            plain.extend(error(&detector.detect("v", &gray).unwrap()));
            let view = rectified_view(&mut detector, "v", &gray, &lens, &pose)
                .unwrap()
                .expect("the board is in front of the camera");
            rectified.extend(error(&view));
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        eprintln!(
            "corner error: detector {:.4} px over {}, rectified {:.4} px over {}",
            mean(&plain),
            plain.len(),
            mean(&rectified),
            rectified.len()
        );
        assert!(rectified.len() >= plain.len() * 9 / 10);
        assert!(
            mean(&rectified) < 0.7 * mean(&plain),
            "{} against {}",
            mean(&rectified),
            mean(&plain)
        );
    }
}
