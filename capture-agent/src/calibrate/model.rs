//! The calibrated camera as the optimiser sees it: intrinsics as numbers,
//! poses as rotation vectors, projection in OpenCV axes.
//!
//! The formulas are `rhocap_shared::camera`'s (a test holds them to
//! `Calibration::project` point for point), without its monotone-range
//! search per call: the refinement projects every corner some thirty times
//! per iteration. The final fit is checked through `Calibration::project`
//! itself.

use glam::{DMat3, DQuat, DVec2, DVec3};
use rhocap_shared::camera::{Calibration, CameraModel, FISHEYE_MAX_THETA};

/// The lens models the calibration fits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LensModel {
    /// `OPENCV`: k1, k2 radial, p1, p2 tangential.
    OpenCv,
    /// `OPENCV_FISHEYE`: equidistant with k1..k4.
    OpenCvFisheye,
}

impl LensModel {
    pub fn name(self) -> &'static str {
        match self {
            Self::OpenCv => "OPENCV",
            Self::OpenCvFisheye => "OPENCV_FISHEYE",
        }
    }
}

/// Focal lengths, principal point (pixels, corner-origin convention) and
/// the model's four distortion coefficients (k1, k2, p1, p2 or k1..k4).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub model: LensModel,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: [f64; 4],
}

/// Parameters of [`Intrinsics`] in the optimiser's vector.
pub const INTRINSIC_PARAMETERS: usize = 8;

impl Intrinsics {
    pub fn to_vector(&self) -> [f64; INTRINSIC_PARAMETERS] {
        let d = self.distortion;
        [self.fx, self.fy, self.cx, self.cy, d[0], d[1], d[2], d[3]]
    }

    pub fn from_vector(model: LensModel, v: &[f64]) -> Self {
        Self {
            model,
            fx: v[0],
            fy: v[1],
            cx: v[2],
            cy: v[3],
            distortion: [v[4], v[5], v[6], v[7]],
        }
    }

    /// The lens of a calibration (a pinhole as `OPENCV` without distortion).
    pub fn of(calibration: &Calibration) -> Self {
        let (model, distortion) = match calibration.model {
            CameraModel::Pinhole => (LensModel::OpenCv, [0.0; 4]),
            CameraModel::OpenCv { k1, k2, p1, p2 } => (LensModel::OpenCv, [k1, k2, p1, p2]),
            CameraModel::OpenCvFisheye { k1, k2, k3, k4 } => {
                (LensModel::OpenCvFisheye, [k1, k2, k3, k4])
            }
        };
        Self {
            model,
            fx: calibration.fl_x,
            fy: calibration.fl_y,
            cx: calibration.cx,
            cy: calibration.cy,
            distortion,
        }
    }

    pub fn calibration(&self, width: u32, height: u32) -> Calibration {
        let [a, b, c, d] = self.distortion;
        Calibration {
            model: match self.model {
                LensModel::OpenCv => CameraModel::OpenCv {
                    k1: a,
                    k2: b,
                    p1: c,
                    p2: d,
                },
                LensModel::OpenCvFisheye => CameraModel::OpenCvFisheye {
                    k1: a,
                    k2: b,
                    k3: c,
                    k4: d,
                },
            },
            width,
            height,
            fl_x: self.fx,
            fl_y: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    /// Pixel position of a point in OpenCV camera axes (x right, y down,
    /// z forward); `None` where the model cannot image it (behind a
    /// pinhole-type camera, or where the distortion folds over).
    pub fn project(&self, p: DVec3) -> Option<DVec2> {
        let [a, b, c, d] = self.distortion;
        let (xn, yn) = match self.model {
            LensModel::OpenCv => {
                if !(p.z > 1e-12 * p.length()) {
                    return None;
                }
                let (x, y) = (p.x / p.z, p.y / p.z);
                let (k1, k2, p1, p2) = (a, b, c, d);
                let r2 = x * x + y * y;
                let radial = 1.0 + r2 * (k1 + k2 * r2);
                let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
                // Inside the region where the radial part still grows, and
                // the map is locally invertible: what `project` accepts.
                if !(r2 < opencv_max_r2(k1, k2)) {
                    return None;
                }
                let dr = 2.0 * (k1 + 2.0 * k2 * r2);
                let fx_x = radial + x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x;
                let fx_y = x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y;
                let fy_y = radial + y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x;
                if !(fx_x * fy_y - fx_y * fx_y > 0.0) {
                    return None;
                }
                (xd, yd)
            }
            LensModel::OpenCvFisheye => {
                let k = [a, b, c, d];
                let rho = p.x.hypot(p.y);
                if rho == 0.0 {
                    if !(p.z > 0.0) {
                        return None;
                    }
                    (0.0, 0.0)
                } else {
                    let theta = rho.atan2(p.z);
                    // Equidistant θ_d(θ) must still be rising here.
                    if !(theta < FISHEYE_MAX_THETA) || !(fisheye_dtheta_d(k, theta) > 0.0) {
                        return None;
                    }
                    let theta_d = fisheye_theta_d(k, theta);
                    (theta_d * p.x / rho, theta_d * p.y / rho)
                }
            }
        };
        let px = DVec2::new(self.fx * xn + self.cx, self.fy * yn + self.cy);
        px.is_finite().then_some(px)
    }
}

impl Intrinsics {
    /// The unit ray (OpenCV axes) through a pixel position, by Newton steps
    /// on the distortion from the distorted point itself; `None` where they
    /// do not converge inside the model's range. For rendering synthetic
    /// views, many rays a frame: no range search per call.
    pub fn unproject(&self, pixel: DVec2) -> Option<DVec3> {
        let xd = (pixel.x - self.cx) / self.fx;
        let yd = (pixel.y - self.cy) / self.fy;
        let [a, b, c, d] = self.distortion;
        let ray = match self.model {
            LensModel::OpenCv => {
                let (k1, k2, p1, p2) = (a, b, c, d);
                let (mut x, mut y) = (xd, yd);
                let mut converged = false;
                for _ in 0..50 {
                    let r2 = x * x + y * y;
                    let radial = 1.0 + r2 * (k1 + k2 * r2);
                    let fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd;
                    let fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd;
                    if fx.hypot(fy) <= 1e-14 * (1.0 + xd.hypot(yd)) {
                        converged = true;
                        break;
                    }
                    let dr = 2.0 * (k1 + 2.0 * k2 * r2);
                    let fx_x = radial + x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x;
                    let fx_y = x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y;
                    let fy_y = radial + y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x;
                    let det = fx_x * fy_y - fx_y * fx_y;
                    if !(det.abs() > 1e-300) {
                        return None;
                    }
                    x -= (fx * fy_y - fy * fx_y) / det;
                    y -= (fy * fx_x - fx * fx_y) / det;
                }
                (converged && x * x + y * y < opencv_max_r2(k1, k2))
                    .then(|| DVec3::new(x, y, 1.0).normalize())?
            }
            LensModel::OpenCvFisheye => {
                let k = [a, b, c, d];
                let theta_d = xd.hypot(yd);
                if theta_d == 0.0 {
                    return Some(DVec3::Z);
                }
                let mut theta = theta_d;
                let mut converged = false;
                for _ in 0..50 {
                    let f = fisheye_theta_d(k, theta) - theta_d;
                    if f.abs() <= 1e-14 * (1.0 + theta_d) {
                        converged = true;
                        break;
                    }
                    let slope = fisheye_dtheta_d(k, theta);
                    if !(slope > 0.0) {
                        return None;
                    }
                    theta = (theta - f / slope).clamp(0.0, FISHEYE_MAX_THETA);
                }
                if !converged || !(fisheye_dtheta_d(k, theta) > 0.0) {
                    return None;
                }
                let s = theta.sin() / theta_d;
                DVec3::new(s * xd, s * yd, theta.cos())
            }
        };
        ray.is_finite().then_some(ray)
    }
}

/// A board's pose in the camera: `camera_from_board`, OpenCV axes, the
/// rotation as a rotation vector (axis × angle).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewPose {
    pub rotation: DVec3,
    pub translation: DVec3,
}

impl ViewPose {
    pub fn from_matrix(rotation: DMat3, translation: DVec3) -> Self {
        Self {
            rotation: DQuat::from_mat3(&rotation).normalize().to_scaled_axis(),
            translation,
        }
    }

    pub fn rotation_matrix(&self) -> DMat3 {
        DMat3::from_quat(DQuat::from_scaled_axis(self.rotation))
    }

    /// A board point (z = 0 in the board frame) in camera axes.
    pub fn camera_point(&self, board: DVec2) -> DVec3 {
        self.rotation_matrix() * board.extend(0.0) + self.translation
    }

    /// The pose after a small step: rotation δω applied on the left (so the
    /// step is well-conditioned whatever the angle), then the shift δt.
    pub fn stepped(&self, step: &[f64]) -> Self {
        let q = DQuat::from_scaled_axis(DVec3::new(step[0], step[1], step[2]))
            * DQuat::from_scaled_axis(self.rotation);
        Self {
            rotation: q.normalize().to_scaled_axis(),
            translation: self.translation + DVec3::new(step[3], step[4], step[5]),
        }
    }

    /// `world_from_camera` in OpenGL camera axes (the agent's convention),
    /// with the board frame as the world.
    pub fn board_from_camera_gl(&self) -> glam::DMat4 {
        let cv_from_gl = DMat3::from_diagonal(DVec3::new(1.0, -1.0, -1.0));
        let r = self.rotation_matrix().transpose();
        let r_wc = r * cv_from_gl;
        let c = -(r * self.translation);
        glam::DMat4::from_cols(
            r_wc.x_axis.extend(0.0),
            r_wc.y_axis.extend(0.0),
            r_wc.z_axis.extend(0.0),
            c.extend(1.0),
        )
    }
}

/// Squared undistorted radius below which r(1 + k1r² + k2r⁴) is increasing:
/// the smallest positive root of 1 + 3k1·s + 5k2·s² (∞ when none), as in
/// `rhocap_shared::camera`.
pub(crate) fn opencv_max_r2(k1: f64, k2: f64) -> f64 {
    let (a, b, c) = (5.0 * k2, 3.0 * k1, 1.0);
    if a == 0.0 {
        return if b < 0.0 { -c / b } else { f64::INFINITY };
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return f64::INFINITY;
    }
    let q = -0.5 * (b + disc.sqrt().copysign(b));
    [q / a, if q != 0.0 { c / q } else { f64::NAN }]
        .into_iter()
        .filter(|r| *r > 0.0)
        .fold(f64::INFINITY, f64::min)
}

pub(crate) fn fisheye_theta_d(k: [f64; 4], theta: f64) -> f64 {
    let t = theta * theta;
    theta * (1.0 + t * (k[0] + t * (k[1] + t * (k[2] + t * k[3]))))
}

fn fisheye_dtheta_d(k: [f64; 4], theta: f64) -> f64 {
    let t = theta * theta;
    1.0 + t * (3.0 * k[0] + t * (5.0 * k[1] + t * (7.0 * k[2] + t * 9.0 * k[3])))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The optimiser's projection is the shared one, to rounding.
    #[test]
    fn projection_matches_the_shared_camera() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(11);
        for (model, distortion, max_theta) in [
            (LensModel::OpenCv, [-0.2, 0.05, 1e-3, -5e-4], 0.8),
            (LensModel::OpenCvFisheye, [0.04, -0.01, 2e-3, -1e-4], 1.6),
        ] {
            let k = Intrinsics {
                model,
                fx: 510.0,
                fy: 505.0,
                cx: 322.0,
                cy: 251.0,
                distortion,
            };
            let shared = k.calibration(640, 512);
            for _ in 0..2000 {
                let theta: f64 = rng.random_range(0.0..max_theta);
                let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let dist: f64 = rng.random_range(0.1..10.0);
                let cv = DVec3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                ) * dist;
                let ours = k.project(cv).unwrap();
                let theirs = shared.project(DVec3::new(cv.x, -cv.y, -cv.z)).unwrap();
                assert!(
                    (ours - theirs).length() < 1e-9,
                    "{model:?} {cv}: {ours} {theirs}"
                );
                let back = k.unproject(ours).unwrap();
                assert!(
                    (back - cv.normalize()).length() < 1e-9,
                    "{model:?} {cv}: {back}"
                );
            }
        }
    }

    #[test]
    fn pose_steps_compose_on_the_left() {
        let pose = ViewPose::from_matrix(
            DMat3::from_rotation_y(0.7) * DMat3::from_rotation_x(-0.4),
            DVec3::new(0.1, -0.2, 1.5),
        );
        let step = [0.01, -0.02, 0.03, 0.001, 0.002, -0.003];
        let got = pose.stepped(&step).rotation_matrix();
        let want = DMat3::from_quat(DQuat::from_scaled_axis(DVec3::new(0.01, -0.02, 0.03)))
            * pose.rotation_matrix();
        assert!((got - want).abs_diff_eq(DMat3::ZERO, 1e-12));
        // board_from_camera maps the camera centre to the board frame.
        let m = pose.board_from_camera_gl();
        let centre = m.w_axis.truncate();
        assert!((pose.rotation_matrix() * centre + pose.translation).length() < 1e-12);
    }
}
