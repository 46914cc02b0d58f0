//! Inverse texturing on the CPU: each covered texel is projected into the
//! observation image (exact perspective: the texel's own 3-D point is
//! projected), checked for visibility by a ray cast from the texel to the
//! camera, and sampled bilinearly.
//!
//! Bilinear sampling reads four pixels; next to an occluding edge or a
//! crease some of them show another surface. A per-frame id-and-depth image
//! (one ray per pixel, the CPU counterpart of the paper's id buffer, cast
//! through image-plane bins: `RayCaster::closest_hits_from`)
//! rejects texels whose four taps do not all lie on the texel's own smooth
//! surface: at the texel's depth, on facets within a few degrees of its own.

use super::super::{
    Frame,
    confidence::{ConfidenceWeights, FrameContext},
};
use crate::scene::{Mesh, RayCaster, atlas::TexelGeometry};
use glam::{DMat4, DVec2, DVec3};
use rayon::prelude::*;
use rhocap_shared::camera::Calibration;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    pub radiance: [f64; 3],
    pub pixel: DVec2,
    pub confidence: f64,
}

/// One frame's camera, image and depth image, ready to observe texels.
#[derive(Debug)]
pub struct View<'a> {
    frame: &'a Frame<'a>,
    caster: &'a RayCaster,
    mesh: &'a Mesh,
    camera_from_world: DMat4,
    /// Per pixel centre: distance to the first surface (metres, infinity
    /// where the ray misses) and that surface's facet.
    depth: Vec<(f32, u32)>,
}

/// The facet of a depth-image pixel whose ray met nothing (its depth is ∞).
/// It is never a facet index: a tap on it is never the texel's surface.
const NO_FACET: u32 = u32::MAX;

/// Facets whose normals differ by less than this (cosine) count as one
/// smooth surface for the tap test: a tessellated sphere passes, a box
/// edge does not.
const SAME_SURFACE_COSINE: f64 = 0.966; // 15°

/// Each pixel centre's unit ray in camera axes (None: the lens gives it
/// none), made once per camera: unprojecting through the lens model every
/// frame costs about as much as the binned cast itself.
#[derive(Debug, Default)]
pub struct PixelRays(std::sync::Mutex<Option<CameraRays>>);

type CameraRays = (Calibration, std::sync::Arc<Vec<Option<DVec3>>>);

impl PixelRays {
    pub fn for_camera(&self, cam: &Calibration) -> std::sync::Arc<Vec<Option<DVec3>>> {
        let mut kept = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((c, rays)) = &*kept
            && c == cam
        {
            return rays.clone();
        }
        let (w, h) = (cam.width, cam.height);
        let rays: Vec<Option<DVec3>> = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let px = DVec2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                cam.unproject(px).map(DVec3::normalize)
            })
            .collect();
        let rays = std::sync::Arc::new(rays);
        *kept = Some((*cam, rays.clone()));
        rays
    }
}

impl<'a> View<'a> {
    pub fn new(
        frame: &'a Frame<'a>,
        caster: &'a RayCaster,
        mesh: &'a Mesh,
        rays: &PixelRays,
    ) -> Self {
        let cam = frame.camera;
        let origin = frame.world_from_camera.w_axis.truncate();
        // Poses are rigid (checked at every entrance): their rotation part.
        let rotation = glam::DMat3::from_quat(glam::DQuat::from_mat3(&glam::DMat3::from_mat4(
            frame.world_from_camera,
        )));
        let directions = rays.for_camera(cam);
        let depth = caster
            .closest_hits_from(origin, rotation, &directions)
            .into_iter()
            .map(|h| h.unwrap_or((f32::INFINITY, NO_FACET)))
            .collect();
        Self {
            frame,
            caster,
            mesh,
            camera_from_world: frame.world_from_camera.inverse(),
            depth,
        }
    }

    pub fn observe(
        &self,
        texel: &TexelGeometry,
        ctx: &FrameContext,
        weights: &ConfidenceWeights,
    ) -> Option<Observation> {
        let cam = self.frame.camera;
        let p_cam = self.camera_from_world.transform_point3(texel.position);
        let pixel = cam.project(p_cam)?;
        let (w, h) = (cam.width as f64, cam.height as f64);
        // Keep all four bilinear taps inside the image.
        if !(pixel.x >= 0.5 && pixel.y >= 0.5 && pixel.x <= w - 0.5 && pixel.y <= h - 0.5) {
            return None;
        }
        // And inside the part of the image that was sent, where only part was.
        if let Some(r) = self.frame.observed_region {
            let (x0, y0) = (r.x as f64, r.y as f64);
            let (x1, y1) = (x0 + r.width as f64, y0 + r.height as f64);
            if !(pixel.x >= x0 + 0.5
                && pixel.y >= y0 + 0.5
                && pixel.x <= x1 - 0.5
                && pixel.y <= y1 - 0.5)
            {
                return None;
            }
        }
        let confidence = weights.evaluate(ctx, texel.position, texel.normal, pixel);
        if !(confidence > 0.0) {
            return None;
        }
        if !self
            .caster
            .visible_point(texel.position, texel.normal, ctx.camera_position)
        {
            return None;
        }
        let distance = ctx.camera_position.distance(texel.position);
        let cos_view = texel
            .normal
            .dot((ctx.camera_position - texel.position) / distance);
        let footprint = distance / cam.fl_x.min(cam.fl_y);
        let tolerance = 0.01 * distance + 4.0 * footprint / cos_view.max(0.1);
        let x0 = ((pixel.x - 0.5).floor() as u32).min(cam.width - 1);
        let y0 = ((pixel.y - 0.5).floor() as u32).min(cam.height - 1);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let x = (x0 + dx).min(cam.width - 1);
            let y = (y0 + dy).min(cam.height - 1);
            let (d, facet) = self.depth[(y * cam.width + x) as usize];
            // Checked on its own: with an unbounded tolerance (a footprint of
            // ∞ from a focal length of ~0) the depth test passes even for ∞.
            if facet == NO_FACET || !((d as f64 - distance).abs() <= tolerance) {
                return None;
            }
            if facet != texel.triangle && !self.same_surface(facet, texel.triangle) {
                return None;
            }
        }
        let radiance = self
            .frame
            .observation
            .sample_bilinear_valid(pixel.x, pixel.y)?
            .map(f64::from);
        if radiance.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return None;
        }
        Some(Observation {
            radiance,
            pixel,
            confidence,
        })
    }
}

impl View<'_> {
    fn same_surface(&self, a: u32, b: u32) -> bool {
        let facets = self.mesh.triangles.len();
        if a as usize >= facets || b as usize >= facets {
            return false;
        }
        match (
            self.mesh.face_normal(a as usize),
            self.mesh.face_normal(b as usize),
        ) {
            (Some(na), Some(nb)) => na.dot(nb) >= SAME_SURFACE_COSINE,
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::image::RgbImage;
    use crate::lighting::Environment;
    use crate::recon::cpu::CpuReconstruction;
    use crate::recon::{Frame, Reconstruction, Settings};
    use glam::{DMat3, DVec3};
    use rhocap_shared::camera::Calibration;
    use std::sync::Arc;

    /// Focal lengths no entrance accepts any more (a tester's: 0 and
    /// subnormals) make the pixel footprint ∞, so the depth test passes for
    /// pixels that see nothing: their empty-pixel facet must never be looked
    /// up (it panicked in `Mesh::face_normal`), and nothing is fused.
    #[test]
    fn a_pixel_that_sees_nothing_is_never_the_texels_surface() {
        let mesh = crate::scene::shapes::uv_sphere(8);
        let mut cpu = CpuReconstruction::new(
            mesh,
            Settings {
                atlas_size: 16,
                lights: 4,
                ..Settings::default()
            },
        );
        let environment = Environment::new(
            Arc::new(RgbImage::from_fn(8, 4, |_, _| [1.0; 3])),
            DMat3::IDENTITY,
        );
        let observation = RgbImage::from_fn(16, 16, |_, _| [0.5; 3]);
        for fl in [0.0, 1e-320, 5e-324] {
            let camera = Calibration::pinhole(16, 16, fl, fl, 8.0, 8.0);
            let stats = cpu.process(&Frame {
                index: 0,
                time_secs: 0.0,
                observation: &observation,
                camera: &camera,
                environment: &environment,
                world_from_camera: rhocap_shared::pose::world_from_camera_looking_at(
                    DVec3::new(0.0, 0.0, 3.0),
                    DVec3::ZERO,
                ),
                observed_region: None,
            });
            assert_eq!(stats.fused, 0, "fl = {fl:e}: {stats:?}");
        }
    }
}
