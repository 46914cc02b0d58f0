//! Radiance encodings.
//!
//! - Frames travel as half floats with one power-of-two exposure scale per frame
//!   (radiance = value · exposure_scale): f16 alone tops out at 65504, far below a sunlit
//!   HDR scene, while a scale chosen from the frame's maximum keeps every value in range.
//! - [`LogResponse`] models a logarithmic sensor whose integer code is linear in log radiance.

// `!(a < b)` is deliberate: it also rejects NaN, which `a >= b` would let through.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use alloc::vec::Vec;
use core::fmt;

use half::f16;

/// The largest |value| of a frame is mapped to at most this (2^14), leaving headroom below
/// f16's 65504 and keeping the frame's top ~28 binary orders of magnitude in normal f16
/// (2^-14 ..= 2^14) at full relative precision (2^-11).
pub const F16_SCALED_MAX: f32 = 16384.0;

/// A frame of scaled half floats with what the encoder had to change.
#[derive(Clone, Debug, PartialEq)]
pub struct F16Encoded {
    pub values: Vec<f16>,
    /// radiance = value · exposure_scale; always a power of two.
    pub exposure_scale: f32,
    /// NaN or ±∞ inputs, written as 0 (the camera's invalid mask should cover them).
    pub non_finite_replaced: usize,
}

/// Encodes linear radiance as f16 with a power-of-two per-frame scale; see
/// [`encode_f16_scaled_report`] for the handling of special values.
pub fn encode_f16_scaled(linear: &[f32]) -> (Vec<f16>, f32) {
    let e = encode_f16_scaled_report(linear);
    (e.values, e.exposure_scale)
}

/// Encodes linear radiance as f16 with the power-of-two scale 2^k that maps the largest finite
/// |value| into (2^13, 2^14]. A power of two makes the scaling exact, so only the f16 rounding
/// (relative error ≤ 2^-11) is lost for values within 2^28 of the maximum; smaller ones become
/// subnormal or 0.
///
/// NaN and ±∞ become 0 and are counted. (Finite values within 2^-11 of f32::MAX round up
/// to +∞ on decoding; no radiance comes near that.) Negative finite values (e.g. after dark-frame
/// subtraction) keep their sign: clamping them would bias averages of noisy dark pixels.
pub fn encode_f16_scaled_report(linear: &[f32]) -> F16Encoded {
    let max_abs = linear
        .iter()
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, v| m.max(v.abs()));
    let exposure_scale = f16_exposure_scale(max_abs);
    let mut non_finite_replaced = 0;
    let values = linear
        .iter()
        .map(|&v| {
            if v.is_finite() {
                f16::from_f32(v / exposure_scale)
            } else {
                non_finite_replaced += 1;
                f16::ZERO
            }
        })
        .collect();
    F16Encoded {
        values,
        exposure_scale,
        non_finite_replaced,
    }
}

/// The power-of-two scale of [`encode_f16_scaled_report`] for the largest
/// finite |value| `max_abs` (1 when it is 0).
pub fn f16_exposure_scale(max_abs: f32) -> f32 {
    if max_abs > 0.0 {
        // max_abs = m·2^e with m in [0.5, 1), so max_abs / 2^(e−14) is in [2^13, 2^14).
        let (_, e) = libm::frexpf(max_abs);
        libm::ldexpf(1.0, (e - 14).clamp(-126, 127))
    } else {
        1.0
    }
}

/// Linear radiance from scaled half floats: value · exposure_scale.
pub fn decode_f16_scaled(values: &[f16], exposure_scale: f32) -> Vec<f32> {
    values.iter().map(|v| v.to_f32() * exposure_scale).collect()
}

/// An idealised logarithmic sensor response: code c ∈ 0..=2^bits − 1 stands for radiance
/// min_radiance · (max_radiance / min_radiance)^(c / (2^bits − 1)), i.e. equal steps in log
/// radiance (each code a constant ratio apart), code 0 = min, the top code = max.
/// Radiances outside [min, max] saturate to the end codes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LogResponse {
    pub min_radiance: f32,
    pub max_radiance: f32,
    pub bits: u8,
}

/// Why a [`LogResponse`] is unusable.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LogResponseError {
    /// Needs 0 < min_radiance < max_radiance, both finite.
    BadRange {
        min_radiance: f32,
        max_radiance: f32,
    },
    /// Needs 1 ..= 16 bits (codes are u16).
    BadBits(u8),
}

impl fmt::Display for LogResponseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadRange {
                min_radiance,
                max_radiance,
            } => write!(
                f,
                "log response needs 0 < min < max, finite (min = {min_radiance}, max = {max_radiance})"
            ),
            Self::BadBits(b) => write!(f, "log response needs 1..=16 bits, got {b}"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for LogResponseError {}

impl LogResponse {
    /// Checks the range and bit depth; the conversions assume a valid response.
    pub fn validate(&self) -> Result<(), LogResponseError> {
        let (lo, hi) = (self.min_radiance, self.max_radiance);
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi > lo) {
            return Err(LogResponseError::BadRange {
                min_radiance: lo,
                max_radiance: hi,
            });
        }
        if !(1..=16).contains(&self.bits) {
            return Err(LogResponseError::BadBits(self.bits));
        }
        Ok(())
    }

    /// The top code, 2^bits − 1.
    pub fn max_code(&self) -> u16 {
        ((1u32 << self.bits.clamp(1, 16)) - 1) as u16
    }

    /// Nearest code for a radiance (in log space); NaN and values ≤ min give 0, ≥ max the top.
    pub fn code_from_radiance(&self, radiance: f32) -> u16 {
        let n = self.max_code();
        if !(radiance > self.min_radiance) {
            return 0;
        }
        if radiance >= self.max_radiance {
            return n;
        }
        let (lo, hi) = (self.min_radiance as f64, self.max_radiance as f64);
        let t = libm::log(radiance as f64 / lo) / libm::log(hi / lo);
        libm::round(t * n as f64).clamp(0.0, n as f64) as u16
    }

    /// Radiance a code stands for; codes above the top are treated as the top.
    pub fn radiance_from_code(&self, code: u16) -> f32 {
        let n = self.max_code();
        let code = code.min(n);
        if code == 0 {
            return self.min_radiance;
        }
        if code == n {
            return self.max_radiance;
        }
        let (lo, hi) = (self.min_radiance as f64, self.max_radiance as f64);
        let t = code as f64 / n as f64;
        (lo * libm::exp(t * libm::log(hi / lo))) as f32
    }

    /// Radiance of every code, indexed by code (2^bits entries).
    pub fn lookup_table(&self) -> Vec<f32> {
        (0..=self.max_code())
            .map(|c| self.radiance_from_code(c))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec;

    fn rel(a: f32, b: f32) -> f32 {
        ((a - b) / b).abs()
    }

    #[test]
    fn f16_wide_range_per_frame() {
        // Each decade from 1e-3 to 1e9 as the frame maximum, with values spanning 6 decades
        // below it (a 120 dB sensor): all round trip at f16 precision.
        let mut top = 1e-3f32;
        while top <= 1e9 {
            let frame: Vec<f32> = (0..=60)
                .map(|i| top * libm::powf(10.0, -(i as f32) / 10.0))
                .collect();
            let (values, scale) = encode_f16_scaled(&frame);
            assert!(values.iter().all(|v| v.is_finite()));
            assert!(values.iter().all(|v| v.to_f32() <= F16_SCALED_MAX));
            let back = decode_f16_scaled(&values, scale);
            for (a, b) in back.iter().zip(&frame) {
                assert!(rel(*a, *b) <= 1.0 / 2048.0, "top {top}: {b} -> {a}");
            }
            top *= 10.0;
        }
    }

    #[test]
    fn f16_extremes_and_specials() {
        // 1e-3 and 1e9 in one frame: nothing overflows, the max keeps full precision.
        let frame = [
            1e9f32,
            1e-3,
            0.0,
            -5e8,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        let e = encode_f16_scaled_report(&frame);
        assert_eq!(e.non_finite_replaced, 3);
        assert!(e.values.iter().all(|v| v.is_finite()));
        assert_eq!(e.exposure_scale, 65536.0); // 1e9 ≈ 2^29.9
        let back = decode_f16_scaled(&e.values, e.exposure_scale);
        assert!(rel(back[0], 1e9) <= 1.0 / 2048.0);
        assert!(rel(back[3], -5e8) <= 1.0 / 2048.0);
        assert_eq!(&back[4..], &[0.0, 0.0, 0.0]);
        // Huge values still fit (only values within 2^-11 of f32::MAX round up to +∞).
        let (v, s) = encode_f16_scaled(&[1e38, 1.0]);
        assert!(v[0].is_finite() && rel(v[0].to_f32() * s, 1e38) <= 1.0 / 2048.0);
        // Empty and all-zero frames.
        assert_eq!(encode_f16_scaled(&[]), (vec![], 1.0));
        assert_eq!(encode_f16_scaled(&[0.0; 3]).1, 1.0);
        // Tiny values use a tiny scale rather than underflowing.
        let (v, s) = encode_f16_scaled(&[1e-30, 3e-31]);
        let back = decode_f16_scaled(&v, s);
        assert!(rel(back[0], 1e-30) <= 1.0 / 2048.0 && rel(back[1], 3e-31) <= 1.0 / 2048.0);
    }

    #[test]
    fn log_response() {
        let r = LogResponse {
            min_radiance: 1e-2,
            max_radiance: 1e5,
            bits: 12,
        };
        r.validate().unwrap();
        assert_eq!(r.max_code(), 4095);
        assert_eq!(r.radiance_from_code(0), 1e-2);
        assert_eq!(r.radiance_from_code(4095), 1e5);
        assert_eq!(r.radiance_from_code(u16::MAX), 1e5);
        assert_eq!(r.code_from_radiance(1e-2), 0);
        assert_eq!(r.code_from_radiance(1e5), 4095);
        assert_eq!(r.code_from_radiance(0.0), 0);
        assert_eq!(r.code_from_radiance(f32::NAN), 0);
        assert_eq!(r.code_from_radiance(1e9), 4095);
        // Geometric mean of the range is the middle code.
        assert!((2047..=2048).contains(&r.code_from_radiance(libm::sqrtf(1e-2 * 1e5))));
        let lut = r.lookup_table();
        assert_eq!(lut.len(), 4096);
        let step = libm::powf(1e7, 1.0 / 4095.0); // ratio between codes
        for c in 0..=4095u16 {
            assert_eq!(r.code_from_radiance(lut[c as usize]), c);
            if c > 0 {
                assert!(rel(lut[c as usize] / lut[c as usize - 1], step) < 1e-5);
            }
        }
        // Radiance → code → radiance is within half a code step (in ratio).
        let mut x = 1e-2f32;
        while x < 1e5 {
            let back = r.radiance_from_code(r.code_from_radiance(x));
            assert!(
                (back / x).max(x / back) <= libm::sqrtf(step) * 1.0001,
                "{x} {back}"
            );
            x *= 1.37;
        }
        assert!(matches!(
            LogResponse { bits: 17, ..r }.validate(),
            Err(LogResponseError::BadBits(17))
        ));
        assert!(
            LogResponse {
                min_radiance: 0.0,
                ..r
            }
            .validate()
            .is_err()
        );
    }
}
