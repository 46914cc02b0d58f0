//! Texels of a lat-long map that the light camera did not see.
//!
//! The agent masks the part of the sphere its fisheye does not cover
//! (`EnvironmentFrameV1::valid_mask`; typically below the horizon, 45.6 %
//! of the sphere for a 95° half field). Every lighting model downstream
//! integrates the whole map, so a masked texel left at zero would be black
//! light: E too small and ρ = πL/E too large wherever the object sees that
//! part of the sphere. Instead every masked texel is filled, before any
//! light is extracted or projected, from the valid texels of its latitude
//! band (its row: sky and room light change far more with elevation than
//! with azimuth): across each gap, linearly in azimuth between the valid
//! texels on either side (the row wraps around). A band with no valid
//! texel at all takes the mean of the nearest band that has some (ties:
//! the one nearer the equator, which has more texels).
//!
//! Within a band the camera partly saw (a sector hidden by a mast) the
//! fill follows the light it saw around the gap. A whole band unseen — a
//! fisheye's blind cap below the horizon — is extrapolation, a guess at
//! the ground: on the four maps in `data/` the nearest band's radiance is
//! 0.5× (dawn) to 6.8× (studio, a softbox at the horizon) the cap's true
//! mean. Both shares of the sphere are reported
//! ([`MaskFill::masked_fraction`], [`MaskFill::extrapolated_fraction`]).

use crate::image::RgbImage;
use rhocap_shared::envmap::texel_solid_angle;

/// What [`fill_masked`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskFill {
    pub masked_texels: usize,
    /// Masked solid angle over 4π.
    pub masked_fraction: f64,
    /// Rows with no valid texel, filled from another row.
    pub rows_extrapolated: u32,
    /// Their solid angle over 4π: the part of `masked_fraction` that is
    /// extrapolation rather than a band's own mean.
    pub extrapolated_fraction: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum MaskError {
    #[error("every texel is masked (the light camera saw none of the sphere)")]
    AllMasked,
}

/// Fills the texels where `valid(col, row)` is false as the module says.
pub fn fill_masked(
    img: &mut RgbImage,
    valid: impl Fn(u32, u32) -> bool,
) -> Result<MaskFill, MaskError> {
    let (w, h) = (img.width, img.height);
    // Per row: its valid columns and their mean.
    let mut seen: Vec<Vec<u32>> = Vec::with_capacity(h as usize);
    let mut means: Vec<Option<[f64; 3]>> = Vec::with_capacity(h as usize);
    let mut masked_texels = 0;
    let mut masked_sr = 0.0;
    for row in 0..h {
        let cols: Vec<u32> = (0..w).filter(|c| valid(*c, row)).collect();
        let mut sum = [0.0f64; 3];
        for &col in &cols {
            let p = img.get(col, row);
            for c in 0..3 {
                sum[c] += f64::from(p[c]);
            }
        }
        let masked = (w as usize) - cols.len();
        masked_texels += masked;
        masked_sr += masked as f64 * texel_solid_angle(row, w, h);
        means.push((!cols.is_empty()).then(|| sum.map(|s| s / cols.len() as f64)));
        seen.push(cols);
    }
    let sphere = 4.0 * std::f64::consts::PI;
    if masked_texels == 0 {
        return Ok(MaskFill {
            masked_texels: 0,
            masked_fraction: 0.0,
            rows_extrapolated: 0,
            extrapolated_fraction: 0.0,
        });
    }
    if means.iter().all(Option::is_none) {
        return Err(MaskError::AllMasked);
    }
    let equator = (h as f64 - 1.0) / 2.0;
    let mut rows_extrapolated = 0;
    let mut extrapolated_sr = 0.0;
    for row in 0..h {
        let cols = &seen[row as usize];
        if cols.len() == w as usize {
            continue;
        }
        if !cols.is_empty() {
            // Across each gap, linear in azimuth between the valid texels
            // either side (the row wraps around).
            let source: Vec<[f32; 3]> = cols.iter().map(|&c| img.get(c, row)).collect();
            for col in (0..w).filter(|c| !valid(*c, row)) {
                let k = cols.partition_point(|c| *c < col);
                let (l, r) = ((k + cols.len() - 1) % cols.len(), k % cols.len());
                let to_left = (col + w - cols[l]) % w;
                let to_right = (cols[r] + w - col) % w;
                let t = to_left as f32 / (to_left + to_right) as f32;
                img.pixels[(row * w + col) as usize] =
                    [0, 1, 2].map(|c| source[l][c] * (1.0 - t) + source[r][c] * t);
            }
            continue;
        }
        rows_extrapolated += 1;
        extrapolated_sr += w as f64 * texel_solid_angle(row, w, h);
        let nearest = (0..h)
            .filter(|r| means[*r as usize].is_some())
            .min_by(|a, b| {
                let key = |r: u32| {
                    (
                        (r as i64 - row as i64).unsigned_abs(),
                        (r as f64 - equator).abs(),
                    )
                };
                let (ka, kb) = (key(*a), key(*b));
                ka.0.cmp(&kb.0).then(ka.1.total_cmp(&kb.1))
            })
            .expect("some row has valid texels");
        let fill = means[nearest as usize].expect("filtered").map(|v| v as f32);
        for col in 0..w {
            img.pixels[(row * w + col) as usize] = fill;
        }
    }
    Ok(MaskFill {
        masked_texels,
        masked_fraction: masked_sr / sphere,
        rows_extrapolated,
        extrapolated_fraction: extrapolated_sr / sphere,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gap_is_bridged_in_azimuth_and_an_unseen_band_takes_the_nearest_bands_mean() {
        // 8×4: rows 0 and 1 half masked, rows 2 and 3 wholly masked.
        let mut img = RgbImage::from_fn(8, 4, |c, r| [c as f32 + 10.0 * r as f32, 1.0, 0.0]);
        let valid = |c: u32, r: u32| r < 2 && c < 4;
        let fill = fill_masked(&mut img, valid).unwrap();
        assert_eq!(fill.masked_texels, 8 * 4 - 8);
        assert_eq!(fill.rows_extrapolated, 2);
        // Row 0's valid values are 0..3 at columns 0..3: column 6 lies
        // between column 3 (3 away) and column 0 (2 away, round the back),
        // column 4 next to column 3; row 1's column 7 next to its column 0.
        let close = |a: [f32; 3], b: [f32; 3]| (0..3).all(|c| (a[c] - b[c]).abs() < 1e-6);
        assert!(close(img.get(6, 0), [1.2, 1.0, 0.0]), "{:?}", img.get(6, 0));
        assert!(close(img.get(4, 0), [2.4, 1.0, 0.0]), "{:?}", img.get(4, 0));
        assert_eq!(img.get(2, 0), [2.0, 1.0, 0.0], "valid texels stay");
        assert!(
            close(img.get(7, 1), [10.6, 1.0, 0.0]),
            "{:?}",
            img.get(7, 1)
        );
        // Rows 2 and 3 have no valid texel: row 1 (mean 11.5) is the
        // nearest to both.
        assert_eq!(img.get(0, 2), [11.5, 1.0, 0.0]);
        assert_eq!(img.get(5, 3), [11.5, 1.0, 0.0]);
        // Half of the upper hemisphere and all of the lower are masked;
        // the lower is extrapolated.
        assert!((fill.masked_fraction - 0.75).abs() < 1e-12, "{fill:?}");
        assert!((fill.extrapolated_fraction - 0.5).abs() < 1e-12, "{fill:?}");
    }

    #[test]
    fn nothing_masked_changes_nothing_and_everything_masked_is_an_error() {
        let mut img = RgbImage::from_fn(4, 2, |c, _| [c as f32; 3]);
        let before = img.clone();
        let fill = fill_masked(&mut img, |_, _| true).unwrap();
        assert_eq!((fill.masked_texels, fill.masked_fraction), (0, 0.0));
        assert_eq!(img, before);
        let e = fill_masked(&mut img, |_, _| false).unwrap_err();
        assert_eq!(e, MaskError::AllMasked);
        assert!(e.to_string().contains("every texel is masked"));
    }

    #[test]
    fn a_masked_cap_below_the_horizon_is_its_solid_angle() {
        // Rows whose centre is below the equator: the lower hemisphere.
        let (w, h) = (64, 32);
        let mut img = RgbImage::from_fn(w, h, |_, _| [1.0; 3]);
        let fill = fill_masked(&mut img, |_, r| r < h / 2).unwrap();
        assert!((fill.masked_fraction - 0.5).abs() < 1e-12, "{fill:?}");
        assert_eq!(fill.masked_fraction, fill.extrapolated_fraction);
        assert!(img.pixels.iter().all(|p| *p == [1.0; 3]));
    }
}
