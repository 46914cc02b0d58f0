//! The total uncertainty of the fused albedo: the statistical standard
//! error of the fused samples, widened where it is itself uncertain, plus
//! the errors that are the same in every frame and so never show in the
//! scatter (docs/uncertainty.md has the terms, formulas and calibration).
//!
//! σ² = σ_stat'² + σ_res² + σ_light², per texel and channel:
//! - σ_stat': the standard error with its per-sample variance shrunk toward
//!   the neighbourhood's (a prior worth [`PRIOR_SAMPLES`] samples, so one or
//!   two observations still get a σ) and widened to the spread of a
//!   Student-t with the samples' degrees of freedom;
//! - σ_res: what the camera's resolution does to the estimate (each sample
//!   is the albedo blurred by the pixel footprint, the bilinear tap and the
//!   pose error, the same blur in every frame): half the largest step to a
//!   4-neighbour, less its noise;
//! - σ_light: the lighting rung's error at the texel, predicted by the scene
//!   probe of `adaptive` from sampled frames' light (the rung's E against
//!   the whole map with visibility and three bounces), carried per probe
//!   texel and interpolated, widened by how much the prediction varies
//!   across the interpolation footprint (shadow boundaries).
//!
//! Both backends end in [`super::fusion::atlases_from_accumulators`] (the
//! first two terms) and [`SystematicLighting::add_to`] (the third), the GPU
//! on the host at readback, so they agree.

use super::adaptive::{Rung, SceneProbe};
use super::{Atlases, Settings};
use crate::image::RgbaImage;
use crate::lighting::Environment;
use crate::lighting::envmap::luminance;
use crate::scene::Mesh;
use std::sync::{Arc, Mutex, OnceLock};

/// Samples the neighbourhood's per-sample variance is worth when it is
/// shrunk into a texel's own (the prior's degrees of freedom).
pub const PRIOR_SAMPLES: f64 = 4.0;

/// Half-width of the window the prior variance is pooled over (texels).
const PRIOR_RADIUS: i64 = 2;

/// Frames whose light the lighting term keeps (thinned to every other one
/// when full, so they stay spread over the run).
const MAX_LIGHT_SAMPLES: usize = 8;

/// What fusion knows of one texel's samples.
pub(crate) struct TexelSpread {
    /// (Σw)²/Σw²: the samples' effective number.
    pub n_eff: f64,
    /// Weighted per-sample variance per channel (Σw(x − x̄)²/Σw).
    pub variance: [f64; 3],
    /// Whether the mean rule fused them (the exponential blend's σ is its
    /// own weighted variance, kept as it is).
    pub mean_rule: bool,
}

/// σ_stat' and σ_res in quadrature, per texel (A as `albedo`).
pub(crate) fn statistical_and_resolution(
    albedo: &RgbaImage,
    statistical: &RgbaImage,
    spreads: &[Option<TexelSpread>],
) -> RgbaImage {
    let (w, h) = (albedo.width as i64, albedo.height as i64);
    let at = |x: i64, y: i64| -> Option<usize> {
        (x >= 0 && y >= 0 && x < w && y < h).then(|| (y * w + x) as usize)
    };
    let mut out = RgbaImage::new(albedo.width, albedo.height);
    let mut window: Vec<[f64; 3]> = Vec::new();
    for (i, s) in spreads.iter().enumerate() {
        let Some(s) = s else { continue };
        let (x, y) = (i as i64 % w, i as i64 / w);
        // The prior: the median per-sample variance over the window (the
        // median, so that an edge's texels, whose samples scatter with the
        // pose error, do not set their neighbours' prior).
        window.clear();
        for dy in -PRIOR_RADIUS..=PRIOR_RADIUS {
            for dx in -PRIOR_RADIUS..=PRIOR_RADIUS {
                let Some(Some(o)) = at(x + dx, y + dy).map(|j| spreads[j].as_ref()) else {
                    continue;
                };
                if o.n_eff > 1.0 + 1e-9 {
                    window.push(unbiased(o));
                }
            }
        }
        let prior = [0, 1, 2].map(|c| {
            let mut v: Vec<f64> = window.iter().map(|w| w[c]).collect();
            median(&mut v)
        });
        let own = (s.n_eff - 1.0).max(0.0);
        let nu = PRIOR_SAMPLES + own;
        // Student-t with ν degrees of freedom: its σ is √(ν/(ν−2)) of the
        // scale (ν ≥ PRIOR_SAMPLES > 2).
        let t_widening = nu / (nu - 2.0);
        let mine = unbiased(s);
        // The estimated 4-neighbours (the resolution term's).
        let nbrs: Vec<usize> = [(1, 0), (-1, 0), (0, 1), (0, -1)]
            .iter()
            .filter_map(|(dx, dy)| at(x + dx, y + dy))
            .filter(|&j| albedo.pixels[j][3] > 0.0)
            .collect();
        let mut px = [0.0f32; 4];
        for c in 0..3 {
            let prior = prior[c].unwrap_or(mine[c]);
            let variance = (PRIOR_SAMPLES * prior + own * mine[c]) / nu;
            let stat2 = if s.mean_rule {
                t_widening * variance / s.n_eff.max(1.0)
            } else {
                (statistical.pixels[i][c] as f64).powi(2)
            };
            // Resolution: a sample is the albedo blurred over about a texel
            // (pixel footprint, bilinear tap, pose error), so next to an
            // edge it mixes in the other side. From the estimate alone a
            // blurred step and a ramp look alike; half the largest step to
            // a neighbour bounds what the mixing can have moved it by.
            let v = albedo.pixels[i][c] as f64;
            let si2 = (statistical.pixels[i][c] as f64).powi(2);
            let mut step2: f64 = 0.0;
            for &j in &nbrs {
                let d = albedo.pixels[j][c] as f64 - v;
                let noise2 = si2 + (statistical.pixels[j][c] as f64).powi(2);
                step2 = step2.max(step_squared_less_noise(d, noise2));
            }
            let res2 = 0.25 * step2;
            px[c] = (stat2 + res2).sqrt() as f32;
        }
        px[3] = 1.0;
        out.pixels[i] = px;
    }
    out
}

/// How many times its noise variance a step's square must exceed to count:
/// noise alone does with probability 4.6 % (|z| > 2) per neighbour, so the
/// resolution term is rarely noise.
const NOISE_MARGIN: f64 = 4.0;

/// A step `d` to a neighbour with noise variance `noise2`, squared, less
/// its noise: nothing up to NOISE_MARGIN times the noise, then taking off
/// NOISE_MARGIN times the noise at the margin, easing to once (the unbiased
/// square) for a step far above it. Taken off four times everywhere, more
/// noise narrowed the total at a real edge (the statistics grow by less
/// than what was taken off); taken off once from the margin on, the largest
/// of four neighbours' noise alone widened a smooth surface.
fn step_squared_less_noise(d: f64, noise2: f64) -> f64 {
    let d2 = d * d;
    if d2 <= NOISE_MARGIN * noise2 {
        return 0.0;
    }
    let margin = (NOISE_MARGIN * noise2 / d2).sqrt();
    (d2 - noise2 * (1.0 + (NOISE_MARGIN - 1.0) * margin)).max(0.0)
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    Some(*v.select_nth_unstable_by(mid, f64::total_cmp).1)
}

/// The per-sample variance with the weighted-sample correction
/// n_eff/(n_eff − 1) (0 with one sample).
fn unbiased(s: &TexelSpread) -> [f64; 3] {
    if s.n_eff > 1.0 + 1e-9 {
        s.variance.map(|v| v * s.n_eff / (s.n_eff - 1.0))
    } else {
        [0.0; 3]
    }
}

/// The lighting term: the light of sampled frames, the probe that predicts
/// each rung's error under it, and the last prediction.
#[derive(Debug)]
pub struct SystematicLighting {
    mesh: Arc<Mesh>,
    probe: OnceLock<SceneProbe>,
    samples: Vec<(Environment, Rung)>,
    /// Every `stride`-th frame is sampled.
    stride: usize,
    seen: usize,
    /// Bumped when `samples` changes: the cache's key with the albedo.
    version: u64,
    cache: Mutex<Option<(u64, u32, Arc<LightingErrors>)>>,
}

/// Per probe texel, the relative error of ρ̂ the sampled frames' rungs give
/// (1 − 1/k̄, k̄ the mean of E_exact/E_rung over the samples).
#[derive(Debug)]
pub struct LightingErrors {
    pub width: u32,
    pub height: u32,
    pub relative: Vec<Option<f64>>,
    /// The mean |relative| over the probe texels: where a texel has no
    /// probe texel near, the scene's own prediction.
    pub scene: f64,
    /// The mean signed relative error (ρ̂ too high where positive).
    pub mean_signed: f64,
}

impl SystematicLighting {
    pub fn new(mesh: &Mesh) -> Self {
        Self {
            mesh: Arc::new(mesh.clone()),
            probe: OnceLock::new(),
            samples: Vec::new(),
            stride: 1,
            seen: 0,
            version: 0,
            cache: Mutex::new(None),
        }
    }

    /// A frame is about to be fused under `env` with `rung`.
    pub fn observe(&mut self, env: &Environment, rung: Rung) {
        if self.seen.is_multiple_of(self.stride) {
            self.samples.push((env.clone(), rung));
            self.version += 1;
            if self.samples.len() > MAX_LIGHT_SAMPLES {
                let mut k = 0;
                self.samples.retain(|_| {
                    k += 1;
                    k % 2 == 1
                });
                self.stride *= 2;
            }
        }
        self.seen += 1;
    }

    /// The prediction for an object of mean albedo `albedo` (luminance).
    pub fn errors(&self, settings: &Settings, albedo: f64) -> Option<Arc<LightingErrors>> {
        if self.samples.is_empty() {
            return None;
        }
        // The albedo to 1/100: the bounces it sets change slowly with it.
        let key = (albedo.clamp(0.0, 1.0) * 100.0).round() as u32;
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((v, a, e)) = cache.as_ref()
            && *v == self.version
            && *a == key
        {
            return Some(e.clone());
        }
        let probe = self.probe.get_or_init(|| SceneProbe::new(&self.mesh));
        let atlas = probe.atlas();
        let n = atlas.texels.len();
        let (mut sum, mut count) = (vec![0.0; n], vec![0u32; n]);
        for (env, rung) in &self.samples {
            let ratios = probe.texel_ratios(env, settings, key as f64 / 100.0, *rung);
            for (i, k) in ratios.iter().enumerate() {
                if let Some(k) = k {
                    sum[i] += k;
                    count[i] += 1;
                }
            }
        }
        let relative: Vec<Option<f64>> = sum
            .iter()
            .zip(&count)
            .map(|(s, &c)| {
                let k = s / c.max(1) as f64;
                (c > 0 && k > 0.0).then(|| 1.0 - 1.0 / k)
            })
            .collect();
        let known: Vec<f64> = relative.iter().flatten().map(|r| r.abs()).collect();
        let signed: Vec<f64> = relative.iter().flatten().copied().collect();
        let mean = |v: &[f64]| {
            if v.is_empty() {
                0.0
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let (scene, mean_signed) = (mean(&known), mean(&signed));
        let e = Arc::new(LightingErrors {
            width: atlas.width,
            height: atlas.height,
            relative,
            scene,
            mean_signed,
        });
        *cache = Some((self.version, key, e.clone()));
        Some(e)
    }

    /// Adds σ_light to `atlases.uncertainty` in quadrature.
    pub fn add_to(&self, atlases: &mut Atlases, settings: &Settings) {
        let Some(albedo) = mean_albedo(&atlases.albedo) else {
            return;
        };
        let Some(first) = self.errors(settings, albedo) else {
            return;
        };
        // The estimate's mean albedo carries the rung's error too (a
        // missed bounce makes it brighter, which predicts more bounce
        // light): predict again from the albedo corrected by the first
        // prediction.
        let corrected = albedo * (1.0 - first.mean_signed);
        let errors = self.errors(settings, corrected).unwrap_or(first);
        let (w, h) = (atlases.albedo.width, atlases.albedo.height);
        for (i, (a, u)) in atlases
            .albedo
            .pixels
            .iter()
            .zip(atlases.uncertainty.pixels.iter_mut())
            .enumerate()
        {
            if !(a[3] > 0.0) {
                continue;
            }
            let r = errors.at(i as u32 % w, i as u32 / w, w, h);
            for c in 0..3 {
                let light = a[c] as f64 * r;
                u[c] = ((u[c] as f64).powi(2) + light * light).sqrt() as f32;
            }
        }
    }
}

impl LightingErrors {
    /// The relative error at atlas texel (col, row) of a `w` × `h` atlas:
    /// interpolated between the probe texels around its UV, widened by half
    /// their range (the probe cannot say where in between an edge lies).
    pub fn at(&self, col: u32, row: u32, w: u32, h: u32) -> f64 {
        let px = (col as f64 + 0.5) * self.width as f64 / w as f64 - 0.5;
        let py = (row as f64 + 0.5) * self.height as f64 / h as f64 - 0.5;
        let value = |x: i64, y: i64| -> Option<f64> {
            if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
                return None;
            }
            self.relative[(y * self.width as i64 + x) as usize]
        };
        for radius in 0..=2i64 {
            let (x0, y0) = (px.floor() as i64 - radius, py.floor() as i64 - radius);
            let (mut sum, mut weight) = (0.0, 0.0);
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for y in y0..=y0 + 1 + 2 * radius {
                for x in x0..=x0 + 1 + 2 * radius {
                    let Some(v) = value(x, y) else { continue };
                    let wx = (1.0 - (x as f64 - px).abs()).max(0.05);
                    let wy = (1.0 - (y as f64 - py).abs()).max(0.05);
                    sum += wx * wy * v;
                    weight += wx * wy;
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
            if weight > 0.0 {
                let mean = sum / weight;
                let half_range = 0.5 * (hi - lo);
                return (mean * mean + half_range * half_range).sqrt();
            }
        }
        self.scene
    }
}

/// Mean luminance of the estimated texels.
fn mean_albedo(albedo: &RgbaImage) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for p in albedo.pixels.iter().filter(|p| p[3] > 0.0) {
        sum += luminance([p[0] as f64, p[1] as f64, p[2] as f64]);
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 5 × 5 patch of texels, each fused from `n` samples of variance
    /// `v`, the albedo `rho(x)`.
    fn patch(
        n: [[f64; 5]; 5],
        rho: impl Fn(usize) -> f32,
    ) -> (RgbaImage, RgbaImage, Vec<Option<TexelSpread>>) {
        let mut albedo = RgbaImage::new(5, 5);
        let mut stat = RgbaImage::new(5, 5);
        let mut spreads = Vec::new();
        for i in 0..25 {
            let n_eff = n[i / 5][i % 5];
            let variance = [1e-4; 3];
            let se = if n_eff > 1.0 {
                (1e-4 * n_eff / (n_eff - 1.0) / n_eff).sqrt() as f32
            } else {
                0.0
            };
            let r = rho(i % 5);
            albedo.pixels[i] = [r, r, r, 1.0];
            stat.pixels[i] = [se, se, se, 1.0];
            spreads.push(Some(TexelSpread {
                n_eff,
                variance: if n_eff > 1.0 { variance } else { [0.0; 3] },
                mean_rule: true,
            }));
        }
        (albedo, stat, spreads)
    }

    #[test]
    fn one_sample_takes_its_neighbours_noise_and_many_keep_their_own() {
        let mut n = [[10.0; 5]; 5];
        n[2][2] = 1.0;
        let (albedo, stat, spreads) = patch(n, |_| 0.5);
        let total = statistical_and_resolution(&albedo, &stat, &spreads);
        // The single sample: the prior (1e-4 × 10/9) over one sample,
        // widened by ν/(ν − 2) = 4/2.
        let expected = (2.0 * 1e-4 * 10.0 / 9.0f64).sqrt();
        let got = total.pixels[12][0] as f64;
        assert!(
            (got - expected).abs() < 1e-3 * expected,
            "{got} vs {expected}"
        );
        // Ten samples of a flat albedo: the standard error × √(ν/(ν − 2)),
        // ν = 4 + 9.
        let se = stat.pixels[0][0] as f64;
        let got = total.pixels[0][0] as f64;
        let expected = se * (13.0f64 / 11.0).sqrt();
        assert!(
            (got - expected).abs() < 1e-3 * expected,
            "{got} vs {expected}"
        );
    }

    #[test]
    fn a_step_in_the_albedo_widens_the_texels_beside_it_only() {
        let (albedo, stat, spreads) = patch([[10.0; 5]; 5], |x| if x < 2 { 0.2 } else { 0.6 });
        let total = statistical_and_resolution(&albedo, &stat, &spreads);
        let sigma = |x: usize| total.pixels[10 + x][0] as f64;
        // Next to the step: about half of it (0.4), less its noise.
        for x in [1, 2] {
            assert!((sigma(x) - 0.2).abs() < 0.01, "x {x}: {}", sigma(x));
        }
        // Away from it: the statistics alone.
        for x in [0, 4] {
            assert!(sigma(x) < 0.01, "x {x}: {}", sigma(x));
        }
    }

    #[test]
    fn more_noise_never_narrows_a_texel_beside_a_step() {
        // The same step under per-sample noise variances 1e-4 … 1e-2: the
        // texel beside it may only widen (taking the step's noise off more
        // than once made it narrow, the statistics growing slower than
        // what was taken off).
        let mut last = 0.0;
        for scale in [1.0f32, 10.0, 40.0, 100.0] {
            let (albedo, mut stat, mut spreads) =
                patch([[10.0; 5]; 5], |x| if x < 2 { 0.2 } else { 0.6 });
            for p in &mut stat.pixels {
                for c in &mut p[..3] {
                    *c *= scale.sqrt();
                }
            }
            for s in spreads.iter_mut().flatten() {
                s.variance = s.variance.map(|v| v * f64::from(scale));
            }
            let total = statistical_and_resolution(&albedo, &stat, &spreads);
            let sigma = total.pixels[11][0] as f64;
            assert!(sigma >= last, "noise ×{scale}: σ {sigma} < {last}");
            last = sigma;
        }
    }

    #[test]
    fn light_samples_stay_spread_over_the_run_and_bounded() {
        let mesh = crate::scene::shapes::uv_sphere(8);
        let mut s = SystematicLighting::new(&mesh);
        let env = Environment::new(
            Arc::new(crate::image::RgbImage::from_fn(16, 8, |_, _| [1.0; 3])),
            glam::DMat3::IDENTITY,
        );
        let rung = Rung {
            model: super::super::LightingModel::Sh9,
            bounces: 0,
        };
        for _ in 0..100 {
            s.observe(&env, rung);
        }
        assert!(s.samples.len() <= MAX_LIGHT_SAMPLES, "{}", s.samples.len());
        assert!(s.samples.len() >= MAX_LIGHT_SAMPLES / 2);
        assert_eq!(s.stride, 16);
    }
}
