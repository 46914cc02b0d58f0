//! Whether `uncertainty.exr` tells the truth: against ground truth, the
//! share of estimates whose true error lies within 1σ, 2σ and 3σ (a
//! calibrated Gaussian σ gives 68 %, 95 % and 99.7 %), and a reliability
//! diagram: the predicted σ against the observed RMS error, binned by σ.
//!
//! Samples are texel channels: each estimated texel inside the layout
//! gives three (R, G, B), each with its own σ. A σ of 0 or not finite
//! (one observation, no spread) covers an error only if the error is 0.

use crate::image::RgbaImage;
use serde::{Deserialize, Serialize};

/// Bins of the reliability diagram (log-spaced in σ).
pub const BINS: usize = 12;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UncertaintyCalibration {
    /// Texel channels compared.
    pub samples: usize,
    /// Shares of samples with |estimate − truth| ≤ kσ, k = 1, 2, 3.
    pub within_1_sigma: f64,
    pub within_2_sigma: f64,
    pub within_3_sigma: f64,
    /// Samples whose σ is 0 or not finite.
    pub without_sigma: usize,
    pub median_sigma: f64,
    pub median_abs_error: f64,
    /// The reliability diagram, lowest σ first; empty bins left out.
    pub bins: Vec<ReliabilityBin>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ReliabilityBin {
    pub sigma_low: f64,
    pub sigma_high: f64,
    pub samples: usize,
    /// RMS of the predicted σ in the bin (comparable with `rms_error`).
    pub rms_sigma: f64,
    pub rms_error: f64,
    pub within_2_sigma: f64,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// The calibration of `uncertainty` (σ per channel) for `estimate` against
/// `truth`, over estimated texels inside `layout`. The caller has checked
/// that the three atlases have one size (as `super::compare` does).
pub fn calibration(
    estimate: &RgbaImage,
    uncertainty: &RgbaImage,
    truth: &RgbaImage,
    layout: &[bool],
) -> UncertaintyCalibration {
    let mut pairs: Vec<(f64, f64)> = Vec::new(); // (σ, |error|)
    for (i, ((e, u), t)) in estimate
        .pixels
        .iter()
        .zip(&uncertainty.pixels)
        .zip(&truth.pixels)
        .enumerate()
    {
        if !layout.get(i).copied().unwrap_or(false) || !(e[3] > 0.0) {
            continue;
        }
        for c in 0..3 {
            let err = (e[c] as f64 - t[c] as f64).abs();
            if err.is_finite() {
                pairs.push((u[c] as f64, err));
            }
        }
    }
    let n = pairs.len();
    if n == 0 {
        return UncertaintyCalibration::default();
    }
    let with_sigma = |s: f64| s.is_finite() && s > 0.0;
    let within = |k: f64| {
        pairs
            .iter()
            .filter(|&&(s, e)| if with_sigma(s) { e <= k * s } else { e == 0.0 })
            .count() as f64
            / n as f64
    };
    let mut sigmas: Vec<f64> = pairs
        .iter()
        .map(|p| p.0)
        .filter(|&s| with_sigma(s))
        .collect();
    let mut errors: Vec<f64> = pairs.iter().map(|p| p.1).collect();
    let without_sigma = n - sigmas.len();
    let bins = reliability_bins(&pairs, &mut sigmas.clone());
    UncertaintyCalibration {
        samples: n,
        within_1_sigma: within(1.0),
        within_2_sigma: within(2.0),
        within_3_sigma: within(3.0),
        without_sigma,
        median_sigma: median(&mut sigmas),
        median_abs_error: median(&mut errors),
        bins,
    }
}

/// Log-spaced bins between the 1st and 99th percentile of σ (the extremes
/// go into the end bins).
fn reliability_bins(pairs: &[(f64, f64)], sigmas: &mut [f64]) -> Vec<ReliabilityBin> {
    if sigmas.is_empty() {
        return Vec::new();
    }
    sigmas.sort_unstable_by(f64::total_cmp);
    let at = |q: f64| sigmas[((sigmas.len() - 1) as f64 * q) as usize];
    let (lo, hi) = (at(0.01), at(0.99));
    let hi = if hi > lo { hi } else { lo * 2.0 };
    let (l0, l1) = (lo.ln(), hi.ln());
    let mut acc = vec![(0usize, 0.0f64, 0.0f64, 0usize); BINS];
    for &(s, e) in pairs {
        if !(s.is_finite() && s > 0.0) {
            continue;
        }
        let f = ((s.ln() - l0) / (l1 - l0) * BINS as f64).floor();
        let b = (f.max(0.0) as usize).min(BINS - 1);
        let a = &mut acc[b];
        a.0 += 1;
        a.1 += s * s;
        a.2 += e * e;
        a.3 += usize::from(e <= 2.0 * s);
    }
    acc.iter()
        .enumerate()
        .filter(|(_, a)| a.0 > 0)
        .map(|(b, a)| {
            let edge = |k: usize| (l0 + (l1 - l0) * k as f64 / BINS as f64).exp();
            ReliabilityBin {
                sigma_low: if b == 0 { sigmas[0] } else { edge(b) },
                sigma_high: if b == BINS - 1 {
                    sigmas[sigmas.len() - 1]
                } else {
                    edge(b + 1)
                },
                samples: a.0,
                rms_sigma: (a.1 / a.0 as f64).sqrt(),
                rms_error: (a.2 / a.0 as f64).sqrt(),
                within_2_sigma: a.3 as f64 / a.0 as f64,
            }
        })
        .collect()
}

/// One line: the shares within 1σ, 2σ, 3σ against the calibrated values.
pub fn format_calibration(c: &UncertaintyCalibration) -> String {
    format!(
        "uncertainty vs true error over {} texel channels: within 1σ {:.1}%  2σ {:.1}%  3σ {:.1}%  (calibrated: 68.3 / 95.4 / 99.7); median σ {:.4}, median |error| {:.4}",
        c.samples,
        c.within_1_sigma * 100.0,
        c.within_2_sigma * 100.0,
        c.within_3_sigma * 100.0,
        c.median_sigma,
        c.median_abs_error
    )
}

/// The reliability diagram as SVG: per bin, the RMS predicted σ (x)
/// against the RMS observed error (y), log-log, with the diagonal a
/// calibrated σ lies on; the marker's area grows with the bin's samples.
pub fn reliability_svg(c: &UncertaintyCalibration, title: &str) -> String {
    use std::fmt::Write as _;
    let (w, h, m) = (640.0, 480.0, 70.0);
    let values: Vec<f64> = c
        .bins
        .iter()
        .flat_map(|b| [b.rms_sigma, b.rms_error])
        .filter(|v| *v > 0.0 && v.is_finite())
        .collect();
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(0.0, f64::max);
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (
            10f64.powf(lo.log10().floor()),
            10f64.powf(hi.log10().ceil()),
        )
    } else {
        (1e-4, 1.0)
    };
    let x =
        |v: f64| m + (v.max(lo).log10() - lo.log10()) / (hi.log10() - lo.log10()) * (w - 2.0 * m);
    let y = |v: f64| {
        h - m - (v.max(lo).log10() - lo.log10()) / (hi.log10() - lo.log10()) * (h - 2.0 * m)
    };
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="DejaVu Sans, sans-serif" font-size="13">"#
    );
    let _ = write!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = write!(
        s,
        r#"<rect x="{m}" y="{m}" width="{}" height="{}" fill="none" stroke="black"/>"#,
        w - 2.0 * m,
        h - 2.0 * m
    );
    // Decades on both axes.
    let mut d = lo;
    while d <= hi * 1.0001 {
        let _ = write!(
            s,
            r##"<line x1="{0}" y1="{1}" x2="{0}" y2="{2}" stroke="#ddd"/><line x1="{3}" y1="{4}" x2="{5}" y2="{4}" stroke="#ddd"/>"##,
            x(d),
            m,
            h - m,
            m,
            y(d),
            w - m
        );
        let _ = write!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">{d:.0e}</text><text x="{}" y="{}" text-anchor="end">{d:.0e}</text>"#,
            x(d),
            h - m + 18.0,
            m - 6.0,
            y(d) + 4.0
        );
        d *= 10.0;
    }
    let _ = write!(
        s,
        r##"<line x1="{}" y1="{}" x2="{}" y2="{}" stroke="#888" stroke-dasharray="6 4"/>"##,
        x(lo),
        y(lo),
        x(hi),
        y(hi)
    );
    let total = c.samples.max(1) as f64;
    for b in &c.bins {
        let r = 3.0 + 12.0 * (b.samples as f64 / total).sqrt();
        let _ = write!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="{r:.1}" fill="#1f77b4" fill-opacity="0.7"/>"##,
            x(b.rms_sigma),
            y(b.rms_error)
        );
    }
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">predicted σ (RMS per bin)</text>"#,
        w / 2.0,
        h - 20.0
    );
    let _ = write!(
        s,
        r#"<text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">observed |error| (RMS per bin)</text>"#,
        h / 2.0,
        h / 2.0
    );
    let escape = |t: &str| {
        t.replace('&', "&amp;")
            .replace('<', "&lt;")
            .replace('>', "&gt;")
    };
    let _ = write!(
        s,
        r#"<text x="{m}" y="24">{}</text><text x="{m}" y="44">within 1σ {:.0} %, 2σ {:.0} %, 3σ {:.0} % of {} texel channels; dashed: calibrated</text>"#,
        escape(title),
        c.within_1_sigma * 100.0,
        c.within_2_sigma * 100.0,
        c.within_3_sigma * 100.0,
        c.samples
    );
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic standard normal (Box–Muller on a xorshift).
    struct Normal(u64);
    impl Normal {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn sample(&mut self) -> f64 {
            let (a, b) = (self.uniform(), self.uniform());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        }
    }

    /// Estimates whose errors are drawn with the σ they report, scaled by
    /// `inflate` (1: honest).
    fn atlases(inflate: f64) -> (RgbaImage, RgbaImage, RgbaImage) {
        let (w, h) = (200u32, 100u32);
        let mut g = Normal(0x9e37_79b9_7f4a_7c15);
        let (mut e, mut u, mut t) = (
            RgbaImage::new(w, h),
            RgbaImage::new(w, h),
            RgbaImage::new(w, h),
        );
        for i in 0..(w * h) as usize {
            // σ over two decades, as a real atlas has.
            let sigma = 0.001 * 100f64.powf(i as f64 / (w * h) as f64);
            let mut p = [0.0f32; 4];
            let mut q = [0.0f32; 4];
            for c in 0..3 {
                p[c] = (0.5 + sigma * g.sample()) as f32;
                q[c] = (sigma * inflate) as f32;
            }
            p[3] = 1.0;
            e.pixels[i] = p;
            u.pixels[i] = q;
            t.pixels[i] = [0.5, 0.5, 0.5, 1.0];
        }
        (e, u, t)
    }

    #[test]
    fn an_honest_sigma_covers_the_gaussian_shares_and_lies_on_the_diagonal() {
        let (e, u, t) = atlases(1.0);
        let layout = vec![true; e.pixels.len()];
        let c = calibration(&e, &u, &t, &layout);
        assert_eq!(c.samples, 60_000);
        // Tolerances: the binomial spread of 60 000 samples is ~0.2 %.
        assert!((c.within_1_sigma - 0.683).abs() < 0.01, "{c:?}");
        assert!((c.within_2_sigma - 0.954).abs() < 0.01, "{c:?}");
        assert!((c.within_3_sigma - 0.997).abs() < 0.005, "{c:?}");
        assert_eq!(c.bins.len(), BINS);
        for b in &c.bins {
            let ratio = b.rms_error / b.rms_sigma;
            assert!((0.85..1.15).contains(&ratio), "{b:?}");
        }
    }

    #[test]
    fn a_sigma_too_small_or_too_large_shows() {
        let layout = vec![true; 20_000];
        let (e, u, t) = atlases(0.5);
        let c = calibration(&e, &u, &t, &layout);
        assert!(c.within_2_sigma < 0.72, "halved σ: {c:?}");
        let (e, u, t) = atlases(3.0);
        let c = calibration(&e, &u, &t, &layout);
        assert!(c.within_1_sigma > 0.99, "tripled σ: {c:?}");
        assert!(c.bins.iter().all(|b| b.rms_error < 0.5 * b.rms_sigma));
    }

    #[test]
    fn zero_sigma_covers_only_an_exact_estimate_and_outside_texels_are_ignored() {
        let mut e = RgbaImage::new(3, 1);
        let u = RgbaImage::new(3, 1);
        let mut t = RgbaImage::new(3, 1);
        e.pixels = vec![
            [0.5, 0.5, 0.5, 1.0],
            [0.6, 0.5, 0.5, 1.0],
            [9.0, 9.0, 9.0, 1.0],
        ];
        t.pixels = vec![[0.5, 0.5, 0.5, 1.0]; 3];
        let c = calibration(&e, &u, &t, &[true, true, false]);
        assert_eq!((c.samples, c.without_sigma), (6, 6));
        assert!((c.within_1_sigma - 5.0 / 6.0).abs() < 1e-12);
        assert!(c.bins.is_empty());
        let svg = reliability_svg(&c, "empty");
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>\n"));
    }

    #[test]
    fn the_diagram_is_valid_svg_with_a_marker_per_bin() {
        let (e, u, t) = atlases(1.0);
        let c = calibration(&e, &u, &t, &vec![true; e.pixels.len()]);
        let svg = reliability_svg(&c, "a <test> & more");
        assert_eq!(svg.matches("<circle").count(), c.bins.len());
        let tree = resvg::usvg::Tree::from_str(&svg, &resvg::usvg::Options::default());
        assert!(tree.is_ok(), "{:?}", tree.err());
    }
}
