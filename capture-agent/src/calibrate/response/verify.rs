//! A stated response against an exposure sweep: through the right
//! response, a pixel's radiance × exposure doubles when its exposure
//! doubles. For each image and the next one of the sweep, the median over
//! the pixels well exposed in both of the ratio of their linearised codes
//! is compared with the ratio of the exposures; the error is in stops
//! (log₂ of measured / predicted). A global factor (the unit) cannot show
//! and does not matter; a wrong curve, range or black level does.

use super::{ImageRow, ResponseError, ResponseOptions, Sweep, check_sweep};
use crate::linearise::{Lineariser, Response};
use serde::Serialize;

/// Fewest pixels a pair of images is compared at.
const MIN_PIXELS: usize = 10;

/// One pair of images.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PairCheck {
    pub shorter: String,
    pub longer: String,
    /// longer's exposure / shorter's.
    pub predicted_ratio: f64,
    /// The median of the pixels' linearised ratios; `None` with fewer than
    /// 10 pixels well exposed in both.
    pub measured_ratio: Option<f64>,
    pub error_stops: Option<f64>,
    pub error_percent: Option<f64>,
    pub pixels: usize,
}

/// The comparison and its verdict.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CheckReport {
    pub response: String,
    pub tolerance_stops: f64,
    pub pairs: Vec<PairCheck>,
    pub max_error_stops: f64,
    pub max_error_percent: f64,
    /// The pair with the largest error.
    pub worst: usize,
    pub passed: bool,
    pub images: Vec<ImageRow>,
}

impl CheckReport {
    /// Why the check failed, naming the worst pair.
    pub fn failure(&self) -> String {
        let p = &self.pairs[self.worst];
        format!(
            "the sweep is not {}: from {} to {} the exposure rises ×{:.4}, the radiance through \
             the response ×{:.4} ({:+.3} stops, {:+.2} %; at most ±{} stops)",
            self.response,
            p.shorter,
            p.longer,
            p.predicted_ratio,
            p.measured_ratio.unwrap_or(f64::NAN),
            p.error_stops.unwrap_or(f64::NAN),
            p.error_percent.unwrap_or(f64::NAN),
            self.tolerance_stops
        )
    }
}

/// The median of `v` (which it reorders); `None` when empty.
fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}

/// Checks `response` (as written, `text`) against the sweep; a failed
/// check is [`ResponseError::CheckFailed`] with the report.
pub fn check_response(
    sweep: &Sweep,
    response: &Response,
    text: &str,
    options: &ResponseOptions,
) -> Result<CheckReport, ResponseError> {
    let lin = Lineariser::new(response).map_err(|e| ResponseError::Response(e.to_string()))?;
    let options = ResponseOptions {
        bits: response.bits().ok_or_else(|| {
            ResponseError::Response(format!("{text}: a recording's table has no code bits"))
        })?,
        ..*options
    };
    let images = check_sweep(sweep, &options)?;
    let table = lin.table();
    // Well exposed: from 5 % of the range above the first code that
    // linearises above 0 (a linear sensor's black level) up to saturation:
    // a ratio of codes just above black is mostly noise.
    let zero = table.iter().position(|&v| v > 0.0).unwrap_or(0);
    let low = (zero as f64 + f64::from(options.top()) * 0.05).ceil() as u16;
    let high = options.saturated();
    let radiance = |z: u16| {
        let v = f64::from(table[usize::from(z)]);
        (z >= low && z < high && v > 0.0).then_some(v)
    };
    let mut pairs = Vec::new();
    for w in sweep.images.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let mut ratios: Vec<f64> = a
            .codes
            .iter()
            .zip(&b.codes)
            .filter_map(|(&za, &zb)| Some(radiance(zb)? / radiance(za)?))
            .collect();
        let predicted = b.exposure() / a.exposure();
        let measured = (ratios.len() >= MIN_PIXELS)
            .then(|| median(&mut ratios))
            .flatten();
        let error = measured.map(|m| (m / predicted).log2());
        pairs.push(PairCheck {
            shorter: a.name.clone(),
            longer: b.name.clone(),
            predicted_ratio: predicted,
            measured_ratio: measured,
            error_stops: error,
            error_percent: error.map(|e| 100.0 * (e.exp2() - 1.0)),
            pixels: ratios.len(),
        });
    }
    let worst = (0..pairs.len())
        .filter(|&i| pairs[i].error_stops.is_some())
        .max_by(|&i, &j| {
            let e = |k: usize| pairs[k].error_stops.unwrap_or(0.0).abs();
            e(i).total_cmp(&e(j))
        })
        .ok_or_else(|| {
            ResponseError::TooFewUsable(format!(
                "no two images of the sweep have {MIN_PIXELS} pixels well exposed in both \
                 (codes {low} to {high}): take exposures closer together"
            ))
        })?;
    let max_error_stops = pairs[worst].error_stops.unwrap_or(0.0).abs();
    let report = CheckReport {
        response: text.to_owned(),
        tolerance_stops: options.tolerance_stops,
        max_error_percent: 100.0 * (max_error_stops.exp2() - 1.0),
        max_error_stops,
        passed: max_error_stops <= options.tolerance_stops,
        worst,
        pairs,
        images,
    };
    if !report.passed {
        return Err(ResponseError::CheckFailed(Box::new(report)));
    }
    Ok(report)
}
