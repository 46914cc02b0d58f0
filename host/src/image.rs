//! In-memory linear images and their EXR files.
//!
//! Every radiance image in the host (observation frames, environment maps,
//! atlases) is an [`RgbImage`] or [`RgbaImage`] of `f32`, row 0 at the top.
//! File I/O lives here and in `ingest`/`output`, never in `recon`.
//!
//! Reading an EXR reads its header first: the size it declares is checked
//! against [`MAX_IMAGE_SIDE`] and [`MAX_IMAGE_PIXELS`] (and against what the
//! caller expects, [`RgbaImage::read_exr_checked`]) before any pixel memory is
//! allocated, so a 250-byte file declaring 60000² pixels is an error, not an
//! abort.

use std::io::{Seek, SeekFrom};
use std::path::{Path, PathBuf};

pub use rhocap_shared::camera::{MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE};

/// Errors reading or writing an image file; always names the file.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{path}: cannot read EXR: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: exr::error::Error,
    },
    #[error("{path}: not a regular file")]
    NotAFile { path: PathBuf },
    /// The size the header declares is too large, or not what the caller
    /// expects; found before any pixel is read.
    #[error("{path}: {reason}")]
    Size { path: PathBuf, reason: String },
    #[error("{path}: cannot write EXR: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: exr::error::Error,
    },
}

/// Whether a `width`×`height` image is within the caps every image the host
/// reads or receives keeps to ([`MAX_IMAGE_SIDE`] per side, [`MAX_IMAGE_PIXELS`]
/// in all); the error completes "W×H is …".
pub fn check_size(width: usize, height: usize) -> Result<(), String> {
    if width.max(height) > MAX_IMAGE_SIDE as usize
        || (width as u64).saturating_mul(height as u64) > MAX_IMAGE_PIXELS
    {
        return Err(format!(
            "more than an image may have ({MAX_IMAGE_SIDE} per side, {MAX_IMAGE_PIXELS} in all)"
        ));
    }
    Ok(())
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
        let (taps, tx, ty) = self.bilinear_taps(x, y);
        Self::blend(taps, tx, ty)
    }

    /// As [`RgbImage::sample_bilinear`], or None where any of the four taps
    /// is NaN, infinite or negative (a bad pixel must not leak into its
    /// neighbours' samples).
    pub fn sample_bilinear_valid(&self, x: f64, y: f64) -> Option<[f32; 3]> {
        let (taps, tx, ty) = self.bilinear_taps(x, y);
        taps.iter()
            .all(|p| p.iter().all(|v| v.is_finite() && *v >= 0.0))
            .then(|| Self::blend(taps, tx, ty))
    }

    /// The four pixels a bilinear sample at (x, y) reads (top left, top
    /// right, bottom left, bottom right) and its weights along x and y.
    fn bilinear_taps(&self, x: f64, y: f64) -> ([[f32; 3]; 4], f32, f32) {
        let fx = (x - 0.5).clamp(0.0, self.width as f64 - 1.0);
        let fy = (y - 0.5).clamp(0.0, self.height as f64 - 1.0);
        // Non-negative: the cast is the floor (without baseline x86-64's
        // call of libm's floor).
        let (x0, y0) = (fx as u32, fy as u32);
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let tx = (fx - x0 as f64) as f32;
        let ty = (fy - y0 as f64) as f32;
        (
            [
                self.get(x0, y0),
                self.get(x1, y0),
                self.get(x0, y1),
                self.get(x1, y1),
            ],
            tx,
            ty,
        )
    }

    fn blend([a, b, c, d]: [[f32; 3]; 4], tx: f32, ty: f32) -> [f32; 3] {
        let mut out = [0.0; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * tx;
            let bottom = c[k] + (d[k] - c[k]) * tx;
            out[k] = top + (bottom - top) * ty;
        }
        out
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
        Self::read_exr_checked(path, |_, _| Ok(()))
    }

    /// As [`RgbaImage::read_exr_checked`], without the alpha channel.
    pub fn read_exr_checked(
        path: &Path,
        check: impl FnOnce(u32, u32) -> Result<(), String>,
    ) -> Result<Self, ImageError> {
        let rgba = RgbaImage::read_exr_checked(path, check)?;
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
        Self::read_exr_checked(path, |_, _| Ok(()))
    }

    /// Reads the first RGB(A) layer, after checking from the header alone
    /// that its size is within [`MAX_IMAGE_SIDE`] and [`MAX_IMAGE_PIXELS`] and
    /// passes `check` (width, height; its `Err` is the reason in
    /// [`ImageError::Size`]). Nothing is allocated from a size that fails.
    pub fn read_exr_checked(
        path: &Path,
        check: impl FnOnce(u32, u32) -> Result<(), String>,
    ) -> Result<Self, ImageError> {
        use exr::prelude::{ReadChannels, ReadLayers};
        let read_err = |source: exr::error::Error| ImageError::Read {
            path: path.to_owned(),
            source,
        };
        let size_err = |reason: String| ImageError::Size {
            path: path.to_owned(),
            reason,
        };
        // Before opening: opening a FIFO would block, a device never ends.
        if !std::fs::metadata(path)
            .map_err(|e| read_err(e.into()))?
            .is_file()
        {
            return Err(ImageError::NotAFile {
                path: path.to_owned(),
            });
        }
        let file = std::fs::File::open(path).map_err(|e| read_err(e.into()))?;
        let mut reader = std::io::BufReader::new(file);
        let meta = exr::meta::MetaData::read_from_buffered(&mut reader, false).map_err(read_err)?;
        for header in &meta.headers {
            let (w, h) = (header.layer_size.width(), header.layer_size.height());
            check_size(w, h)
                .map_err(|e| size_err(format!("the header declares {w}x{h} pixels, {e}")))?;
        }
        // The layer `first_valid_layer` reads: the first with R, G and B.
        let has = |header: &exr::meta::header::Header, name: &str| {
            header.channels.list.iter().any(|c| c.name.eq(name))
        };
        let (width, height) = meta
            .headers
            .iter()
            .find(|h| has(h, "R") && has(h, "G") && has(h, "B"))
            .map(|h| (h.layer_size.width() as u32, h.layer_size.height() as u32))
            .ok_or_else(|| size_err("no layer has R, G and B channels".to_owned()))?;
        check(width, height).map_err(size_err)?;
        reader
            .seek(SeekFrom::Start(0))
            .map_err(|e| read_err(e.into()))?;
        let image = exr::prelude::read()
            .no_deep_data()
            .largest_resolution_level()
            .rgba_channels(
                |resolution, _| {
                    let (w, h) = (resolution.width(), resolution.height());
                    // Only what was checked is allocated (the file could
                    // have changed since).
                    if (w, h) == (width as usize, height as usize) {
                        Self::new(width, height)
                    } else {
                        Self {
                            width: 0,
                            height: 0,
                            pixels: Vec::new(),
                        }
                    }
                },
                |img: &mut Self,
                 pos: exr::math::Vec2<usize>,
                 (r, g, b, a): (f32, f32, f32, f32)| {
                    let i = pos.y() * img.width as usize + pos.x();
                    if let Some(p) = img.pixels.get_mut(i) {
                        *p = [r, g, b, a];
                    }
                },
            )
            .first_valid_layer()
            .all_attributes()
            .from_buffered(reader)
            .map_err(read_err)?;
        let image = image.layer_data.channel_data.pixels;
        if (image.width, image.height) != (width, height) {
            return Err(size_err(format!(
                "the layer read is not the {width}x{height} one its header declares"
            )));
        }
        Ok(image)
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
pub(crate) mod tests {
    use super::*;

    /// A valid sample is the plain bilinear one, bit for bit; a sample
    /// that reads a NaN, infinite or negative pixel (at the border too,
    /// where taps clamp) is None, and its neighbours' samples are not.
    #[test]
    fn a_bad_pixel_spoils_only_the_samples_that_read_it() {
        for bad in [f32::NAN, f32::INFINITY, -1e-3] {
            let img = RgbImage::from_fn(5, 4, |c, r| {
                if (c, r) == (4, 1) {
                    [0.5, bad, 0.5]
                } else {
                    [c as f32 + 0.25 * r as f32, 1.0, 2.0]
                }
            });
            for (x, y, reads_bad) in [
                (1.2, 1.7, false),
                (4.3, 1.6, true),
                (4.9, 1.5, true),
                (3.7, 2.4, true),
                (3.4, 2.6, false),
                (4.7, 3.9, false),
                (0.0, 0.0, false),
            ] {
                let got = img.sample_bilinear_valid(x, y);
                if reads_bad {
                    assert_eq!(got, None, "({x}, {y}) under {bad}");
                } else {
                    assert_eq!(got, Some(img.sample_bilinear(x, y)), "({x}, {y})");
                }
            }
        }
    }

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

    /// A real EXR of 1×1 pixel whose header is patched to declare `width`×`height`
    /// (its dataWindow): a few hundred bytes that would ask for gigabytes.
    pub(crate) fn write_exr_declaring(path: &Path, width: u32, height: u32) {
        RgbImage::new(1, 1).write_exr(path).unwrap();
        let mut bytes = std::fs::read(path).unwrap();
        let key = b"dataWindow\0box2i\0";
        let at = bytes
            .windows(key.len())
            .position(|w| w == key)
            .expect("an EXR header has a dataWindow")
            + key.len()
            + 4; // the attribute's size
        // xMin, yMin, xMax, yMax (inclusive), little-endian i32.
        for (k, v) in [0i32, 0, width as i32 - 1, height as i32 - 1]
            .iter()
            .enumerate()
        {
            bytes[at + 4 * k..at + 4 * k + 4].copy_from_slice(&v.to_le_bytes());
        }
        std::fs::write(path, bytes).unwrap();
    }

    /// The tester's EXRs (a header declaring a huge size, no pixels), and
    /// what a caller's size check refuses: errors naming the file, before
    /// anything is allocated.
    #[test]
    fn the_header_is_checked_before_any_pixel_is_allocated() {
        fn check(width: u32, height: u32, expect: &str) {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("huge.exr");
            write_exr_declaring(&path, width, height);
            assert!(std::fs::metadata(&path).unwrap().len() < 1000);
            let camera = |w: u32, h: u32| {
                if (w, h) == (4, 3) {
                    Ok(())
                } else {
                    Err(format!("image is {w}x{h}, but the camera is 4x3"))
                }
            };
            let got = match RgbImage::read_exr_checked(&path, camera) {
                Ok(img) => format!("ok {}x{}", img.width, img.height),
                Err(e) => e.to_string(),
            };
            assert_eq!(
                got.replace(&dir.path().display().to_string(), "$DIR"),
                expect
            );
        }
        let cap = "more than an image may have (16384 per side, 134217728 in all)";
        for (w, h) in [
            (30000, 30000),
            (60000, 60000),
            (1_000_000_000, 1),
            (16385, 1),
        ] {
            check(
                w,
                h,
                &format!("$DIR/huge.exr: the header declares {w}x{h} pixels, {cap}"),
            );
        }
        check(
            16384,
            8192,
            "$DIR/huge.exr: image is 16384x8192, but the camera is 4x3",
        );
        check(8, 4, "$DIR/huge.exr: image is 8x4, but the camera is 4x3");
        // Within the caps and as expected: the header passes, the missing
        // pixels are then exr's error.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("short.exr");
        write_exr_declaring(&path, 4, 3);
        let e = RgbImage::read_exr_checked(&path, |_, _| Ok(())).unwrap_err();
        assert!(matches!(e, ImageError::Read { .. }), "{e}");
    }

    #[cfg(unix)]
    #[test]
    fn a_device_is_not_an_image() {
        let e = RgbaImage::read_exr(Path::new("/dev/zero")).unwrap_err();
        assert_eq!(e.to_string(), "/dev/zero: not a regular file");
    }

    #[test]
    fn bilinear_hits_pixel_centres_exactly() {
        let img = RgbImage::from_fn(4, 4, |c, r| [c as f32, r as f32, 0.0]);
        assert_eq!(img.sample_bilinear(2.5, 1.5), [2.0, 1.0, 0.0]);
        assert_eq!(img.sample_bilinear(3.0, 1.5), [2.5, 1.0, 0.0]);
    }
}
