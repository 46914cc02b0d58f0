//! Camera intrinsics: pinhole, OpenCV (Brown–Conrady, as nerfstudio's `OPENCV`) and OpenCV
//! fisheye (nerfstudio's `OPENCV_FISHEYE`).
//!
//! Conventions, chosen to match nerfstudio's `transforms.json`:
//! - camera axes are OpenGL's: x right, y up, the camera looks along −z;
//! - pixel coordinates have their origin at the top-left *corner* of the image, x right, y down,
//!   so pixel (i, j) covers [i, i+1) × [j, j+1) and its centre is (i + 0.5, j + 0.5);
//! - distortion acts on normalised coordinates in OpenCV axes (x right, y down, z forward),
//!   obtained from OpenGL axes by negating y and z.

// `!(a < b)` is deliberate: it also rejects NaN, which `a >= b` would let through.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use core::f64::consts::PI;
use core::fmt;

use glam::{DVec2, DVec3};
use serde::{Deserialize, Serialize};

/// Largest angle from the optical axis a fisheye calibration is trusted at: just short of π
/// because at π every azimuth collapses onto one image point and `unproject` is undefined.
pub const FISHEYE_MAX_THETA: f64 = 0.999 * PI;

/// Newton iterations before `unproject` gives up.
const MAX_ITERATIONS: usize = 100;

/// Lens model and its distortion coefficients.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum CameraModel {
    /// No distortion.
    Pinhole,
    /// OpenCV radial (k1, k2) + tangential (p1, p2) distortion.
    OpenCv { k1: f64, k2: f64, p1: f64, p2: f64 },
    /// OpenCV fisheye: equidistant with θ_d = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸); sees beyond 90°.
    OpenCvFisheye { k1: f64, k2: f64, k3: f64, k4: f64 },
}

/// Intrinsic calibration of one camera (nerfstudio field names).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub model: CameraModel,
    pub width: u32,
    pub height: u32,
    /// Focal lengths in pixels.
    pub fl_x: f64,
    pub fl_y: f64,
    /// Principal point in pixels, in the corner-origin convention (image centre = width / 2).
    pub cx: f64,
    pub cy: f64,
}

/// Largest width or height of a camera image, and of any image the host reads: 16384 (an 8K
/// frame is 7680 wide; the widest common lat-long environment maps are 16384).
pub const MAX_IMAGE_SIDE: u32 = 16_384;
/// Largest pixel count of a camera image, and of any image the host reads: 2²⁷ = 16384 × 8192
/// (an 8K frame has 33 M). As RGB f32 that is 1.5 GiB, so nothing bigger is ever allocated
/// from a size a file or a message declares.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 27;
/// Focal lengths (pixels) must lie within these multiples of the image diagonal (pixels).
/// 0.05× admits every real fisheye: an equidistant lens imaging θ_max off axis on a circle of
/// radius r has f = r/θ_max, so a 280° lens whose circle fills the short side of a 16:9 frame
/// has f ≈ 0.14× the diagonal, and one whose circle is half that size ≈ 0.07×. 100× admits a
/// 1600 mm telephoto on a 1-inch sensor (f/diagonal is focal length over sensor diagonal,
/// whatever the resolution). Below the range the pixel footprint of a surface point, distance
/// over f, grows without bound (f = 1e-320 made it ∞); above it the camera sees nothing.
pub const FOCAL_LENGTH_DIAGONALS: (f64, f64) = (0.05, 100.0);
/// The principal point may lie up to one image size beyond each edge: cx in [−w, 2w],
/// cy in [−h, 2h] (off-centre crops and shifted lenses stay well inside).
pub const PRINCIPAL_POINT_MARGIN: f64 = 1.0;
/// Largest magnitude of a distortion coefficient. Real lenses have |k| well below 10; the bound
/// keeps θ_d and the radial polynomial finite everywhere `project` evaluates them (θ ≤ π).
pub const MAX_DISTORTION_COEFFICIENT: f64 = 1000.0;

/// Why a [`Calibration`] is unusable; each says which field and why.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CameraError {
    ZeroSize {
        width: u32,
        height: u32,
    },
    /// Width or height above [`MAX_IMAGE_SIDE`], or more than [`MAX_IMAGE_PIXELS`] pixels.
    ImageTooLarge {
        width: u32,
        height: u32,
    },
    /// A focal length that is not positive, or not finite.
    BadFocalLength {
        fl_x: f64,
        fl_y: f64,
    },
    /// A positive focal length outside [`FOCAL_LENGTH_DIAGONALS`] × the image diagonal
    /// (`field` is `fl_x` or `fl_y`; `min`, `max` in pixels).
    FocalLengthOutOfRange {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    NonFinitePrincipalPoint {
        cx: f64,
        cy: f64,
    },
    /// `cx` or `cy` more than [`PRINCIPAL_POINT_MARGIN`] image sizes beyond the image.
    PrincipalPointOutsideImage {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    NonFiniteDistortion,
    /// A distortion coefficient (`k1` … `p2`) beyond ±[`MAX_DISTORTION_COEFFICIENT`].
    DistortionOutOfRange {
        field: &'static str,
        value: f64,
    },
}

impl fmt::Display for CameraError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ZeroSize { width, height } => {
                write!(f, "camera image size {width}x{height} is empty")
            }
            Self::ImageTooLarge { width, height } => write!(
                f,
                "camera image size {width}x{height} is too large (at most {MAX_IMAGE_SIDE} \
                 per side and {MAX_IMAGE_PIXELS} pixels)"
            ),
            Self::BadFocalLength { fl_x, fl_y } => write!(
                f,
                "focal lengths must be positive and finite (fl_x = {fl_x}, fl_y = {fl_y})"
            ),
            Self::FocalLengthOutOfRange {
                field,
                value,
                min,
                max,
            } => write!(
                f,
                "{field} = {value:?} px is outside {}x to {}x the image diagonal \
                 ({min:.3} to {max:.1} px)",
                FOCAL_LENGTH_DIAGONALS.0, FOCAL_LENGTH_DIAGONALS.1
            ),
            Self::NonFinitePrincipalPoint { cx, cy } => {
                write!(f, "principal point is not finite (cx = {cx}, cy = {cy})")
            }
            Self::PrincipalPointOutsideImage {
                field,
                value,
                min,
                max,
            } => write!(
                f,
                "{field} = {value:?} px is outside {min} to {max} px (the principal point may \
                 lie at most one image size beyond an edge)"
            ),
            Self::NonFiniteDistortion => write!(f, "distortion coefficients are not finite"),
            Self::DistortionOutOfRange { field, value } => write!(
                f,
                "distortion coefficient {field} = {value:?} is beyond ±{MAX_DISTORTION_COEFFICIENT}"
            ),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for CameraError {}

impl Calibration {
    /// An undistorted camera.
    pub fn pinhole(width: u32, height: u32, fl_x: f64, fl_y: f64, cx: f64, cy: f64) -> Self {
        Self {
            model: CameraModel::Pinhole,
            width,
            height,
            fl_x,
            fl_y,
            cx,
            cy,
        }
    }

    /// Checks the calibration can be used, by the rules every entrance applies (capture
    /// folders, recordings, the live link): a nonzero image of at most [`MAX_IMAGE_SIDE`] per
    /// side and [`MAX_IMAGE_PIXELS`] pixels; finite focal lengths within
    /// [`FOCAL_LENGTH_DIAGONALS`] × the image diagonal; a finite principal point at most
    /// [`PRINCIPAL_POINT_MARGIN`] image sizes beyond each edge; finite distortion coefficients
    /// within ±[`MAX_DISTORTION_COEFFICIENT`].
    pub fn validate(&self) -> Result<(), CameraError> {
        let (width, height) = (self.width, self.height);
        if width == 0 || height == 0 {
            return Err(CameraError::ZeroSize { width, height });
        }
        if width > MAX_IMAGE_SIDE
            || height > MAX_IMAGE_SIDE
            || u64::from(width) * u64::from(height) > MAX_IMAGE_PIXELS
        {
            return Err(CameraError::ImageTooLarge { width, height });
        }
        let good_fl = |f: f64| f.is_finite() && f > 0.0;
        if !good_fl(self.fl_x) || !good_fl(self.fl_y) {
            return Err(CameraError::BadFocalLength {
                fl_x: self.fl_x,
                fl_y: self.fl_y,
            });
        }
        let diagonal = libm::hypot(f64::from(width), f64::from(height));
        let (min, max) = (
            FOCAL_LENGTH_DIAGONALS.0 * diagonal,
            FOCAL_LENGTH_DIAGONALS.1 * diagonal,
        );
        for (field, value) in [("fl_x", self.fl_x), ("fl_y", self.fl_y)] {
            if !(value >= min && value <= max) {
                return Err(CameraError::FocalLengthOutOfRange {
                    field,
                    value,
                    min,
                    max,
                });
            }
        }
        if !self.cx.is_finite() || !self.cy.is_finite() {
            return Err(CameraError::NonFinitePrincipalPoint {
                cx: self.cx,
                cy: self.cy,
            });
        }
        for (field, value, size) in [("cx", self.cx, width), ("cy", self.cy, height)] {
            let size = f64::from(size);
            let (min, max) = (
                -PRINCIPAL_POINT_MARGIN * size,
                (1.0 + PRINCIPAL_POINT_MARGIN) * size,
            );
            if !(value >= min && value <= max) {
                return Err(CameraError::PrincipalPointOutsideImage {
                    field,
                    value,
                    min,
                    max,
                });
            }
        }
        let coefficients = match self.model {
            CameraModel::Pinhole => [("k1", 0.0), ("k2", 0.0), ("p1", 0.0), ("p2", 0.0)],
            CameraModel::OpenCv { k1, k2, p1, p2 } => {
                [("k1", k1), ("k2", k2), ("p1", p1), ("p2", p2)]
            }
            CameraModel::OpenCvFisheye { k1, k2, k3, k4 } => {
                [("k1", k1), ("k2", k2), ("k3", k3), ("k4", k4)]
            }
        };
        if coefficients.iter().any(|(_, v)| !v.is_finite()) {
            return Err(CameraError::NonFiniteDistortion);
        }
        if let Some(&(field, value)) = coefficients
            .iter()
            .find(|(_, v)| !(libm::fabs(*v) <= MAX_DISTORTION_COEFFICIENT))
        {
            return Err(CameraError::DistortionOutOfRange { field, value });
        }
        Ok(())
    }

    /// Largest angle from the optical axis (radians) at which `project` answers: beyond it the
    /// model is not monotone (the image would fold back on itself). π/2 (exclusive) at most for
    /// pinhole and OpenCV, [`FISHEYE_MAX_THETA`] at most for fisheye.
    pub fn max_view_angle_radians(&self) -> f64 {
        match self.model {
            CameraModel::Pinhole => PI / 2.0,
            CameraModel::OpenCv { k1, k2, .. } => libm::atan(libm::sqrt(opencv_max_r2(k1, k2))),
            CameraModel::OpenCvFisheye { k1, k2, k3, k4 } => fisheye_max_theta([k1, k2, k3, k4]),
        }
    }

    /// Projects `p_camera` (OpenGL camera axes: x right, y up, looking along −z) to pixel
    /// coordinates (origin at the top-left corner, x right, y down; pixel (i, j) has its centre
    /// at (i + 0.5, j + 0.5)). The result may lie outside the image.
    ///
    /// `None` when the point cannot be imaged: for pinhole/OpenCV when it is not in front
    /// (z ≥ −tiny·|p|) or lies beyond the radius where the distortion stops being monotone
    /// (there the distorted image folds back and `unproject` could not return it); for fisheye
    /// when its angle θ from the optical axis (which may exceed 90°, i.e. z ≥ 0 is fine) is not
    /// below [`Calibration::max_view_angle_radians`].
    pub fn project(&self, p_camera: DVec3) -> Option<DVec2> {
        if !p_camera.is_finite() {
            return None;
        }
        // OpenGL → OpenCV axes.
        let (x, y, z) = (p_camera.x, -p_camera.y, -p_camera.z);
        let (xn, yn) = match self.model {
            CameraModel::Pinhole | CameraModel::OpenCv { .. } => {
                if !(z > 1e-12 * p_camera.length()) {
                    return None;
                }
                let (a, b) = (x / z, y / z);
                match self.model {
                    CameraModel::OpenCv { k1, k2, p1, p2 } => {
                        let (xd, yd, det) = opencv_distort(k1, k2, p1, p2, a, b);
                        if !(a * a + b * b < opencv_max_r2(k1, k2)) || !(det > 0.0) {
                            return None;
                        }
                        (xd, yd)
                    }
                    _ => (a, b),
                }
            }
            CameraModel::OpenCvFisheye { k1, k2, k3, k4 } => {
                let k = [k1, k2, k3, k4];
                let rho = libm::hypot(x, y);
                if rho == 0.0 && z <= 0.0 {
                    return None; // zero vector, or straight behind (θ = π)
                }
                let theta = libm::atan2(rho, z);
                if !(theta < FISHEYE_MAX_THETA) {
                    return None;
                }
                if !fisheye_monotone_quick(k, theta * theta) && !(theta < fisheye_max_theta(k)) {
                    return None;
                }
                if rho == 0.0 {
                    (0.0, 0.0)
                } else {
                    let theta_d = fisheye_theta_d(k, theta);
                    (theta_d * x / rho, theta_d * y / rho)
                }
            }
        };
        Some(DVec2::new(
            self.fl_x * xn + self.cx,
            self.fl_y * yn + self.cy,
        ))
    }

    /// Unit ray direction (OpenGL camera axes) through a pixel position (conventions as in
    /// [`Calibration::project`]), so that `project(unproject(p)) == p`. OpenCV distortion is
    /// inverted by 2-D Newton iteration, fisheye by a bracketed Newton solve for θ.
    ///
    /// `None` when the iteration does not converge or the only solution is outside the
    /// model's monotone region (the pixel is not the image of any valid direction).
    pub fn unproject(&self, pixel: DVec2) -> Option<DVec3> {
        if !pixel.is_finite() {
            return None;
        }
        let xd = (pixel.x - self.cx) / self.fl_x;
        let yd = (pixel.y - self.cy) / self.fl_y;
        if !xd.is_finite() || !yd.is_finite() {
            return None;
        }
        // Direction in OpenCV axes.
        let dir_cv = match self.model {
            CameraModel::Pinhole => DVec3::new(xd, yd, 1.0),
            CameraModel::OpenCv { k1, k2, p1, p2 } => {
                let (x, y) = opencv_undistort(k1, k2, p1, p2, xd, yd)?;
                DVec3::new(x, y, 1.0)
            }
            CameraModel::OpenCvFisheye { k1, k2, k3, k4 } => {
                let k = [k1, k2, k3, k4];
                let theta_d = libm::hypot(xd, yd);
                if theta_d == 0.0 {
                    DVec3::Z
                } else {
                    let theta = fisheye_theta(k, theta_d)?;
                    let s = libm::sin(theta) / theta_d;
                    DVec3::new(s * xd, s * yd, libm::cos(theta))
                }
            }
        };
        // OpenCV → OpenGL axes.
        let dir = DVec3::new(dir_cv.x, -dir_cv.y, -dir_cv.z);
        let len = dir.length();
        (len > 0.0 && len.is_finite()).then(|| dir / len)
    }
}

/// OpenCV distortion of normalised coordinates; also returns the Jacobian determinant, whose
/// sign tells whether the map is locally orientation-preserving (i.e. invertible) there.
fn opencv_distort(k1: f64, k2: f64, p1: f64, p2: f64, x: f64, y: f64) -> (f64, f64, f64) {
    let (fx, fy, j) = opencv_residual_jacobian(k1, k2, p1, p2, x, y, 0.0, 0.0);
    (fx, fy, j[0] * j[3] - j[1] * j[2])
}

/// Distorted position minus (xd, yd), and its Jacobian [∂fx/∂x, ∂fx/∂y, ∂fy/∂x, ∂fy/∂y]
/// (the same formulation as nerfstudio's `_compute_residual_and_jacobian`).
#[allow(clippy::too_many_arguments)]
fn opencv_residual_jacobian(
    k1: f64,
    k2: f64,
    p1: f64,
    p2: f64,
    x: f64,
    y: f64,
    xd: f64,
    yd: f64,
) -> (f64, f64, [f64; 4]) {
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + k2 * r2);
    let fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd;
    let fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd;
    // ∂radial/∂x = 2x(k1 + 2k2 r²), likewise for y.
    let dr = 2.0 * (k1 + 2.0 * k2 * r2);
    let (dr_x, dr_y) = (x * dr, y * dr);
    let fx_x = radial + x * dr_x + 2.0 * p1 * y + 6.0 * p2 * x;
    let fx_y = x * dr_y + 2.0 * p1 * x + 2.0 * p2 * y;
    let fy_x = y * dr_x + 2.0 * p1 * x + 2.0 * p2 * y;
    let fy_y = radial + y * dr_y + 6.0 * p1 * y + 2.0 * p2 * x;
    (fx, fy, [fx_x, fx_y, fy_x, fy_y])
}

/// Squared undistorted radius below which the radial part r(1 + k1r² + k2r⁴) is increasing:
/// the smallest positive root s of 1 + 3k1·s + 5k2·s² (∞ when there is none).
fn opencv_max_r2(k1: f64, k2: f64) -> f64 {
    let (a, b, c) = (5.0 * k2, 3.0 * k1, 1.0);
    let mut best = f64::INFINITY;
    if a == 0.0 {
        if b < 0.0 {
            best = -c / b;
        }
        return best;
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return best;
    }
    // Numerically stable roots q/a and c/q.
    let q = -0.5 * (b + libm::copysign(libm::sqrt(disc), b));
    for root in [q / a, if q != 0.0 { c / q } else { f64::NAN }] {
        if root > 0.0 && root < best {
            best = root;
        }
    }
    best
}

/// Inverts OpenCV distortion by Newton iteration from the distorted point; the solution is
/// accepted only inside the monotone region, so a folded-back branch is never returned.
fn opencv_undistort(k1: f64, k2: f64, p1: f64, p2: f64, xd: f64, yd: f64) -> Option<(f64, f64)> {
    let (mut x, mut y) = (xd, yd);
    let tolerance = 1e-14 * (1.0 + libm::hypot(xd, yd));
    for _ in 0..MAX_ITERATIONS {
        let (fx, fy, [fx_x, fx_y, fy_x, fy_y]) =
            opencv_residual_jacobian(k1, k2, p1, p2, x, y, xd, yd);
        let det = fx_x * fy_y - fx_y * fy_x;
        if libm::hypot(fx, fy) <= tolerance && det > 0.0 {
            return (x * x + y * y < opencv_max_r2(k1, k2)).then_some((x, y));
        }
        if !(libm::fabs(det) > 1e-300) {
            return None;
        }
        x -= (fx * fy_y - fy * fx_y) / det;
        y -= (fy * fx_x - fx * fy_x) / det;
        if !x.is_finite() || !y.is_finite() {
            return None;
        }
    }
    None
}

fn fisheye_theta_d(k: [f64; 4], theta: f64) -> f64 {
    let t = theta * theta;
    theta * (1.0 + t * (k[0] + t * (k[1] + t * (k[2] + t * k[3]))))
}

fn fisheye_dtheta_d(k: [f64; 4], theta: f64) -> f64 {
    let t = theta * theta;
    1.0 + t * (3.0 * k[0] + t * (5.0 * k[1] + t * (7.0 * k[2] + t * 9.0 * k[3])))
}

/// Cheap sufficient test that dθ_d/dθ > 0 for all θ² ≤ `t_max`: bound every negative term of
/// 1 + 3k1·t + 5k2·t² + 7k3·t³ + 9k4·t⁴ by its value at `t_max`.
fn fisheye_monotone_quick(k: [f64; 4], t_max: f64) -> bool {
    let mut lower = 1.0;
    let mut tp = 1.0;
    for (i, ki) in k.iter().enumerate() {
        tp *= t_max;
        let a = (2 * i + 3) as f64 * ki;
        if a < 0.0 {
            lower += a * tp;
        }
    }
    lower > 0.0
}

/// First θ where θ_d(θ) stops increasing, capped at [`FISHEYE_MAX_THETA`].
fn fisheye_max_theta(k: [f64; 4]) -> f64 {
    if fisheye_monotone_quick(k, FISHEYE_MAX_THETA * FISHEYE_MAX_THETA) {
        return FISHEYE_MAX_THETA;
    }
    const STEPS: usize = 1024;
    let step = FISHEYE_MAX_THETA / STEPS as f64;
    let mut lo = 0.0;
    for i in 1..=STEPS {
        let hi = step * i as f64;
        if !(fisheye_dtheta_d(k, hi) > 0.0) {
            let mut hi = hi;
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if fisheye_dtheta_d(k, mid) > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            return lo;
        }
        lo = hi;
    }
    FISHEYE_MAX_THETA
}

/// Solves θ_d(θ) = `theta_d` for θ in the monotone range by Newton steps that fall back to
/// bisection whenever they leave the bracket, so it always converges when a root exists.
fn fisheye_theta(k: [f64; 4], theta_d: f64) -> Option<f64> {
    let theta_max = fisheye_max_theta(k);
    if !(theta_d < fisheye_theta_d(k, theta_max)) {
        return None;
    }
    let (mut lo, mut hi) = (0.0, theta_max);
    let mut theta = theta_d.clamp(lo, hi);
    for _ in 0..MAX_ITERATIONS {
        let f = fisheye_theta_d(k, theta) - theta_d;
        if libm::fabs(f) <= 1e-15 * (1.0 + theta_d) {
            return Some(theta);
        }
        if f > 0.0 {
            hi = theta;
        } else {
            lo = theta;
        }
        let next = theta - f / fisheye_dtheta_d(k, theta);
        theta = if next > lo && next < hi {
            next
        } else {
            0.5 * (lo + hi)
        };
        if hi - lo <= 1e-16 * hi {
            return Some(theta);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn base(model: CameraModel) -> Calibration {
        Calibration {
            model,
            ..Calibration::pinhole(640, 480, 500.0, 510.0, 320.5, 239.5)
        }
    }

    #[test]
    fn pinhole_hand_value() {
        let cal = Calibration::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0);
        // OpenCV axes: (0.2, -0.1, 2) → normalised (0.1, -0.05).
        let px = cal.project(DVec3::new(0.2, 0.1, -2.0)).unwrap();
        assert!((px - DVec2::new(370.0, 215.0)).length() < 1e-12, "{px}");
        // The optical axis hits the principal point; behind the camera is refused.
        let c = cal.project(DVec3::new(0.0, 0.0, -1.0)).unwrap();
        assert_eq!(c, DVec2::new(320.0, 240.0));
        assert!(cal.project(DVec3::new(0.0, 0.0, 1.0)).is_none());
        assert!(cal.project(DVec3::new(1.0, 0.0, 0.0)).is_none());
        assert!(cal.project(DVec3::ZERO).is_none());
        let d = cal.unproject(DVec2::new(320.0, 240.0)).unwrap();
        assert!((d - DVec3::NEG_Z).length() < 1e-15);
        // Up in the camera is up in the image (smaller row).
        let d = cal.unproject(DVec2::new(320.0, 0.0)).unwrap();
        assert!(d.y > 0.0 && d.z < 0.0);
    }

    #[test]
    fn fisheye_hand_value_beyond_90_degrees() {
        let cal = base(CameraModel::OpenCvFisheye {
            k1: 0.0,
            k2: 0.0,
            k3: 0.0,
            k4: 0.0,
        });
        // 90° to the right: θ_d = π/2.
        let px = cal.project(DVec3::X).unwrap();
        assert!((px - DVec2::new(320.5 + 500.0 * PI / 2.0, 239.5)).length() < 1e-9);
        // 120° off axis, upwards (z > 0 in OpenGL axes).
        let theta = 120f64.to_radians();
        let p = DVec3::new(0.0, libm::sin(theta), -libm::cos(theta));
        let px = cal.project(p).unwrap();
        assert!((px - DVec2::new(320.5, 239.5 - 510.0 * theta)).length() < 1e-9);
        assert!((cal.unproject(px).unwrap() - p).length() < 1e-12);
        assert!(cal.project(DVec3::Z).is_none());
    }

    #[test]
    fn opencv_fold_is_refused() {
        // r(1 - 0.5 r²) peaks at r² = 2/3.
        let cal = base(CameraModel::OpenCv {
            k1: -0.5,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
        });
        assert!((cal.max_view_angle_radians() - libm::atan(libm::sqrt(2.0 / 3.0))).abs() < 1e-12);
        assert!(cal.project(DVec3::new(0.8, 0.0, -1.0)).is_some());
        assert!(cal.project(DVec3::new(0.9, 0.0, -1.0)).is_none());
        // Beyond the peak distorted radius (0.544) nothing maps there.
        assert!(
            cal.unproject(DVec2::new(320.5 + 500.0 * 0.6, 239.5))
                .is_none()
        );
    }

    #[test]
    fn fisheye_fold_is_refused() {
        // θ(1 − 0.3θ²) peaks where 1 − 0.9θ² = 0.
        let cal = base(CameraModel::OpenCvFisheye {
            k1: -0.3,
            k2: 0.0,
            k3: 0.0,
            k4: 0.0,
        });
        let theta_max = 1.0 / libm::sqrt(0.9);
        assert!((cal.max_view_angle_radians() - theta_max).abs() < 1e-12);
        let at = |theta: f64| DVec3::new(libm::sin(theta), 0.0, -libm::cos(theta));
        let px = cal.project(at(theta_max - 1e-3)).unwrap();
        assert!((cal.unproject(px).unwrap() - at(theta_max - 1e-3)).length() < 1e-9);
        assert!(cal.project(at(theta_max + 1e-3)).is_none());
        let peak = theta_max * (1.0 - 0.3 * theta_max * theta_max);
        assert!(
            cal.unproject(DVec2::new(320.5 + 500.0 * (peak + 1e-6), 239.5))
                .is_none()
        );
    }

    #[test]
    fn validate_rejects_bad_values() {
        assert!(base(CameraModel::Pinhole).validate().is_ok());
        let mut c = base(CameraModel::Pinhole);
        c.fl_x = 0.0;
        assert!(matches!(
            c.validate(),
            Err(CameraError::BadFocalLength { .. })
        ));
        c = base(CameraModel::Pinhole);
        c.width = 0;
        assert!(matches!(c.validate(), Err(CameraError::ZeroSize { .. })));
        c = base(CameraModel::OpenCv {
            k1: f64::NAN,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
        });
        assert_eq!(c.validate(), Err(CameraError::NonFiniteDistortion));
    }

    /// Every rule of `validate`, one case each: an edit of the 640×480 base camera (diagonal
    /// 800 px) and the outcome, `ok` or the message.
    #[test]
    fn calibration_rules() {
        fn check(model: CameraModel, edit: fn(&mut Calibration), expect: &str) {
            let mut c = base(model);
            edit(&mut c);
            let got = match c.validate() {
                Ok(()) => "ok".to_owned(),
                Err(e) => e.to_string(),
            };
            assert_eq!(got, expect, "{c:?}");
        }
        let fisheye = CameraModel::OpenCvFisheye {
            k1: 0.0,
            k2: 0.0,
            k3: 0.0,
            k4: 0.0,
        };
        let opencv = CameraModel::OpenCv {
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
        };
        let focal_range = "0.05x to 100x the image diagonal (40.000 to 80000.0 px)";
        type Edit = fn(&mut Calibration);
        let cases: &[(CameraModel, Edit, &str)] = &[
            (CameraModel::Pinhole, |_| {}, "ok"),
            // The tester's crashes: zero and subnormal focal lengths.
            (
                CameraModel::Pinhole,
                |c| c.fl_x = 0.0,
                "focal lengths must be positive and finite (fl_x = 0, fl_y = 510)",
            ),
            (
                CameraModel::Pinhole,
                |c| c.fl_x = 1e-320,
                "fl_x = 1e-320 px is outside $R",
            ),
            (
                CameraModel::Pinhole,
                |c| c.fl_y = 5e-324,
                "fl_y = 5e-324 px is outside $R",
            ),
            (
                CameraModel::Pinhole,
                |c| c.fl_y = -500.0,
                "focal lengths must be positive and finite (fl_x = 500, fl_y = -500)",
            ),
            (
                CameraModel::Pinhole,
                |c| c.fl_x = f64::NAN,
                "focal lengths must be positive and finite (fl_x = NaN, fl_y = 510)",
            ),
            (
                CameraModel::Pinhole,
                |c| c.fl_x = f64::INFINITY,
                "focal lengths must be positive and finite (fl_x = inf, fl_y = 510)",
            ),
            (
                CameraModel::Pinhole,
                |c| c.fl_x = 39.9,
                "fl_x = 39.9 px is outside $R",
            ),
            (CameraModel::Pinhole, |c| c.fl_x = 40.0, "ok"),
            (CameraModel::Pinhole, |c| c.fl_y = 80000.0, "ok"),
            (
                CameraModel::Pinhole,
                |c| c.fl_y = 80000.5,
                "fl_y = 80000.5 px is outside $R",
            ),
            // A 280° equidistant fisheye whose circle fills the short side, and one whose
            // circle is half as big.
            (fisheye, |c| c.fl_x = 240.0 / 140f64.to_radians(), "ok"),
            (fisheye, |c| c.fl_y = 120.0 / 140f64.to_radians(), "ok"),
            (
                CameraModel::Pinhole,
                |c| c.cy = f64::NAN,
                "principal point is not finite (cx = 320.5, cy = NaN)",
            ),
            (CameraModel::Pinhole, |c| c.cx = -640.0, "ok"),
            (CameraModel::Pinhole, |c| c.cy = 960.0, "ok"),
            (
                CameraModel::Pinhole,
                |c| c.cx = 1280.5,
                "cx = 1280.5 px is outside -640 to 1280 px (the principal point may lie at \
                 most one image size beyond an edge)",
            ),
            (
                CameraModel::Pinhole,
                |c| c.cy = -480.5,
                "cy = -480.5 px is outside -480 to 960 px (the principal point may lie at \
                 most one image size beyond an edge)",
            ),
            (
                CameraModel::Pinhole,
                |c| c.height = 0,
                "camera image size 640x0 is empty",
            ),
            (
                CameraModel::Pinhole,
                |c| c.width = 16385,
                "camera image size 16385x480 is too large (at most 16384 per side and \
                 134217728 pixels)",
            ),
            (
                CameraModel::Pinhole,
                |c| {
                    (c.width, c.height) = (16384, 16384);
                    (c.cx, c.cy, c.fl_x, c.fl_y) = (8192.0, 8192.0, 9000.0, 9000.0);
                },
                "camera image size 16384x16384 is too large (at most 16384 per side and \
                 134217728 pixels)",
            ),
            (
                CameraModel::Pinhole,
                |c| {
                    (c.width, c.height) = (16384, 8192);
                    (c.cx, c.cy, c.fl_x, c.fl_y) = (8192.0, 4096.0, 9000.0, 9000.0);
                },
                "ok",
            ),
            (
                opencv,
                |c| {
                    c.model = CameraModel::OpenCv {
                        k1: -0.3,
                        k2: 0.1,
                        p1: 1e-3,
                        p2: -1e-3,
                    }
                },
                "ok",
            ),
            (
                opencv,
                |c| {
                    c.model = CameraModel::OpenCv {
                        k1: 0.0,
                        k2: f64::INFINITY,
                        p1: 0.0,
                        p2: 0.0,
                    }
                },
                "distortion coefficients are not finite",
            ),
            (
                opencv,
                |c| {
                    c.model = CameraModel::OpenCv {
                        k1: 0.0,
                        k2: 0.0,
                        p1: 1000.5,
                        p2: 0.0,
                    }
                },
                "distortion coefficient p1 = 1000.5 is beyond ±1000",
            ),
            (
                fisheye,
                |c| {
                    c.model = CameraModel::OpenCvFisheye {
                        k1: 0.0,
                        k2: 0.0,
                        k3: 0.0,
                        k4: -1e300,
                    }
                },
                "distortion coefficient k4 = -1e300 is beyond ±1000",
            ),
        ];
        for &(model, edit, expect) in cases {
            check(model, edit, &expect.replace("$R", focal_range));
        }
    }

    fn models() -> impl Strategy<Value = CameraModel> {
        prop_oneof![
            Just(CameraModel::Pinhole),
            (
                -0.15..0.15f64,
                -0.05..0.05f64,
                -0.005..0.005f64,
                -0.005..0.005f64
            )
                .prop_map(|(k1, k2, p1, p2)| CameraModel::OpenCv { k1, k2, p1, p2 }),
            (
                -0.05..0.05f64,
                -0.01..0.01f64,
                -0.002..0.002f64,
                -0.0005..0.0005f64
            )
                .prop_map(|(k1, k2, k3, k4)| CameraModel::OpenCvFisheye {
                    k1,
                    k2,
                    k3,
                    k4
                }),
        ]
    }

    proptest! {
        #[test]
        fn pixel_round_trip(model in models(), u in 0.0..640.0f64, v in 0.0..480.0f64) {
            let cal = base(model);
            let px = DVec2::new(u, v);
            // Every pixel of the image is reachable with moderate distortion.
            let d = cal.unproject(px).unwrap();
            prop_assert!((d.length() - 1.0).abs() < 1e-12);
            let back = cal.project(d).unwrap();
            prop_assert!((back - px).length() < 1e-7, "{px} -> {d} -> {back}");
        }

        #[test]
        fn point_round_trip(
            model in models(),
            theta in 0.0..1.0f64,
            phi in 0.0..(2.0 * PI),
            dist in 0.01..100.0f64,
        ) {
            let cal = base(model);
            // Fisheye is tested out to ~143°, the others to ~57° off axis.
            let theta = if matches!(model, CameraModel::OpenCvFisheye { .. }) { theta * 2.5 } else { theta };
            let dir = DVec3::new(
                libm::sin(theta) * libm::cos(phi),
                libm::sin(theta) * libm::sin(phi),
                -libm::cos(theta),
            );
            // Points beyond the monotone region are refused by project; all others come back.
            if let Some(px) = cal.project(dir * dist) {
                let back = cal.unproject(px).unwrap();
                prop_assert!((back - dir).length() < 1e-9, "{dir} -> {px} -> {back}");
            } else {
                prop_assert!(!matches!(model, CameraModel::Pinhole));
            }
        }
    }
}
