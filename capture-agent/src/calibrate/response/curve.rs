//! Any monotone response from an exposure sweep: Debevec and Malik
//! (SIGGRAPH 1997). With g(Z) = ln f⁻¹(Z), every sample of pixel p at
//! exposure t_i says g(Z_pi) = ln E_p + ln t_i; least squares over all
//! samples, weighted by the hat w(Z) (0 at code 0 and at saturation, 1 in
//! the middle), with λ·w·g″ keeping g smooth and g(middle code) = 0
//! fixing the scale nobody can know without a reference.
//!
//! g is solved at `knots` codes spread evenly up to saturation (every
//! code of an 8-bit sensor, one in 16 of a 12-bit one), codes between
//! them read it linearly. The unknowns ln E_p enter only their own
//! pixel's rows, so they are eliminated pixel by pixel (the Schur
//! complement of their diagonal block): what is left is one dense system
//! in the knots, solved by Cholesky, whatever the number of pixels.
//!
//! The objective: mean over the samples of w²·r², plus λ²·∫ w²·g″² over
//! the code range scaled to [0, 1] (so λ means the same at any bit
//! depth), with w floored at 0.1 in the smoothness term so that the codes
//! the sweep never reached follow the curve's ends.

use super::{ImageRow, ResponseError, ResponseOptions, Sweep, check_sweep};
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

/// One image's residuals.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ImageResidual {
    pub file: String,
    pub exposure_micros: f64,
    pub gain: f64,
    /// Weighted RMS of g(Z) − ln E − ln t, in stops.
    pub rms_stops: f64,
    pub samples: usize,
}

/// The curve and how well it explains the sweep.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CurveFit {
    pub bits: u8,
    pub knots: usize,
    pub lambda: f64,
    /// Radiance per code (2ⁿ entries), in `scale_unit`; the table file's rows.
    #[serde(skip)]
    pub table: Vec<f32>,
    pub scale_unit: String,
    /// The lowest and highest code a sample had (with weight): the table is
    /// measured between them and extrapolated beyond.
    pub measured_codes: [u16; 2],
    pub rms_residual_stops: f64,
    pub pixels: usize,
    pub samples: usize,
    /// Codes whose radiance was raised (or, below the measured codes,
    /// lowered) to that of their neighbour so the table never decreases.
    pub monotone_fixes: usize,
    pub residuals: Vec<ImageResidual>,
    pub images: Vec<ImageRow>,
}

/// The hat weight of a code, 0 at code 0 and at saturation, 1 midway.
fn hat(z: u16, saturated: u16) -> f64 {
    if z == 0 || z >= saturated {
        return 0.0;
    }
    let (z, s) = (f64::from(z), f64::from(saturated));
    let half = s / 2.0;
    if z <= half {
        z / half
    } else {
        (s - z) / (s - half)
    }
}

/// Where code z falls among the knots: the lower knot and the share of
/// the upper one.
#[derive(Clone, Copy, Debug)]
struct Knots {
    count: usize,
    saturated: f64,
}

impl Knots {
    fn locate(&self, z: f64) -> (usize, f64) {
        let u = (z / self.saturated * (self.count - 1) as f64).clamp(0.0, (self.count - 1) as f64);
        let k = (u.floor() as usize).min(self.count - 2);
        (k, u - k as f64)
    }

    fn value(&self, g: &DVector<f64>, z: f64) -> f64 {
        let (k, f) = self.locate(z);
        g[k] * (1.0 - f) + g[k + 1] * f
    }
}

/// The normal equations in the knots after eliminating every ln E_p.
struct Normal {
    s: DMatrix<f64>,
    rhs: DVector<f64>,
    pixels: usize,
    samples: usize,
}

/// Adds every pixel's data rows, its ln E_p eliminated (each data row
/// scaled by 1/√M for M samples in all).
fn data_terms(sweep: &Sweep, knots: Knots, saturated: u16) -> Normal {
    let k = knots.count;
    let ln_t: Vec<f64> = sweep.images.iter().map(|i| i.exposure().ln()).collect();
    let total: usize = (0..sweep.pixels.len())
        .map(|p| pixel_samples(sweep, p, saturated))
        .filter(|&n| n >= 2)
        .sum();
    let c = 1.0 / total.max(1) as f64;
    let mut normal = Normal {
        s: DMatrix::zeros(k, k),
        rhs: DVector::zeros(k),
        pixels: 0,
        samples: total,
    };
    // The pixel's column of A_gE and b_g, over the knots it touches.
    let mut age = vec![0.0; k];
    let mut is_touched = vec![false; k];
    let mut touched: Vec<usize> = Vec::new();
    for p in 0..sweep.pixels.len() {
        if pixel_samples(sweep, p, saturated) < 2 {
            continue;
        }
        normal.pixels += 1;
        let (mut d, mut be) = (0.0, 0.0);
        for (image, &lt) in sweep.images.iter().zip(&ln_t) {
            let z = image.codes[p];
            let w = hat(z, saturated);
            if w == 0.0 {
                continue;
            }
            let (k0, f) = knots.locate(f64::from(z));
            let a = [(k0, w * (1.0 - f)), (k0 + 1, w * f)];
            for &(i, ai) in &a {
                for &(j, aj) in &a {
                    normal.s[(i, j)] += c * ai * aj;
                }
                normal.rhs[i] += c * ai * w * lt;
                if !is_touched[i] {
                    is_touched[i] = true;
                    touched.push(i);
                }
                age[i] -= c * ai * w;
            }
            d += c * w * w;
            be -= c * w * w * lt;
        }
        for &i in &touched {
            for &j in &touched {
                normal.s[(i, j)] -= age[i] * age[j] / d;
            }
            normal.rhs[i] -= age[i] * be / d;
        }
        for &i in &touched {
            age[i] = 0.0;
            is_touched[i] = false;
        }
        touched.clear();
    }
    normal
}

/// A pixel's samples with weight.
fn pixel_samples(sweep: &Sweep, p: usize, saturated: u16) -> usize {
    sweep
        .images
        .iter()
        .filter(|i| hat(i.codes[p], saturated) > 0.0)
        .count()
}

/// λ·w·g″ at every inner knot, and g(middle) = 0.
fn smoothness_and_scale(normal: &mut Normal, knots: Knots, options: &ResponseOptions) {
    let k = knots.count;
    let dx = 1.0 / (k - 1) as f64;
    let saturated = options.saturated();
    for i in 1..k - 1 {
        let z = (i as f64 * dx * knots.saturated).round() as u16;
        let w = hat(z, saturated).max(0.01);
        let scale = options.lambda * w * dx.powf(-1.5);
        let row = [(i - 1, scale), (i, -2.0 * scale), (i + 1, scale)];
        for &(a, va) in &row {
            for &(b, vb) in &row {
                normal.s[(a, b)] += va * vb;
            }
        }
    }
    let (m, f) = knots.locate(f64::from(options.middle()));
    let row = [(m, 1.0 - f), (m + 1, f)];
    for &(a, va) in &row {
        for &(b, vb) in &row {
            normal.s[(a, b)] += va * vb;
        }
    }
}

/// ln E of pixel p given g: the weighted mean of g(Z) − ln t.
fn ln_radiance(
    sweep: &Sweep,
    p: usize,
    g: &DVector<f64>,
    knots: Knots,
    saturated: u16,
) -> Option<f64> {
    let (mut num, mut den) = (0.0, 0.0);
    for image in &sweep.images {
        let z = image.codes[p];
        let w2 = hat(z, saturated).powi(2);
        num += w2 * (knots.value(g, f64::from(z)) - image.exposure().ln());
        den += w2;
    }
    (den > 0.0).then(|| num / den)
}

/// Weighted residuals per image, in stops, and the measured code range.
fn residuals(
    sweep: &Sweep,
    g: &DVector<f64>,
    knots: Knots,
    saturated: u16,
) -> (Vec<ImageResidual>, f64, [u16; 2]) {
    let ln_e: Vec<Option<f64>> = (0..sweep.pixels.len())
        .map(|p| {
            (pixel_samples(sweep, p, saturated) >= 2)
                .then(|| ln_radiance(sweep, p, g, knots, saturated))
                .flatten()
        })
        .collect();
    let (mut all_r, mut all_w) = (0.0, 0.0);
    let mut range = [u16::MAX, 0];
    let rows = sweep
        .images
        .iter()
        .map(|image| {
            let (mut r2, mut w2, mut n) = (0.0, 0.0, 0);
            for (p, e) in ln_e.iter().enumerate() {
                let z = image.codes[p];
                let w = hat(z, saturated);
                let Some(e) = e.filter(|_| w > 0.0) else {
                    continue;
                };
                let r = knots.value(g, f64::from(z)) - e - image.exposure().ln();
                r2 += w * w * r * r;
                w2 += w * w;
                n += 1;
                range = [range[0].min(z), range[1].max(z)];
            }
            all_r += r2;
            all_w += w2;
            ImageResidual {
                file: image.name.clone(),
                exposure_micros: image.exposure_micros,
                gain: image.gain,
                rms_stops: if w2 > 0.0 {
                    (r2 / w2).sqrt() / std::f64::consts::LN_2
                } else {
                    0.0
                },
                samples: n,
            }
        })
        .collect();
    let rms = if all_w > 0.0 {
        (all_r / all_w).sqrt() / std::f64::consts::LN_2
    } else {
        0.0
    };
    (rows, rms, range)
}

/// g at every code, made non-decreasing away from the lowest measured
/// code; the number of codes changed.
fn per_code(
    g: &DVector<f64>,
    knots: Knots,
    options: &ResponseOptions,
    lowest: u16,
) -> (Vec<f64>, usize) {
    let saturated = options.saturated();
    let mut values: Vec<f64> = (0..=options.top())
        .map(|z| knots.value(g, f64::from(z.min(saturated))))
        .collect();
    let mut fixes = 0;
    let low = usize::from(lowest).min(values.len() - 1);
    for z in low + 1..values.len() {
        if values[z] < values[z - 1] {
            values[z] = values[z - 1];
            fixes += 1;
        }
    }
    for z in (0..low).rev() {
        if values[z] > values[z + 1] {
            values[z] = values[z + 1];
            fixes += 1;
        }
    }
    (values, fixes)
}

/// The factor that puts the reference region at its radiance, and the unit.
fn unit(
    sweep: &Sweep,
    g: &DVector<f64>,
    knots: Knots,
    options: &ResponseOptions,
) -> Result<(f64, String), ResponseError> {
    let Some(reference) = options.reference else {
        return Ok((
            1.0,
            format!(
                "relative: 1 is the radiance that reads the middle code {} after 1 s of \
                 exposure at gain 1",
                options.middle()
            ),
        ));
    };
    let saturated = options.saturated();
    let e: Vec<f64> = sweep
        .samples_in(&reference.region)
        .iter()
        .filter_map(|&p| ln_radiance(sweep, p, g, knots, saturated))
        .map(f64::exp)
        .collect();
    if e.is_empty() {
        return Err(ResponseError::ReferenceUnusable {
            region: reference.region,
            width: sweep.width,
            height: sweep.height,
        });
    }
    let mean = e.iter().sum::<f64>() / e.len() as f64;
    Ok((
        reference.radiance / mean,
        format!(
            "the reference's: the region {} has radiance {} (after 1 s at gain 1)",
            reference.region, reference.radiance
        ),
    ))
}

/// The response curve of the sweep as a table of radiance per code.
pub fn fit_curve(sweep: &Sweep, options: &ResponseOptions) -> Result<CurveFit, ResponseError> {
    let images = check_sweep(sweep, options)?;
    let saturated = options.saturated();
    if saturated < 4 {
        return Err(ResponseError::NoCurve(format!(
            "saturation at code {saturated}"
        )));
    }
    let knots = Knots {
        count: options.knots.clamp(3, usize::from(saturated) + 1),
        saturated: f64::from(saturated),
    };
    let mut normal = data_terms(sweep, knots, saturated);
    if normal.pixels < 2 {
        return Err(ResponseError::TooFewUsable(format!(
            "{} pixels have codes between 0 and saturation ({saturated}) in at least two \
             images: the sweep is saturated or black almost everywhere",
            normal.pixels
        )));
    }
    smoothness_and_scale(&mut normal, knots, options);
    let g = normal
        .s
        .clone()
        .cholesky()
        .ok_or_else(|| ResponseError::NoCurve("the normal equations are singular".into()))?
        .solve(&normal.rhs);
    if g.iter().any(|v| !v.is_finite()) {
        return Err(ResponseError::NoCurve("the solution is not finite".into()));
    }
    let (rows, rms, measured) = residuals(sweep, &g, knots, saturated);
    let (scale, scale_unit) = unit(sweep, &g, knots, options)?;
    let (values, monotone_fixes) = per_code(&g, knots, options, measured[0]);
    let table: Vec<f32> = values.iter().map(|v| (v.exp() * scale) as f32).collect();
    crate::linearise::table::check_values(&table)
        .map_err(|e| ResponseError::NoCurve(format!("the table it gives is unusable: {e}")))?;
    Ok(CurveFit {
        bits: options.bits,
        knots: knots.count,
        lambda: options.lambda,
        table,
        scale_unit,
        measured_codes: measured,
        rms_residual_stops: rms,
        pixels: normal.pixels,
        samples: normal.samples,
        monotone_fixes,
        residuals: rows,
        images,
    })
}
