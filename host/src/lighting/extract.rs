//! Directional lights from a lat-long environment.
//!
//! Two extractors place the lights:
//! - **importance inversion** (Havran et al. 2005): luminance × solid angle
//!   is a 2-D density over the map; N Hammersley points go through its
//!   inverse CDF (marginal over rows, conditional over columns), so bright
//!   regions get more lights;
//! - **median cut** (Debevec 2005): the map is split recursively into
//!   regions of equal energy along their longer side (width measured with
//!   the cos-latitude factor).
//!
//! Both then give every light the energy of the map region it stands for
//! (inversion: the texels nearest to it; median cut: its rectangle), so the
//! lights' total is exactly the map's. A light points along its region's
//! first moment m = Σ L·d·dΩ and carries |m|: for a region wholly above a
//! surface's horizon, the light's irradiance n·m is then the region's exact
//! irradiance, not an approximation.
//!
//! A region that straddles the horizon would still be all-or-nothing for a
//! point light. So each light also keeps the angular size of its region: a
//! uniform spherical cap with the same power P and moment |m| has
//! cos α = 2|m|/P − 1, and the irradiance of a cap crossing the horizon has
//! a closed form (Snyder 1996, as in Frostbite's sphere lights). With it the
//! lights' irradiance is smooth across the terminator; only partly shadowed
//! regions remain approximated (one shadow ray per light).

use super::envmap::{Environment, luminance};
use glam::DVec3;
use rhocap_shared::envmap;

/// A distant light: radiance integrated over the solid angle it represents.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DirectionalLight {
    /// Unit direction towards the light, world coordinates.
    pub direction_world: DVec3,
    /// Irradiance at normal incidence, per channel (radiance × sr).
    pub irradiance: [f64; 3],
    /// sin² of the half-angle of the cap the light stands for (0: a point).
    pub sin2_half_angle: f64,
}

impl DirectionalLight {
    /// A point light (no angular extent).
    pub fn point(direction_world: DVec3, irradiance: [f64; 3]) -> Self {
        Self {
            direction_world,
            irradiance,
            sin2_half_angle: 0.0,
        }
    }

    /// The fraction of `irradiance` received by a surface whose normal makes
    /// cos θ = `cos_theta` with the light: cos θ for a point light or a cap
    /// wholly above the horizon, smooth and positive while the cap crosses
    /// it, 0 below.
    pub fn cosine_factor(&self, cos_theta: f64) -> f64 {
        let s2 = self.sin2_half_angle;
        if s2 <= 1e-12 || cos_theta * cos_theta >= s2 {
            return cos_theta.max(0.0);
        }
        // Snyder's horizon-clipped sphere/disk irradiance for unit radiance,
        // divided by its unclipped value π·sin²α.
        let cos_theta = cos_theta.clamp(-1.0, 1.0);
        let sin_theta = (1.0 - cos_theta * cos_theta).max(0.0).sqrt().max(1e-12);
        let x = (1.0 / s2 - 1.0).max(0.0).sqrt();
        let y = (-x * cos_theta / sin_theta).clamp(-1.0, 1.0);
        let sin_theta_sqrt_y = sin_theta * (1.0 - y * y).max(0.0).sqrt();
        let e = (cos_theta * y.acos() - x * sin_theta_sqrt_y) * s2
            + (sin_theta_sqrt_y / x.max(1e-300)).atan();
        (e / (std::f64::consts::PI * s2)).max(0.0)
    }

    /// The direction to trace a shadow ray along for a surface with normal
    /// `normal`: the light's centre, or, where the centre is below the
    /// horizon but part of the cap is above it, a direction just above.
    pub fn shadow_direction(&self, normal: DVec3) -> DVec3 {
        let cos = normal.dot(self.direction_world);
        const MIN_ELEVATION: f64 = 0.02;
        if cos >= MIN_ELEVATION {
            return self.direction_world;
        }
        let tangent = (self.direction_world - normal * cos)
            .try_normalize()
            .unwrap_or(normal.any_orthonormal_vector());
        (tangent + normal * MIN_ELEVATION).normalize()
    }
}

/// A light's [`DirectionalLight::cosine_factor`], tabulated where its cap
/// crosses the horizon (|cos θ| < sin α: an acos and an atan each) and
/// read by linear interpolation; exact elsewhere. A frame of the shadow-map
/// rung asks it of every (texel, light) pair: with 64 lights, about a
/// sixth of the pairs cross, and the two calls were a tenth of the frame.
/// The error is at most 10⁻⁴ sin α (relative, it is larger just above
/// cos θ = −sin α, where the factor itself is ~0). Caps wider than 71.6°
/// (sin² α > 0.9), whose factor bends too sharply near cos θ = ±1 for a
/// table (128 intervals: 4.9·10⁻⁴ sin α off at 88°, 512: 1.2·10⁻⁴), keep
/// the exact form.
#[derive(Clone, Debug, PartialEq)]
pub struct CosineFactors {
    light: DirectionalLight,
    sin_half_angle: f64,
    step: f64,
    /// At cos θ = −sin α + i · step, i = 0..=[`Self::INTERVALS`]; empty
    /// for a point light and for a wide cap.
    values: Vec<f64>,
}

impl CosineFactors {
    /// Intervals across the horizon band: 64 lights' tables take 66 kB.
    pub const INTERVALS: usize = 128;
    /// sin² α above which a cap keeps the exact form.
    pub const WIDEST_SIN2: f64 = 0.9;

    pub fn new(light: &DirectionalLight) -> Self {
        let s2 = light.sin2_half_angle;
        let sin_a = s2.max(0.0).sqrt();
        let step = 2.0 * sin_a / Self::INTERVALS as f64;
        let values = if s2 > 1e-12 && s2 <= Self::WIDEST_SIN2 {
            (0..=Self::INTERVALS)
                .map(|i| light.cosine_factor(-sin_a + i as f64 * step))
                .collect()
        } else {
            Vec::new()
        };
        Self {
            light: *light,
            sin_half_angle: sin_a,
            step,
            values,
        }
    }

    /// Is this the table of a light with `light`'s cap?
    pub fn serves(&self, light: &DirectionalLight) -> bool {
        self.light.sin2_half_angle == light.sin2_half_angle
    }

    /// The cosine factor at `cos_theta`.
    pub fn at(&self, cos_theta: f64) -> f64 {
        if self.values.is_empty() || cos_theta * cos_theta >= self.light.sin2_half_angle {
            return self.light.cosine_factor(cos_theta);
        }
        let x = ((cos_theta + self.sin_half_angle) / self.step).max(0.0);
        let i = (x as usize).min(Self::INTERVALS - 1);
        let t = x - i as f64;
        self.values[i] + (self.values[i + 1] - self.values[i]) * t
    }
}

/// [`CosineFactors`] in f32, for sums in f32 lanes (the CPU's shadow
/// maps): the same table, interpolated in f32; across the band of a cap
/// the table does not hold (a point, a wide cap), the exact form.
#[derive(Clone, Debug)]
pub struct CosineFactorsF32 {
    light: DirectionalLight,
    sin2: f32,
    sin_half_angle: f32,
    inv_step: f32,
    values: Vec<f32>,
}

impl CosineFactorsF32 {
    pub fn new(table: &CosineFactors) -> Self {
        Self {
            light: table.light,
            sin2: table.light.sin2_half_angle as f32,
            sin_half_angle: table.sin_half_angle as f32,
            inv_step: (1.0 / table.step) as f32,
            values: table.values.iter().map(|v| *v as f32).collect(),
        }
    }

    /// Is this the table of a light with `light`'s cap?
    pub fn serves(&self, light: &DirectionalLight) -> bool {
        self.light.sin2_half_angle == light.sin2_half_angle
    }

    /// The cosine factor at `cos_theta`: max(cos θ, 0) outside the band.
    #[inline(always)]
    pub fn at(&self, cos_theta: f32) -> f32 {
        if cos_theta * cos_theta >= self.sin2 {
            return cos_theta.max(0.0);
        }
        if self.values.is_empty() {
            return self.light.cosine_factor(cos_theta as f64) as f32;
        }
        let x = ((cos_theta + self.sin_half_angle) * self.inv_step).max(0.0);
        let i = (x as usize).min(CosineFactors::INTERVALS - 1);
        let t = x - i as f32;
        self.values[i] + (self.values[i + 1] - self.values[i]) * t
    }
}

#[derive(
    Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Extractor {
    Inversion,
    MedianCut,
}

/// Extraction works on a map at most this wide: 1.4° texels locate a sun
/// well enough, and the cost stays independent of the camera's resolution.
pub const EXTRACTION_MAX_WIDTH: u32 = 256;

pub(super) struct Texel {
    pub(super) direction: DVec3,
    /// Radiance × solid angle, per channel.
    pub(super) power: [f64; 3],
    /// Luminance × solid angle: the importance density.
    pub(super) weight: f64,
}

pub(super) fn texels(env: &Environment) -> (Vec<Texel>, u32, u32) {
    let img = &env.image;
    let (w, h) = (img.width, img.height);
    let mut out = Vec::with_capacity((w * h) as usize);
    // Per column φ and per row θ: the same directions as texel_direction
    // with W + H sines and cosines instead of W·H (this runs every frame).
    let azimuths: Vec<(f64, f64)> = (0..w)
        .map(|col| envmap::azimuth_sin_cos(envmap::texel_center_uv(col, 0, w, h).x))
        .collect();
    for row in 0..h {
        let omega = envmap::texel_solid_angle(row, w, h);
        let polar = envmap::polar_sin_cos(envmap::texel_center_uv(0, row, w, h).y);
        for (col, &azimuth) in (0..w).zip(&azimuths) {
            let l = img.get(col, row).map(|v| f64::from(v).max(0.0));
            let l = if l.iter().all(|v| v.is_finite()) {
                l
            } else {
                [0.0; 3]
            };
            let power = l.map(|v| v * omega);
            out.push(Texel {
                direction: envmap::direction_from_angles(polar, azimuth),
                power,
                weight: luminance(power),
            });
        }
    }
    (out, w, h)
}

/// Extracts up to `count` lights. Regions with no energy give no light, so a
/// black map yields none.
pub fn extract_lights(
    env: &Environment,
    count: usize,
    extractor: Extractor,
) -> Vec<DirectionalLight> {
    let env = env.downsampled(EXTRACTION_MAX_WIDTH);
    let (texels, w, h) = texels(&env);
    let total: f64 = texels.iter().map(|t| t.weight).sum();
    if count == 0 || !(total > 0.0) {
        return Vec::new();
    }
    let region_of_texel: Vec<u32> = match extractor {
        Extractor::Inversion => {
            let seeds = inversion_directions(&texels, w, h, count);
            nearest_partition(&texels, &seeds)
        }
        Extractor::MedianCut => median_cut_partition(&texels, w, h, count),
    };
    lights_from_partition(&env, &texels, &region_of_texel, total)
}

/// One light per region of a partition of the map's texels (regions
/// numbered from 0), each carrying its region's moment and cap size.
pub(super) fn lights_from_partition(
    env: &Environment,
    texels: &[Texel],
    region_of_texel: &[u32],
    total: f64,
) -> Vec<DirectionalLight> {
    let regions = region_of_texel
        .iter()
        .copied()
        .max()
        .map_or(0, |m| m as usize + 1);
    let mut moment_y = vec![DVec3::ZERO; regions];
    let mut moment_rgb = vec![[DVec3::ZERO; 3]; regions];
    let mut centre = vec![DVec3::ZERO; regions];
    let mut power_y = vec![0.0; regions];
    for (t, &r) in texels.iter().zip(region_of_texel) {
        let r = r as usize;
        power_y[r] += t.weight;
        moment_y[r] += t.direction * t.weight;
        for c in 0..3 {
            moment_rgb[r][c] += t.direction * t.power[c];
        }
        centre[r] += t.direction;
    }
    let mut lights = Vec::with_capacity(regions);
    for r in 0..regions {
        if moment_y[r].length() <= total * 1e-12 {
            continue;
        }
        // A region whose light cancels (it spans the sphere evenly) has no
        // useful direction; fall back to its geometric centre.
        let direction = moment_y[r]
            .try_normalize()
            .or_else(|| centre[r].try_normalize())
            .unwrap_or(DVec3::Y);
        let irradiance = [0, 1, 2].map(|c| moment_rgb[r][c].dot(direction).max(0.0));
        // The cap with this region's power and moment: cos α = 2|m|/P − 1.
        let cos_alpha = (2.0 * moment_y[r].length() / power_y[r] - 1.0).clamp(0.0, 1.0);
        lights.push(DirectionalLight {
            direction_world: (env.world_from_environment * direction).normalize(),
            irradiance,
            sin2_half_angle: 1.0 - cos_alpha * cos_alpha,
        });
    }
    lights
}

/// Radical inverse in base 2 (van der Corput), for Hammersley points.
fn radical_inverse_2(mut i: u32) -> f64 {
    i = i.reverse_bits();
    i as f64 / 4_294_967_296.0
}

/// Importance inversion: N Hammersley points through the inverse CDF of
/// luminance × solid angle. Directions in environment coordinates.
///
/// A compact sun would draw most of the points into the same one or two
/// texels, where a single light is already exact; the extra lights are
/// better spent on the sky that lights the shadows. So at most one light
/// goes to a texel: points that land in an already-lit texel are dropped,
/// those texels leave the density, and the missing points are drawn again
/// from what remains (a few rounds).
fn inversion_directions(texels: &[Texel], w: u32, h: u32, count: usize) -> Vec<DVec3> {
    let (w, h) = (w as usize, h as usize);
    let mut weights: Vec<f64> = texels.iter().map(|t| t.weight).collect();
    let mut taken = vec![false; w * h];
    let mut out = Vec::with_capacity(count);
    for _round in 0..8 {
        let need = count - out.len();
        if need == 0 {
            break;
        }
        let row_sums: Vec<f64> = (0..h)
            .map(|r| weights[r * w..(r + 1) * w].iter().sum())
            .collect();
        if !(row_sums.iter().sum::<f64>() > 0.0) {
            break;
        }
        let marginal = cdf(&row_sums);
        for i in 0..need {
            let a = (i as f64 + 0.5) / need as f64;
            let b = radical_inverse_2(i as u32);
            let (row, row_f) = invert(&marginal, a);
            let (col, col_f) = invert(&cdf(&weights[row * w..(row + 1) * w]), b);
            if std::mem::replace(&mut taken[row * w + col], true) {
                continue;
            }
            let uv = glam::DVec2::new(
                (col as f64 + col_f) / w as f64,
                (row as f64 + row_f) / h as f64,
            );
            out.push(envmap::direction_from_uv(uv));
        }
        for (weight, &t) in weights.iter_mut().zip(&taken) {
            if t {
                *weight = 0.0;
            }
        }
    }
    out
}

/// Normalised cumulative sums with a leading 0 (len = values + 1).
fn cdf(values: &[f64]) -> Vec<f64> {
    let mut c = Vec::with_capacity(values.len() + 1);
    let mut acc = 0.0;
    c.push(0.0);
    for v in values {
        acc += v;
        c.push(acc);
    }
    if acc > 0.0 {
        for x in &mut c {
            *x /= acc;
        }
    }
    c
}

/// Index of the bin containing `x` and the fraction within it.
fn invert(cdf: &[f64], x: f64) -> (usize, f64) {
    let n = cdf.len() - 1;
    let i = cdf.partition_point(|&c| c <= x).clamp(1, n) - 1;
    let span = cdf[i + 1] - cdf[i];
    let f = if span > 0.0 {
        ((x - cdf[i]) / span).clamp(0.0, 1.0)
    } else {
        0.5
    };
    (i, f)
}

/// Each texel's nearest seed (largest dot product, the first on a tie).
/// The seeds are searched outwards in y from the texel's: for unit vectors
/// s·d = 1 − |s − d|²/2 ≤ 1 − (s.y − d.y)²/2, so a seed whose bound is below
/// the best dot so far (with a margin for rounding) cannot win or tie, nor
/// can any seed further out in y. The same partition as comparing every
/// seed, with a fraction of the products.
fn nearest_partition(texels: &[Texel], seeds: &[DVec3]) -> Vec<u32> {
    use rayon::prelude::*;
    // Far below the gap between distinct dot products that decide a tie.
    const MARGIN: f64 = 1e-9;
    let mut by_y: Vec<(f64, u32, DVec3)> = seeds
        .iter()
        .enumerate()
        .map(|(i, s)| (s.y, i as u32, *s))
        .collect();
    by_y.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    texels
        .par_iter()
        .map(|t| {
            let d = t.direction;
            let mut best = 0;
            let mut best_dot = f64::NEG_INFINITY;
            let mut consider = |&(y, i, s): &(f64, u32, DVec3)| {
                let dy = y - d.y;
                if 1.0 - 0.5 * dy * dy < best_dot - MARGIN {
                    return false;
                }
                let dot = s.dot(d);
                if dot > best_dot || (dot == best_dot && i < best) {
                    best_dot = dot;
                    best = i;
                }
                true
            };
            let start = by_y.partition_point(|s| s.0 < d.y);
            for s in &by_y[start..] {
                if !consider(s) {
                    break;
                }
            }
            for s in by_y[..start].iter().rev() {
                if !consider(s) {
                    break;
                }
            }
            best
        })
        .collect()
}

#[derive(Clone, Copy, Debug)]
struct Rect {
    c0: usize,
    c1: usize,
    r0: usize,
    r1: usize,
    energy: f64,
}

fn median_cut_partition(texels: &[Texel], w: u32, h: u32, count: usize) -> Vec<u32> {
    let (w, h) = (w as usize, h as usize);
    let energy = |c0: usize, c1: usize, r0: usize, r1: usize| -> f64 {
        let mut e = 0.0;
        for r in r0..r1 {
            for c in c0..c1 {
                e += texels[r * w + c].weight;
            }
        }
        e
    };
    let mut rects = vec![Rect {
        c0: 0,
        c1: w,
        r0: 0,
        r1: h,
        energy: energy(0, w, 0, h),
    }];
    while rects.len() < count {
        // Split the region with the most energy that can still be split.
        let Some((idx, _)) = rects
            .iter()
            .enumerate()
            .filter(|(_, r)| (r.c1 - r.c0 > 1 || r.r1 - r.r0 > 1) && r.energy > 0.0)
            .max_by(|a, b| a.1.energy.total_cmp(&b.1.energy))
        else {
            break;
        };
        let r = rects[idx];
        let mid_row = (r.r0 + r.r1) as f64 * 0.5 / h as f64;
        let lat_scale = (std::f64::consts::PI * mid_row).sin().max(1e-3);
        let width_rad = (r.c1 - r.c0) as f64 * 2.0 * std::f64::consts::PI / w as f64 * lat_scale;
        let height_rad = (r.r1 - r.r0) as f64 * std::f64::consts::PI / h as f64;
        let split_cols = (width_rad >= height_rad && r.c1 - r.c0 > 1) || r.r1 - r.r0 <= 1;
        let (a, b) = if split_cols {
            let sums: Vec<f64> = (r.c0..r.c1).map(|c| energy(c, c + 1, r.r0, r.r1)).collect();
            let cut = r.c0 + median_index(&sums);
            (
                Rect {
                    c1: cut,
                    energy: energy(r.c0, cut, r.r0, r.r1),
                    ..r
                },
                Rect {
                    c0: cut,
                    energy: energy(cut, r.c1, r.r0, r.r1),
                    ..r
                },
            )
        } else {
            let sums: Vec<f64> = (r.r0..r.r1)
                .map(|row| energy(r.c0, r.c1, row, row + 1))
                .collect();
            let cut = r.r0 + median_index(&sums);
            (
                Rect {
                    r1: cut,
                    energy: energy(r.c0, r.c1, r.r0, cut),
                    ..r
                },
                Rect {
                    r0: cut,
                    energy: energy(r.c0, r.c1, cut, r.r1),
                    ..r
                },
            )
        };
        rects[idx] = a;
        rects.push(b);
    }
    let mut region = vec![0u32; w * h];
    for (i, r) in rects.iter().enumerate() {
        for row in r.r0..r.r1 {
            for c in r.c0..r.c1 {
                region[row * w + c] = i as u32;
            }
        }
    }
    region
}

/// Split point (1..len-1) where the cumulative energy first reaches half.
fn median_index(sums: &[f64]) -> usize {
    let total: f64 = sums.iter().sum();
    let mut acc = 0.0;
    for (i, s) in sums.iter().enumerate() {
        acc += s;
        if acc >= total * 0.5 {
            // Put the bin that crosses the half on the lighter side.
            let cut = if acc - s * 0.5 > total * 0.5 {
                i
            } else {
                i + 1
            };
            return cut.clamp(1, sums.len() - 1);
        }
    }
    sums.len() / 2
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tabulated cosine factor against the exact one, swept across and
    /// beyond the horizon band of caps from 0.5° to 90°, and a point light.
    #[test]
    fn tabulated_cosine_factors_are_within_a_ten_thousandth_of_the_cap() {
        for deg in [
            0.0f64, 0.5, 2.0, 5.0, 10.0, 20.0, 45.0, 60.0, 68.0, 71.5, 72.0, 75.0, 80.0, 85.0,
            88.0, 89.0, 90.0,
        ] {
            let sin_a = deg.to_radians().sin();
            let light = DirectionalLight {
                sin2_half_angle: sin_a * sin_a,
                ..DirectionalLight::point(DVec3::Y, [1.0; 3])
            };
            let table = CosineFactors::new(&light);
            assert!(table.serves(&light));
            let mut worst = 0.0f64;
            for k in 0..=20_000 {
                let c = -1.0 + 2.0 * k as f64 / 20_000.0;
                let err = (table.at(c) - light.cosine_factor(c)).abs();
                worst = worst.max(err);
                if c * c >= sin_a * sin_a {
                    assert_eq!(table.at(c), light.cosine_factor(c), "{deg}°, cos {c}");
                }
            }
            eprintln!("{deg}°: worst {worst:.2e} (sin α {sin_a:.3})");
            // In f32: the same within f32's rounding of the band's values.
            let table32 = CosineFactorsF32::new(&table);
            for k in 0..=20_000 {
                let c = -1.0 + 2.0 * k as f32 / 20_000.0;
                let want = light.cosine_factor(c as f64);
                let err = (table32.at(c) as f64 - want).abs();
                assert!(
                    err <= 1e-4 * sin_a.max(1e-12) + 1e-6,
                    "{deg}°, cos {c}: f32 {} against {want}",
                    table32.at(c)
                );
            }
            assert!(
                worst <= 1e-4 * sin_a.max(1e-12),
                "{deg}°: {worst} against sin α {sin_a}"
            );
        }
    }
    use crate::image::RgbImage;
    use glam::DMat3;
    use std::sync::Arc;

    /// The texels' directions from row and column tables are exactly
    /// texel_direction's.
    #[test]
    fn texel_directions_from_tables_are_exact() {
        for (w, h) in [(256, 128), (7, 3), (1, 1)] {
            let env = Environment::new(Arc::new(RgbImage::new(w, h)), DMat3::IDENTITY);
            let (texels, _, _) = texels(&env);
            for (k, t) in texels.iter().enumerate() {
                let (col, row) = (k as u32 % w, k as u32 / w);
                assert_eq!(t.direction, envmap::texel_direction(col, row, w, h));
            }
        }
    }

    /// The pruned search gives the partition of comparing every seed, ties
    /// (repeated seeds, seeds at the same height) to the lowest index.
    #[test]
    fn nearest_partition_equals_the_exhaustive_search() {
        let w = 96;
        let env = Environment::new(Arc::new(RgbImage::new(w, w / 2)), DMat3::IDENTITY);
        let (texels, _, _) = texels(&env);
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for count in [1, 2, 5, 64, 300] {
            let mut seeds: Vec<DVec3> = (0..count)
                .map(|_| envmap::direction_from_uv(glam::DVec2::new(next(), next())))
                .collect();
            // Ties: a repeated seed, and texel directions themselves.
            seeds.push(seeds[0]);
            seeds.push(texels[w as usize * 5 + 3].direction);
            seeds.push(texels[w as usize * 5 + 3].direction);
            let exhaustive: Vec<u32> = texels
                .iter()
                .map(|t| {
                    let (mut best, mut best_dot) = (0, f64::NEG_INFINITY);
                    for (i, s) in seeds.iter().enumerate() {
                        let d = s.dot(t.direction);
                        if d > best_dot {
                            (best, best_dot) = (i as u32, d);
                        }
                    }
                    best
                })
                .collect();
            assert_eq!(
                nearest_partition(&texels, &seeds),
                exhaustive,
                "{count} seeds"
            );
        }
    }

    fn env_from(w: u32, f: impl Fn(DVec3) -> [f32; 3]) -> Environment {
        let img = RgbImage::from_fn(w, w / 2, |c, r| f(envmap::texel_direction(c, r, w, w / 2)));
        Environment::new(Arc::new(img), DMat3::IDENTITY)
    }

    /// Exact irradiance of the map on a normal, with no occlusion.
    fn exact_irradiance(env: &Environment, n: DVec3) -> [f64; 3] {
        let img = &env.image;
        let mut e = [0.0; 3];
        for row in 0..img.height {
            let omega = envmap::texel_solid_angle(row, img.width, img.height);
            for col in 0..img.width {
                let d = envmap::texel_direction(col, row, img.width, img.height);
                let cos = n.dot(d).max(0.0);
                let l = img.get(col, row);
                for c in 0..3 {
                    e[c] += l[c] as f64 * cos * omega;
                }
            }
        }
        e
    }

    fn lights_irradiance(lights: &[DirectionalLight], n: DVec3) -> [f64; 3] {
        let mut e = [0.0; 3];
        for l in lights {
            let cos = l.cosine_factor(n.dot(l.direction_world));
            for c in 0..3 {
                e[c] += l.irradiance[c] * cos;
            }
        }
        e
    }

    fn check(extractor: Extractor, env: &Environment, n_lights: usize, max_rel_error: f64) {
        let lights = extract_lights(env, n_lights, extractor);
        assert!(!lights.is_empty() && lights.len() <= n_lights);
        for n in [
            DVec3::Y,
            DVec3::X,
            -DVec3::Z,
            DVec3::new(1.0, 1.0, 1.0).normalize(),
            -DVec3::Y,
        ] {
            let exact = exact_irradiance(env, n);
            let approx = lights_irradiance(&lights, n);
            let scale = luminance(exact_irradiance(env, DVec3::Y)).max(luminance(exact));
            let err = (luminance(approx) - luminance(exact)).abs() / scale;
            assert!(
                err < max_rel_error,
                "{extractor:?} n={n}: exact {exact:?} approx {approx:?} err {err}"
            );
        }
    }

    #[test]
    fn a_single_sun_becomes_lights_at_the_sun() {
        let sun = DVec3::new(0.3, 0.8, -0.5).normalize();
        let env = env_from(128, |d| {
            if d.dot(sun) > 0.995 {
                [1000.0, 900.0, 800.0]
            } else {
                [0.0; 3]
            }
        });
        for ex in [Extractor::Inversion, Extractor::MedianCut] {
            let lights = extract_lights(&env, 16, ex);
            for l in &lights {
                assert!(l.direction_world.dot(sun) > 0.99, "{ex:?}: {l:?}");
            }
            check(ex, &env, 16, 0.01);
        }
    }

    #[test]
    fn total_energy_is_preserved_and_sky_irradiance_matches() {
        // A smooth sky: brighter at the zenith, with colour.
        let env = env_from(128, |d| {
            let s = 1.0 + 2.0 * d.y.max(0.0) as f32;
            [s, s * 0.9, s * 1.2]
        });
        check(Extractor::Inversion, &env, 64, 0.02);
        check(Extractor::MedianCut, &env, 64, 0.02);
    }

    #[test]
    fn cap_factor_is_continuous_and_matches_the_point_limit() {
        let cap = DirectionalLight {
            direction_world: DVec3::Y,
            irradiance: [1.0; 3],
            sin2_half_angle: 0.25,
        };
        // Wholly above (θ < 90° − 30°): plain cosine. Wholly below: 0.
        assert!((cap.cosine_factor(0.9) - 0.9).abs() < 1e-12);
        assert_eq!(cap.cosine_factor(-0.6), 0.0);
        // Continuous at both ends of the crossing, positive at the horizon.
        let s = 0.25f64.sqrt();
        assert!((cap.cosine_factor(s + 1e-9) - cap.cosine_factor(s - 1e-9)).abs() < 1e-6);
        assert!(cap.cosine_factor(-s + 1e-9).abs() < 1e-6);
        assert!(cap.cosine_factor(0.0) > 0.05);
        // Monotonic through the crossing.
        let mut last = 0.0;
        for i in 0..=100 {
            let f = cap.cosine_factor(-s + 2.0 * s * i as f64 / 100.0);
            assert!(f >= last - 1e-12);
            last = f;
        }
        // Numerically exact: a cap of half-angle 30° centred on the horizon
        // receives the integral of cos over its upper half.
        let mut exact = 0.0;
        let n = 400;
        for i in 0..n {
            for j in 0..n {
                // Sample the cap around +y in polar coordinates.
                let a = (i as f64 + 0.5) / n as f64 * std::f64::consts::FRAC_PI_6;
                let b = (j as f64 + 0.5) / n as f64 * std::f64::consts::TAU;
                let d = DVec3::new(a.sin() * b.cos(), a.cos(), a.sin() * b.sin());
                let omega = a.sin()
                    * (std::f64::consts::FRAC_PI_6 / n as f64)
                    * (std::f64::consts::TAU / n as f64);
                exact += d.x.max(0.0) * omega; // surface normal +x: the cap sits on its horizon
            }
        }
        let approx = cap.cosine_factor(0.0) * std::f64::consts::PI * 0.25;
        assert!(
            (approx - exact).abs() < 1e-3 * exact.max(1e-9) * 10.0,
            "{approx} vs {exact}"
        );
    }

    #[test]
    fn black_map_gives_no_lights_and_world_rotation_applies() {
        let env = env_from(64, |_| [0.0; 3]);
        assert!(extract_lights(&env, 8, Extractor::Inversion).is_empty());
        let sun = DVec3::Y;
        let mut env = env_from(64, |d| {
            if d.dot(sun) > 0.99 {
                [10.0; 3]
            } else {
                [0.0; 3]
            }
        });
        // Environment +y becomes world +x.
        env.world_from_environment = DMat3::from_cols(-DVec3::Y, DVec3::X, DVec3::Z);
        let lights = extract_lights(&env, 4, Extractor::MedianCut);
        assert!(
            lights
                .iter()
                .all(|l| l.direction_world.dot(DVec3::X) > 0.98),
            "{lights:?}"
        );
    }
}
