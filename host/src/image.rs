//! In-memory linear images and their EXR files.
//!
//! Every radiance image in the host (observation frames, environment maps,
//! atlases) is an [`RgbImage`] or [`RgbaImage`] of `f32`, row 0 at the top.
//! File I/O lives here and in `ingest`/`output`, never in `recon`.

use std::path::{Path, PathBuf};

/// Errors reading or writing an image file; always names the file.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{path}: cannot read EXR: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: exr::error::Error,
    },
    #[error("{path}: cannot write EXR: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: exr::error::Error,
    },
}

/// A linear RGB image, row-major, row 0 at the top.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<[f32; 3]>,
}

/// A linear RGBA image, row-major, row 0 at the top.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbaImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<[f32; 4]>,
}

impl RgbImage {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            pixels: vec![[0.0; 3]; width as usize * height as usize],
        }
    }

    pub fn from_fn(width: u32, height: u32, mut f: impl FnMut(u32, u32) -> [f32; 3]) -> Self {
        let mut pixels = Vec::with_capacity(width as usize * height as usize);
        for row in 0..height {
            for col in 0..width {
                pixels.push(f(col, row));
            }
        }
        Self {
            width,
            height,
            pixels,
        }
    }

    #[inline]
    pub fn get(&self, col: u32, row: u32) -> [f32; 3] {
        self.pixels[row as usize * self.width as usize + col as usize]
    }

    /// Bilinear sample at continuous pixel coordinates (pixel centres at
    /// i + 0.5), clamped to the border.
    pub fn sample_bilinear(&self, x: f64, y: f64) -> [f32; 3] {
        let fx = (x - 0.5).clamp(0.0, self.width as f64 - 1.0);
        let fy = (y - 0.5).clamp(0.0, self.height as f64 - 1.0);
        let x0 = fx.floor() as u32;
        let y0 = fy.floor() as u32;
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let tx = (fx - x0 as f64) as f32;
        let ty = (fy - y0 as f64) as f32;
        let (a, b, c, d) = (
            self.get(x0, y0),
            self.get(x1, y0),
            self.get(x0, y1),
            self.get(x1, y1),
        );
        let mut out = [0.0; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * tx;
            let bottom = c[k] + (d[k] - c[k]) * tx;
            out[k] = top + (bottom - top) * ty;
        }
        out
    }

    /// As [`RgbImage::sample_bilinear`], or None where any of the four taps
    /// is NaN, infinite or negative (a bad pixel must not leak into its
    /// neighbours' samples).
    pub fn sample_bilinear_valid(&self, x: f64, y: f64) -> Option<[f32; 3]> {
        let fx = (x - 0.5).clamp(0.0, self.width as f64 - 1.0);
        let fy = (y - 0.5).clamp(0.0, self.height as f64 - 1.0);
        let x0 = fx.floor() as u32;
        let y0 = fy.floor() as u32;
        for (c, r) in [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)] {
            let p = self.get(c.min(self.width - 1), r.min(self.height - 1));
            if !p.iter().all(|v| v.is_finite() && *v >= 0.0) {
                return None;
            }
        }
        Some(self.sample_bilinear(x, y))
    }

    /// First pixel that is NaN, infinite or negative, as (col, row, value).
    pub fn first_invalid_pixel(&self) -> Option<(u32, u32, f32)> {
        self.pixels.iter().enumerate().find_map(|(i, p)| {
            p.iter()
                .find(|v| !v.is_finite() || **v < 0.0)
                .map(|v| ((i as u32) % self.width, (i as u32) / self.width, *v))
        })
    }

    pub fn read_exr(path: &Path) -> Result<Self, ImageError> {
        let rgba = RgbaImage::read_exr(path)?;
        Ok(Self {
            width: rgba.width,
            height: rgba.height,
            pixels: rgba.pixels.iter().map(|p| [p[0], p[1], p[2]]).collect(),
        })
    }

    pub fn write_exr(&self, path: &Path) -> Result<(), ImageError> {
        exr::prelude::write_rgb_file(path, self.width as usize, self.height as usize, |x, y| {
            let p = self.get(x as u32, y as u32);
            (p[0], p[1], p[2])
        })
        .map_err(|source| ImageError::Write {
            path: path.to_owned(),
            source,
        })
    }
}

impl RgbaImage {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            pixels: vec![[0.0; 4]; width as usize * height as usize],
        }
    }

    #[inline]
    pub fn get(&self, col: u32, row: u32) -> [f32; 4] {
        self.pixels[row as usize * self.width as usize + col as usize]
    }

    /// Reads the first RGB(A) layer; a missing alpha channel reads as 1.
    pub fn read_exr(path: &Path) -> Result<Self, ImageError> {
        use exr::prelude::{ReadChannels, ReadLayers};
        let image = exr::prelude::read()
            .no_deep_data()
            .largest_resolution_level()
            .rgba_channels(
                |resolution, _| Self::new(resolution.width() as u32, resolution.height() as u32),
                |img: &mut Self,
                 pos: exr::math::Vec2<usize>,
                 (r, g, b, a): (f32, f32, f32, f32)| {
                    let i = pos.y() * img.width as usize + pos.x();
                    img.pixels[i] = [r, g, b, a];
                },
            )
            .first_valid_layer()
            .all_attributes()
            .from_file(path)
            .map_err(|source| ImageError::Read {
                path: path.to_owned(),
                source,
            })?;
        Ok(image.layer_data.channel_data.pixels)
    }

    pub fn write_exr(&self, path: &Path) -> Result<(), ImageError> {
        exr::prelude::write_rgba_file(path, self.width as usize, self.height as usize, |x, y| {
            let p = self.get(x as u32, y as u32);
            (p[0], p[1], p[2], p[3])
        })
        .map_err(|source| ImageError::Write {
            path: path.to_owned(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exr_round_trip_keeps_f32_values_and_layout() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.exr");
        let img = RgbImage::from_fn(5, 3, |c, r| [c as f32, r as f32, 1e9 + c as f32 * 1e3]);
        img.write_exr(&path).unwrap();
        let back = RgbImage::read_exr(&path).unwrap();
        assert_eq!(back, img);
        let rgba = RgbaImage::read_exr(&path).unwrap();
        assert_eq!(rgba.get(4, 2), [4.0, 2.0, 1e9 + 4e3, 1.0]);
    }

    #[test]
    fn missing_file_error_names_the_file() {
        let err = RgbImage::read_exr(Path::new("/nonexistent/x.exr")).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/x.exr"), "{err}");
    }

    #[test]
    fn bilinear_hits_pixel_centres_exactly() {
        let img = RgbImage::from_fn(4, 4, |c, r| [c as f32, r as f32, 0.0]);
        assert_eq!(img.sample_bilinear(2.5, 1.5), [2.0, 1.0, 0.0]);
        assert_eq!(img.sample_bilinear(3.0, 1.5), [2.5, 1.0, 0.0]);
    }
}
