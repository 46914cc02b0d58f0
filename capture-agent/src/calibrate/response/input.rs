//! A sweep's files: the images (8- or 16-bit grayscale PNG of the
//! sensor's codes, as [`crate::calibrate::image::read_codes_png`] reads
//! them) and `exposures.csv`, one row per image:
//!
//! ```text
//! # file, exposure time in µs, gain (a factor; optional, default 1)
//! file,exposure_micros,gain
//! sweep-00.png,1000,1
//! sweep-01.png,2000,1
//! ```
//!
//! Files are relative to the list's folder. `--images DIR` reads
//! `DIR/exposures.csv`, and every PNG of the folder must be in it.
//! Large images are sampled on a regular grid of at most
//! [`MAX_SAMPLES`] pixels (plus every pixel of a reference region, on its
//! own grid), which is more than any of the fits needs.

use super::{Region, Sweep, SweepImage};
use crate::calibrate::image::{ImageError, SizeMismatch, pngs_in, read_codes_png};
use std::path::{Path, PathBuf};

/// The list `--images DIR` reads.
pub const EXPOSURES_FILE: &str = "exposures.csv";

/// Most pixels a sweep keeps of each image.
pub const MAX_SAMPLES: usize = 1 << 16;

/// One row of the list.
#[derive(Clone, Debug, PartialEq)]
pub struct ExposureEntry {
    /// Resolved against the list's folder.
    pub file: PathBuf,
    pub exposure_micros: f64,
    pub gain: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error("{}: {}{reason}", file.display(), line.map_or(String::new(), |l| format!("line {l}: ")))]
    Exposures {
        file: PathBuf,
        line: Option<usize>,
        reason: String,
    },
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error(transparent)]
    SizeMismatch(#[from] SizeMismatch),
    #[error(
        "{}: not in {}: give every image of the folder its exposure (or move it out)",
        image.display(),
        list.display()
    )]
    NotListed { image: PathBuf, list: PathBuf },
    #[error("the reference region {region} is not inside the {width}×{height} images")]
    RegionOutside {
        region: Region,
        width: u32,
        height: u32,
    },
}

fn positive(field: &str, text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{field} `{text}` is not a positive number")),
    }
}

/// The rows of an exposure list (`text`, the contents of `list`).
pub fn parse_exposures(text: &str, list: &Path) -> Result<Vec<ExposureEntry>, InputError> {
    let folder = list.parent().unwrap_or(Path::new(""));
    let err = |line: Option<usize>, reason: String| InputError::Exposures {
        file: list.to_owned(),
        line,
        reason,
    };
    let mut entries: Vec<ExposureEntry> = Vec::new();
    let mut first = true;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if std::mem::take(&mut first) && fields.get(1) == Some(&"exposure_micros") {
            continue;
        }
        let (name, micros, gain) = match fields[..] {
            [name, micros] => (name, micros, "1"),
            [name, micros, gain] => (name, micros, gain),
            _ => {
                return Err(err(
                    Some(i + 1),
                    format!("`{line}`: expected file,exposure_micros[,gain]"),
                ));
            }
        };
        let entry = ExposureEntry {
            file: folder.join(name),
            exposure_micros: positive("exposure_micros", micros)
                .map_err(|r| err(Some(i + 1), r))?,
            gain: positive("gain", gain).map_err(|r| err(Some(i + 1), r))?,
        };
        if entries.iter().any(|e| e.file == entry.file) {
            return Err(err(Some(i + 1), format!("{name} is listed twice")));
        }
        entries.push(entry);
    }
    if entries.is_empty() {
        return Err(err(None, "no images listed".into()));
    }
    Ok(entries)
}

/// The exposure list at `list`.
pub fn read_exposures(list: &Path) -> Result<Vec<ExposureEntry>, InputError> {
    let text = std::fs::read_to_string(list).map_err(|e| InputError::Exposures {
        file: list.to_owned(),
        line: None,
        reason: format!("cannot read: {e}"),
    })?;
    parse_exposures(&text, list)
}

/// `DIR/exposures.csv`, which must list every PNG of `dir`.
pub fn exposures_of_folder(dir: &Path) -> Result<Vec<ExposureEntry>, InputError> {
    let list = dir.join(EXPOSURES_FILE);
    let entries = read_exposures(&list)?;
    for png in pngs_in(dir)? {
        if !entries.iter().any(|e| e.file == png) {
            return Err(InputError::NotListed { image: png, list });
        }
    }
    Ok(entries)
}

/// The sample pixels of a `width` × `height` image: a grid of at most
/// [`MAX_SAMPLES`], and every pixel of `region` on a grid of as many.
pub fn sample_pixels(width: u32, height: u32, region: Option<Region>) -> Vec<u32> {
    let grid = |x0: u32, y0: u32, w: u32, h: u32| {
        let n = u64::from(w) * u64::from(h);
        let step = ((n as f64 / MAX_SAMPLES as f64).sqrt().ceil() as u32).max(1);
        (y0..y0 + h).step_by(step as usize).flat_map(move |y| {
            (x0..x0 + w)
                .step_by(step as usize)
                .map(move |x| y * width + x)
        })
    };
    let mut pixels: Vec<u32> = grid(0, 0, width, height).collect();
    if let Some(r) = region {
        pixels.extend(grid(r.x, r.y, r.width, r.height));
    }
    pixels.sort_unstable();
    pixels.dedup();
    pixels
}

/// The images of the list, at the sample pixels, shortest exposure first.
pub fn read_sweep(entries: &[ExposureEntry], region: Option<Region>) -> Result<Sweep, InputError> {
    let mut images = Vec::with_capacity(entries.len());
    let mut first: Option<(String, u32, u32, Vec<u32>)> = None;
    for entry in entries {
        let image = read_codes_png(&entry.file)?;
        let name = entry.file.display().to_string();
        let (first_name, width, height, pixels) = first.get_or_insert_with(|| {
            let pixels = sample_pixels(image.width, image.height, region);
            (name.clone(), image.width, image.height, pixels)
        });
        if (image.width, image.height) != (*width, *height) {
            return Err(SizeMismatch {
                image: name,
                width: image.width,
                height: image.height,
                first: first_name.clone(),
                first_width: *width,
                first_height: *height,
            }
            .into());
        }
        if let Some(r) = region
            && (u64::from(r.x) + u64::from(r.width) > u64::from(*width)
                || u64::from(r.y) + u64::from(r.height) > u64::from(*height))
        {
            return Err(InputError::RegionOutside {
                region: r,
                width: *width,
                height: *height,
            });
        }
        images.push(SweepImage {
            name,
            exposure_micros: entry.exposure_micros,
            gain: entry.gain,
            codes: pixels.iter().map(|&p| image.codes[p as usize]).collect(),
        });
    }
    let (_, width, height, pixels) = first.expect("the list has at least one image");
    images.sort_by(|a, b| a.exposure().total_cmp(&b.exposure()));
    Ok(Sweep {
        width,
        height,
        pixels,
        images,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_exposure_list_reads_and_bad_rows_are_named() {
        let list = Path::new("sweep/exposures.csv");
        let e = parse_exposures(
            "# the sweep\nfile,exposure_micros,gain\na.png, 1000\nb.png,2000,2\n",
            list,
        )
        .unwrap();
        assert_eq!(e.len(), 2);
        assert_eq!(e[0].file, Path::new("sweep/a.png"));
        assert_eq!((e[0].exposure_micros, e[0].gain), (1000.0, 1.0));
        assert_eq!((e[1].exposure_micros, e[1].gain), (2000.0, 2.0));
        let bad = |text: &str| parse_exposures(text, list).unwrap_err().to_string();
        assert_eq!(
            bad("a.png,0\n"),
            "sweep/exposures.csv: line 1: exposure_micros `0` is not a positive number"
        );
        assert_eq!(
            bad("a.png,10\nb.png,20,-1\n"),
            "sweep/exposures.csv: line 2: gain `-1` is not a positive number"
        );
        assert_eq!(
            bad("a.png\n"),
            "sweep/exposures.csv: line 1: `a.png`: expected file,exposure_micros[,gain]"
        );
        assert_eq!(
            bad("a.png,1\na.png,2\n"),
            "sweep/exposures.csv: line 2: a.png is listed twice"
        );
        assert_eq!(bad("# nothing\n"), "sweep/exposures.csv: no images listed");
    }

    #[test]
    fn samples_cover_large_images_on_a_grid_and_a_region_whole() {
        assert_eq!(sample_pixels(4, 2, None), (0..8).collect::<Vec<_>>());
        let p = sample_pixels(1024, 1024, None);
        assert!(
            p.len() <= MAX_SAMPLES && p.len() > MAX_SAMPLES / 2,
            "{}",
            p.len()
        );
        let region = Region {
            x: 101,
            y: 203,
            width: 5,
            height: 3,
        };
        let p = sample_pixels(1024, 1024, Some(region));
        for y in 203..206 {
            for x in 101..106 {
                assert!(p.binary_search(&(y * 1024 + x)).is_ok());
            }
        }
    }
}
