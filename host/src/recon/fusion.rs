//! Fusion of per-frame estimates in texture space.
//!
//! - `Mean` (default): the confidence-weighted running mean, with West's
//!   weighted incremental variance. Accumulators are f64: 10⁵ frames of
//!   f32 sums would lose the small increments.
//! - `Exponential { lambda }`: the paper's blend R ← (1 − λc)R + λc·R_t with
//!   c the confidence, λ = 0.02 in the paper; the first estimate initialises R.
//!   Its variance is the matching exponentially weighted variance.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "kebab-case")]
pub enum FusionRule {
    Mean,
    Exponential { lambda: f64 },
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TexelAccumulator {
    pub weight: f64,
    pub weight_squared: f64,
    pub count: u32,
    pub mean: [f64; 3],
    /// Σ w (x − mean)² for Mean; the EW variance for Exponential.
    pub spread: [f64; 3],
}

impl TexelAccumulator {
    /// Rounds what is kept between frames to precision `p`'s storage: the
    /// estimate and its spread (the atlas a backend would store), and the
    /// weights in the arithmetic type.
    pub fn round_to(&mut self, p: super::Precision) {
        if p == super::Precision::F64 {
            return;
        }
        self.mean = self.mean.map(|v| p.storage(v));
        self.spread = self.spread.map(|v| p.storage(v));
        self.weight = p.arithmetic(self.weight);
        self.weight_squared = p.arithmetic(self.weight_squared);
    }

    pub fn add(&mut self, rule: FusionRule, rho: [f64; 3], confidence: f64) {
        if !(confidence > 0.0) || rho.iter().any(|v| !v.is_finite()) {
            return;
        }
        match rule {
            FusionRule::Mean => {
                let w_new = self.weight + confidence;
                for c in 0..3 {
                    let delta = rho[c] - self.mean[c];
                    let r = delta * confidence / w_new;
                    self.mean[c] += r;
                    self.spread[c] += self.weight * delta * r;
                }
                self.weight = w_new;
            }
            FusionRule::Exponential { lambda } => {
                let alpha = (lambda * confidence).clamp(0.0, 1.0);
                if self.count == 0 {
                    self.mean = rho;
                    self.spread = [0.0; 3];
                } else {
                    for c in 0..3 {
                        let delta = rho[c] - self.mean[c];
                        self.mean[c] += alpha * delta;
                        self.spread[c] = (1.0 - alpha) * (self.spread[c] + alpha * delta * delta);
                    }
                }
                self.weight += confidence;
            }
        }
        self.weight_squared += confidence * confidence;
        self.count += 1;
    }

    /// Standard error of the fused estimate per channel.
    pub fn standard_error(&self, rule: FusionRule) -> [f64; 3] {
        if self.count == 0 || !(self.weight > 0.0) {
            return [0.0; 3];
        }
        match rule {
            FusionRule::Mean => {
                // Sample variance × Σw²/(Σw)² (the effective-sample-size form).
                let factor = self.weight_squared / (self.weight * self.weight);
                self.spread
                    .map(|s| (s / self.weight * factor).max(0.0).sqrt())
            }
            FusionRule::Exponential { .. } => self.spread.map(|s| s.max(0.0).sqrt()),
        }
    }
}

/// The output images of a set of per-texel accumulators (both backends
/// end here: the GPU reads its accumulators back into the same type). The
/// uncertainty is the statistical one widened for few samples, with the
/// resolution term (`super::uncertainty`); the lighting term is the
/// backend's to add.
pub fn atlases_from_accumulators(
    width: u32,
    height: u32,
    accumulators: &[TexelAccumulator],
    rule: super::FusionRule,
) -> super::Atlases {
    let mut albedo = crate::image::RgbaImage::new(width, height);
    let mut statistical = crate::image::RgbaImage::new(width, height);
    let mut confidence = crate::image::RgbaImage::new(width, height);
    let mut spreads: Vec<Option<super::uncertainty::TexelSpread>> =
        (0..albedo.pixels.len()).map(|_| None).collect();
    for (i, acc) in accumulators.iter().enumerate().take(spreads.len()) {
        if acc.count == 0 {
            continue;
        }
        let m = acc.mean.map(|v| v as f32);
        let se = acc.standard_error(rule).map(|v| v as f32);
        albedo.pixels[i] = [m[0], m[1], m[2], 1.0];
        statistical.pixels[i] = [se[0], se[1], se[2], 1.0];
        confidence.pixels[i] = [
            acc.weight as f32,
            acc.count as f32,
            (acc.weight / acc.count as f64) as f32,
            1.0,
        ];
        let n_eff = if acc.weight_squared > 0.0 {
            (acc.weight * acc.weight / acc.weight_squared).max(1.0)
        } else {
            1.0
        };
        spreads[i] = Some(super::uncertainty::TexelSpread {
            n_eff,
            variance: acc.spread.map(|s| {
                if acc.weight > 0.0 {
                    (s / acc.weight).max(0.0)
                } else {
                    0.0
                }
            }),
            mean_rule: rule == FusionRule::Mean,
        });
    }
    let uncertainty =
        super::uncertainty::statistical_and_resolution(&albedo, &statistical, &spreads);
    super::Atlases {
        albedo,
        uncertainty,
        statistical_uncertainty: statistical,
        confidence,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_mean_and_error_match_closed_form() {
        let mut acc = TexelAccumulator::default();
        let obs = [(0.2, 1.0), (0.4, 3.0), (0.9, 0.0), (0.3, 2.0)];
        for (x, w) in obs {
            acc.add(FusionRule::Mean, [x; 3], w);
        }
        let sw: f64 = 6.0;
        let mean = (0.2 + 1.2 + 0.6) / sw;
        assert!((acc.mean[0] - mean).abs() < 1e-15);
        let var = (1.0 * (0.2f64 - mean).powi(2)
            + 3.0 * (0.4f64 - mean).powi(2)
            + 2.0 * (0.3f64 - mean).powi(2))
            / sw;
        let se = (var * 14.0 / 36.0).sqrt();
        assert!((acc.standard_error(FusionRule::Mean)[0] - se).abs() < 1e-12);
        assert_eq!(acc.count, 3);
    }

    #[test]
    fn hundred_thousand_frames_do_not_drift() {
        for rule in [FusionRule::Mean, FusionRule::Exponential { lambda: 0.02 }] {
            let mut acc = TexelAccumulator::default();
            for i in 0..100_000u32 {
                let x = if i % 2 == 0 { 0.3 } else { 0.5 };
                acc.add(rule, [x, 0.123_456_7, 1.0], 0.37);
            }
            assert!((acc.mean[0] - 0.4).abs() < 0.02, "{rule:?} {:?}", acc.mean);
            assert!(
                (acc.mean[1] - 0.123_456_7).abs() < 1e-12,
                "{rule:?} {:?}",
                acc.mean
            );
            assert!((acc.mean[2] - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn lambda_zero_keeps_the_first_estimate_and_one_takes_the_latest() {
        let mut a = TexelAccumulator::default();
        let mut b = TexelAccumulator::default();
        for x in [0.1, 0.5, 0.7] {
            a.add(FusionRule::Exponential { lambda: 0.0 }, [x; 3], 1.0);
            b.add(FusionRule::Exponential { lambda: 1.0 }, [x; 3], 1.0);
        }
        assert_eq!(a.mean, [0.1; 3]);
        assert_eq!(b.mean, [0.7; 3]);
        assert!(a.standard_error(FusionRule::Exponential { lambda: 0.0 })[0].is_finite());
    }
}
