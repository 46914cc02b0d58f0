//! AprilTag detection (the C reference library) on an 8-bit view of a
//! linear radiance frame.
//!
//! The detector wants an 8-bit grey image with contrast. HDR frames span
//! decades, so luminance is mapped logarithmically between its 1st and
//! 99.5th percentiles (a histogram of log₂ read from the floats' bits, and
//! a lookup per pixel): tag edges keep their contrast whether the table is
//! in shade or in sun.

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

fn log_bin(v: f32) -> Option<usize> {
    // Positive and finite only: the sign bit and exponent 255 fall out.
    (v > 0.0 && v.is_finite()).then(|| (v.to_bits() >> (23 - MANTISSA_BITS)) as usize)
}

impl Gray8 {
    /// Luminance (linear, any scale) → 8 bits, logarithmically between its
    /// 1st and 99.5th percentiles. Non-finite and non-positive values are
    /// black; an image without two distinct levels is all mid-grey.
    pub fn from_luminance(luminance: &[f32], width: u32, height: u32) -> Self {
        assert_eq!(luminance.len(), (width * height) as usize);
        let mut histogram = vec![0u32; BINS];
        let mut valid = 0u32;
        for &v in luminance {
            if let Some(b) = log_bin(v) {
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
            // One lookup per pixel: bin → grey level.
            let scale = 255.0 / (hi - lo) as f32;
            let table: Vec<u8> = (0..BINS)
                .map(|b| ((b as f32 - lo as f32) * scale).clamp(0.0, 255.0) as u8)
                .collect();
            luminance
                .iter()
                .map(|&v| match log_bin(v) {
                    Some(b) => table[b],
                    None if v == f32::INFINITY => 255,
                    None => 0,
                })
                .collect()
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
        .map(|p| 0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2])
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
}
