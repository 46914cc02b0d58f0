//! AprilTag detection (the C reference library) on an 8-bit view of a
//! linear radiance frame.
//!
//! The detector wants an 8-bit grey image with contrast. HDR frames span
//! decades, so luminance is mapped logarithmically between its 1st and
//! 99.5th percentiles (a histogram of log₂ read from the floats' bits, and
//! a lookup per pixel): tag edges keep their contrast whether the table is
//! in shade or in sun. From sensor codes the same map needs no floats per
//! pixel: a histogram of codes and a grey level per code
//! ([`Gray8::from_codes`]).

use crate::linearise::max_code;
use glam::DVec2;

/// Detector settings (AprilTag's own names).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectorOptions {
    /// Quads are found on an image decimated by this factor (speed against
    /// range); bits are still decoded at full resolution.
    pub decimate: f32,
    /// Gaussian blur σ in pixels before quad finding (0 = none).
    pub sigma: f32,
    pub threads: u8,
    /// Bit errors corrected when decoding (more finds damaged tags, and
    /// more false ids).
    pub bits_corrected: u8,
    /// Detections with a lower decision margin are ignored.
    pub min_decision_margin: f32,
}

impl Default for DetectorOptions {
    fn default() -> Self {
        Self {
            decimate: 2.0,
            sigma: 0.0,
            threads: 1,
            bits_corrected: 1,
            min_decision_margin: 20.0,
        }
    }
}

/// One tag found in an image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarkerDetection {
    pub id: u32,
    /// Pixel coordinates (pixel (i, j) spans [i, i+1) × [j, j+1)), in the
    /// layout's corner order.
    pub corners_px: [DVec2; 4],
    pub decision_margin: f32,
    pub hamming: u32,
}

/// An 8-bit grey image, row 0 at the top.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Gray8 {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

/// Bins of the log histogram: an f32's exponent and its top 6 mantissa
/// bits, i.e. 1/64 octave (piecewise linear in log₂, monotone), read
/// straight from the bits so one pass needs no logarithm.
const MANTISSA_BITS: u32 = 6;
const BINS: usize = 1 << (8 + MANTISSA_BITS);
/// Two more bins past the log ones, outside the percentiles: non-positive
/// or NaN luminance (black), and +∞ (white).
const BLACK_BIN: u16 = BINS as u16;
const WHITE_BIN: u16 = BINS as u16 + 1;

fn log_bin(v: f32) -> u16 {
    // Positive and finite only: the sign bit and exponent 255 fall out.
    if v > 0.0 && v.is_finite() {
        (v.to_bits() >> (23 - MANTISSA_BITS)) as u16
    } else if v == f32::INFINITY {
        WHITE_BIN
    } else {
        BLACK_BIN
    }
}

/// Rec. 709 luminance of one linear RGB pixel.
fn luminance(r: f32, g: f32, b: f32) -> f32 {
    0.2126 * r + 0.7152 * g + 0.0722 * b
}

/// Counts per bin (`size` bins). Four interleaved counters per bin, so
/// runs of one value do not wait on their own increments.
fn histogram(bins: &[u16], size: usize) -> Vec<u32> {
    let mut counts = vec![[0u32; 4]; size];
    let chunks = bins.chunks_exact(4);
    for &b in chunks.remainder() {
        counts[b as usize][0] += 1;
    }
    for c in chunks {
        counts[c[0] as usize][0] += 1;
        counts[c[1] as usize][1] += 1;
        counts[c[2] as usize][2] += 1;
        counts[c[3] as usize][3] += 1;
    }
    counts.iter().map(|c| c.iter().sum()).collect()
}

/// The grey level of every bin (the log bins, then black and white), from
/// the log histogram: logarithmic between its 1st and 99.5th percentiles.
/// `None` where the image has no two distinct levels.
fn levels(log_histogram: &[u32]) -> Option<Vec<u8>> {
    let valid: u32 = log_histogram.iter().sum();
    let percentile = |q: f64| -> usize {
        let target = (q * valid as f64) as u32;
        let mut seen = 0;
        for (b, &n) in log_histogram.iter().enumerate() {
            seen += n;
            if seen > target {
                return b;
            }
        }
        BINS - 1
    };
    let (lo, hi) = (percentile(0.01), percentile(0.995));
    if valid == 0 || hi <= lo {
        return None;
    }
    let scale = 255.0 / (hi - lo) as f32;
    let mut table: Vec<u8> = (0..BINS)
        .map(|b| ((b as f32 - lo as f32) * scale).clamp(0.0, 255.0) as u8)
        .collect();
    table.extend([0, 255]);
    Some(table)
}

impl Gray8 {
    /// Luminance (linear, any scale) → 8 bits, logarithmically between its
    /// 1st and 99.5th percentiles. Non-finite and non-positive values are
    /// black (+∞ white); an image without two distinct levels is all
    /// mid-grey.
    pub fn from_luminance(luminance: &[f32], width: u32, height: u32) -> Self {
        assert_eq!(luminance.len(), (width * height) as usize);
        let bins: Vec<u16> = luminance.iter().map(|&v| log_bin(v)).collect();
        Self::from_bins(&bins, width, height)
    }

    /// [`Self::from_luminance`] of [`luminance_of_rgb`], without the
    /// luminance image.
    pub fn from_rgb(rgb: &[f32], width: u32, height: u32) -> Self {
        assert_eq!(rgb.len(), (width * height) as usize * 3);
        let bins: Vec<u16> = rgb
            .chunks_exact(3)
            .map(|p| log_bin(luminance(p[0], p[1], p[2])))
            .collect();
        Self::from_bins(&bins, width, height)
    }

    /// [`Self::from_rgb`] of the RGB image that `radiance[code]` makes of
    /// interleaved codes (`channels` 1: mono, repeated into R, G, B; or 3),
    /// through tables per code: the same grey levels, bit for bit. Codes
    /// beyond the table read its last entry.
    pub fn from_codes(
        codes: &[u16],
        channels: u32,
        radiance: &[f32],
        width: u32,
        height: u32,
    ) -> Self {
        assert_eq!(codes.len(), (width * height * channels) as usize);
        let top = radiance.len() - 1;
        if channels == 3 {
            let weighted = |w: f32| -> Vec<f32> { radiance.iter().map(|v| w * v).collect() };
            let (r, g, b) = (weighted(0.2126), weighted(0.7152), weighted(0.0722));
            let at = |t: &[f32], c: u16| t[(c as usize).min(top)];
            // The sum in luminance()'s order, of the same products.
            let bins: Vec<u16> = codes
                .chunks_exact(3)
                .map(|p| log_bin(at(&r, p[0]) + at(&g, p[1]) + at(&b, p[2])))
                .collect();
            return Self::from_bins(&bins, width, height);
        }
        // Mono: the histogram of codes gives the histogram of bins, and a
        // code's grey level is its bin's.
        let code_bins: Vec<u16> = radiance
            .iter()
            .map(|&v| log_bin(luminance(v, v, v)))
            .collect();
        let clamped;
        let codes = if max_code(codes) as usize > top {
            clamped = codes.iter().map(|&c| c.min(top as u16)).collect::<Vec<_>>();
            &clamped[..]
        } else {
            codes
        };
        let mut bin_counts = vec![0u32; BINS + 2];
        for (&b, n) in code_bins.iter().zip(histogram(codes, radiance.len())) {
            bin_counts[b as usize] += n;
        }
        let pixels = match levels(&bin_counts[..BINS]) {
            None => vec![128; codes.len()],
            Some(table) => {
                let grey: Vec<u8> = code_bins.iter().map(|&b| table[b as usize]).collect();
                codes.iter().map(|&c| grey[c as usize]).collect()
            }
        };
        Self {
            width,
            height,
            pixels,
        }
    }

    fn from_bins(bins: &[u16], width: u32, height: u32) -> Self {
        let counts = histogram(bins, BINS + 2);
        let pixels = match levels(&counts[..BINS]) {
            None => vec![128; bins.len()],
            Some(table) => bins.iter().map(|&b| table[b as usize]).collect(),
        };
        Self {
            width,
            height,
            pixels,
        }
    }
}

/// Rec. 709 luminance of interleaved linear RGB.
pub fn luminance_of_rgb(rgb: &[f32]) -> Vec<f32> {
    rgb.chunks_exact(3)
        .map(|p| luminance(p[0], p[1], p[2]))
        .collect()
}

#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("AprilTag detector: {0}")]
    Create(String),
    #[error("{width}×{height}: cannot make an AprilTag image: {reason}")]
    Image {
        width: u32,
        height: u32,
        reason: String,
    },
}

/// The tag36h11 detector with its image buffer (reused while frames keep
/// their size).
pub struct MarkerDetector {
    detector: apriltag::Detector,
    options: DetectorOptions,
    image: Option<apriltag::Image>,
}

impl std::fmt::Debug for MarkerDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MarkerDetector")
            .field("options", &self.options)
            .finish_non_exhaustive()
    }
}

impl MarkerDetector {
    pub fn new(options: DetectorOptions) -> Result<Self, DetectError> {
        let mut detector = apriltag::Detector::builder()
            .add_family_bits(
                apriltag::Family::tag_36h11(),
                options.bits_corrected as usize,
            )
            .build()
            .map_err(|e| DetectError::Create(e.to_string()))?;
        detector.set_decimation(options.decimate.max(1.0));
        detector.set_sigma(options.sigma.max(0.0));
        detector.set_thread_number(options.threads.max(1));
        detector.set_refine_edges(true);
        Ok(Self {
            detector,
            options,
            image: None,
        })
    }

    pub fn detect(&mut self, gray: &Gray8) -> Result<Vec<MarkerDetection>, DetectError> {
        let (w, h) = (gray.width as usize, gray.height as usize);
        let fits = self
            .image
            .as_ref()
            .is_some_and(|im| im.width() == w && im.height() == h);
        if !fits {
            let im = apriltag::Image::zeros_with_alignment(w, h, 96).map_err(|e| {
                DetectError::Image {
                    width: gray.width,
                    height: gray.height,
                    reason: e.to_string(),
                }
            })?;
            self.image = Some(im);
        }
        let image = self.image.as_mut().expect("just made");
        let stride = image.stride();
        let dst = image.as_slice_mut();
        for (r, row) in gray.pixels.chunks_exact(w).enumerate() {
            dst[r * stride..r * stride + w].copy_from_slice(row);
        }
        let min_margin = self.options.min_decision_margin;
        Ok(self
            .detector
            .detect(image)
            .into_iter()
            .filter(|d| d.decision_margin() >= min_margin)
            .map(|d| MarkerDetection {
                id: d.id() as u32,
                corners_px: d.corners().map(|[x, y]| DVec2::new(x, y)),
                decision_margin: d.decision_margin(),
                hamming: d.hamming() as u32,
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_log_map_spreads_any_exposure_over_eight_bits() {
        for scale in [1e-3f32, 1.0, 1e9] {
            let lum: Vec<f32> = (0..1000).map(|i| scale * (1.0 + i as f32)).collect();
            let g = Gray8::from_luminance(&lum, 100, 10);
            assert!(g.pixels[5] < 10, "{scale}: {}", g.pixels[5]);
            assert!(g.pixels[999] >= 250, "{scale}: {}", g.pixels[999]);
            assert!(
                (80..180).contains(&g.pixels[60]),
                "{scale}: {}",
                g.pixels[60]
            );
        }
        let flat = Gray8::from_luminance(&[2.0; 4], 2, 2);
        assert_eq!(flat.pixels, vec![128; 4]);
        let bad = Gray8::from_luminance(&[f32::NAN, -1.0, 1.0, 100.0, f32::INFINITY, 0.0], 3, 2);
        assert_eq!(bad.pixels[..2], [0, 0]);
        assert_eq!(bad.pixels[4..], [255, 0]);
    }

    /// The map as it was first written: a histogram of optional bins, then
    /// a lookup per pixel.
    fn reference_gray(luminance: &[f32], width: u32, height: u32) -> Gray8 {
        let bin = |v: f32| (v > 0.0 && v.is_finite()).then(|| (v.to_bits() >> 17) as usize);
        let mut histogram = vec![0u32; BINS];
        let mut valid = 0u32;
        for &v in luminance {
            if let Some(b) = bin(v) {
                histogram[b] += 1;
                valid += 1;
            }
        }
        let percentile = |q: f64| -> usize {
            let target = (q * valid as f64) as u32;
            let mut seen = 0;
            for (b, &n) in histogram.iter().enumerate() {
                seen += n;
                if seen > target {
                    return b;
                }
            }
            BINS - 1
        };
        let (lo, hi) = (percentile(0.01), percentile(0.995));
        let pixels = if valid == 0 || hi <= lo {
            vec![128; luminance.len()]
        } else {
            let scale = 255.0 / (hi - lo) as f32;
            let table: Vec<u8> = (0..BINS)
                .map(|b| ((b as f32 - lo as f32) * scale).clamp(0.0, 255.0) as u8)
                .collect();
            luminance
                .iter()
                .map(|&v| match bin(v) {
                    Some(b) => table[b],
                    None if v == f32::INFINITY => 255,
                    None => 0,
                })
                .collect()
        };
        Gray8 {
            width,
            height,
            pixels,
        }
    }

    #[test]
    fn the_fused_maps_equal_the_first_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
        let specials = [0.0, -2.0, f32::NAN, f32::INFINITY, f32::MAX, 1e-40];
        for (w, h) in [(1, 1), (7, 3), (64, 48)] {
            let n = (w * h) as usize;
            let mut rgb: Vec<f32> = (0..3 * n)
                .map(|_| 10f32.powf(rng.random_range(-4.0..9.0)))
                .collect();
            for (i, s) in specials.iter().enumerate() {
                if i * 5 < rgb.len() {
                    rgb[i * 5] = *s;
                }
            }
            let lum = luminance_of_rgb(&rgb);
            let want = reference_gray(&lum, w, h);
            assert_eq!(Gray8::from_luminance(&lum, w, h), want);
            assert_eq!(Gray8::from_rgb(&rgb, w, h), want);
        }
    }

    /// The map from codes against the map the stream made from the frame
    /// on the wire: half floats decoded, luminance, then the map.
    #[test]
    fn the_map_from_codes_equals_the_map_of_the_decoded_frame() {
        use crate::linearise::{Lineariser, Response};
        use rand::{Rng, SeedableRng};
        use rhocap_shared::radiance::{LogResponse, decode_f16_scaled};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(4);
        let responses = [
            Response::Log(LogResponse {
                min_radiance: 1e-3,
                max_radiance: 1e9,
                bits: 12,
            }),
            Response::Linear {
                bits: 12,
                black: 100,
                scale: 0.25,
            },
            Response::Linear {
                bits: 8,
                black: 0,
                scale: 3.0,
            },
        ];
        for response in &responses {
            let lin = Lineariser::new(response).unwrap();
            let top = lin.max_code();
            for channels in [1u32, 3] {
                for (w, h, lo, hi) in [
                    (64u32, 48u32, 0, top),
                    (33, 7, 90, 140),
                    (5, 5, 3, 3),
                    (16, 4, 0, u16::MAX),
                ] {
                    let n = (w * h * channels) as usize;
                    let mut codes: Vec<u16> = (0..n).map(|_| rng.random_range(lo..=hi)).collect();
                    codes[0] = lo;
                    codes[n - 1] = hi;
                    let table = lin.f16_table(&codes);
                    let values = table.rgb(&codes, channels);
                    let decoded = decode_f16_scaled(&values, table.exposure_scale);
                    let want = reference_gray(&luminance_of_rgb(&decoded), w, h);
                    let got = Gray8::from_codes(&codes, channels, &table.decoded(), w, h);
                    assert_eq!(
                        got, want,
                        "{response:?} {channels} channels {w}×{h} {lo}..={hi}"
                    );
                }
            }
        }
    }
}
