//! Exposure sweeps with known truth: a static scene of known radiances (a
//! gradient over several decades and a row of flat patches), known
//! exposures, a known response, and sensor noise (shot and read noise in
//! electrons, then the response, then rounding to codes). For the tests.

use super::{Region, Sweep, SweepImage};
use crate::calibrate::synthetic::SplitMix;
use rhocap_shared::radiance::LogResponse;

/// How the sensor turns radiance × exposure X (radiance × seconds) into a
/// code before rounding.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TrueResponse {
    /// code = black + k·X.
    Linear { black: f64, codes_per_unit: f64 },
    /// code = top · (X / x_max)^(1/γ), saturating at x_max.
    Gamma { x_max: f64, gamma: f64 },
    /// code = top · u / (1 + u), u = (X / x_half)^power: an S-curve in
    /// ln X, a toe and a shoulder, half the range at x_half.
    SCurve { x_half: f64, power: f64 },
    /// The logarithmic sensor of [`LogResponse`].
    Log(LogResponse),
}

impl TrueResponse {
    /// The code (unrounded, unclipped) of X.
    pub fn code(&self, x: f64, top: f64) -> f64 {
        match *self {
            TrueResponse::Linear {
                black,
                codes_per_unit,
            } => black + codes_per_unit * x,
            TrueResponse::Gamma { x_max, gamma } => top * (x.max(0.0) / x_max).powf(1.0 / gamma),
            TrueResponse::SCurve { x_half, power } => {
                let u = (x.max(0.0) / x_half).powf(power);
                top * u / (1.0 + u)
            }
            TrueResponse::Log(r) => {
                let (min, max) = (f64::from(r.min_radiance), f64::from(r.max_radiance));
                top * (x.max(min) / min).ln() / (max / min).ln()
            }
        }
    }

    /// X of a code (the inverse of [`TrueResponse::code`]), inside the range.
    pub fn exposure_of(&self, code: f64, top: f64) -> f64 {
        match *self {
            TrueResponse::Linear {
                black,
                codes_per_unit,
            } => (code - black) / codes_per_unit,
            TrueResponse::Gamma { x_max, gamma } => x_max * (code / top).powf(gamma),
            TrueResponse::SCurve { x_half, power } => {
                let y = code / top;
                x_half * (y / (1.0 - y)).powf(1.0 / power)
            }
            TrueResponse::Log(r) => {
                let (min, max) = (f64::from(r.min_radiance), f64::from(r.max_radiance));
                min * (max / min).powf(code / top)
            }
        }
    }
}

/// Shot noise of `electrons_per_unit` electrons per unit of X, and read
/// noise (electrons, RMS).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Noise {
    pub electrons_per_unit: f64,
    pub read_electrons: f64,
}

/// A scene of `width` × `height`: the upper two thirds a gradient from
/// `min` to `max` radiance (even in ln L, left to right, each row a
/// little brighter), the lower third six flat patches, each a region of
/// known radiance (a reference).
pub fn scene(width: u32, height: u32, min: f64, max: f64) -> (Vec<f64>, Vec<(Region, f64)>) {
    let span = (max / min).ln();
    let patch_top = height * 2 / 3;
    let patch_width = width / 6;
    let patches: Vec<(Region, f64)> = (0..6)
        .map(|i| {
            let region = Region {
                x: i * patch_width + patch_width / 4,
                y: patch_top + (height - patch_top) / 4,
                width: patch_width / 2,
                height: (height - patch_top) / 2,
            };
            (region, min * (span * (f64::from(i) + 0.5) / 6.0).exp())
        })
        .collect();
    let mut radiance = Vec::with_capacity((width * height) as usize);
    for y in 0..height {
        for x in 0..width {
            let l = if y < patch_top {
                let u = (f64::from(x) + f64::from(y) / f64::from(patch_top)) / f64::from(width);
                min * (span * u.min(1.0)).exp()
            } else {
                patches
                    .iter()
                    .find(|(r, _)| r.contains(x, y))
                    .map_or(min * (span * 0.5).exp(), |(_, l)| *l)
            };
            radiance.push(l);
        }
    }
    (radiance, patches)
}

/// The codes of `scene` at each exposure (seconds), through `response`,
/// with `noise`, for a sensor of `bits` bits.
pub fn render_sweep(
    scene: &[f64],
    exposures: &[f64],
    response: &TrueResponse,
    bits: u8,
    noise: Option<Noise>,
    seed: u64,
) -> Vec<Vec<u16>> {
    let top = f64::from((1u32 << bits) - 1);
    let mut rng = SplitMix::new(seed);
    exposures
        .iter()
        .map(|&t| {
            scene
                .iter()
                .map(|&l| {
                    let mut x = l * t;
                    if let Some(n) = noise {
                        let e = x * n.electrons_per_unit;
                        let sigma = (e.max(0.0) + n.read_electrons.powi(2)).sqrt();
                        x = (e + sigma * rng.normal()) / n.electrons_per_unit;
                    }
                    response.code(x, top).round().clamp(0.0, top) as u16
                })
                .collect()
        })
        .collect()
}

/// A sweep of `codes` (one image per exposure, seconds at gain 1), named
/// `sweep-00.png`, `sweep-01.png`, ….
pub fn sweep_of(width: u32, height: u32, exposures: &[f64], codes: Vec<Vec<u16>>) -> Sweep {
    let images = exposures
        .iter()
        .zip(codes)
        .enumerate()
        .map(|(i, (&t, codes))| SweepImage {
            name: format!("sweep-{i:02}.png"),
            exposure_micros: t * 1e6,
            gain: 1.0,
            codes,
        })
        .collect();
    Sweep::new(width, height, images)
}

/// `count` exposures a stop apart from `first` seconds.
pub fn stops(first: f64, count: usize) -> Vec<f64> {
    (0..count).map(|i| first * f64::from(1u32 << i)).collect()
}
