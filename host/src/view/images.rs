//! The window's pictures, made on its own thread from a snapshot: the
//! atlas, its uncertainty and coverage, the AR composite with the guidance
//! over it, the environment with its lights. 8-bit sRGB, as egui shows them.

use super::guidance::TexelNeed;
use crate::image::{RgbImage, RgbaImage};
use crate::lighting::{DirectionalLight, Environment};
use crate::output::texture::srgb_from_linear;
use crate::scene::{Mesh, RayCaster};
use glam::{DMat4, DVec2, DVec3};
use rhocap_shared::camera::Calibration;

/// Texels outside the UV layout (no surface there).
pub const OUTSIDE: [u8; 3] = [38, 38, 42];
/// Layout texels with no estimate yet.
pub const UNOBSERVED: [u8; 3] = [200, 0, 200];
/// Estimated, but σ above the threshold.
pub const UNCERTAIN: [u8; 3] = [255, 140, 0];
/// The extracted lights on the environment map.
pub const LIGHT_MARKER: [u8; 3] = [0, 255, 255];
/// The plots' line colours.
pub const PLOT_COVERAGE: [u8; 3] = [80, 220, 100];
pub const PLOT_FUSED: [u8; 3] = [90, 150, 255];
pub const PLOT_SIGMA: [u8; 3] = [255, 170, 40];
pub const PLOT_MAE: [u8; 3] = [255, 70, 70];
pub const PLOT_RECONSTRUCT: [u8; 3] = [200, 120, 255];
pub const PLOT_INGEST: [u8; 3] = [160, 160, 160];
/// The current camera and the suggested next view, on the 3-D panel and
/// the composite.
pub const MARK_CAMERA: [u8; 3] = [70, 170, 255];
pub const MARK_NEXT: [u8; 3] = [60, 255, 60];

/// An 8-bit RGB picture, row 0 at the top.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Picture {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl Picture {
    fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            rgb: vec![0; width as usize * height as usize * 3],
        }
    }
    fn set(&mut self, i: usize, c: [u8; 3]) {
        self.rgb[i * 3..i * 3 + 3].copy_from_slice(&c);
    }
    /// RGBA with opaque alpha (what a GPU texture takes).
    pub fn rgba(&self) -> Vec<u8> {
        self.rgb
            .chunks_exact(3)
            .flat_map(|c| [c[0], c[1], c[2], 255])
            .collect()
    }
}

fn encode(rho: f32) -> u8 {
    (srgb_from_linear(rho.clamp(0.0, 1.0)) * 255.0 + 0.5) as u8
}

fn blend(a: [u8; 3], b: [u8; 3], t: f32) -> [u8; 3] {
    std::array::from_fn(|k| (a[k] as f32 * (1.0 - t) + b[k] as f32 * t + 0.5) as u8)
}

/// A perceptually ordered ramp (viridis's ends and three stops between).
pub fn ramp(t: f64) -> [u8; 3] {
    const STOPS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (STOPS.len() - 1) as f64;
    let i = (x as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    std::array::from_fn(|k| (STOPS[i][k] * (1.0 - f) + STOPS[i + 1][k] * f + 0.5) as u8)
}

fn need_colour(n: TexelNeed) -> Option<[u8; 3]> {
    match n {
        TexelNeed::Outside => Some(OUTSIDE),
        TexelNeed::Unobserved => Some(UNOBSERVED),
        _ => None,
    }
}

/// ρ, sRGB-encoded; unobserved and outside texels in their colours.
/// `tint_uncertain`: uncertain texels half-way to [`UNCERTAIN`].
pub fn albedo_picture(albedo: &RgbaImage, needs: &[TexelNeed], tint_uncertain: bool) -> Picture {
    let mut p = Picture::new(albedo.width, albedo.height);
    for (i, (a, n)) in albedo.pixels.iter().zip(needs).enumerate() {
        let c = need_colour(*n).unwrap_or_else(|| {
            let c = [encode(a[0]), encode(a[1]), encode(a[2])];
            if tint_uncertain && *n == TexelNeed::Uncertain {
                blend(c, UNCERTAIN, 0.5)
            } else {
                c
            }
        });
        p.set(i, c);
    }
    p
}

/// σ (the worst channel) on a log ramp from 10⁻⁴ to 10⁻¹ reflectance.
pub fn uncertainty_picture(uncertainty: &RgbaImage, needs: &[TexelNeed]) -> Picture {
    let mut p = Picture::new(uncertainty.width, uncertainty.height);
    for (i, (s, n)) in uncertainty.pixels.iter().zip(needs).enumerate() {
        let c = need_colour(*n).unwrap_or_else(|| {
            let worst = s[0].max(s[1]).max(s[2]) as f64;
            if worst.is_finite() {
                ramp((worst.max(1e-4).log10() + 4.0) / 3.0)
            } else {
                ramp(1.0)
            }
        });
        p.set(i, c);
    }
    p
}

/// Observations fused per texel (the confidence atlas's G) on a log ramp
/// up to the most observed texel.
pub fn coverage_picture(confidence: &RgbaImage, needs: &[TexelNeed]) -> Picture {
    let most = confidence
        .pixels
        .iter()
        .map(|c| c[1])
        .filter(|c| c.is_finite())
        .fold(1.0f32, f32::max) as f64;
    let mut p = Picture::new(confidence.width, confidence.height);
    for (i, (c, n)) in confidence.pixels.iter().zip(needs).enumerate() {
        let colour = need_colour(*n).unwrap_or_else(|| {
            let count = (c[1] as f64).max(1.0);
            // One observation is the ramp's first quarter, not black.
            ramp(0.25 + 0.75 * count.ln() / most.ln().max(f64::MIN_POSITIVE))
        });
        p.set(i, colour);
    }
    p
}

/// The factor that brings `width` to at most `max_width`.
fn shrink(width: u32, max_width: u32) -> u32 {
    width.div_ceil(max_width.max(1)).max(1)
}

/// An HDR image averaged over `f`×`f` blocks (non-finite pixels left out).
fn downsample(img: &RgbImage, f: u32) -> RgbImage {
    let (w, h) = (img.width / f, img.height / f);
    let mut out = RgbImage::new(w.max(1), h.max(1));
    for y in 0..out.height {
        for x in 0..out.width {
            let (mut sum, mut n) = ([0.0f32; 3], 0.0f32);
            for dy in 0..f {
                for dx in 0..f {
                    let (sx, sy) = (x * f + dx, y * f + dy);
                    if sx >= img.width || sy >= img.height {
                        continue;
                    }
                    let p = img.pixels[(sy * img.width + sx) as usize];
                    if p.iter().all(|v| v.is_finite()) {
                        sum = std::array::from_fn(|k| sum[k] + p[k]);
                        n += 1.0;
                    }
                }
            }
            out.pixels[(y * out.width + x) as usize] = sum.map(|v| v / n.max(1.0));
        }
    }
    out
}

/// The AR composite (the replica over the observation, or the observation
/// alone) at most `max_width` wide, tone-mapped, and over it the guidance:
/// the surface whose texels are unobserved or uncertain, tinted. Each
/// pixel's ray through the camera model finds the texel it shows.
pub fn composite_picture(
    image: &RgbImage,
    camera: &Calibration,
    world_from_camera: DMat4,
    mesh: &Mesh,
    caster: &RayCaster,
    needs: &[TexelNeed],
    atlas_size: (u32, u32),
    max_width: u32,
) -> Picture {
    let f = shrink(image.width, max_width);
    let small = downsample(image, f);
    let rgb = crate::render::tone_map(&small);
    let mut p = Picture {
        width: small.width,
        height: small.height,
        rgb,
    };
    let origin = world_from_camera.transform_point3(DVec3::ZERO);
    let (aw, ah) = atlas_size;
    for y in 0..p.height {
        for x in 0..p.width {
            let pixel = DVec2::new((x as f64 + 0.5) * f as f64, (y as f64 + 0.5) * f as f64);
            let Some(d) = camera.unproject(pixel) else {
                continue;
            };
            let d = world_from_camera.transform_vector3(d).normalize_or_zero();
            let Some(hit) = caster.closest_hit(origin, d, 0.0, f64::INFINITY) else {
                continue;
            };
            let uv = mesh.uv(hit.triangle as usize, hit.bary);
            let t = rhocap_shared::atlas::texel_coords_from_uv(uv, aw, ah);
            let (col, row) = (t.x.floor(), t.y.floor());
            if !(col >= 0.0 && row >= 0.0 && col < aw as f64 && row < ah as f64) {
                continue;
            }
            let i = (y * p.width + x) as usize;
            let tint = match needs.get(row as usize * aw as usize + col as usize) {
                Some(TexelNeed::Unobserved) => Some((UNOBSERVED, 0.55)),
                Some(TexelNeed::Uncertain) => Some((UNCERTAIN, 0.45)),
                _ => None,
            };
            if let Some((c, t)) = tint {
                let old = [p.rgb[i * 3], p.rgb[i * 3 + 1], p.rgb[i * 3 + 2]];
                p.set(i, blend(old, c, t));
            }
        }
    }
    p
}

/// The environment's lat-long map, tone-mapped, at most `max_width` wide.
pub fn environment_picture(env: &Environment, max_width: u32) -> Picture {
    let small = downsample(&env.image, shrink(env.image.width, max_width));
    Picture {
        width: small.width,
        height: small.height,
        rgb: crate::render::tone_map(&small),
    }
}

/// Where each light sits on the lat-long map (u, v in [0, 1], v down, as
/// the image), and its share of the lights' total irradiance.
pub fn light_marks(env: &Environment, lights: &[DirectionalLight]) -> Vec<([f32; 2], f32)> {
    let total: f64 = lights
        .iter()
        .map(|l| l.irradiance.iter().sum::<f64>())
        .sum::<f64>()
        .max(f64::MIN_POSITIVE);
    let environment_from_world = env.world_from_environment.transpose();
    lights
        .iter()
        .map(|l| {
            let d = environment_from_world * l.direction_world;
            let uv = rhocap_shared::envmap::uv_from_direction(d);
            (
                [uv.x as f32, uv.y as f32],
                (l.irradiance.iter().sum::<f64>() / total) as f32,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ramp_runs_from_dark_to_bright() {
        let lum = |c: [u8; 3]| c[0] as u32 * 2 + c[1] as u32 * 7 + c[2] as u32;
        let steps: Vec<u32> = (0..=10).map(|i| lum(ramp(i as f64 / 10.0))).collect();
        assert!(steps.windows(2).all(|w| w[0] < w[1]), "{steps:?}");
        assert_eq!(ramp(f64::NAN), ramp(0.0));
    }

    #[test]
    fn pictures_colour_each_need() {
        let mut albedo = RgbaImage::new(2, 2);
        albedo.pixels = vec![
            [0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0],
            [0.5, 0.5, 0.5, 1.0],
            [0.5, 0.5, 0.5, 1.0],
        ];
        let needs = [
            TexelNeed::Outside,
            TexelNeed::Unobserved,
            TexelNeed::Uncertain,
            TexelNeed::Good,
        ];
        let p = albedo_picture(&albedo, &needs, true);
        let grey = encode(0.5);
        assert_eq!(&p.rgb[0..3], &OUTSIDE);
        assert_eq!(&p.rgb[3..6], &UNOBSERVED);
        assert_eq!(&p.rgb[6..9], &blend([grey; 3], UNCERTAIN, 0.5));
        assert_eq!(&p.rgb[9..12], &[grey; 3]);
        let plain = albedo_picture(&albedo, &needs, false);
        assert_eq!(&plain.rgb[6..9], &[grey; 3]);
    }

    #[test]
    fn a_light_lands_where_its_direction_points() {
        let env = Environment::new(
            std::sync::Arc::new(RgbImage::new(8, 4)),
            glam::DMat3::IDENTITY,
        );
        let d = DVec3::new(0.3, 0.8, -0.5).normalize();
        let marks = light_marks(&env, &[DirectionalLight::point(d, [1.0, 1.0, 1.0])]);
        let uv = rhocap_shared::envmap::uv_from_direction(d);
        assert!((marks[0].0[0] as f64 - uv.x).abs() < 1e-6);
        assert!((marks[0].1 - 1.0).abs() < 1e-6);
    }
}
