//! `rhocap-agent bench`'s wire budget: what each compaction of an observation
//! frame would put on the wire, measured on a textured scene with sensor
//! noise. A measurement only: nothing here changes what the agent streams.
//! ("Today" is the half-float `ObservationFrameV1` path, `--wire f16`; the
//! agent's default since protocol 5 is this table's "planar codes +
//! zstd-1", inside the object's region: `process::WireFormat::Codes`, whose
//! real messages `bench` measures beside this table.)
//!
//! Every representation is framed the way the link frames today's messages
//! (COBS + CRC-32 + delimiter) and carries today's message header, so its
//! bytes compare one to one with the bytes the link carries now.

use crate::process::FrameProcessor;
use crate::source::RawFrame;
use crate::source::pixel::PixelFormat;
use rhocap_shared::codes::{planar_decode, planar_encode};
use rhocap_shared::framing::{encode_envelope, encode_frame};
use rhocap_shared::radiance::LogResponse;
use rhocap_shared::wire::{CameraRole, Envelope, Message, PixelsV1};
use std::fmt::Write as _;
use std::time::Instant;

/// The scene's seed: the noise is the same on every run.
pub const SEED: u64 = 0x5eed_cafe_f00d_0001;

/// Electrons per unit of radiance (the bench's log response spans 10⁻³..10⁹).
pub const ELECTRONS_PER_UNIT: f64 = 1000.0;
/// Read noise, electrons RMS.
pub const READ_NOISE_E: f64 = 3.0;
/// ADC / log-amplifier noise, LSB RMS, added in the code domain.
pub const ADC_NOISE_LSB: f64 = 0.5;
/// The region of interest: a centred box covering this fraction of the frame.
pub const ROI_FRACTION: f64 = 0.30;

/// A small deterministic generator (xorshift64*), so the bench needs no
/// `rand` at run time.
#[derive(Clone, Debug)]
pub struct XorShift64Star {
    state: u64,
    spare_normal: Option<f64>,
}

impl XorShift64Star {
    pub fn new(seed: u64) -> Self {
        // A zero state would stay zero.
        Self {
            state: seed ^ 0x9e37_79b9_7f4a_7c15 | 1,
            spare_normal: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.state;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.state = x;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Uniform in (0, 1].
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Box–Muller, both values used).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare_normal = Some(r * s);
        r * c
    }

    /// Poisson-distributed count of mean `mean`: exact (Knuth) below 30,
    /// the normal approximation above.
    pub fn poisson(&mut self, mean: f64) -> f64 {
        if mean <= 0.0 {
            return 0.0;
        }
        if mean < 30.0 {
            let limit = (-mean).exp();
            let (mut k, mut p) = (0.0, self.uniform());
            while p > limit {
                k += 1.0;
                p *= self.uniform();
            }
            return k;
        }
        (mean + mean.sqrt() * self.normal()).max(0.0)
    }
}

/// Scene radiance at a pixel: a wall with a soft gradient and a woven
/// texture, a wood-grain table in the lower third, a Lambert-shaded sphere
/// with a checker albedo in the centre, a specular highlight on it and a
/// lamp in the top-left corner. Spans about 10⁻¹ .. 10⁷.
fn scene_radiance(x: f64, y: f64, w: f64, h: f64) -> f64 {
    let (u, v) = (x / w, y / h);
    // The lamp.
    let (lx, ly) = ((x - 0.1 * w) / (0.04 * w), (y - 0.1 * h) / (0.04 * w));
    if lx * lx + ly * ly < 1.0 {
        return 3e6 * (1.0 - 0.5 * (lx * lx + ly * ly));
    }
    // The sphere: centred, radius 0.26 of the short side.
    let r = 0.26 * w.min(h);
    let (sx, sy) = ((x - 0.5 * w) / r, (y - 0.5 * h) / r);
    let d2 = sx * sx + sy * sy;
    if d2 < 1.0 {
        let sz = (1.0 - d2).sqrt();
        // Light from the upper left, towards the camera.
        let l = glam::DVec3::new(-0.5, -0.6, 0.62).normalize();
        let n = glam::DVec3::new(sx, sy, sz);
        let lambert = n.dot(l).max(0.0);
        // Checker albedo on the sphere's own coordinates.
        let (cu, cv) = ((sx / sz.max(0.2) * 3.0).floor(), (sy * 6.0).floor());
        let albedo = if (cu + cv) as i64 % 2 == 0 { 0.85 } else { 0.2 };
        let half = (l + glam::DVec3::Z).normalize();
        let spec = n.dot(half).max(0.0).powi(200);
        return 300.0 * albedo * (lambert + 0.03) + 2e5 * spec;
    }
    if v > 0.68 {
        // The table: wood grain, lit from above.
        let grain = (x * 0.09 + 4.0 * (y * 0.013).sin() + 2.0 * (x * 0.004).sin()).sin();
        return 40.0 * (0.6 + 0.25 * grain) * (1.2 - 0.5 * (v - 0.68) / 0.32);
    }
    // The wall: gradient, weave, and a shadow under the sphere.
    let weave = 0.15 * ((x * 0.7).sin() * (y * 0.7).sin()) + 0.1 * (x * 0.031 + y * 0.017).sin();
    let gradient = 2.0 + 6.0 * (1.0 - u) * (1.0 - 0.6 * v);
    let shadow = {
        let (dx, dy) = ((x - 0.58 * w) / (0.4 * w), (y - 0.62 * h) / (0.12 * h));
        1.0 - 0.7 * (-(dx * dx + dy * dy)).exp()
    };
    gradient * (1.0 + weave) * shadow
}

/// The 12-bit log codes a sensor reads for the scene: shot noise (Poisson)
/// and read noise in electrons, then ADC noise in the code domain. The same
/// `seed` gives the same frame.
pub fn noisy_scene_codes(w: u32, h: u32, response: &LogResponse, seed: u64) -> Vec<u16> {
    let mut rng = XorShift64Star::new(seed);
    let n = response.max_code() as f64;
    let lo = response.min_radiance as f64;
    let per_ln = n / (response.max_radiance as f64 / lo).ln();
    let (wf, hf) = (w as f64, h as f64);
    let mut codes = Vec::with_capacity(w as usize * h as usize);
    for y in 0..h {
        for x in 0..w {
            let radiance = scene_radiance(x as f64 + 0.5, y as f64 + 0.5, wf, hf);
            let electrons =
                rng.poisson(radiance * ELECTRONS_PER_UNIT) + READ_NOISE_E * rng.normal();
            let read = electrons / ELECTRONS_PER_UNIT;
            let t = if read > lo {
                (read / lo).ln() * per_ln
            } else {
                0.0
            };
            let code = (t + ADC_NOISE_LSB * rng.normal()).round().clamp(0.0, n);
            codes.push(code as u16);
        }
    }
    codes
}

/// 12-bit codes packed two to three bytes: `a[7:0]`, `a[11:8] | b[3:0] << 4`,
/// `b[11:4]`. An odd last code takes two bytes.
pub fn pack12(codes: &[u16]) -> Vec<u8> {
    let mut out = Vec::with_capacity(codes.len().div_ceil(2) * 3);
    let (pairs, rest) = codes.as_chunks::<2>();
    for &[a, b] in pairs {
        let (a, b) = (a & 0x0fff, b & 0x0fff);
        out.extend_from_slice(&[a as u8, (a >> 8) as u8 | (b << 4) as u8, (b >> 4) as u8]);
    }
    if let [a] = rest {
        out.extend_from_slice(&(a & 0x0fff).to_le_bytes());
    }
    out
}

/// The inverse of [`pack12`] for `n` codes; `None` if the bytes are the wrong size.
pub fn unpack12(bytes: &[u8], n: usize) -> Option<Vec<u16>> {
    if bytes.len() != n / 2 * 3 + (n % 2) * 2 {
        return None;
    }
    let mut out = Vec::with_capacity(n);
    let (triples, rest) = bytes[..n / 2 * 3].as_chunks::<3>();
    debug_assert!(rest.is_empty());
    for &[b0, b1, b2] in triples {
        out.push(b0 as u16 | ((b1 as u16 & 0x0f) << 8));
        out.push((b1 >> 4) as u16 | ((b2 as u16) << 4));
    }
    if n % 2 == 1 {
        let t = &bytes[n / 2 * 3..];
        out.push(u16::from_le_bytes([t[0], t[1]]));
    }
    Some(out)
}

fn u16_le(codes: &[u16]) -> Vec<u8> {
    codes.iter().flat_map(|c| c.to_le_bytes()).collect()
}

fn f16_le(values: &[half::f16]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Codes as differences to the left neighbour (first of a row as is),
/// wrapping, in 16-bit containers: a predictor that zstd and lz4 lack.
fn delta_rows(codes: &[u16], w: usize) -> Vec<u16> {
    let mut out = Vec::with_capacity(codes.len());
    for row in codes.chunks(w) {
        let mut prev = 0u16;
        for &c in row {
            out.push(c.wrapping_sub(prev));
            prev = c;
        }
    }
    out
}

fn undelta_rows(deltas: &[u16], w: usize) -> Vec<u16> {
    let mut out = Vec::with_capacity(deltas.len());
    for row in deltas.chunks(w) {
        let mut prev = 0u16;
        for &d in row {
            prev = prev.wrapping_add(d);
            out.push(prev);
        }
    }
    out
}

/// A centred box covering `fraction` of a w×h frame: (x0, y0, bw, bh).
pub fn centred_box(w: u32, h: u32, fraction: f64) -> (u32, u32, u32, u32) {
    let s = fraction.clamp(0.0, 1.0).sqrt();
    let bw = ((w as f64 * s).round() as u32).clamp(1, w);
    let bh = ((h as f64 * s).round() as u32).clamp(1, h);
    ((w - bw) / 2, (h - bh) / 2, bw, bh)
}

fn crop(codes: &[u16], w: u32, (x0, y0, bw, bh): (u32, u32, u32, u32)) -> Vec<u16> {
    let mut out = Vec::with_capacity(bw as usize * bh as usize);
    for y in y0..y0 + bh {
        let start = (y * w + x0) as usize;
        out.extend_from_slice(&codes[start..start + bw as usize]);
    }
    out
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Codec {
    Lz4,
    Zstd(i32),
}

impl Codec {
    const ALL: [Codec; 3] = [Codec::Lz4, Codec::Zstd(1), Codec::Zstd(3)];

    fn name(self) -> String {
        match self {
            Codec::Lz4 => "lz4_flex".into(),
            Codec::Zstd(l) => format!("zstd-{l}"),
        }
    }

    fn compress(self, data: &[u8]) -> Vec<u8> {
        match self {
            Codec::Lz4 => lz4_flex::block::compress_prepend_size(data),
            Codec::Zstd(level) => {
                zstd::bulk::compress(data, level).expect("zstd compresses any input")
            }
        }
    }

    fn decompress(self, data: &[u8], len: usize) -> Result<Vec<u8>, String> {
        match self {
            Codec::Lz4 => {
                lz4_flex::block::decompress_size_prepended(data).map_err(|e| e.to_string())
            }
            Codec::Zstd(_) => zstd::bulk::decompress(data, len).map_err(|e| e.to_string()),
        }
    }
}

/// One measured row.
#[derive(Clone, Debug)]
struct Row {
    name: String,
    /// Bytes on the wire: framed, with the message header.
    wire: usize,
    encode_ms: f64,
    decode_ms: Option<f64>,
}

/// What is measured: the framed size of a payload with `header` bytes of
/// message around it.
fn wire_len(payload: &[u8], header: usize) -> usize {
    encode_frame(payload).len() + header
}

fn time_ms<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let t = Instant::now();
    let mut last = f();
    for _ in 1..reps {
        last = std::hint::black_box(f());
    }
    (t.elapsed().as_secs_f64() * 1e3 / reps as f64, last)
}

/// Compresses, decompresses and checks the round trip. `prep_ms` is what it
/// took to make `data` from the frame's codes (added to the encode time).
fn compressed_row(
    name: &str,
    data: &[u8],
    codec: Codec,
    header: usize,
    prep_ms: f64,
    reps: usize,
) -> Result<Row, String> {
    let (enc_ms, packed) = time_ms(reps, || codec.compress(data));
    let (dec_ms, back) = time_ms(reps, || codec.decompress(&packed, data.len()));
    let back = back.map_err(|e| format!("{name} + {}: does not decompress: {e}", codec.name()))?;
    if back != data {
        let at = back.iter().zip(data).position(|(a, b)| a != b);
        return Err(format!(
            "{name} + {}: round trip differs ({} bytes back of {}, first difference at {at:?})",
            codec.name(),
            back.len(),
            data.len()
        ));
    }
    Ok(Row {
        name: format!("{name} + {}", codec.name()),
        wire: wire_len(&packed, header),
        encode_ms: prep_ms + enc_ms,
        decode_ms: Some(dec_ms),
    })
}

/// `FrameProcessor::process`, timed without the copy of the camera's bytes.
fn process_ms(
    processor: &FrameProcessor,
    reps: usize,
    frame: impl Fn() -> RawFrame,
) -> (f64, Result<Message, crate::process::ProcessError>) {
    let mut total = 0.0;
    let mut last = None;
    for _ in 0..reps {
        let f = frame();
        let t = Instant::now();
        last = Some(processor.process(f));
        total += t.elapsed().as_secs_f64() * 1e3;
    }
    (total / reps as f64, last.expect("reps ≥ 1"))
}

fn mbs(bytes: usize, fps: f64) -> f64 {
    bytes as f64 * fps / 1e6
}

/// Every codec's row for one representation.
fn codec_rows(
    name: &str,
    data: &[u8],
    header: usize,
    prep_ms: f64,
    reps: usize,
) -> Result<Vec<Row>, String> {
    Codec::ALL
        .into_iter()
        .map(|codec| compressed_row(name, data, codec, header, prep_ms, reps))
        .collect()
}

/// Today's observation message for the frame and the pixels it carries.
struct TodayFrame {
    ms: f64,
    wire: usize,
    rgb_bytes: Vec<u8>,
    mono_bytes: Vec<u8>,
    /// The message around the pixels (postcard header, lengths), measured.
    header: usize,
}

/// Today: the agent's own message for this frame, as the link frames it.
fn today_observation(
    processor: &FrameProcessor,
    reps: usize,
    frame: impl Fn() -> RawFrame,
) -> Result<TodayFrame, String> {
    let (ms, obs) = process_ms(processor, reps, frame);
    let obs = obs.map_err(|e| format!("observation frame: {e}"))?;
    let wire = encode_envelope(&Envelope::new(0, obs.clone())).len();
    let Message::ObservationFrameV1(o) = &obs else {
        return Err("observation frame: not an ObservationFrameV1".into());
    };
    let PixelsV1::F16 { values: rgb } = &o.pixels else {
        return Err("observation frame: not half floats".into());
    };
    let rgb_bytes = f16_le(rgb);
    let header = wire.saturating_sub(encode_frame(&rgb_bytes).len());
    let mono: Vec<half::f16> = rgb.iter().step_by(3).copied().collect();
    Ok(TodayFrame {
        ms,
        wire,
        mono_bytes: f16_le(&mono),
        rgb_bytes,
        header,
    })
}

/// The frame's codes as each uncompressed representation, with the ms it
/// takes to make each; every one checked to round-trip.
struct CodeForms {
    u16_ms: f64,
    u16_bytes: Vec<u8>,
    pack_ms: f64,
    packed: Vec<u8>,
    delta_ms: f64,
    delta: Vec<u8>,
    /// The planar form the agent sends (`rhocap_shared::codes::planar_encode`).
    planar_ms: f64,
    planar: Vec<u8>,
}

fn code_forms(codes: &[u16], w: u32, reps: usize) -> Result<CodeForms, String> {
    let (u16_ms, u16_bytes) = time_ms(reps, || u16_le(codes));
    let (pack_ms, packed) = time_ms(reps, || pack12(codes));
    match unpack12(&packed, codes.len()) {
        Some(back) if back == codes => {}
        _ => return Err("12-bit packing: round trip differs".into()),
    }
    let (delta_ms, delta) = time_ms(reps, || u16_le(&delta_rows(codes, w as usize)));
    if undelta_rows(&delta_rows(codes, w as usize), w as usize) != codes {
        return Err("row deltas: round trip differs".into());
    }
    let (planar_ms, planar) = time_ms(reps, || planar_encode(&mut codes.to_vec(), w as usize, 1));
    if planar_decode(&planar, w as usize, 1).as_deref() != Some(codes) {
        return Err("planar form: round trip differs".into());
    }
    Ok(CodeForms {
        u16_ms,
        u16_bytes,
        pack_ms,
        packed,
        delta_ms,
        delta,
        planar_ms,
        planar,
    })
}

/// The whole frame's rows: today's, the uncompressed forms, then every
/// codec over each.
fn full_frame_rows(today: &TodayFrame, forms: &CodeForms, reps: usize) -> Result<Vec<Row>, String> {
    let header = today.header;
    let mut rows = vec![
        Row {
            name: "today: RGB half floats (3 × f16 a pixel)".into(),
            wire: today.wire,
            encode_ms: today.ms,
            decode_ms: None,
        },
        Row {
            name: "mono half floats (1 × f16 a pixel)".into(),
            wire: wire_len(&today.mono_bytes, header),
            encode_ms: today.ms / 3.0,
            decode_ms: None,
        },
        Row {
            name: "12-bit codes in 16-bit containers".into(),
            wire: wire_len(&forms.u16_bytes, header),
            encode_ms: forms.u16_ms,
            decode_ms: None,
        },
        Row {
            name: "12-bit codes packed (3 bytes / 2 px)".into(),
            wire: wire_len(&forms.packed, header),
            encode_ms: forms.pack_ms,
            decode_ms: None,
        },
    ];
    rows.extend(codec_rows(
        "u16 codes",
        &forms.u16_bytes,
        header,
        forms.u16_ms,
        reps,
    )?);
    rows.extend(codec_rows(
        "packed codes",
        &forms.packed,
        header,
        forms.pack_ms,
        reps,
    )?);
    rows.extend(codec_rows(
        "row-delta u16 codes",
        &forms.delta,
        header,
        forms.delta_ms,
        reps,
    )?);
    rows.extend(codec_rows(
        "planar codes (deltas, zigzag, planes)",
        &forms.planar,
        header,
        forms.planar_ms,
        reps,
    )?);
    rows.extend(codec_rows(
        "RGB f16 (today's pixels)",
        &today.rgb_bytes,
        header,
        today.ms,
        reps,
    )?);
    Ok(rows)
}

/// Region of interest: what the object's bounding volume covers.
fn roi_rows(codes: &[u16], w: u32, h: u32, header: usize, reps: usize) -> Result<Vec<Row>, String> {
    let roi = centred_box(w, h, ROI_FRACTION);
    // The box travels too: four u32.
    let roi_header = header + 16;
    let (crop_ms, roi_packed) = time_ms(reps, || pack12(&crop(codes, w, roi)));
    let roi_name = format!(
        "ROI {:.0} % ({}×{} centred) packed",
        ROI_FRACTION * 100.0,
        roi.2,
        roi.3
    );
    let mut rows = vec![Row {
        name: roi_name.clone(),
        wire: wire_len(&roi_packed, roi_header),
        encode_ms: crop_ms,
        decode_ms: None,
    }];
    rows.extend(codec_rows(
        &roi_name,
        &roi_packed,
        roi_header,
        crop_ms,
        reps,
    )?);
    let (roi_delta_ms, roi_delta) = time_ms(reps, || {
        u16_le(&delta_rows(&crop(codes, w, roi), roi.2 as usize))
    });
    rows.extend(codec_rows(
        &format!("ROI {:.0} % row-delta u16", ROI_FRACTION * 100.0),
        &roi_delta,
        roi_header,
        roi_delta_ms,
        reps,
    )?);
    let (roi_planar_ms, roi_planar) = time_ms(reps, || {
        planar_encode(&mut crop(codes, w, roi), roi.2 as usize, 1)
    });
    rows.extend(codec_rows(
        &format!("ROI {:.0} % planar", ROI_FRACTION * 100.0),
        &roi_planar,
        roi_header,
        roi_planar_ms,
        reps,
    )?);
    Ok(rows)
}

/// The light camera's lat-long map: today's message and every codec over
/// its pixels and mask.
struct LightRows {
    rows: Vec<Row>,
    /// Today's message, framed.
    wire: usize,
}

fn light_rows(
    processor: &FrameProcessor,
    reps: usize,
    frame: impl Fn() -> RawFrame,
) -> Result<LightRows, String> {
    let (light_ms, light) = process_ms(processor, reps, frame);
    let light = light.map_err(|e| format!("light frame: {e}"))?;
    let light_wire = encode_envelope(&Envelope::new(0, light.clone())).len();
    let Message::EnvironmentFrameV1(e) = &light else {
        return Err("light frame: not an EnvironmentFrameV1".into());
    };
    let PixelsV1::F16 { values } = &e.pixels else {
        return Err("light frame: not half floats".into());
    };
    let mut light_bytes = f16_le(values);
    light_bytes.extend_from_slice(e.valid_mask.as_deref().unwrap_or_default());
    let light_header = light_wire.saturating_sub(encode_frame(&light_bytes).len());
    let mut rows = vec![Row {
        name: format!("today: lat-long {}×{} RGB f16 + mask", e.width, e.height),
        wire: light_wire,
        encode_ms: light_ms,
        decode_ms: None,
    }];
    rows.extend(codec_rows(
        "lat-long f16 + mask",
        &light_bytes,
        light_header,
        light_ms,
        reps,
    )?);
    Ok(LightRows {
        rows,
        wire: light_wire,
    })
}

/// What the observation table measured: the scene, the noise, the framing.
fn write_observation_heading(
    out: &mut String,
    w: u32,
    h: u32,
    scene_ms: f64,
    header: usize,
    reps: usize,
) {
    let _ = writeln!(
        out,
        "\nwire budget, observation frame {w}×{h}: textured scene (wall, wood table, checkered sphere \
         with highlight, lamp; radiance ~10⁻¹..10⁶), sensor noise: Poisson shot noise at {ELECTRONS_PER_UNIT} e⁻ \
         per unit radiance + {READ_NOISE_E} e⁻ read noise + {ADC_NOISE_LSB} LSB ADC noise, \
         12-bit log codes, seed {SEED:#x} (made in {scene_ms:.0} ms)"
    );
    let _ = writeln!(
        out,
        "(wire bytes = COBS + CRC framing + today's message header of {header} bytes; ms are per frame \
         on this core, mean of {reps}; encode includes making the representation from codes; \
         every compressed row round-trips exactly)"
    );
}

/// A table's column heads; `fps` is the rate its MB/s column assumes.
fn write_columns(out: &mut String, first: &str, fps: u32) {
    let _ = writeln!(
        out,
        "{:<52} {:>10} {:>8} {:>9} {:>9} {:>9}",
        first,
        "wire bytes",
        "of today",
        format!("MB/s@{fps}"),
        "enc ms",
        "dec ms"
    );
}

/// The rows, each against `today_wire`, MB/s at `fps` with
/// `mbs_decimals` places.
fn write_rows(out: &mut String, rows: &[Row], today_wire: usize, fps: f64, mbs_decimals: usize) {
    for r in rows {
        let _ = writeln!(
            out,
            "{:<52} {:>10} {:>8.3} {:>9.mbs_decimals$} {:>9.2} {:>9}",
            r.name,
            r.wire,
            r.wire as f64 / today_wire as f64,
            mbs(r.wire, fps),
            r.encode_ms,
            r.decode_ms.map_or("-".into(), |d| format!("{d:.2}"))
        );
    }
}

fn smallest(rows: &[Row]) -> &Row {
    rows.iter()
        .min_by_key(|r| r.wire)
        .expect("rows are not empty")
}

/// The bottom lines: the smallest representations and the budget left
/// on a 100 Mbit/s link.
fn write_summary(
    out: &mut String,
    rows: &[Row],
    full_frame_rows: usize,
    today_wire: usize,
    light: &LightRows,
) {
    let best = smallest(rows);
    let best_full = smallest(&rows[..full_frame_rows]);
    let _ = writeln!(
        out,
        "wire bytes per observation frame (today): {today_wire}"
    );
    let _ = writeln!(
        out,
        "wire bytes per observation frame (best measured: {}): {}",
        best.name, best.wire
    );
    let _ = writeln!(
        out,
        "wire bytes per observation frame (best full frame: {}): {}",
        best_full.name, best_full.wire
    );
    let _ = writeln!(
        out,
        "at 30 fps: today {:.1} MB/s, best measured {:.1} MB/s, best full frame {:.1} MB/s \
         (100 Mbit/s ≈ 12.5 MB/s)",
        mbs(today_wire, 30.0),
        mbs(best.wire, 30.0),
        mbs(best_full.wire, 30.0)
    );
    let _ = writeln!(
        out,
        "light bytes per frame (today): {} ({:.2} MB/s at 10 fps)",
        light.wire,
        mbs(light.wire, 10.0)
    );
    let best_light = smallest(&light.rows);
    let budget = (12.5e6 - mbs(best_light.wire, 10.0) * 1e6) / 30.0;
    let _ = writeln!(
        out,
        "100 Mbit/s at 30 fps, less light frames at 10 fps ({}): {:.0} bytes per observation frame",
        best_light.name, budget
    );
}

/// The wire-budget table: every representation of one noisy observation
/// frame and of the light camera's lat-long map. `Err` names a round trip
/// that failed (a bug).
pub fn table(
    w: u32,
    h: u32,
    reps: usize,
    response: &LogResponse,
    processor: &FrameProcessor,
) -> Result<String, String> {
    let reps = reps.max(1);
    let t = Instant::now();
    let codes = noisy_scene_codes(w, h, response, SEED);
    let scene_ms = t.elapsed().as_secs_f64() * 1e3;
    let y12: Vec<u8> = u16_le(&codes);
    let frame = |role| RawFrame::packed(role, PixelFormat::Y12, w, h, y12.clone());

    let today = today_observation(processor, reps, || frame(CameraRole::Observation))?;
    let forms = code_forms(&codes, w, reps)?;
    let mut rows = full_frame_rows(&today, &forms, reps)?;
    let full_frame_rows = rows.len();
    rows.extend(roi_rows(&codes, w, h, today.header, reps)?);

    let mut out = String::new();
    write_observation_heading(&mut out, w, h, scene_ms, today.header, reps);
    write_columns(&mut out, "representation", 30);
    write_rows(&mut out, &rows, today.wire, 30.0, 1);
    let light = light_rows(processor, reps, || frame(CameraRole::Light))?;
    write_columns(
        &mut out,
        "light camera (same scene as its fisheye frame)",
        10,
    );
    write_rows(&mut out, &light.rows, light.wire, 10.0, 2);
    write_summary(&mut out, &rows, full_frame_rows, today.wire, &light);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packing_round_trips_even_and_odd_lengths() {
        let mut rng = XorShift64Star::new(7);
        for n in [0usize, 1, 2, 3, 4, 5, 1001, 4096] {
            let codes: Vec<u16> = (0..n).map(|_| (rng.next_u64() & 0x0fff) as u16).collect();
            let packed = pack12(&codes);
            assert_eq!(packed.len(), n / 2 * 3 + (n % 2) * 2);
            assert_eq!(unpack12(&packed, n), Some(codes));
        }
        // Every code, both halves of a pair.
        let all: Vec<u16> = (0..4096).chain((0..4096).rev()).collect();
        assert_eq!(unpack12(&pack12(&all), all.len()), Some(all));
        assert_eq!(unpack12(&[0, 0], 2), None);
    }

    #[test]
    fn row_deltas_round_trip() {
        let codes: Vec<u16> = (0..60).map(|i| ((i * 977) % 4096) as u16).collect();
        assert_eq!(undelta_rows(&delta_rows(&codes, 7), 7), codes);
    }

    #[test]
    fn noise_is_deterministic_and_plausible() {
        let (mut a, mut b) = (XorShift64Star::new(SEED), XorShift64Star::new(SEED));
        let xs: Vec<u64> = (0..100).map(|_| a.next_u64()).collect();
        let ys: Vec<u64> = (0..100).map(|_| b.next_u64()).collect();
        assert_eq!(xs, ys);
        assert_ne!(
            xs,
            (0..100)
                .map(|_| XorShift64Star::new(1).next_u64())
                .collect::<Vec<_>>()
        );
        let response = LogResponse {
            min_radiance: 1e-3,
            max_radiance: 1e9,
            bits: 12,
        };
        let f1 = noisy_scene_codes(64, 48, &response, SEED);
        assert_eq!(f1, noisy_scene_codes(64, 48, &response, SEED));
        assert_ne!(f1, noisy_scene_codes(64, 48, &response, SEED + 1));
        assert!(f1.iter().all(|&c| c <= 4095));
        // Poisson mean and variance, and a unit normal.
        let mut r = XorShift64Star::new(3);
        for mean in [4.0, 100.0] {
            let s: Vec<f64> = (0..20000).map(|_| r.poisson(mean)).collect();
            let m = s.iter().sum::<f64>() / s.len() as f64;
            let v = s.iter().map(|x| (x - m).powi(2)).sum::<f64>() / s.len() as f64;
            assert!((m - mean).abs() < 0.05 * mean, "mean {m} for {mean}");
            assert!((v - mean).abs() < 0.1 * mean, "variance {v} for {mean}");
        }
    }

    #[test]
    fn centred_box_covers_the_fraction() {
        let (x0, y0, bw, bh) = centred_box(1280, 1024, 0.3);
        let frac = (bw * bh) as f64 / (1280.0 * 1024.0);
        assert!((frac - 0.3).abs() < 0.005, "{frac}");
        assert!(1280 - (x0 * 2 + bw) <= 1 && 1024 - (y0 * 2 + bh) <= 1);
    }

    #[test]
    fn every_codec_round_trips() {
        let data: Vec<u8> = (0..10000u32).map(|i| (i * 31 % 251) as u8).collect();
        for c in Codec::ALL {
            let z = c.compress(&data);
            assert_eq!(c.decompress(&z, data.len()).unwrap(), data);
        }
    }
}
