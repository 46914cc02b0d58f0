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
//! Per frame the agent takes a shorter road to the same bits: the frame's
//! largest code gives the exposure scale, an [`F16Table`] holds every
//! code's half float under it, and each value is one lookup
//! ([`Lineariser::apply`] and [`LinearFrame`] remain the reference the
//! tests compare it with; nothing downstream reads the range flags).
//!
//! The logarithmic model (HDR video cameras such as the paper's) is the
//! one of [`LogResponse`]: code c of an n-bit sensor reads
//! L = L_min · (L_max / L_min)^(c / (2ⁿ − 1)).
//!
//! A sensor of any other response is a table of radiance per code
//! ([`Response::Table`], `table:FILE`, [`table`]), as `rhocap-agent
//! calibrate response --model curve` measures it.

pub mod table;

use half::f16;
use half::slice::HalfFloatSliceExt;
use rhocap_shared::radiance::{LogResponse, encode_f16_scaled_report, f16_exposure_scale};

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
    /// The radiance of every code as a recording states it (its
    /// `SensorResponseV1`): a replayed camera whose frames are recorded
    /// codes, which go out as recorded with this table beside them.
    Recorded { radiance_per_code: Vec<f32> },
    /// The radiance of every code as a table file states it (`table:FILE`,
    /// [`table`]): 2ⁿ rows for an n-bit sensor.
    Table {
        file: std::path::PathBuf,
        radiance_per_code: Vec<f32>,
    },
}

impl Response {
    /// The response of the table in `file` (`table:FILE`).
    pub fn from_table_file(file: &std::path::Path) -> Result<Self, LineariseError> {
        let radiance_per_code =
            table::read_table(file).map_err(|e| LineariseError::Response(e.to_string()))?;
        Ok(Response::Table {
            file: file.to_owned(),
            radiance_per_code,
        })
    }

    /// The code bits the response is for.
    pub fn bits(&self) -> Option<u8> {
        match self {
            Response::Linear { bits, .. } => Some(*bits),
            Response::Log(r) => Some(r.bits),
            Response::Table {
                radiance_per_code, ..
            } => table::table_bits(radiance_per_code.len()),
            Response::Recorded { .. } => None,
        }
    }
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
    /// Every entry finite and |entry| non-decreasing with the code: then a
    /// frame's largest |radiance| is its largest code's.
    monotone: bool,
}

/// One frame's half floats, one entry per code: the exposure scale comes
/// from the frame's largest code exactly as
/// [`encode_f16_scaled_report`] derives it from the frame's largest value,
/// so a lookup per value gives the same half floats as linearising and
/// then encoding.
#[derive(Clone, Debug, PartialEq)]
pub struct F16Table {
    /// radiance = value · exposure_scale (a power of two).
    pub exposure_scale: f32,
    /// Indexed by code; codes above the sensor's top read the top's entry.
    values: Vec<f16>,
}

impl F16Table {
    fn top(&self) -> u16 {
        (self.values.len() - 1) as u16
    }

    /// The half float of one code.
    pub fn get(&self, code: u16) -> f16 {
        self.values[code.min(self.top()) as usize]
    }

    /// Half floats of interleaved codes as the wire carries them: RGB, mono
    /// codes repeated into R, G and B.
    pub fn rgb(&self, codes: &[u16], channels: u32) -> Vec<f16> {
        let top = self.top();
        if channels == 3 {
            codes
                .iter()
                .map(|&c| self.values[c.min(top) as usize])
                .collect()
        } else {
            // A table of triples, four pixels per step: `collect` over
            // fixed-size chunks writes without per-element capacity checks.
            let triples: Vec<[f16; 3]> = self.values.iter().map(|&v| [v, v, v]).collect();
            let at = |c: u16| triples[c.min(top) as usize];
            let (quads, rest) = codes.as_chunks::<4>();
            // One more for the last few codes (a push past capacity would copy).
            let mut rgb: Vec<[f16; 12]> = Vec::with_capacity(quads.len() + 1);
            rgb.extend(quads.iter().map(|q| {
                // Indexed, not `q.map(at)`: array `map` vectorises worse.
                let a = triples[q[0].min(top) as usize];
                let b = triples[q[1].min(top) as usize];
                let c = triples[q[2].min(top) as usize];
                let d = triples[q[3].min(top) as usize];
                [
                    a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2], d[0], d[1], d[2],
                ]
            }));
            let mut last = [f16::ZERO; 12];
            for (o, &c) in last.chunks_exact_mut(3).zip(rest) {
                o.copy_from_slice(&at(c));
            }
            rgb.push(last);
            let mut rgb = rgb.into_flattened();
            rgb.truncate(codes.len() * 3);
            rgb
        }
    }

    /// Per code, the radiance the host decodes from its half float
    /// (value · exposure_scale, as `PixelsV1::to_radiance` computes it).
    pub fn decoded(&self) -> Vec<f32> {
        self.values
            .iter()
            .map(|v| v.to_f32() * self.exposure_scale)
            .collect()
    }
}

/// The largest value; 0 for none. Chunked so that it vectorises.
pub fn max_code(codes: &[u16]) -> u16 {
    let mut lanes = [0u16; 32];
    let chunks = codes.chunks_exact(lanes.len());
    let rest = chunks.remainder().iter().copied().max().unwrap_or(0);
    for chunk in chunks {
        for (m, &c) in lanes.iter_mut().zip(chunk) {
            *m = (*m).max(c);
        }
    }
    lanes.into_iter().max().unwrap_or(0).max(rest)
}

/// [`rhocap_shared::radiance::encode_f16_scaled`], bit for bit, in passes
/// that vectorise (a chunked max, then `half`'s slice conversion).
pub fn encode_f16_scaled_fast(linear: &[f32]) -> (Vec<f16>, f32) {
    // |v| < ∞ is false for NaN and ±∞: the encoder's finite values.
    let finite_max = |m: f32, v: f32| {
        let a = v.abs();
        if a < f32::INFINITY && a > m { a } else { m }
    };
    let mut lanes = [0f32; 16];
    let chunks = linear.chunks_exact(lanes.len());
    let rest = chunks
        .remainder()
        .iter()
        .fold(0.0, |m, &v| finite_max(m, v));
    for chunk in chunks {
        for (m, &v) in lanes.iter_mut().zip(chunk) {
            *m = finite_max(*m, v);
        }
    }
    let max_abs = lanes.into_iter().fold(rest, f32::max);
    let scale = f16_exposure_scale(max_abs);
    let scaled: Vec<f32> = linear
        .iter()
        .map(|&v| if v.is_finite() { v / scale } else { 0.0 })
        .collect();
    let mut values = vec![f16::ZERO; scaled.len()];
    values.convert_from_f32_slice(&scaled);
    (values, scale)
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
            Response::Recorded { radiance_per_code } => {
                let n = radiance_per_code.len();
                if !(2..=rhocap_shared::codes::MAX_RESPONSE_ENTRIES).contains(&n)
                    || !radiance_per_code.iter().all(|v| v.is_finite() && *v >= 0.0)
                {
                    return Err(LineariseError::Response(format!(
                        "recorded: {n} entries (2 to {} finite, non-negative radiances expected)",
                        rhocap_shared::codes::MAX_RESPONSE_ENTRIES
                    )));
                }
                radiance_per_code.clone()
            }
            Response::Table {
                file,
                radiance_per_code,
            } => {
                // What `table:FILE` read was checked there; a table built
                // in code is checked here by the same rules.
                table::check_values(radiance_per_code).map_err(|reason| {
                    LineariseError::Response(format!("{}: {reason}", file.display()))
                })?;
                radiance_per_code.clone()
            }
        };
        Ok(Self::from_lut(lut))
    }

    fn from_lut(lut: Vec<f32>) -> Self {
        let monotone =
            lut.iter().all(|v| v.is_finite()) && lut.windows(2).all(|w| w[0].abs() <= w[1].abs());
        Self { lut, monotone }
    }

    /// Radiance of every code, indexed by code.
    pub fn table(&self) -> &[f32] {
        &self.lut
    }

    /// The frame's [`F16Table`]: one pass over the codes for the exposure
    /// scale, then one entry per code of the sensor.
    pub fn f16_table(&self, codes: &[u16]) -> F16Table {
        let top = self.max_code();
        let max_abs = if codes.is_empty() {
            0.0
        } else if self.monotone {
            self.lut[max_code(codes).min(top) as usize].abs()
        } else {
            // Any table: the largest finite |value| of the codes present.
            let mut seen = vec![false; self.lut.len()];
            for &c in codes {
                seen[c.min(top) as usize] = true;
            }
            seen.iter()
                .zip(&self.lut)
                .filter(|(s, v)| **s && v.is_finite())
                .fold(0.0f32, |m, (_, v)| m.max(v.abs()))
        };
        let exposure_scale = f16_exposure_scale(max_abs);
        let values = self
            .lut
            .iter()
            .map(|&v| {
                if v.is_finite() {
                    f16::from_f32(v / exposure_scale)
                } else {
                    f16::ZERO
                }
            })
            .collect();
        F16Table {
            exposure_scale,
            values,
        }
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

    /// `log:BITS:MIN:MAX` (radiance at code 0 and at the top code),
    /// `linear:BITS:BLACK:SCALE` or `table:FILE` (a path from the current
    /// folder; the rig resolves it against the rig's), as on the agent's
    /// command line.
    fn from_str(s: &str) -> Result<Self, LineariseError> {
        if let Some(file) = s.strip_prefix("table:") {
            return Response::from_table_file(std::path::Path::new(file));
        }
        let bad = || {
            LineariseError::Response(format!(
                "`{s}`: expected log:BITS:MIN:MAX, linear:BITS:BLACK:SCALE or table:FILE"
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
    fn a_recorded_table_is_the_lineariser_s_own_and_a_bad_one_is_refused() {
        let table = vec![0.0, 0.5, 2.0, 7.5];
        let recorded = |t: Vec<f32>| {
            Lineariser::new(&Response::Recorded {
                radiance_per_code: t,
            })
        };
        let lin = recorded(table.clone()).unwrap();
        assert_eq!((lin.table(), lin.max_code()), (&table[..], 3));
        for bad in [
            vec![1.0],
            vec![0.0, f32::NAN],
            vec![0.0, -1.0],
            vec![0.0; 65537],
        ] {
            let e = recorded(bad).unwrap_err();
            assert!(e.to_string().contains("recorded:"), "{e}");
        }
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
        // A table file, read where the path says.
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("t.csv");
        let values: Vec<f32> = (0..256).map(|c| c as f32 * 0.5).collect();
        table::write_table(&file, &values, "test").unwrap();
        let r: Response = format!("table:{}", file.display()).parse().unwrap();
        assert_eq!(
            r,
            Response::Table {
                file: file.clone(),
                radiance_per_code: values.clone()
            }
        );
        assert_eq!(r.bits(), Some(8));
        assert_eq!(Lineariser::new(&r).unwrap().table(), &values[..]);
        let e = "table:/nonexistent/t.csv".parse::<Response>().unwrap_err();
        assert!(
            e.to_string().contains("/nonexistent/t.csv: cannot read"),
            "{e}"
        );
        // Built in code, the same rules.
        let bad = Response::Table {
            file: file.clone(),
            radiance_per_code: vec![0.0, 2.0, 1.0, 3.0],
        };
        let e = Lineariser::new(&bad).unwrap_err().to_string();
        assert!(e.contains("t.csv: radiance of code 2 (1) is below"), "{e}");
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

    /// The straightforward path the agent took before the per-frame
    /// tables: linearise, repeat mono into RGB, encode the floats.
    fn reference_f16(lin: &Lineariser, codes: &[u16], channels: u32) -> (Vec<f16>, f32) {
        let n = codes.len() as u32 / channels;
        let f = lin.apply(codes, n, 1, channels);
        let rgb: Vec<f32> = if channels == 3 {
            f.values
        } else {
            f.values.iter().flat_map(|v| [*v, *v, *v]).collect()
        };
        rhocap_shared::radiance::encode_f16_scaled(&rgb)
    }

    /// Random codes of `bits` bits with 0, the top and (corrupt) codes above
    /// the top among them; `len` values.
    fn random_codes(rng: &mut impl rand::Rng, bits: u8, len: usize, top: Option<u16>) -> Vec<u16> {
        let max = ((1u32 << bits) - 1) as u16;
        let hi = top.unwrap_or(max);
        let mut codes: Vec<u16> = (0..len).map(|_| rng.random_range(0..=hi)).collect();
        if len >= 3 {
            codes[0] = 0;
            codes[len / 2] = hi;
        }
        codes
    }

    fn assert_bits_equal(got: &(Vec<f16>, f32), want: &(Vec<f16>, f32), what: &str) {
        assert_eq!(got.1.to_bits(), want.1.to_bits(), "{what}: exposure scale");
        assert_eq!(got.0.len(), want.0.len(), "{what}: length");
        for (i, (a, b)) in got.0.iter().zip(&want.0).enumerate() {
            assert_eq!(a.to_bits(), b.to_bits(), "{what}: value {i}");
        }
    }

    #[test]
    fn the_f16_table_path_is_bit_identical_to_linearise_then_encode() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::SmallRng::seed_from_u64(15);
        let responses = [
            Response::Log(log12()),
            Response::Log(LogResponse {
                min_radiance: 0.05,
                max_radiance: 2e4,
                bits: 10,
            }),
            Response::Log(LogResponse {
                min_radiance: 1e-6,
                max_radiance: 3e38,
                bits: 16,
            }),
            Response::Linear {
                bits: 12,
                black: 64,
                scale: 0.37,
            },
            Response::Linear {
                bits: 8,
                black: 0,
                scale: 1e-9,
            },
            Response::Linear {
                bits: 16,
                black: 3,
                scale: 1e30,
            },
        ];
        for response in &responses {
            let lin = Lineariser::new(response).unwrap();
            let bits = match response {
                Response::Linear { bits, .. } => *bits,
                Response::Log(r) => r.bits,
                Response::Recorded { .. } | Response::Table { .. } => {
                    unreachable!("not among the cases")
                }
            };
            assert!(lin.monotone, "{response:?}");
            for channels in [1, 3] {
                // Full-range frames, dark frames (a small top code, so the
                // scale differs), odd lengths, a frame of one code, and empty.
                for (len, top) in [
                    (3 * 1001, None),
                    (3 * 257, Some(40)),
                    (3 * 5, Some(1)),
                    (3, Some(0)),
                    (0, None),
                ] {
                    let mut codes = random_codes(&mut rng, bits, len, top);
                    // Codes above the sensor's range read as its top.
                    if len > 9 && bits < 16 {
                        codes[7] = u16::MAX;
                        codes[8] = (1 << bits) as u16;
                    }
                    let table = lin.f16_table(&codes);
                    let got = (table.rgb(&codes, channels), table.exposure_scale);
                    let want = reference_f16(&lin, &codes, channels);
                    assert_bits_equal(
                        &got,
                        &want,
                        &format!("{response:?}, {channels} channels, {len} codes, top {top:?}"),
                    );
                    // And what the host decodes, per code.
                    let decoded = table.decoded();
                    for &c in &codes {
                        let v = table.get(c);
                        assert_eq!(
                            decoded[c.min(lin.max_code()) as usize].to_bits(),
                            (v.to_f32() * table.exposure_scale).to_bits()
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_table_of_any_shape_gives_the_same_scale_as_the_encoder() {
        // Not monotone, with non-finite entries: the codes present decide.
        let lut = vec![
            5.0,
            -300.0,
            f32::NAN,
            1e-3,
            f32::INFINITY,
            7e5,
            0.0,
            -f32::INFINITY,
        ];
        let lin = Lineariser::from_lut(lut);
        assert!(!lin.monotone);
        for codes in [
            vec![0u16, 3, 6],
            vec![1, 0, 2],
            vec![4, 7, 2],
            vec![5, 1, 9, 0],
            vec![2, 2, 2],
            (0..8).collect(),
        ] {
            for channels in [1, 3] {
                if codes.len() % channels as usize != 0 {
                    continue;
                }
                let table = lin.f16_table(&codes);
                let got = (table.rgb(&codes, channels), table.exposure_scale);
                assert_bits_equal(
                    &got,
                    &reference_f16(&lin, &codes, channels),
                    &format!("{codes:?}, {channels} channels"),
                );
            }
        }
    }

    #[test]
    fn the_fast_encoder_is_bit_identical_to_the_encoder() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(16);
        let specials = [
            0.0,
            -0.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MIN_POSITIVE,
            1e-45,
            f32::MAX,
            -f32::MAX,
            65504.0,
            1e9,
            -5e8,
        ];
        for len in [0usize, 1, 15, 16, 17, 1000, 4099] {
            for spread in [1.0f32, 1e6, 1e30] {
                let mut v: Vec<f32> = (0..len)
                    .map(|_| {
                        let x: f32 = rng.random_range(-1.0..1.0);
                        x * spread * rng.random_range(0.0f32..1.0).powi(8)
                    })
                    .collect();
                for (i, s) in specials.iter().enumerate() {
                    if i * 7 < len && rng.random_bool(0.5) {
                        v[i * 7] = *s;
                    }
                }
                let got = encode_f16_scaled_fast(&v);
                let want = rhocap_shared::radiance::encode_f16_scaled(&v);
                assert_bits_equal(&got, &want, &format!("{len} values, spread {spread}"));
            }
        }
        // Only non-finite values: scale 1, zeros.
        let got = encode_f16_scaled_fast(&[f32::NAN, f32::INFINITY]);
        assert_eq!(got, (vec![f16::ZERO; 2], 1.0));
    }

    #[test]
    fn max_code_is_the_largest_of_any_length() {
        assert_eq!(max_code(&[]), 0);
        for len in [1usize, 31, 32, 33, 100] {
            for at in [0, len / 2, len - 1] {
                let mut v = vec![7u16; len];
                v[at] = 4095;
                assert_eq!(max_code(&v), 4095, "{len} {at}");
            }
        }
    }
}
