//! Calibration images: 8- or 16-bit grayscale PNG files, as the detector's
//! 8-bit grey ([`read_gray_png`]) or as the sensor's codes
//! ([`read_codes_png`]).
//!
//! 8-bit images go to the detector as they are. 16-bit images (a linear
//! sensor's codes, often 10 or 12 bits in 16) are stretched linearly
//! between their 0.5th and 99.5th percentiles: linearly, not through the
//! stream's logarithmic map, because a nonlinear map moves a blurred
//! edge's mid-level, and the corners are what the calibration measures.

use crate::pose::detect::Gray8;
use rhocap_shared::camera::{MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE};
use std::path::{Path, PathBuf};

/// An image of a set whose size differs from the set's first image's.
#[derive(Debug, thiserror::Error)]
#[error("{image}: {width}×{height}, but {first} is {first_width}×{first_height}")]
pub struct SizeMismatch {
    pub image: String,
    pub width: u32,
    pub height: u32,
    pub first: String,
    pub first_width: u32,
    pub first_height: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{path}: cannot read: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: not a readable PNG: {error}")]
    Decode {
        path: PathBuf,
        error: png::DecodingError,
    },
    #[error(
        "{path}: a {color:?} PNG of {bits} bits; calibration images are 8- or 16-bit grayscale"
    )]
    Format {
        path: PathBuf,
        color: png::ColorType,
        bits: u8,
    },
    #[error(
        "{path}: {width}×{height} is too large (at most {MAX_IMAGE_SIDE} per side and \
         {MAX_IMAGE_PIXELS} pixels)"
    )]
    TooLarge {
        path: PathBuf,
        width: u32,
        height: u32,
    },
    #[error("{path}: no PNG files (*.png) in the folder")]
    EmptyFolder { path: PathBuf },
}

/// A grayscale image's codes as the file holds them: 8-bit samples as
/// 0–255, 16-bit ones as 0–65535 (a 12-bit sensor's codes in 16 bits are
/// read as they were written, not shifted).
#[derive(Clone, Debug, PartialEq)]
pub struct CodeImage {
    pub width: u32,
    pub height: u32,
    /// 8 or 16.
    pub bits: u8,
    /// Row-major, row 0 at the top.
    pub codes: Vec<u16>,
}

/// The image's codes (an exposure sweep's image for `calibrate response`).
pub fn read_codes_png(path: &Path) -> Result<CodeImage, ImageError> {
    let file = std::fs::File::open(path).map_err(|error| ImageError::Read {
        path: path.to_owned(),
        error,
    })?;
    let decode = |error| ImageError::Decode {
        path: path.to_owned(),
        error,
    };
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    // Grey of 1, 2 or 4 bits becomes 8; 16 stays 16.
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(decode)?;
    let (width, height) = (reader.info().width, reader.info().height);
    if width > MAX_IMAGE_SIDE
        || height > MAX_IMAGE_SIDE
        || u64::from(width) * u64::from(height) > MAX_IMAGE_PIXELS
    {
        return Err(ImageError::TooLarge {
            path: path.to_owned(),
            width,
            height,
        });
    }
    let (color, depth) = reader.output_color_type();
    if color != png::ColorType::Grayscale {
        return Err(ImageError::Format {
            path: path.to_owned(),
            color: reader.info().color_type,
            bits: reader.info().bit_depth as u8,
        });
    }
    let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let info = reader.next_frame(&mut buf).map_err(decode)?;
    buf.truncate(info.buffer_size());
    let (bits, codes) = match depth {
        png::BitDepth::Sixteen => (
            16,
            buf.chunks_exact(2)
                .map(|b| u16::from_be_bytes([b[0], b[1]]))
                .collect(),
        ),
        _ => (8, buf.iter().map(|&b| u16::from(b)).collect()),
    };
    Ok(CodeImage {
        width,
        height,
        bits,
        codes,
    })
}

/// The image, as the detector's 8-bit grey.
pub fn read_gray_png(path: &Path) -> Result<Gray8, ImageError> {
    let image = read_codes_png(path)?;
    let pixels = match image.bits {
        16 => stretch16(&image.codes),
        _ => image.codes.iter().map(|&c| c as u8).collect(),
    };
    Ok(Gray8 {
        width: image.width,
        height: image.height,
        pixels,
    })
}

/// 16-bit codes → 8 bits, linear between the 0.5th and 99.5th percentiles.
fn stretch16(codes: &[u16]) -> Vec<u8> {
    let mut histogram = vec![0u32; 1 << 16];
    for &c in codes {
        histogram[c as usize] += 1;
    }
    let percentile = |q: f64| -> usize {
        let target = (q * codes.len() as f64) as u64;
        let mut seen = 0u64;
        for (c, &n) in histogram.iter().enumerate() {
            seen += u64::from(n);
            if seen > target {
                return c;
            }
        }
        u16::MAX as usize
    };
    let (lo, hi) = (percentile(0.005) as f64, percentile(0.995) as f64);
    if hi <= lo {
        return vec![128; codes.len()];
    }
    let scale = 255.0 / (hi - lo);
    codes
        .iter()
        .map(|&c| ((f64::from(c) - lo) * scale).round().clamp(0.0, 255.0) as u8)
        .collect()
}

/// Writes a grayscale PNG, 16-bit or 8-bit (samples above 255 clamped):
/// synthetic calibration images, tests.
pub fn write_gray_png(
    path: &Path,
    width: u32,
    height: u32,
    samples: &[u16],
    sixteen_bits: bool,
) -> std::io::Result<()> {
    assert_eq!(samples.len(), (width * height) as usize);
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut enc = png::Encoder::new(file, width, height);
    enc.set_color(png::ColorType::Grayscale);
    let bytes: Vec<u8> = if sixteen_bits {
        enc.set_depth(png::BitDepth::Sixteen);
        samples.iter().flat_map(|s| s.to_be_bytes()).collect()
    } else {
        enc.set_depth(png::BitDepth::Eight);
        samples.iter().map(|&s| s.min(255) as u8).collect()
    };
    let mut w = enc.write_header().map_err(std::io::Error::other)?;
    w.write_image_data(&bytes).map_err(std::io::Error::other)?;
    w.finish().map_err(std::io::Error::other)
}

/// The PNG files of a folder, by name.
pub fn pngs_in(dir: &Path) -> Result<Vec<PathBuf>, ImageError> {
    let read = |error| ImageError::Read {
        path: dir.to_owned(),
        error,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(read)? {
        let path = entry.map_err(read)?.path();
        let png = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("png"));
        if png && path.is_file() {
            files.push(path);
        }
    }
    if files.is_empty() {
        return Err(ImageError::EmptyFolder {
            path: dir.to_owned(),
        });
    }
    files.sort();
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_pngs_of_8_and_16_bits_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let p8 = dir.path().join("a.png");
        let samples: Vec<u16> = (0..12).map(|i| i * 20).collect();
        write_gray_png(&p8, 4, 3, &samples, false).unwrap();
        let g = read_gray_png(&p8).unwrap();
        assert_eq!((g.width, g.height), (4, 3));
        assert_eq!(
            g.pixels,
            samples.iter().map(|&s| s as u8).collect::<Vec<_>>()
        );
        // 12-bit codes in 16: stretched linearly over 0..255.
        let p16 = dir.path().join("b.png");
        let codes: Vec<u16> = (0..1000).map(|i| 100 + 4 * i).collect();
        write_gray_png(&p16, 100, 10, &codes, true).unwrap();
        let g = read_gray_png(&p16).unwrap();
        assert_eq!(g.pixels[0], 0);
        assert_eq!(g.pixels[999], 255);
        assert!((g.pixels[500] as i32 - 128).abs() <= 2, "{}", g.pixels[500]);
        // As codes: exactly what was written.
        let c = read_codes_png(&p16).unwrap();
        assert_eq!((c.width, c.height, c.bits), (100, 10, 16));
        assert_eq!(c.codes, codes);
        assert_eq!(read_codes_png(&p8).unwrap().codes, samples);
    }

    #[test]
    fn bad_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.png");
        let e = read_gray_png(&missing).unwrap_err();
        assert!(matches!(e, ImageError::Read { .. }), "{e}");
        assert!(e.to_string().contains("missing.png: cannot read"), "{e}");
        let junk = dir.path().join("junk.png");
        std::fs::write(&junk, b"not a png").unwrap();
        let e = read_gray_png(&junk).unwrap_err();
        assert!(
            e.to_string().contains("junk.png: not a readable PNG"),
            "{e}"
        );
        let rgb = dir.path().join("rgb.png");
        let file = std::fs::File::create(&rgb).unwrap();
        let mut enc = png::Encoder::new(file, 1, 1);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()
            .unwrap()
            .write_image_data(&[1, 2, 3])
            .unwrap();
        let e = read_gray_png(&rgb).unwrap_err();
        assert!(
            e.to_string().contains("rgb.png: a Rgb PNG of 8 bits"),
            "{e}"
        );
        let e = pngs_in(dir.path().join("nothing").as_path()).unwrap_err();
        assert!(e.to_string().contains("nothing: cannot read"), "{e}");
        let empty = tempfile::tempdir().unwrap();
        let e = pngs_in(empty.path()).unwrap_err();
        assert!(e.to_string().contains("no PNG files"), "{e}");
    }
}
