//! Intrinsic calibration from images of a printed AprilTag board
//! (`rhocap-agent calibrate intrinsics`), the light camera's placement in
//! the world from images of the world's markers (`rhocap-agent calibrate
//! placement`, [`placement`]), and a sensor's response from an exposure
//! sweep (`rhocap-agent calibrate response`, [`response`]).
//!
//! - [`board`]: the board (a marker layout on the plane z = 0) and its
//!   corners found in an image by the agent's own detector.
//! - [`image`]: 8- and 16-bit grayscale PNG files.
//! - [`zhang`]: the closed-form start (Zhang's method for `OPENCV`, an
//!   equidistant model for `OPENCV_FISHEYE`) and how well the views
//!   constrain it.
//! - [`rectified`]: the corners found again in each view resampled into a
//!   pinhole camera under a first calibration (a fisheye bends the tags'
//!   edges, which biases the detector's corners).
//! - [`refine`]: Levenberg–Marquardt over the intrinsics, the distortion and
//!   every view's pose, on pixel reprojection error.
//! - [`file`]: the calibration JSON (`stream --calibration` reads it) with
//!   the report under its own key.
//! - [`synthetic`]: views with known truth for the tests.
//!
//! [`calibrate`] checks every view before it fits: a view with too few
//! corners, or corners that leave its homography undetermined, is refused
//! naming its image (or left out, with [`CalibrateOptions::skip_bad_views`],
//! and listed in the report); fewer than [`MIN_VIEWS`] usable views are
//! refused; and views whose boards are all nearly parallel to the image
//! plane are refused from the conditioning of Zhang's system.

pub mod board;
pub mod file;
pub mod image;
pub mod model;
pub mod placement;
pub mod rectified;
pub mod refine;
pub mod response;
pub mod synthetic;
pub mod zhang;

use board::BoardView;
use glam::{DVec2, DVec3};
use image::SizeMismatch;
pub use model::{Intrinsics, LensModel, ViewPose};
use rhocap_shared::camera::{Calibration, CameraError};
use serde::{Deserialize, Serialize};

/// Fewest views the fit accepts. Zhang's zero-skew system has four
/// unknowns and each view gives two constraints, so two views determine it
/// exactly; four leave it over-determined, so one bad view shows. 15–40
/// views, tilted in different directions and covering the whole image, are
/// what a good calibration takes.
pub const MIN_VIEWS: usize = 4;

/// Fewest views before the command warns that the result may not hold
/// across the image.
pub const RECOMMENDED_VIEWS: usize = 15;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CalibrateOptions {
    pub model: LensModel,
    pub min_views: usize,
    /// Board corners a view must have (4 per marker).
    pub min_corners_per_view: usize,
    /// Leave refused views out (listed in the report) instead of refusing
    /// the calibration.
    pub skip_bad_views: bool,
    /// A view's homography must have σ₈/σ₁ at least this (its corners not
    /// nearly collinear). Measured on the test board (σ = 0.3 px): whole
    /// views 0.28 or more, one tag 0.47, one row of seven tags 0.083,
    /// corners on a line 0.
    pub min_view_conditioning: f64,
    /// Zhang's system must have σ₄/σ₁ at least this (see the measurements
    /// at `boards_parallel_to_the_image_plane_are_refused`: 0.01 refuses
    /// boards tilted 5° or less from the image plane, passes 10°).
    pub min_conditioning: f64,
    /// The fitted focal lengths' standard deviations must be at most this
    /// share of them (a last check that the views determine the camera;
    /// 20 views at 10° tilt and 0.3 px noise give 0.5 %).
    pub max_focal_deviation_percent: f64,
}

impl CalibrateOptions {
    pub fn new(model: LensModel) -> Self {
        Self {
            model,
            min_views: MIN_VIEWS,
            min_corners_per_view: 16,
            skip_bad_views: false,
            min_view_conditioning: 1e-2,
            min_conditioning: 1e-2,
            max_focal_deviation_percent: 2.0,
        }
    }
}

/// One image's share of the fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageReport {
    pub file: String,
    pub markers: usize,
    pub corners: usize,
    /// RMS of the corners' 2-D reprojection errors, pixels.
    pub rms_px: f64,
    pub max_px: f64,
}

/// An image left out of the fit, and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SkippedImage {
    pub file: String,
    pub reason: String,
}

/// Focal lengths and principal point, pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FocalAndCentre {
    pub fl_x: f64,
    pub fl_y: f64,
    pub cx: f64,
    pub cy: f64,
}

/// One standard deviation of each fitted intrinsic.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsDeviation {
    pub fl_x: f64,
    pub fl_y: f64,
    pub cx: f64,
    pub cy: f64,
    /// In the model's order (k1, k2, p1, p2 or k1..k4).
    pub distortion: [f64; 4],
}

/// What the calibration command reports beside the calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    /// `OPENCV` or `OPENCV_FISHEYE`.
    pub model: String,
    /// RMS over all corners of the 2-D reprojection error, pixels.
    pub rms_reprojection_px: f64,
    pub views: usize,
    pub corners: usize,
    pub iterations: usize,
    /// σ₄/σ₁ of Zhang's system: near 0, the views do not fix the focal length.
    pub zhang_conditioning: f64,
    /// The closed-form start.
    pub initial: FocalAndCentre,
    pub standard_deviation: IntrinsicsDeviation,
    pub images: Vec<ImageReport>,
    pub skipped: Vec<SkippedImage>,
    /// The RMS reprojection error after each round whose corners were found
    /// again in rectified images ([`rectified`]), where it lowered it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rectified_rounds_rms_px: Vec<f64>,
}

/// The fit, its report, and each used view's pose.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrationResult {
    pub calibration: Calibration,
    pub report: CalibrationReport,
    /// `camera_from_board` (OpenCV axes) per image in `report.images`.
    pub poses: Vec<ViewPose>,
}

fn list(skipped: &[SkippedImage]) -> String {
    if skipped.is_empty() {
        return String::new();
    }
    let items: Vec<String> = skipped
        .iter()
        .map(|s| format!("{} ({})", s.file, s.reason))
        .collect();
    format!("; left out: {}", items.join(", "))
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("no images")]
    NoImages,
    #[error(transparent)]
    SizeMismatch(#[from] SizeMismatch),
    #[error(
        "{image}: {corners} corners of the board found ({markers} markers); a view needs at \
         least {min} (pass --skip-bad-views to leave such images out)"
    )]
    TooFewCorners {
        image: String,
        corners: usize,
        markers: usize,
        min: usize,
    },
    #[error(
        "{image}: the board's corners nearly lie on a line (homography conditioning \
         {conditioning:.1e}, at least {min:.0e} needed) (pass --skip-bad-views to leave \
         such images out)"
    )]
    DegenerateView {
        image: String,
        conditioning: f64,
        min: f64,
    },
    #[error(
        "{usable} usable views of the board, at least {min} needed ({RECOMMENDED_VIEWS}–40 \
         make a good calibration){}",
        list(.skipped)
    )]
    TooFewViews {
        usable: usize,
        min: usize,
        skipped: Vec<SkippedImage>,
    },
    #[error(
        "the views do not determine the focal length: Zhang's system has σ₄/σ₁ = \
         {conditioning:.1e}, at least {min:.0e} needed. The board is nearly parallel to the \
         image plane in every view (or parallel across views): tilt it 20–45° in different \
         directions"
    )]
    Degenerate { conditioning: f64, min: f64 },
    #[error(
        "{reason} (Zhang's σ₄/σ₁ = {conditioning:.1e}): usually the board is nearly parallel \
         to the image plane in every view, or corners are misplaced; tilt it 20–45° in \
         different directions"
    )]
    NoClosedForm {
        reason: zhang::ZhangError,
        conditioning: f64,
    },
    #[error(
        "the views determine {field} only to ±{percent:.1} % (at most {max_percent} %): tilt \
         the board 20–45° in different directions and cover the whole image"
    )]
    IllConditioned {
        field: &'static str,
        percent: f64,
        max_percent: f64,
    },
    #[error(
        "{image}: a corner does not project through the initial guess (behind the camera or beyond the lens model)"
    )]
    InitialNotProjecting { image: String },
    #[error(transparent)]
    Refine(refine::RefineError),
    #[error("the fitted camera is unusable: {0}")]
    Invalid(CameraError),
    #[error("{image}: a corner does not project through the fitted camera")]
    NotProjecting { image: String },
}

/// Board points and pixels of a view.
fn corners(view: &BoardView) -> (Vec<DVec2>, Vec<DVec2>) {
    view.points.iter().map(|p| (p.board, p.pixel)).unzip()
}

/// The image size every view must share: the first view's.
fn common_size(views: &[BoardView]) -> Result<(u32, u32), CalibrateError> {
    let first = views.first().ok_or(CalibrateError::NoImages)?;
    let (width, height) = (first.width, first.height);
    if let Some(v) = views
        .iter()
        .find(|v| (v.width, v.height) != (width, height))
    {
        return Err(SizeMismatch {
            image: v.name.clone(),
            width: v.width,
            height: v.height,
            first: first.name.clone(),
            first_width: width,
            first_height: height,
        }
        .into());
    }
    Ok((width, height))
}

/// A view's board points and their pixels.
type ViewCorners = (Vec<DVec2>, Vec<DVec2>);

/// The views the fit uses, each with its corners and pixel homography, and
/// those left out.
struct UsableViews<'a> {
    used: Vec<&'a BoardView>,
    data: Vec<ViewCorners>,
    homographies: Vec<glam::DMat3>,
    skipped: Vec<SkippedImage>,
}

/// Why `v` cannot be used, if it cannot: too few corners, or corners that
/// leave its homography undetermined. Otherwise its corners and homography.
fn check_view(
    v: &BoardView,
    options: &CalibrateOptions,
) -> Result<(ViewCorners, glam::DMat3), CalibrateError> {
    if v.points.len() < options.min_corners_per_view {
        return Err(CalibrateError::TooFewCorners {
            image: v.name.clone(),
            corners: v.points.len(),
            markers: v.markers(),
            min: options.min_corners_per_view,
        });
    }
    let (board, pixels) = corners(v);
    match zhang::pixel_homography(&board, &pixels) {
        Some(h) if h.conditioning >= options.min_view_conditioning => Ok(((board, pixels), h.h)),
        h => Err(CalibrateError::DegenerateView {
            image: v.name.clone(),
            conditioning: h.map_or(0.0, |h| h.conditioning),
            min: options.min_view_conditioning,
        }),
    }
}

/// A refused view as the report lists it: the refusal without the image's
/// name (the report names it) or the hint to skip it (it was).
fn skipped_image(v: &BoardView, refusal: &CalibrateError) -> SkippedImage {
    let reason = refusal.to_string();
    let reason = reason
        .strip_prefix(&format!("{}: ", v.name))
        .unwrap_or(&reason);
    let reason = reason
        .split(" (pass --skip-bad-views")
        .next()
        .unwrap_or(reason);
    SkippedImage {
        file: v.name.clone(),
        reason: reason.to_owned(),
    }
}

/// Checks every view; a refused one fails the calibration unless
/// `skip_bad_views`, and too few usable views always do.
fn usable_views<'a>(
    views: &'a [BoardView],
    options: &CalibrateOptions,
) -> Result<UsableViews<'a>, CalibrateError> {
    let mut usable = UsableViews {
        used: Vec::new(),
        data: Vec::new(),
        homographies: Vec::new(),
        skipped: Vec::new(),
    };
    for v in views {
        match check_view(v, options) {
            Ok((corners, h)) => {
                usable.used.push(v);
                usable.data.push(corners);
                usable.homographies.push(h);
            }
            Err(e) if options.skip_bad_views => usable.skipped.push(skipped_image(v, &e)),
            Err(e) => return Err(e),
        }
    }
    if usable.used.len() < options.min_views.max(2) {
        return Err(CalibrateError::TooFewViews {
            usable: usable.used.len(),
            min: options.min_views.max(2),
            skipped: usable.skipped,
        });
    }
    Ok(usable)
}

/// The closed-form start for the model, refused when the views leave the
/// focal length undetermined.
fn initial_guess(
    usable: &UsableViews<'_>,
    options: &CalibrateOptions,
    (width, height): (u32, u32),
) -> Result<zhang::Initial, CalibrateError> {
    let initial = match options.model {
        LensModel::OpenCv => {
            let k0_inv = zhang::preconditioner(width, height).inverse();
            let conditioning = zhang::conditioning(&usable.homographies, &k0_inv).unwrap_or(0.0);
            if !(conditioning >= options.min_conditioning) {
                return Err(CalibrateError::Degenerate {
                    conditioning,
                    min: options.min_conditioning,
                });
            }
            zhang::initialise_pinhole(&usable.data, &usable.homographies, width, height).map_err(
                |reason| CalibrateError::NoClosedForm {
                    reason,
                    conditioning,
                },
            )?
        }
        LensModel::OpenCvFisheye => zhang::initialise_fisheye(&usable.data, width, height)
            .map_err(|reason| CalibrateError::NoClosedForm {
                reason,
                conditioning: f64::NAN,
            })?,
    };
    if !(initial.conditioning >= options.min_conditioning) {
        return Err(CalibrateError::Degenerate {
            conditioning: initial.conditioning,
            min: options.min_conditioning,
        });
    }
    Ok(initial)
}

/// Levenberg–Marquardt from the start, refused when the focal lengths
/// come out too uncertain.
fn refine_views(
    usable: &UsableViews<'_>,
    initial: &zhang::Initial,
    options: &CalibrateOptions,
) -> Result<refine::Refined, CalibrateError> {
    let view_corners: Vec<refine::ViewCorners> = usable
        .data
        .iter()
        .map(|(b, p)| (b.as_slice(), p.as_slice()))
        .collect();
    let refined = refine::refine(initial.intrinsics, initial.poses.clone(), &view_corners)
        .map_err(|e| match e {
            refine::RefineError::InitialNotProjecting { view } => {
                CalibrateError::InitialNotProjecting {
                    image: usable.used[view].name.clone(),
                }
            }
            e => CalibrateError::Refine(e),
        })?;
    let sd = refined.standard_deviation;
    for (field, value, sd) in [
        ("fl_x", refined.intrinsics.fx, sd[0]),
        ("fl_y", refined.intrinsics.fy, sd[1]),
    ] {
        let percent = 100.0 * sd / value.abs();
        if !(percent <= options.max_focal_deviation_percent) {
            return Err(CalibrateError::IllConditioned {
                field,
                percent,
                max_percent: options.max_focal_deviation_percent,
            });
        }
    }
    Ok(refined)
}

/// Each image's reprojection errors as the agent will see them: through
/// the shared camera. Returns the reports, the sum of squared errors and
/// the corner count.
fn image_reports(
    usable: &UsableViews<'_>,
    poses: &[ViewPose],
    calibration: &Calibration,
) -> Result<(Vec<ImageReport>, f64, usize), CalibrateError> {
    let mut images = Vec::with_capacity(usable.used.len());
    let (mut total, mut count) = (0.0, 0);
    for ((v, pose), (board, pixels)) in usable.used.iter().zip(poses).zip(&usable.data) {
        let mut sum = 0.0;
        let mut max: f64 = 0.0;
        for (b, p) in board.iter().zip(pixels) {
            let c = pose.camera_point(*b);
            let px = calibration
                .project(DVec3::new(c.x, -c.y, -c.z))
                .ok_or_else(|| CalibrateError::NotProjecting {
                    image: v.name.clone(),
                })?;
            let e = (px - *p).length_squared();
            sum += e;
            max = max.max(e.sqrt());
        }
        total += sum;
        count += board.len();
        images.push(ImageReport {
            file: v.name.clone(),
            markers: v.markers(),
            corners: board.len(),
            rms_px: (sum / board.len() as f64).sqrt(),
            max_px: max,
        });
    }
    Ok((images, total, count))
}

/// Fits the camera to the views (all of one camera, one image size).
pub fn calibrate(
    views: &[BoardView],
    options: &CalibrateOptions,
) -> Result<CalibrationResult, CalibrateError> {
    let (width, height) = common_size(views)?;
    let usable = usable_views(views, options)?;
    let initial = initial_guess(&usable, options, (width, height))?;
    let refined = refine_views(&usable, &initial, options)?;
    let calibration = refined.intrinsics.calibration(width, height);
    calibration.validate().map_err(CalibrateError::Invalid)?;
    let (images, total, count) = image_reports(&usable, &refined.poses, &calibration)?;
    let s = refined.standard_deviation;
    let k0 = initial.intrinsics;
    Ok(CalibrationResult {
        calibration,
        report: CalibrationReport {
            model: options.model.name().to_owned(),
            rms_reprojection_px: (total / count as f64).sqrt(),
            views: usable.used.len(),
            corners: count,
            iterations: refined.iterations,
            zhang_conditioning: initial.conditioning,
            initial: FocalAndCentre {
                fl_x: k0.fx,
                fl_y: k0.fy,
                cx: k0.cx,
                cy: k0.cy,
            },
            standard_deviation: IntrinsicsDeviation {
                fl_x: s[0],
                fl_y: s[1],
                cx: s[2],
                cy: s[3],
                distortion: [s[4], s[5], s[6], s[7]],
            },
            images,
            skipped: usable.skipped,
            rectified_rounds_rms_px: Vec::new(),
        },
        poses: refined.poses,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use board::{BoardPoint, grid_layout};
    use rhocap_shared::camera::CameraModel;
    use synthetic::{PoseSampler, SplitMix, board_poses, visible_corners};

    pub(crate) fn opencv_camera() -> Calibration {
        Intrinsics {
            model: LensModel::OpenCv,
            fx: 520.0,
            fy: 515.0,
            cx: 323.5,
            cy: 250.0,
            distortion: [-0.2, 0.05, 1e-3, -5e-4],
        }
        .calibration(640, 512)
    }

    pub(crate) fn fisheye_camera() -> Calibration {
        Intrinsics {
            model: LensModel::OpenCvFisheye,
            fx: 250.0,
            fy: 249.0,
            cx: 318.0,
            cy: 258.0,
            distortion: [0.04, -0.01, 2e-3, -2e-4],
        }
        .calibration(640, 512)
    }

    /// Views of the exact corners (plus Gaussian pixel noise).
    fn exact_views(
        camera: &Calibration,
        sampler: &PoseSampler,
        count: usize,
        noise_px: f64,
        seed: u64,
    ) -> Vec<BoardView> {
        let layout = grid_layout(7, 5, 0, 0.05, 0.065);
        let mut rng = SplitMix::new(seed ^ 0x5eed);
        board_poses(camera, &layout, sampler, count, seed)
            .iter()
            .enumerate()
            .map(|(i, pose)| {
                let points = visible_corners(camera, &layout, pose, 3.0)
                    .into_iter()
                    .flat_map(|(id, px)| {
                        let m = layout.find(id).unwrap().corners_world();
                        (0..4)
                            .map(|k| BoardPoint {
                                marker_id: id,
                                board: m[k].truncate(),
                                pixel: px[k],
                            })
                            .collect::<Vec<_>>()
                    })
                    .map(|mut p| {
                        p.pixel += DVec2::new(rng.normal(), rng.normal()) * noise_px;
                        p
                    })
                    .collect();
                BoardView {
                    name: format!("view{i:02}.png"),
                    width: camera.width,
                    height: camera.height,
                    points,
                }
            })
            .collect()
    }

    fn fisheye_sampler() -> PoseSampler {
        PoseSampler {
            max_centre_angle: 1.0,
            distance_m: (0.25, 0.5),
            ..PoseSampler::default()
        }
    }

    fn close(got: f64, want: f64, tolerance: f64) -> bool {
        (got - want).abs() <= tolerance
    }

    #[test]
    fn exact_corners_give_the_exact_camera() {
        for (truth, sampler, model) in [
            (opencv_camera(), PoseSampler::default(), LensModel::OpenCv),
            (
                fisheye_camera(),
                fisheye_sampler(),
                LensModel::OpenCvFisheye,
            ),
        ] {
            let views = exact_views(&truth, &sampler, 20, 0.0, 1);
            let r = calibrate(&views, &CalibrateOptions::new(model)).unwrap();
            let c = r.calibration;
            assert_eq!(r.report.views, 20);
            assert!(
                r.report.rms_reprojection_px < 1e-6,
                "{model:?}: {:?}",
                r.report
            );
            assert!(
                close(c.fl_x, truth.fl_x, 1e-6)
                    && close(c.fl_y, truth.fl_y, 1e-6)
                    && close(c.cx, truth.cx, 1e-6)
                    && close(c.cy, truth.cy, 1e-6),
                "{model:?}: {c:?}"
            );
            let coefficients = |m| match m {
                CameraModel::OpenCv { k1, k2, p1, p2 } => [k1, k2, p1, p2],
                CameraModel::OpenCvFisheye { k1, k2, k3, k4 } => [k1, k2, k3, k4],
                CameraModel::Pinhole => [0.0; 4],
            };
            for (got, want) in coefficients(c.model).iter().zip(coefficients(truth.model)) {
                assert!(close(*got, want, 1e-9), "{model:?}: {:?}", c.model);
            }
        }
    }

    /// σ = 0.3 px of corner noise (each axis): the 2-D RMS is √2·0.3 =
    /// 0.42 px, and the estimate stays within 3 of its own standard
    /// deviations and 0.2 % (focal) and 1.5 px (centre) of the truth.
    /// Measured: OPENCV fl_x 520.15 (+0.03 %, 0.35σ), cx 322.63 (−0.87 px,
    /// 1.7σ); OPENCV_FISHEYE fl_x 250.07 (+0.03 %), cy 258.24 (+0.24 px, 1.4σ).
    #[test]
    fn corner_noise_degrades_the_fit_gracefully() {
        for (truth, sampler, model) in [
            (opencv_camera(), PoseSampler::default(), LensModel::OpenCv),
            (
                fisheye_camera(),
                fisheye_sampler(),
                LensModel::OpenCvFisheye,
            ),
        ] {
            let views = exact_views(&truth, &sampler, 20, 0.3, 1);
            let r = calibrate(&views, &CalibrateOptions::new(model)).unwrap();
            let (c, s) = (r.calibration, r.report.standard_deviation);
            let rms = r.report.rms_reprojection_px;
            assert!((0.38..0.46).contains(&rms), "{model:?}: rms {rms}");
            for (name, got, want, sd, limit) in [
                ("fl_x", c.fl_x, truth.fl_x, s.fl_x, 0.002 * truth.fl_x),
                ("fl_y", c.fl_y, truth.fl_y, s.fl_y, 0.002 * truth.fl_y),
                ("cx", c.cx, truth.cx, s.cx, 1.5),
                ("cy", c.cy, truth.cy, s.cy, 1.5),
            ] {
                let e = (got - want).abs();
                assert!(
                    e <= limit && e <= 3.0 * sd && sd < 1.0,
                    "{model:?} {name}: {got} against {want} (σ {sd})"
                );
            }
            for image in &r.report.images {
                assert!(image.rms_px < 0.6 && image.max_px < 2.0, "{image:?}");
            }
        }
    }

    #[test]
    fn too_few_views_are_refused() {
        let views = exact_views(&opencv_camera(), &PoseSampler::default(), 3, 0.0, 4);
        let e = calibrate(&views, &CalibrateOptions::new(LensModel::OpenCv)).unwrap_err();
        assert!(
            matches!(
                e,
                CalibrateError::TooFewViews {
                    usable: 3,
                    min: 4,
                    ..
                }
            ),
            "{e}"
        );
        assert!(
            e.to_string()
                .starts_with("3 usable views of the board, at least 4 needed"),
            "{e}"
        );
        let e = calibrate(&[], &CalibrateOptions::new(LensModel::OpenCv)).unwrap_err();
        assert!(matches!(e, CalibrateError::NoImages), "{e}");
    }

    #[test]
    fn a_view_with_too_few_corners_is_refused_or_left_out() {
        let mut views = exact_views(&opencv_camera(), &PoseSampler::default(), 6, 0.0, 5);
        // Three markers of view03 (12 corners) are all that is left of it.
        views[3].points.truncate(12);
        let options = CalibrateOptions::new(LensModel::OpenCv);
        let e = calibrate(&views, &options).unwrap_err();
        assert_eq!(
            e.to_string(),
            "view03.png: 12 corners of the board found (3 markers); a view needs at least 16 \
             (pass --skip-bad-views to leave such images out)"
        );
        let skip = CalibrateOptions {
            skip_bad_views: true,
            ..options
        };
        let r = calibrate(&views, &skip).unwrap();
        assert_eq!(r.report.views, 5);
        assert_eq!(
            r.report.skipped,
            vec![SkippedImage {
                file: "view03.png".into(),
                reason: "12 corners of the board found (3 markers); a view needs at least 16"
                    .into()
            }]
        );
        assert!(r.report.images.iter().all(|i| i.file != "view03.png"));
        // Left out until too few remain: the refusal lists what was left out.
        for v in &mut views[..2] {
            v.points.truncate(4);
        }
        let e = calibrate(&views, &skip).unwrap_err().to_string();
        assert!(
            e.starts_with("3 usable views of the board, at least 4 needed")
                && e.contains("left out: view00.png (4 corners")
                && e.contains("view03.png (12 corners"),
            "{e}"
        );
    }

    #[test]
    fn a_view_whose_corners_lie_on_a_line_is_refused() {
        let mut views = exact_views(&opencv_camera(), &PoseSampler::default(), 5, 0.0, 6);
        let line: Vec<BoardPoint> = (0..20)
            .map(|i| BoardPoint {
                marker_id: i / 4,
                board: DVec2::new(0.01 * f64::from(i), 0.0),
                pixel: DVec2::new(100.0 + 10.0 * f64::from(i), 200.0 + 3.0 * f64::from(i)),
            })
            .collect();
        views[2].points = line;
        let e = calibrate(&views, &CalibrateOptions::new(LensModel::OpenCv)).unwrap_err();
        assert!(
            matches!(&e, CalibrateError::DegenerateView { image, .. } if image == "view02.png"),
            "{e}"
        );
        assert!(e.to_string().contains("nearly lie on a line"), "{e}");
    }

    /// Boards parallel to the image plane in every view: Zhang's σ₄/σ₁ is
    /// at the noise floor. Measured at σ = 0.3 px, 20 views: tilted 0°, 2°,
    /// 5°, 10°, 20° from the image plane gives 1.1e-3, 1.2e-3, 7.3e-3,
    /// 3.0e-2, 1.2e-1 without distortion and 3.1e-3, 3.5e-3, 6.8e-3,
    /// 2.6e-2, 1.1e-1 through the fisheye's ray homographies; with OPENCV
    /// distortion the homographies of distorted pixels floor it at 1.2e-2,
    /// and the closed form then has no real solution.
    #[test]
    fn boards_parallel_to_the_image_plane_are_refused() {
        let flat = PoseSampler {
            tilt: (0.0, 0.0),
            from_image_plane: true,
            ..PoseSampler::default()
        };
        let mut pinhole = opencv_camera();
        pinhole.model = CameraModel::Pinhole;
        let views = exact_views(&pinhole, &flat, 20, 0.3, 3);
        let e = calibrate(&views, &CalibrateOptions::new(LensModel::OpenCv)).unwrap_err();
        assert!(matches!(e, CalibrateError::Degenerate { .. }), "{e}");
        assert!(
            e.to_string().contains("nearly parallel to the image plane"),
            "{e}"
        );
        let views = exact_views(&opencv_camera(), &flat, 20, 0.3, 3);
        let e = calibrate(&views, &CalibrateOptions::new(LensModel::OpenCv)).unwrap_err();
        assert!(matches!(e, CalibrateError::NoClosedForm { .. }), "{e}");
        assert!(
            e.to_string().contains("nearly parallel to the image plane"),
            "{e}"
        );
        let fisheye = PoseSampler {
            distance_m: (0.25, 0.5),
            max_centre_angle: 1.0,
            ..flat
        };
        let views = exact_views(&fisheye_camera(), &fisheye, 20, 0.3, 3);
        let e = calibrate(&views, &CalibrateOptions::new(LensModel::OpenCvFisheye)).unwrap_err();
        assert!(matches!(e, CalibrateError::Degenerate { .. }), "{e}");
        // Tilted 10° they calibrate, if less precisely.
        let tilted = PoseSampler {
            tilt: (10f64.to_radians(), 10f64.to_radians()),
            ..flat
        };
        let views = exact_views(&opencv_camera(), &tilted, 20, 0.3, 3);
        let r = calibrate(&views, &CalibrateOptions::new(LensModel::OpenCv)).unwrap();
        assert!(
            close(r.calibration.fl_x, 520.0, 0.01 * 520.0),
            "{:?}",
            r.calibration
        );
    }
}
