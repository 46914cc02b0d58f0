//! Accuracy against ground truth: MAE, RMSE and PSNR of the albedo atlas
//! over the estimated texels, coverage of the UV layout, and a per-patch
//! table for colour charts (the paper's Table 1).

pub mod calibration;
pub mod radiometry;

pub use calibration::{UncertaintyCalibration, format_calibration, reliability_svg};

use crate::image::RgbaImage;
use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(
        "estimate is {estimate_w}×{estimate_h} but truth is {truth_w}×{truth_h}: \
         reconstruct with --atlas-size {truth_w} (or leave it out: the truth's size is the default)"
    )]
    SizeMismatch {
        estimate_w: u32,
        estimate_h: u32,
        truth_w: u32,
        truth_h: u32,
    },
}

/// Error figures in reflectance units (0..1), averaged over R, G and B.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub mae: f64,
    pub rmse: f64,
    /// 10·log10(1 / MSE), peak reflectance 1.
    pub psnr_db: f64,
    pub max_abs_error: f64,
    /// Estimated texels / texels inside the UV layout.
    pub coverage: f64,
    pub estimated_texels: usize,
    pub layout_texels: usize,
}

/// A named region of the atlas with one known reflectance (a chart patch).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Patch {
    pub name: String,
    /// Region averaged, in UV: [u0, v0, u1, v1].
    pub uv_rect: [f64; 4],
    pub albedo: [f64; 3],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PatchRow {
    pub name: String,
    pub truth: [f64; 3],
    /// Mean estimate over the patch's estimated texels (None: none estimated).
    pub estimate: Option<[f64; 3]>,
    pub texels: usize,
    /// Largest per-channel |estimate − truth|.
    pub max_abs_error: Option<f64>,
}

/// `layout`: per texel, whether it lies inside the UV layout.
pub fn compare(
    estimate: &RgbaImage,
    truth: &RgbaImage,
    layout: &[bool],
) -> Result<Metrics, EvalError> {
    if (estimate.width, estimate.height) != (truth.width, truth.height) {
        return Err(EvalError::SizeMismatch {
            estimate_w: estimate.width,
            estimate_h: estimate.height,
            truth_w: truth.width,
            truth_h: truth.height,
        });
    }
    let mut sum_abs = 0.0;
    let mut sum_sq = 0.0;
    let mut max_abs: f64 = 0.0;
    let mut n = 0usize;
    let mut layout_texels = 0usize;
    for (i, (e, t)) in estimate.pixels.iter().zip(&truth.pixels).enumerate() {
        if !layout.get(i).copied().unwrap_or(false) {
            continue;
        }
        layout_texels += 1;
        if !(e[3] > 0.0) {
            continue;
        }
        n += 1;
        for c in 0..3 {
            let d = (e[c] as f64 - t[c] as f64).abs();
            sum_abs += d;
            sum_sq += d * d;
            max_abs = max_abs.max(d);
        }
    }
    let samples = (n * 3).max(1) as f64;
    let mse = sum_sq / samples;
    Ok(Metrics {
        mae: sum_abs / samples,
        rmse: mse.sqrt(),
        psnr_db: if mse > 0.0 {
            -10.0 * mse.log10()
        } else {
            f64::INFINITY
        },
        max_abs_error: max_abs,
        coverage: if layout_texels > 0 {
            n as f64 / layout_texels as f64
        } else {
            0.0
        },
        estimated_texels: n,
        layout_texels,
    })
}

pub fn patch_table(estimate: &RgbaImage, patches: &[Patch]) -> Vec<PatchRow> {
    let (w, h) = (estimate.width, estimate.height);
    patches
        .iter()
        .map(|p| {
            let mut sum = [0.0; 3];
            let mut n = 0usize;
            for row in 0..h {
                for col in 0..w {
                    let uv = rhocap_shared::atlas::texel_center_uv(col, row, w, h);
                    let [u0, v0, u1, v1] = p.uv_rect;
                    if uv.x < u0 || uv.x > u1 || uv.y < v0 || uv.y > v1 {
                        continue;
                    }
                    let e = estimate.get(col, row);
                    if e[3] > 0.0 {
                        for c in 0..3 {
                            sum[c] += e[c] as f64;
                        }
                        n += 1;
                    }
                }
            }
            let estimate = (n > 0).then(|| sum.map(|s| s / n as f64));
            PatchRow {
                name: p.name.clone(),
                truth: p.albedo,
                estimate,
                texels: n,
                max_abs_error: estimate.map(|e| {
                    (0..3)
                        .map(|c| (e[c] - p.albedo[c]).abs())
                        .fold(0.0, f64::max)
                }),
            }
        })
        .collect()
}

/// Mean over the texels estimated in both atlases of the per-channel mean
/// |a − b| (comparing two reconstructions, e.g. two backends).
pub fn mean_abs_difference(a: &RgbaImage, b: &RgbaImage) -> f64 {
    let (mut d, mut n) = (0.0, 0.0f64);
    for (a, b) in a.pixels.iter().zip(&b.pixels) {
        if a[3] > 0.0 && b[3] > 0.0 {
            d += (0..3).map(|k| (a[k] - b[k]).abs() as f64).sum::<f64>() / 3.0;
            n += 1.0;
        }
    }
    d / n.max(1.0)
}

/// Plain-text table of metrics.
pub fn format_metrics(label: &str, m: &Metrics) -> String {
    format!(
        "{label:<44} MAE {:.4}  RMSE {:.4}  PSNR {:6.2} dB  max {:.3}  coverage {:5.1}% ({} of {} texels)",
        m.mae,
        m.rmse,
        m.psnr_db,
        m.max_abs_error,
        m.coverage * 100.0,
        m.estimated_texels,
        m.layout_texels
    )
}

/// The paper's Table 1 layout: one row per patch, truth then one estimate
/// column per lighting (R,G,B in percent).
pub fn format_patch_table(lightings: &[(String, Vec<PatchRow>)]) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let pct = |v: [f64; 3]| {
        format!(
            "{:3.0} {:3.0} {:3.0}",
            v[0] * 100.0,
            v[1] * 100.0,
            v[2] * 100.0
        )
    };
    let _ = write!(s, "{:<26} {:>11}", "patch", "truth %");
    for (name, _) in lightings {
        let _ = write!(s, " | {:>11} {:>5}", name, "max|Δ|");
    }
    s.push('\n');
    let Some((_, first)) = lightings.first() else {
        return s;
    };
    for (i, row) in first.iter().enumerate() {
        let _ = write!(s, "{:<26} {:>11}", row.name, pct(row.truth));
        for (_, rows) in lightings {
            let r = &rows[i];
            match (r.estimate, r.max_abs_error) {
                (Some(e), Some(d)) => {
                    let _ = write!(s, " | {:>11} {:>5.3}", pct(e), d);
                }
                _ => {
                    let _ = write!(s, " | {:>11} {:>5}", "—", "—");
                }
            }
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(w: u32, h: u32, f: impl Fn(usize) -> [f32; 4]) -> RgbaImage {
        RgbaImage {
            width: w,
            height: h,
            pixels: (0..(w * h) as usize).map(f).collect(),
        }
    }

    #[test]
    fn metrics_over_estimated_layout_texels_only() {
        let truth = img(2, 2, |_| [0.5, 0.5, 0.5, 1.0]);
        // Texel 0: error 0.1 in every channel; texel 1: exact; texel 2 not
        // estimated; texel 3 outside the layout (its huge error is ignored).
        let est = img(2, 2, |i| match i {
            0 => [0.6, 0.4, 0.6, 1.0],
            1 => [0.5, 0.5, 0.5, 1.0],
            2 => [0.0, 0.0, 0.0, 0.0],
            _ => [9.0, 9.0, 9.0, 1.0],
        });
        let m = compare(&est, &truth, &[true, true, true, false]).unwrap();
        assert!((m.mae - 0.05).abs() < 1e-6);
        assert!((m.rmse - (0.01f64 / 2.0).sqrt()).abs() < 1e-6);
        assert!((m.psnr_db - 23.0103).abs() < 1e-3);
        assert!((m.coverage - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!((m.estimated_texels, m.layout_texels), (2, 3));
        assert!(
            compare(&img(4, 4, |_| [0.0; 4]), &truth, &[])
                .unwrap_err()
                .to_string()
                .contains("--atlas-size 2")
        );
    }

    #[test]
    fn patch_means_use_only_texels_inside_the_rect() {
        // 4×1 atlas: u centres 0.125, 0.375, 0.625, 0.875.
        let est = img(4, 1, |i| [i as f32 / 10.0, 0.0, 0.0, 1.0]);
        let p = Patch {
            name: "x".into(),
            uv_rect: [0.3, 0.0, 0.7, 1.0],
            albedo: [0.2, 0.0, 0.0],
        };
        let rows = patch_table(&est, &[p]);
        assert_eq!(rows[0].texels, 2);
        assert!((rows[0].estimate.unwrap()[0] - 0.15).abs() < 1e-7);
        assert!((rows[0].max_abs_error.unwrap() - 0.05).abs() < 1e-7);
    }
}
