//! Synthetic calibration views with known truth: board poses drawn from a
//! seed, the corners' exact projections, and rendered images
//! ([`crate::pose::render`]). For the tests, the bench and the synthesizer.

use super::model::{Intrinsics, ViewPose};
use crate::pose::layout::{MarkerLayout, PrintedMarkers};
use glam::{DMat3, DMat4, DQuat, DVec2, DVec3};
use rhocap_shared::camera::Calibration;

/// A small deterministic generator (SplitMix64): the same views on every
/// machine without a dependency.
#[derive(Clone, Debug)]
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u = 1.0 - self.unit();
        let v = self.unit();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// How board poses are drawn, in the camera's OpenCV axes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseSampler {
    /// The board's centre lies within this angle of the optical axis (radians).
    pub max_centre_angle: f64,
    /// Its distance from the camera, metres.
    pub distance_m: (f64, f64),
    /// Tilt of the board (radians, about a random axis in the board) from
    /// facing the camera, or from the image plane with `from_image_plane`.
    pub tilt: (f64, f64),
    /// Tilt from the image plane instead of from the line of sight: with
    /// no tilt, the degenerate case of Zhang's method.
    pub from_image_plane: bool,
    /// A view is kept when at least this share of the markers lies wholly
    /// inside the image, `margin_px` from its edges.
    pub min_markers_inside: f64,
    pub margin_px: f64,
}

impl Default for PoseSampler {
    fn default() -> Self {
        Self {
            max_centre_angle: 0.45,
            distance_m: (0.45, 0.8),
            tilt: (15f64.to_radians(), 45f64.to_radians()),
            from_image_plane: false,
            min_markers_inside: 0.6,
            margin_px: 3.0,
        }
    }
}

/// Each marker's corners where `camera` sees them from `pose`
/// (`camera_from_board`), for the markers wholly inside the image.
pub fn visible_corners(
    camera: &Calibration,
    layout: &MarkerLayout,
    pose: &ViewPose,
    margin_px: f64,
) -> Vec<(u32, [DVec2; 4])> {
    let (w, h) = (f64::from(camera.width), f64::from(camera.height));
    layout
        .markers
        .iter()
        .filter_map(|m| {
            let mut out = [DVec2::ZERO; 4];
            for (o, c) in out.iter_mut().zip(m.corners_world()) {
                let p = pose.camera_point(c.truncate());
                // Facing the camera, in front of it.
                let px = camera.project(DVec3::new(p.x, -p.y, -p.z))?;
                let inside = px.x >= margin_px
                    && px.y >= margin_px
                    && px.x <= w - margin_px
                    && px.y <= h - margin_px;
                if !inside {
                    return None;
                }
                *o = px;
            }
            // Seen from the front: the printed side towards the camera.
            let normal = pose.rotation_matrix() * DVec3::Z;
            (normal.dot(-pose.camera_point(m.corners_world()[0].truncate())) > 0.0)
                .then_some((m.id, out))
        })
        .collect()
}

/// `count` board poses (`camera_from_board`, OpenCV axes) for which the
/// board is well in view, drawn from `seed`.
pub fn board_poses(
    camera: &Calibration,
    layout: &MarkerLayout,
    sampler: &PoseSampler,
    count: usize,
    seed: u64,
) -> Vec<ViewPose> {
    let mut rng = SplitMix::new(seed);
    let mut poses = Vec::with_capacity(count);
    let need = (sampler.min_markers_inside * layout.markers.len() as f64).ceil() as usize;
    for _ in 0..count * 1000 {
        if poses.len() == count {
            break;
        }
        let angle = sampler.max_centre_angle * rng.unit().sqrt();
        let phi = rng.range(0.0, std::f64::consts::TAU);
        let dir = DVec3::new(
            angle.sin() * phi.cos(),
            angle.sin() * phi.sin(),
            angle.cos(),
        );
        let centre = dir * rng.range(sampler.distance_m.0, sampler.distance_m.1);
        // The board's +z (towards a viewer) towards the camera, then tilted.
        let n0 = if sampler.from_image_plane {
            -DVec3::Z
        } else {
            -dir
        };
        let any = n0.any_orthonormal_vector();
        let axis = DQuat::from_axis_angle(n0, rng.range(0.0, std::f64::consts::TAU)) * any;
        let normal = DQuat::from_axis_angle(axis, rng.range(sampler.tilt.0, sampler.tilt.1)) * n0;
        let x0 = normal.any_orthonormal_vector();
        let x = DQuat::from_axis_angle(normal, rng.range(0.0, std::f64::consts::TAU)) * x0;
        let y = normal.cross(x);
        let pose = ViewPose::from_matrix(DMat3::from_cols(x, y, normal), centre);
        if visible_corners(camera, layout, &pose, sampler.margin_px).len() >= need.max(1) {
            poses.push(pose);
        }
    }
    poses
}

/// The board rendered from `pose`: 8-bit codes, linear in luminance
/// (paper white 230, ink 12, background 100), anti-aliased edges.
pub fn render_view(
    camera: &Intrinsics,
    width: u32,
    height: u32,
    layout: &MarkerLayout,
    pose: &ViewPose,
) -> Vec<u16> {
    let printed = PrintedMarkers::new(layout);
    let world_from_camera: DMat4 = pose.board_from_camera_gl();
    let white = crate::pose::render::PAPER_WHITE;
    let lum = crate::pose::render::render_luminance_with_rays(
        &printed,
        width,
        height,
        |px| camera.unproject(px).map(|r| DVec3::new(r.x, -r.y, -r.z)),
        &world_from_camera,
        std::f64::consts::PI,
        100.0 / 230.0 * white,
    );
    lum.iter()
        .map(|&l| (f64::from(l) / white * 230.0).round().clamp(0.0, 255.0) as u16)
        .collect()
}

/// Markers of `layout` as a camera of `calibration` sees them from
/// `world_from_camera` (OpenGL axes), as [`render_view`] renders a board:
/// 8-bit codes, paper white 230, background 100. The light camera's
/// placement tests' images.
pub fn render_markers(
    calibration: &Calibration,
    layout: &MarkerLayout,
    world_from_camera: &DMat4,
) -> Vec<u16> {
    let printed = PrintedMarkers::new(layout);
    let white = crate::pose::render::PAPER_WHITE;
    let lum = crate::pose::render::render_luminance_with_rays(
        &printed,
        calibration.width,
        calibration.height,
        |px| calibration.unproject(px),
        world_from_camera,
        std::f64::consts::PI,
        100.0 / 230.0 * white,
    );
    lum.iter()
        .map(|&l| (f64::from(l) / white * 230.0).round().clamp(0.0, 255.0) as u16)
        .collect()
}
