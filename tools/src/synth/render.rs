//! Observation frames: one ray per pixel into the scene; a hit shows
//! ρ(x)·E(x)/π, a miss shows the environment behind the object.

use super::scenes::AlbedoFn;
use glam::{DMat4, DVec2, DVec3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use rhocap_agent::pose::layout::{PaperHit, PrintedMarkers};
use rhocap_agent::pose::render::{INK_BLACK, PAPER_WHITE};
use rhocap_host::image::RgbImage;
use rhocap_host::lighting::Environment;
use rhocap_host::scene::{Mesh, RayCaster};
use rhocap_shared::atlas::texel_coords_from_uv;
use rhocap_shared::camera::Calibration;

/// Bilinear lookup of a per-texel atlas at a UV (centres at +0.5).
pub fn sample_atlas(values: &[[f64; 3]], width: u32, height: u32, uv: DVec2) -> [f64; 3] {
    let t = texel_coords_from_uv(uv, width, height) - DVec2::splat(0.5);
    let fx = t.x.clamp(0.0, width as f64 - 1.0);
    let fy = t.y.clamp(0.0, height as f64 - 1.0);
    let (x0, y0) = (fx.floor() as u32, fy.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (tx, ty) = (fx - x0 as f64, fy - y0 as f64);
    let at = |x: u32, y: u32| values[(y * width + x) as usize];
    let mut out = [0.0; 3];
    for c in 0..3 {
        let top = at(x0, y0)[c] * (1.0 - tx) + at(x1, y0)[c] * tx;
        let bottom = at(x0, y1)[c] * (1.0 - tx) + at(x1, y1)[c] * tx;
        out[c] = top * (1.0 - ty) + bottom * ty;
    }
    out
}

pub struct RenderInputs<'a> {
    pub mesh: &'a Mesh,
    pub caster: &'a RayCaster,
    pub albedo: &'a AlbedoFn,
    /// Irradiance per atlas texel (dilated into gutters) from every
    /// direction but `bright`.
    pub irradiance: &'a [[f64; 3]],
    /// The brightest directions, traced from every pixel's surface point.
    pub bright: &'a [super::transfer::BrightDirection],
    pub atlas_size: u32,
    pub environment: &'a Environment,
    pub camera: &'a Calibration,
    /// Printed AprilTags on the object's support, and the irradiance on them.
    pub markers: Option<(&'a PrintedMarkers, [f64; 3])>,
}

pub fn render(inputs: &RenderInputs<'_>, world_from_camera: &DMat4) -> RgbImage {
    use rayon::prelude::*;
    let cam = inputs.camera;
    let origin = world_from_camera.w_axis.truncate();
    let ray = |px: DVec2| -> Option<DVec3> {
        Some(
            world_from_camera
                .transform_vector3(cam.unproject(px)?)
                .normalize(),
        )
    };
    let pixels: Vec<[f32; 3]> = (0..cam.width * cam.height)
        .into_par_iter()
        .map(|i| {
            let corner = DVec2::new((i % cam.width) as f64, (i / cam.width) as f64);
            let Some(dir) = ray(corner + 0.5) else {
                return [0.0; 3];
            };
            let Some((printed, _)) = inputs.markers else {
                return shade(inputs, origin, dir, None);
            };
            // Tag edges are anti-aliased (4×4 samples) as a lens would blur
            // them: the detector's sub-pixel corners depend on it.
            let paper = |d: Option<DVec3>| d.and_then(|d| printed.trace(origin, d));
            let centre = paper(Some(dir));
            let edge = [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)]
                .iter()
                .any(|&(x, y)| paper(ray(corner + DVec2::new(x, y))) != centre);
            if !edge {
                return shade(inputs, origin, dir, centre);
            }
            const N: u32 = 4;
            let mut sum = [0.0f64; 3];
            for s in 0..N * N {
                let sub = DVec2::new(
                    ((s % N) as f64 + 0.5) / N as f64,
                    ((s / N) as f64 + 0.5) / N as f64,
                );
                if let Some(d) = ray(corner + sub) {
                    let v = shade(inputs, origin, d, printed.trace(origin, d));
                    for c in 0..3 {
                        sum[c] += v[c] as f64;
                    }
                }
            }
            sum.map(|v| (v / (N * N) as f64) as f32)
        })
        .collect();
    RgbImage {
        width: cam.width,
        height: cam.height,
        pixels,
    }
}

/// Radiance along one ray: the object, a printed tag in front of it, or
/// the environment.
fn shade(
    inputs: &RenderInputs<'_>,
    origin: DVec3,
    dir: DVec3,
    paper: Option<PaperHit>,
) -> [f32; 3] {
    let hit = inputs.caster.closest_hit(origin, dir, 0.0, f64::INFINITY);
    if let (Some(p), Some((_, e))) = (paper, inputs.markers)
        && hit.as_ref().is_none_or(|h| p.distance < h.distance)
    {
        let rho = if p.white { PAPER_WHITE } else { INK_BLACK };
        return e.map(|e| (rho * e / std::f64::consts::PI) as f32);
    }
    match hit {
        Some(hit) => {
            let t = hit.triangle as usize;
            let uv = inputs.mesh.uv(t, hit.bary);
            let p = inputs.mesh.position(t, hit.bary);
            let rho = (inputs.albedo)(p, uv);
            let mut e = sample_atlas(inputs.irradiance, inputs.atlas_size, inputs.atlas_size, uv);
            // The brightest directions are traced from this very
            // point, so hard shadows are exact per pixel.
            let n = inputs.mesh.shading_normal(t, hit.bary);
            for b in inputs.bright {
                let cos = n.dot(b.direction);
                if cos > 0.0 && inputs.caster.visible_towards(p, n, b.direction) {
                    for c in 0..3 {
                        e[c] += b.radiance_solid_angle[c] * cos;
                    }
                }
            }
            [0, 1, 2].map(|c| (rho[c] * e[c] / std::f64::consts::PI) as f32)
        }
        None => inputs.environment.radiance(dir).map(|v| v as f32),
    }
}

/// Shot noise: each channel is a Poisson count of photons, approximated by
/// a Gaussian, where `photons_at_mean` photons make the image's mean value.
pub fn add_shot_noise(img: &mut RgbImage, photons_at_mean: f64, rng: &mut impl Rng) {
    let n = img.pixels.len() as f64 * 3.0;
    let mean: f64 = img
        .pixels
        .iter()
        .flat_map(|p| p.iter())
        .map(|v| *v as f64)
        .sum::<f64>()
        / n;
    if !(mean > 0.0) {
        return;
    }
    let gain = mean / photons_at_mean; // radiance per photon
    for p in &mut img.pixels {
        for v in p.iter_mut() {
            let photons = *v as f64 / gain;
            let sigma = photons.max(0.0).sqrt();
            let noisy = Normal::new(photons, sigma.max(1e-12)).map_or(photons, |d| d.sample(rng));
            *v = (noisy.max(0.0) * gain) as f32;
        }
    }
}

/// A pose error like a tracker's: a small random rotation (degrees) and
/// translation (metres) applied to the true camera pose.
pub fn jitter_pose(pose: &DMat4, degrees: f64, metres: f64, rng: &mut impl Rng) -> DMat4 {
    let normal = Normal::new(0.0, 1.0).unwrap();
    let axis = DVec3::new(normal.sample(rng), normal.sample(rng), normal.sample(rng))
        .try_normalize()
        .unwrap_or(DVec3::Y);
    let angle = normal.sample(rng) * degrees.to_radians();
    let shift = DVec3::new(normal.sample(rng), normal.sample(rng), normal.sample(rng)) * metres;
    DMat4::from_translation(shift) * *pose * DMat4::from_axis_angle(axis, angle)
}

impl std::fmt::Debug for RenderInputs<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RenderInputs")
            .field("triangles", &self.mesh.triangles.len())
            .field("bright", &self.bright.len())
            .field("atlas_size", &self.atlas_size)
            .field("camera", self.camera)
            .finish_non_exhaustive()
    }
}
