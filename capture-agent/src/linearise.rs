//! Sensor codes → linear radiance.
//!
//! The observation and light cameras deliver integer codes: 8-, 12- or
//! 16-bit, linear or logarithmic. A [`Lineariser`] turns them into linear
//! radiance through a lookup table built once per calibration (4096
//! entries for a 12-bit sensor), flags the codes at either end of the
//! range (black: no information below; saturated: no information above)
//! instead of silently clipping them, and the result goes on the link as
//! half floats with a per-frame exposure scale (`rhocap_shared::radiance`),
//! so that direct sun (10⁹) does not overflow f16's 65504.
//!
//! The logarithmic model (HDR video cameras such as the paper's) is the
//! one of [`LogResponse`]: code c of an n-bit sensor reads
//! L = L_min · (L_max / L_min)^(c / (2ⁿ − 1)).

use rhocap_shared::radiance::{LogResponse, encode_f16_scaled_report};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LineariseError {
    #[error("{format}: expected {expected} bytes for {width}×{height}, got {got}")]
    Size {
        format: &'static str,
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
    #[error("sensor response: {0}")]
    Response(String),
}

/// How codes map to radiance.
#[derive(Clone, Debug, PartialEq)]
pub enum Response {
    /// L = (code − black) · scale, for codes of `bits` bits.
    Linear { bits: u8, black: u16, scale: f32 },
    /// The logarithmic sensor of [`LogResponse`].
    Log(LogResponse),
}

/// One frame of linear radiance with its range flags.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearFrame {
    pub width: u32,
    pub height: u32,
    /// Values per pixel: 1 (mono) or 3 (RGB).
    pub channels: u32,
    pub values: Vec<f32>,
    /// Per value: the code was the sensor's lowest (black) or highest
    /// (saturated) — the true radiance may be anywhere beyond.
    pub black: Vec<bool>,
    pub saturated: Vec<bool>,
}

impl LinearFrame {
    pub fn black_count(&self) -> usize {
        self.black.iter().filter(|b| **b).count()
    }

    pub fn saturated_count(&self) -> usize {
        self.saturated.iter().filter(|b| **b).count()
    }

    /// The values as half floats with their exposure scale (radiance =
    /// value × scale), as the wire's `PixelsV1::F16` carries them.
    pub fn to_f16(&self) -> (Vec<half::f16>, f32) {
        let e = encode_f16_scaled_report(&self.values);
        (e.values, e.exposure_scale)
    }
}

/// A lookup table from every code of a sensor to radiance.
#[derive(Clone, Debug)]
pub struct Lineariser {
    lut: Vec<f32>,
}

impl Lineariser {
    pub fn new(response: &Response) -> Result<Self, LineariseError> {
        let lut = match response {
            Response::Linear { bits, black, scale } => {
                if !(1..=16).contains(bits) || !scale.is_finite() || *scale <= 0.0 {
                    return Err(LineariseError::Response(format!(
                        "linear: bits {bits}, scale {scale}"
                    )));
                }
                (0..1u32 << bits)
                    .map(|c| (c as f32 - *black as f32).max(0.0) * scale)
                    .collect()
            }
            Response::Log(r) => {
                r.validate()
                    .map_err(|e| LineariseError::Response(e.to_string()))?;
                r.lookup_table()
            }
        };
        Ok(Self { lut })
    }

    pub fn max_code(&self) -> u16 {
        (self.lut.len() - 1) as u16
    }

    /// Linearises codes (interleaved channels). Codes above the sensor's
    /// range (corrupt data) count as saturated.
    pub fn apply(&self, codes: &[u16], width: u32, height: u32, channels: u32) -> LinearFrame {
        let max = self.max_code();
        let mut values = Vec::with_capacity(codes.len());
        let mut black = Vec::with_capacity(codes.len());
        let mut saturated = Vec::with_capacity(codes.len());
        for &c in codes {
            let c = c.min(max);
            values.push(self.lut[c as usize]);
            black.push(c == 0);
            saturated.push(c == max);
        }
        LinearFrame {
            width,
            height,
            channels,
            values,
            black,
            saturated,
        }
    }
}

fn check(
    format: &'static str,
    bytes: &[u8],
    width: u32,
    height: u32,
    expected: usize,
) -> Result<(), LineariseError> {
    if bytes.len() != expected {
        return Err(LineariseError::Size {
            format,
            width,
            height,
            expected,
            got: bytes.len(),
        });
    }
    Ok(())
}

/// 8-bit codes (Mono8, or RGB8 with 3 values per pixel).
pub fn unpack_8bit(
    bytes: &[u8],
    width: u32,
    height: u32,
    channels: u32,
) -> Result<Vec<u16>, LineariseError> {
    check(
        "8-bit",
        bytes,
        width,
        height,
        (width * height * channels) as usize,
    )?;
    Ok(bytes.iter().map(|&b| b as u16).collect())
}

/// 16-bit little-endian codes (Mono16, or 12 bits in 16 as V4L2's Y12 and
/// GenICam's Mono12 deliver them).
pub fn unpack_16bit_le(
    bytes: &[u8],
    width: u32,
    height: u32,
    channels: u32,
) -> Result<Vec<u16>, LineariseError> {
    check(
        "16-bit",
        bytes,
        width,
        height,
        (width * height * channels) as usize * 2,
    )?;
    Ok(bytes
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .collect())
}

/// GenICam Mono12Packed: two 12-bit pixels in three bytes,
/// byte0 = p0[11:4], byte1 = p1[3:0] << 4 | p0[3:0], byte2 = p1[11:4].
pub fn unpack_mono12_packed(
    bytes: &[u8],
    width: u32,
    height: u32,
) -> Result<Vec<u16>, LineariseError> {
    let n = (width * height) as usize;
    check("Mono12Packed", bytes, width, height, n.div_ceil(2) * 3)?;
    let mut out = Vec::with_capacity(n + 1);
    for b in bytes.chunks_exact(3) {
        out.push(((b[0] as u16) << 4) | (b[1] as u16 & 0x0f));
        out.push(((b[2] as u16) << 4) | (b[1] as u16 >> 4));
    }
    out.truncate(n);
    Ok(out)
}

impl std::str::FromStr for Response {
    type Err = LineariseError;

    /// `log:BITS:MIN:MAX` (radiance at code 0 and at the top code) or
    /// `linear:BITS:BLACK:SCALE`, as on the agent's command line.
    fn from_str(s: &str) -> Result<Self, LineariseError> {
        let bad = || {
            LineariseError::Response(format!(
                "`{s}`: expected log:BITS:MIN:MAX or linear:BITS:BLACK:SCALE"
            ))
        };
        let parts: Vec<&str> = s.split(':').collect();
        let [kind, bits, a, b] = parts[..] else {
            return Err(bad());
        };
        let bits: u8 = bits.parse().map_err(|_| bad())?;
        let response = match kind {
            "log" => Response::Log(LogResponse {
                bits,
                min_radiance: a.parse().map_err(|_| bad())?,
                max_radiance: b.parse().map_err(|_| bad())?,
            }),
            "linear" => Response::Linear {
                bits,
                black: a.parse().map_err(|_| bad())?,
                scale: b.parse().map_err(|_| bad())?,
            },
            _ => return Err(bad()),
        };
        // Refuse what the table could not be built from now, not at the first frame.
        Lineariser::new(&response)?;
        Ok(response)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log12() -> LogResponse {
        LogResponse {
            min_radiance: 1e-3,
            max_radiance: 1e9,
            bits: 12,
        }
    }

    #[test]
    fn the_log_table_has_4096_entries_and_flags_both_ends() {
        let lin = Lineariser::new(&Response::Log(log12())).unwrap();
        assert_eq!(lin.max_code(), 4095);
        let f = lin.apply(&[0, 1, 2048, 4094, 4095, 9999], 6, 1, 1);
        assert!((f.values[0] - 1e-3).abs() < 1e-9);
        assert!((f.values[4] / 1e9 - 1.0).abs() < 1e-5);
        // Halfway in code is the geometric mean of the range: 10³.
        assert!((f.values[2] / 1e3 - 1.0).abs() < 0.01, "{}", f.values[2]);
        assert_eq!(f.black, [true, false, false, false, false, false]);
        assert_eq!(f.saturated, [false, false, false, false, true, true]);
        assert_eq!((f.black_count(), f.saturated_count()), (1, 2));
        // Every value is finite and increasing with the code.
        let all = lin
            .apply(&(0..4096).collect::<Vec<u16>>(), 4096, 1, 1)
            .values;
        assert!(all.windows(2).all(|w| w[1] > w[0] && w[1].is_finite()));
    }

    #[test]
    fn sun_and_night_survive_half_floats() {
        let lin = Lineariser::new(&Response::Log(log12())).unwrap();
        let f = lin.apply(&[4095, 3000, 100], 3, 1, 1);
        let (h, scale) = f.to_f16();
        for (v, e) in h.iter().zip(&f.values) {
            let back = v.to_f32() * scale;
            assert!(back.is_finite());
            // The sun keeps f16 precision; the night value is far below it
            // in the same frame and keeps what a per-frame scale allows.
            if *e > 1.0 {
                assert!((back / e - 1.0).abs() < 2e-3, "{back} vs {e}");
            }
        }
    }

    #[test]
    fn linear_sensors_subtract_black_and_scale() {
        let lin = Lineariser::new(&Response::Linear {
            bits: 8,
            black: 16,
            scale: 0.5,
        })
        .unwrap();
        let f = lin.apply(&[0, 16, 116, 255], 4, 1, 1);
        assert_eq!(f.values, [0.0, 0.0, 50.0, 119.5]);
        assert_eq!(f.saturated, [false, false, false, true]);
        assert!(
            Lineariser::new(&Response::Linear {
                bits: 0,
                black: 0,
                scale: 1.0
            })
            .is_err()
        );
        assert!(
            Lineariser::new(&Response::Log(LogResponse {
                min_radiance: 1.0,
                max_radiance: 0.5,
                bits: 12
            }))
            .is_err()
        );
    }

    #[test]
    fn responses_parse_from_the_command_line() {
        assert_eq!(
            "log:12:0.001:1e9".parse::<Response>().unwrap(),
            Response::Log(log12())
        );
        assert_eq!(
            "linear:8:16:0.5".parse::<Response>().unwrap(),
            Response::Linear {
                bits: 8,
                black: 16,
                scale: 0.5
            }
        );
        for bad in ["log:12:1", "gamma:8:1:1", "log:12:5:1", "linear:x:0:1"] {
            assert!(bad.parse::<Response>().is_err(), "{bad}");
        }
    }

    #[test]
    fn pixel_formats_unpack_to_the_hand_computed_codes() {
        // Mono12Packed: p0 = 0xABC, p1 = 0x123 → bytes AB, 3C, 12.
        assert_eq!(
            unpack_mono12_packed(&[0xAB, 0x3C, 0x12], 2, 1).unwrap(),
            [0xABC, 0x123]
        );
        // Odd pixel count: the last triple carries one pixel.
        assert_eq!(
            unpack_mono12_packed(&[0xFF, 0x0F, 0x00], 1, 1).unwrap(),
            [0xFFF]
        );
        assert_eq!(
            unpack_16bit_le(&[0x34, 0x12, 0xFF, 0x0F], 2, 1, 1).unwrap(),
            [0x1234, 0x0FFF]
        );
        assert_eq!(unpack_8bit(&[1, 2, 3], 1, 1, 3).unwrap(), [1, 2, 3]);
        let e = unpack_16bit_le(&[0; 5], 2, 1, 1).unwrap_err();
        assert_eq!(
            e,
            LineariseError::Size {
                format: "16-bit",
                width: 2,
                height: 1,
                expected: 4,
                got: 5
            }
        );
        assert!(e.to_string().contains("expected 4 bytes"));
    }
}
