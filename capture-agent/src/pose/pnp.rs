//! The camera's pose from 2-D/3-D corner pairs of every marker seen.
//!
//! SQPnP (Terzakis & Lourakis 2020) gives the global minimum of its
//! object-space error from any number of points, planar layouts included,
//! with no initial guess. Levenberg–Marquardt then minimises what the user
//! judges a pose by: the reprojection error in pixels, through the
//! calibration's own distortion. A marker whose corners sit far off the
//! fit (a misread id, a tag moved on the table) is dropped and the rest
//! refitted.

use glam::{DMat3, DMat4, DQuat, DVec2, DVec3};
use rhocap_shared::camera::Calibration;

/// One corner: where it is in the object frame, where it was seen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Correspondence {
    pub marker_id: u32,
    pub world: DVec3,
    pub pixel: DVec2,
}

/// The corners of every detection whose id the layout places (other
/// tags in view are ignored), in the layout's corner order.
pub fn correspondences(
    detections: &[super::detect::MarkerDetection],
    layout: &super::layout::MarkerLayout,
) -> Vec<Correspondence> {
    detections
        .iter()
        .filter_map(|d| Some((d, layout.find(d.id)?)))
        .flat_map(|(d, m)| {
            d.corners_px
                .iter()
                .zip(m.corners_world())
                .map(|(&pixel, world)| Correspondence {
                    marker_id: d.id,
                    world,
                    pixel,
                })
        })
        .collect()
}

#[derive(Clone, Debug, PartialEq)]
pub struct PoseFit {
    /// Camera-to-world, OpenGL camera axes (as the capture format).
    pub world_from_camera: DMat4,
    /// Root mean square of the corners' reprojection errors.
    pub rms_reprojection_px: f64,
    pub max_reprojection_px: f64,
    pub markers_used: Vec<u32>,
    pub markers_dropped: Vec<u32>,
}

/// A fit worse than this (RMS over all corners) is checked for one
/// outlying marker: refitted without each marker in turn, the marker is
/// dropped when that cuts the RMS by `OUTLIER_FACTOR`.
const OUTLIER_FLOOR_PX: f64 = 1.0;
const OUTLIER_FACTOR: f64 = 4.0;

/// `camera_from_world` in OpenCV axes (x right, y down, z forward), which
/// is what PnP solves for.
#[derive(Clone, Copy, Debug)]
struct CvPose {
    rotation: DMat3,
    translation: DVec3,
}

impl CvPose {
    fn camera_point_gl(&self, world: DVec3) -> DVec3 {
        let p = self.rotation * world + self.translation;
        DVec3::new(p.x, -p.y, -p.z)
    }

    fn world_from_camera_gl(&self) -> DMat4 {
        let cv_from_gl = DMat3::from_diagonal(DVec3::new(1.0, -1.0, -1.0));
        let r_wc = self.rotation.transpose() * cv_from_gl;
        let c = -(self.rotation.transpose() * self.translation);
        DMat4::from_cols(
            r_wc.x_axis.extend(0.0),
            r_wc.y_axis.extend(0.0),
            r_wc.z_axis.extend(0.0),
            c.extend(1.0),
        )
    }

    /// Small rotation (axis × angle, applied on the left) and shift.
    fn perturbed(&self, delta: &[f64; 6]) -> Self {
        let w = DVec3::new(delta[0], delta[1], delta[2]);
        let q = DQuat::from_scaled_axis(w);
        Self {
            rotation: DMat3::from_quat(q) * self.rotation,
            translation: DMat3::from_quat(q) * self.translation
                + DVec3::new(delta[3], delta[4], delta[5]),
        }
    }
}

fn residuals(camera: &Calibration, pose: &CvPose, points: &[Correspondence]) -> Option<Vec<f64>> {
    let mut r = Vec::with_capacity(points.len() * 2);
    for c in points {
        let px = camera.project(pose.camera_point_gl(c.world))?;
        r.push(px.x - c.pixel.x);
        r.push(px.y - c.pixel.y);
    }
    Some(r)
}

fn sum_sq(r: &[f64]) -> f64 {
    r.iter().map(|v| v * v).sum()
}

/// SQPnP on normalised, undistorted coordinates, relative to the points'
/// centroid (its interface is f32).
fn initial_pose(camera: &Calibration, points: &[Correspondence]) -> Option<CvPose> {
    let centroid = points.iter().map(|c| c.world).sum::<DVec3>() / points.len() as f64;
    let mut world = Vec::with_capacity(points.len());
    let mut image = Vec::with_capacity(points.len());
    for c in points {
        let d = camera.unproject(c.pixel)?;
        // OpenGL → OpenCV axes; the ray must point forwards.
        let (x, y, z) = (d.x, -d.y, -d.z);
        if z <= 1e-9 {
            return None;
        }
        let p = c.world - centroid;
        world.push(glam030::Vec3::new(p.x as f32, p.y as f32, p.z as f32));
        image.push(glam030::Vec2::new((x / z) as f32, (y / z) as f32));
    }
    let mut solver = sqpnp::Solver::<sqpnp::DefaultParameters>::new();
    if !solver.solve(&world, &image, None) {
        return None;
    }
    let s = solver.best_solution()?;
    let r = s.rotation_matrix().to_cols_array().map(f64::from);
    let t = s.translation();
    let rotation = DMat3::from_cols_array(&r);
    // Re-orthonormalise the f32 rotation before refining in f64.
    let rotation = DMat3::from_quat(DQuat::from_mat3(&rotation).normalize());
    let translation = DVec3::new(t.x as f64, t.y as f64, t.z as f64) - rotation * centroid;
    Some(CvPose {
        rotation,
        translation,
    })
}

/// Levenberg–Marquardt on the pixel residuals, central-difference Jacobian
/// (six parameters, a few dozen corners: cheap next to detection).
fn refine(camera: &Calibration, mut pose: CvPose, points: &[Correspondence]) -> CvPose {
    let Some(mut r) = residuals(camera, &pose, points) else {
        return pose;
    };
    let mut cost = sum_sq(&r);
    let mut lambda = 1e-3;
    for _ in 0..30 {
        let n = r.len();
        let mut jac = nalgebra::DMatrix::<f64>::zeros(n, 6);
        let mut ok = true;
        for k in 0..6 {
            let h = if k < 3 {
                1e-6
            } else {
                1e-6 * (1.0 + pose.translation.length())
            };
            let mut d = [0.0; 6];
            d[k] = h;
            let plus = residuals(camera, &pose.perturbed(&d), points);
            d[k] = -h;
            let minus = residuals(camera, &pose.perturbed(&d), points);
            let (Some(plus), Some(minus)) = (plus, minus) else {
                ok = false;
                break;
            };
            for i in 0..n {
                jac[(i, k)] = (plus[i] - minus[i]) / (2.0 * h);
            }
        }
        if !ok {
            break;
        }
        let rv = nalgebra::DVector::from_column_slice(&r);
        let jtj = jac.transpose() * &jac;
        let jtr = jac.transpose() * rv;
        let mut improved = false;
        for _ in 0..8 {
            let mut a = jtj.clone();
            for k in 0..6 {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-&jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let d = [step[0], step[1], step[2], step[3], step[4], step[5]];
            let candidate = pose.perturbed(&d);
            if let Some(rc) = residuals(camera, &candidate, points) {
                let c = sum_sq(&rc);
                if c < cost {
                    let converged = cost - c < 1e-12 * cost.max(1e-30);
                    pose = candidate;
                    r = rc;
                    cost = c;
                    lambda = (lambda * 0.3).max(1e-9);
                    improved = !converged;
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    pose
}

fn fit_rms(camera: &Calibration, points: &[Correspondence]) -> Option<(CvPose, f64)> {
    if points.len() < 4 {
        return None;
    }
    let pose = refine(camera, initial_pose(camera, points)?, points);
    let r = residuals(camera, &pose, points)?;
    Some((pose, (sum_sq(&r) / points.len() as f64).sqrt()))
}

/// The pose that best explains the corners, or `None` when they cannot
/// give one (fewer than 4, behind the camera, a degenerate layout).
pub fn solve(camera: &Calibration, points: &[Correspondence]) -> Option<PoseFit> {
    let mut points = points.to_vec();
    let mut dropped = Vec::new();
    let (mut pose, mut rms) = fit_rms(camera, &points)?;
    loop {
        let mut ids: Vec<u32> = points.iter().map(|c| c.marker_id).collect();
        ids.dedup();
        if rms <= OUTLIER_FLOOR_PX || ids.len() < 3 {
            break;
        }
        let best = ids
            .iter()
            .filter_map(|&id| {
                let rest: Vec<_> = points
                    .iter()
                    .copied()
                    .filter(|c| c.marker_id != id)
                    .collect();
                fit_rms(camera, &rest).map(|(p, e)| (id, p, e))
            })
            .min_by(|a, b| a.2.total_cmp(&b.2));
        match best {
            Some((id, p, e)) if e * OUTLIER_FACTOR <= rms => {
                dropped.push(id);
                points.retain(|c| c.marker_id != id);
                (pose, rms) = (p, e);
            }
            _ => break,
        }
    }
    let r = residuals(camera, &pose, &points)?;
    let errors: Vec<f64> = r.chunks_exact(2).map(|e| e[0].hypot(e[1])).collect();
    let mut used: Vec<u32> = points.iter().map(|c| c.marker_id).collect();
    used.dedup();
    Some(PoseFit {
        world_from_camera: pose.world_from_camera_gl(),
        rms_reprojection_px: rms,
        max_reprojection_px: errors.iter().copied().fold(0.0, f64::max),
        markers_used: used,
        markers_dropped: dropped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn camera() -> Calibration {
        let mut c = Calibration::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0);
        c.model = rhocap_shared::camera::CameraModel::OpenCv {
            k1: -0.12,
            k2: 0.03,
            p1: 0.001,
            p2: -0.0005,
        };
        c
    }

    /// Four markers' corners on a table, seen from a known pose.
    fn scene(world_from_camera: &DMat4, noise_px: f64, seed: u64) -> Vec<Correspondence> {
        let cam = camera();
        let camera_from_world = world_from_camera.inverse();
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let mut out = Vec::new();
        for (id, (x, z)) in [
            (0u32, (-0.5, -0.5)),
            (1, (0.5, -0.5)),
            (2, (0.5, 0.5)),
            (3, (-0.5, 0.5)),
        ] {
            for (dx, dz) in [(-0.05, 0.05), (0.05, 0.05), (0.05, -0.05), (-0.05, -0.05)] {
                let world = DVec3::new(x + dx, 0.0, z + dz);
                let px = cam
                    .project(camera_from_world.transform_point3(world))
                    .unwrap();
                let n = DVec2::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5)
                    * (noise_px * 12f64.sqrt());
                out.push(Correspondence {
                    marker_id: id,
                    world,
                    pixel: px + n,
                });
            }
        }
        out
    }

    fn pose_errors(a: &DMat4, b: &DMat4) -> (f64, f64) {
        let ra = DQuat::from_mat4(a);
        let rb = DQuat::from_mat4(b);
        let deg = ra.angle_between(rb).to_degrees();
        let m = (a.w_axis - b.w_axis).truncate().length();
        (deg, m)
    }

    fn check(eye: DVec3, noise_px: f64, max_deg: f64, max_m: f64, max_rms_px: f64) {
        let truth = rhocap_shared::pose::world_from_camera_looking_at(eye, DVec3::ZERO);
        let points = scene(&truth, noise_px, 7);
        let fit = solve(&camera(), &points).expect("a pose");
        let (deg, m) = pose_errors(&fit.world_from_camera, &truth);
        assert!(
            deg <= max_deg && m <= max_m && fit.rms_reprojection_px <= max_rms_px,
            "eye {eye} noise {noise_px}: {deg:.4}° {m:.5} m rms {:.3} px",
            fit.rms_reprojection_px
        );
        assert_eq!(fit.markers_used.len(), 4);
    }

    #[test]
    fn exact_corners_give_the_exact_pose_through_distortion() {
        check(DVec3::new(0.3, 1.5, 1.2), 0.0, 1e-6, 1e-7, 1e-6);
        check(DVec3::new(-1.8, 0.6, 0.4), 0.0, 1e-6, 1e-7, 1e-6);
    }

    #[test]
    fn pixel_noise_moves_the_pose_a_little() {
        // 0.3 px of corner noise at ~2 m: well under a degree and a centimetre.
        check(DVec3::new(0.3, 1.5, 1.2), 0.3, 0.3, 0.01, 0.5);
    }

    #[test]
    fn a_misplaced_marker_is_dropped() {
        let truth = rhocap_shared::pose::world_from_camera_looking_at(
            DVec3::new(0.3, 1.5, 1.2),
            DVec3::ZERO,
        );
        let mut points = scene(&truth, 0.0, 1);
        // Marker 2's corners claim a place 0.2 m away from where it lies.
        for c in points.iter_mut().filter(|c| c.marker_id == 2) {
            c.world.x += 0.2;
        }
        let fit = solve(&camera(), &points).unwrap();
        assert_eq!(fit.markers_dropped, vec![2]);
        assert_eq!(fit.markers_used.len(), 3);
        let (deg, m) = pose_errors(&fit.world_from_camera, &truth);
        assert!(deg < 1e-5 && m < 1e-6, "{deg} {m}");
    }

    #[test]
    fn too_few_or_degenerate_corners_give_no_pose() {
        let truth = rhocap_shared::pose::world_from_camera_looking_at(
            DVec3::new(0.3, 1.5, 1.2),
            DVec3::ZERO,
        );
        let points = scene(&truth, 0.0, 1);
        assert!(solve(&camera(), &points[..3]).is_none());
        let same: Vec<_> = (0..6).map(|_| points[0]).collect();
        assert!(solve(&camera(), &same).is_none());
    }
}
