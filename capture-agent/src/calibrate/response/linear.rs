//! A linear sensor's black level and linearity from an exposure sweep.
//!
//! Every pixel p reads z = b + s_p·t at exposure t (seconds × gain): one
//! black level b for the sensor, a slope s_p (k·L_p) for each pixel. For
//! a given b each slope is a pixel's own least-squares line through
//! (t, z − b); putting those back leaves a least-squares problem in b
//! alone, solved in closed form:
//!
//! b = Σ_p (Σz − Σt·Σtz / Σt²) / Σ_p (n − (Σt)² / Σt²).
//!
//! Samples at code 0 (clipped below black) or saturated are left out. How
//! linear the sensor is: for each exposure, the mean residual over the
//! well-exposed pixels relative to their signal above black (a sensor that
//! compresses near the top shows there), and R² over all samples.

use super::{ImageRow, Reference, ResponseError, ResponseOptions, Sweep, check_sweep, usable};
use serde::Serialize;

/// Fewest usable samples a pixel needs to enter the fit.
const MIN_SAMPLES_PER_PIXEL: usize = 3;

/// Fewest pixels the fit needs.
const MIN_PIXELS: usize = 10;

/// One exposure's distance from the line.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ExposureDeviation {
    pub file: String,
    pub exposure_micros: f64,
    pub gain: f64,
    /// Mean residual over the pixels above 5 % of the range, relative to
    /// their signal above black.
    pub deviation_percent: f64,
    pub pixels: usize,
}

/// The fit and how well it holds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LinearFit {
    pub bits: u8,
    /// Codes; the response string rounds it to a whole code.
    pub black: f64,
    /// Radiance per code above black, in `scale_unit`.
    pub scale: f64,
    pub scale_unit: String,
    /// `linear:BITS:BLACK:SCALE`.
    pub response: String,
    pub r_squared: f64,
    pub rms_residual_codes: f64,
    /// The largest |deviation| of an exposure, and its image.
    pub max_deviation_percent: f64,
    pub worst_image: String,
    pub pixels: usize,
    pub samples: usize,
    pub exposures: Vec<ExposureDeviation>,
    pub images: Vec<ImageRow>,
    /// Why the sweep is not a linear sensor's, when it is not.
    pub refusal: Option<String>,
}

/// Per pixel, the sums of its usable samples.
#[derive(Clone, Copy, Debug, Default)]
struct Sums {
    n: f64,
    t: f64,
    tt: f64,
    z: f64,
    tz: f64,
}

fn pixel_sums(sweep: &Sweep, saturated: u16) -> Vec<Option<Sums>> {
    (0..sweep.pixels.len())
        .map(|p| {
            let mut s = Sums::default();
            let mut exposures = Vec::new();
            for image in &sweep.images {
                let z = image.codes[p];
                if usable(z, saturated) {
                    let (t, z) = (image.exposure(), f64::from(z));
                    s.n += 1.0;
                    s.t += t;
                    s.tt += t * t;
                    s.z += z;
                    s.tz += t * z;
                    exposures.push(t);
                }
            }
            exposures.dedup_by(|a, b| (*a - *b).abs() <= 1e-12 * b.abs());
            (s.n as usize >= MIN_SAMPLES_PER_PIXEL && exposures.len() >= 2).then_some(s)
        })
        .collect()
}

/// The black level of the closed form, `None` when no pixel has two
/// exposures apart.
fn black_level(sums: &[Option<Sums>]) -> Option<f64> {
    let (mut num, mut den) = (0.0, 0.0);
    for s in sums.iter().flatten() {
        num += s.z - s.t * s.tz / s.tt;
        den += s.n - s.t * s.t / s.tt;
    }
    (den > 0.0).then(|| num / den)
}

/// Residual statistics of the line through every used pixel.
struct Residuals {
    exposures: Vec<ExposureDeviation>,
    r_squared: f64,
    rms: f64,
    samples: usize,
}

fn residuals(
    sweep: &Sweep,
    sums: &[Option<Sums>],
    black: f64,
    options: &ResponseOptions,
) -> Residuals {
    let saturated = options.saturated();
    let well_exposed = 0.05 * (f64::from(saturated) - black);
    let slopes: Vec<Option<f64>> = sums
        .iter()
        .map(|s| s.map(|s| (s.tz - black * s.t) / s.tt))
        .collect();
    let (mut ss_res, mut sum_z, mut sum_zz, mut samples) = (0.0, 0.0, 0.0, 0usize);
    let mut exposures = Vec::with_capacity(sweep.images.len());
    for image in &sweep.images {
        let t = image.exposure();
        let (mut res, mut signal, mut pixels) = (0.0, 0.0, 0usize);
        for (p, slope) in slopes.iter().enumerate() {
            let (Some(s), z) = (slope, image.codes[p]) else {
                continue;
            };
            if !usable(z, saturated) {
                continue;
            }
            let z = f64::from(z);
            let r = z - black - s * t;
            ss_res += r * r;
            sum_z += z;
            sum_zz += z * z;
            samples += 1;
            if s * t >= well_exposed {
                res += r;
                signal += s * t;
                pixels += 1;
            }
        }
        exposures.push(ExposureDeviation {
            file: image.name.clone(),
            exposure_micros: image.exposure_micros,
            gain: image.gain,
            deviation_percent: if pixels > 0 {
                100.0 * res / signal
            } else {
                0.0
            },
            pixels,
        });
    }
    let n = samples.max(1) as f64;
    let ss_tot = sum_zz - sum_z * sum_z / n;
    Residuals {
        exposures,
        r_squared: if ss_tot > 0.0 {
            1.0 - ss_res / ss_tot
        } else {
            0.0
        },
        rms: (ss_res / n).sqrt(),
        samples,
    }
}

/// The scale and its unit: the reference's, or the relative unit (the
/// radiance that reads the middle code after 1 s at gain 1).
fn scale_and_unit(
    sweep: &Sweep,
    sums: &[Option<Sums>],
    black: f64,
    options: &ResponseOptions,
) -> Result<(f64, String), ResponseError> {
    let Some(Reference { region, radiance }) = options.reference else {
        let middle = options.middle();
        return Ok((
            1.0 / (f64::from(middle) - black),
            format!(
                "relative: 1 is the radiance that reads the middle code {middle} after 1 s of \
                 exposure at gain 1"
            ),
        ));
    };
    let slopes: Vec<f64> = sweep
        .samples_in(&region)
        .iter()
        .filter_map(|&p| sums[p].map(|s| (s.tz - black * s.t) / s.tt))
        .filter(|s| *s > 0.0)
        .collect();
    if slopes.is_empty() {
        return Err(ResponseError::ReferenceUnusable {
            region,
            width: sweep.width,
            height: sweep.height,
        });
    }
    let mean = slopes.iter().sum::<f64>() / slopes.len() as f64;
    Ok((
        radiance / mean,
        format!(
            "the reference's: the region {region} has radiance {radiance} (after 1 s at gain 1)"
        ),
    ))
}

/// Why the fit is not a linear sensor's, if it is not.
fn refusal(fit: &LinearFit, options: &ResponseOptions) -> Option<String> {
    let middle = f64::from(options.middle());
    if !(fit.black >= 0.0 && fit.black < middle) {
        return Some(format!(
            "the codes are not linear in the exposure: the best line's black level is {:.1}, \
             outside 0 to {middle} (a logarithmic or gamma-encoded sensor? try --model curve, \
             or --check its stated response)",
            fit.black
        ));
    }
    (fit.max_deviation_percent > options.max_deviation_percent).then(|| {
        format!(
            "the codes are not linear in the exposure: {} lies {:.2} % from the best line \
             (at most {} %; R² {:.5}). A logarithmic or gamma-encoded sensor? try --model \
             curve, or --check its stated response. A sensor that compresses near the top: \
             --saturated-at a lower code",
            fit.worst_image,
            fit.max_deviation_percent,
            options.max_deviation_percent,
            fit.r_squared
        )
    })
}

/// The black level and scale of a linear sensor, refused
/// ([`ResponseError::NotLinear`], with the fit) when its codes are not on
/// a line.
pub fn fit_linear(sweep: &Sweep, options: &ResponseOptions) -> Result<LinearFit, ResponseError> {
    let images = check_sweep(sweep, options)?;
    let saturated = options.saturated();
    let sums = pixel_sums(sweep, saturated);
    let pixels = sums.iter().flatten().count();
    if pixels < MIN_PIXELS {
        return Err(ResponseError::TooFewUsable(format!(
            "{pixels} pixels have codes between 0 and saturation ({saturated}) in at least \
             {MIN_SAMPLES_PER_PIXEL} images at two exposures, at least {MIN_PIXELS} needed: the \
             sweep is saturated or black almost everywhere"
        )));
    }
    let black = black_level(&sums).ok_or_else(|| {
        ResponseError::TooFewUsable("no pixel is usable at two different exposures".into())
    })?;
    let r = residuals(sweep, &sums, black, options);
    let (scale, scale_unit) = scale_and_unit(sweep, &sums, black, options)?;
    let worst = r
        .exposures
        .iter()
        .max_by(|a, b| {
            a.deviation_percent
                .abs()
                .total_cmp(&b.deviation_percent.abs())
        })
        .expect("at least one image");
    let mut fit = LinearFit {
        bits: options.bits,
        black,
        scale,
        scale_unit,
        response: format!(
            "linear:{}:{}:{:.6e}",
            options.bits,
            black.round().clamp(0.0, f64::from(options.top())),
            scale
        ),
        r_squared: r.r_squared,
        rms_residual_codes: r.rms,
        max_deviation_percent: worst.deviation_percent.abs(),
        worst_image: worst.file.clone(),
        pixels,
        samples: r.samples,
        exposures: r.exposures.clone(),
        images,
        refusal: None,
    };
    fit.refusal = refusal(&fit, options);
    if fit.refusal.is_some() {
        return Err(ResponseError::NotLinear(Box::new(fit)));
    }
    Ok(fit)
}
