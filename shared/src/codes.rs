//! Observation frames as sensor codes (protocol 4; the planar form 5): the wire's compact form.
//!
//! A 12-bit sensor's codes are a quarter of the RGB half floats they become,
//! and differences between neighbouring codes compress far better than the
//! codes or the floats (measured in `rhocap-agent bench`'s wire budget). So
//! the agent sends, per frame, the codes of the region the object can
//! project into, row-delta filtered, zigzag-folded, split into byte planes
//! and compressed ([`planar_encode`]); the sensor's response
//! (radiance per code) travels once, in [`crate::wire::SensorResponseV1`];
//! the host linearises.
//!
//! This module holds what both ends must agree on bit for bit: the region,
//! the filters and their inverses, and the checks a received frame
//! passes before anything is allocated from it. Compression itself (zstd)
//! lives in the agent and the host, which have `std`.

use alloc::vec::Vec;

/// A rectangle of pixels: columns `x..x + width`, rows `y..y + height`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PixelRegion {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl PixelRegion {
    /// The whole `width`×`height` image.
    pub fn whole(width: u32, height: u32) -> Self {
        Self {
            x: 0,
            y: 0,
            width,
            height,
        }
    }

    /// Whether it is non-empty and lies inside a `width`×`height` image.
    pub fn fits(&self, width: u32, height: u32) -> bool {
        self.width > 0
            && self.height > 0
            && self.x.checked_add(self.width).is_some_and(|e| e <= width)
            && self.y.checked_add(self.height).is_some_and(|e| e <= height)
    }

    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Whether the pixel centre (col + ½, row + ½) of `(col, row)` lies inside.
    pub fn contains(&self, col: u32, row: u32) -> bool {
        col >= self.x && row >= self.y && col - self.x < self.width && row - self.y < self.height
    }
}

/// Replaces each code by its difference (wrapping) from the same channel of
/// the pixel to its left; the first pixel of each row keeps its codes.
/// `codes` is row-major with `row_values` values (pixels × channels) a row.
pub fn row_delta_encode(codes: &mut [u16], row_values: usize, channels: usize) {
    if row_values == 0 || channels == 0 {
        return;
    }
    for row in codes.chunks_mut(row_values) {
        for i in (channels..row.len()).rev() {
            row[i] = row[i].wrapping_sub(row[i - channels]);
        }
    }
}

/// Inverse of [`row_delta_encode`].
pub fn row_delta_decode(codes: &mut [u16], row_values: usize, channels: usize) {
    if row_values == 0 || channels == 0 {
        return;
    }
    for row in codes.chunks_mut(row_values) {
        for i in channels..row.len() {
            row[i] = row[i].wrapping_add(row[i - channels]);
        }
    }
}

/// A wrapping difference read as signed and folded so that small ones of
/// either sign are small values (0, −1, 1, −2 … → 0, 1, 2, 3 …): the high
/// byte of a smooth image's differences is then mostly 0, not 0 or 255.
pub fn zigzag(difference: u16) -> u16 {
    let s = difference as i16;
    ((s << 1) ^ (s >> 15)) as u16
}

/// Inverse of [`zigzag`].
pub fn unzigzag(folded: u16) -> u16 {
    (folded >> 1) ^ (folded & 1).wrapping_neg()
}

/// The planar form of `CodesV1::PlanarZstd` (protocol 5), before zstd:
/// [`row_delta_encode`], then [`zigzag`], then every value's low byte
/// followed by every value's high byte. On a noisy 12-bit frame zstd makes
/// a fifth fewer bytes of it than of the interleaved row deltas, in a fifth
/// of the time (`rhocap-agent bench`): the high bytes become long runs.
/// `codes` is left row-delta filtered.
pub fn planar_encode(codes: &mut [u16], row_values: usize, channels: usize) -> Vec<u8> {
    row_delta_encode(codes, row_values, channels);
    let n = codes.len();
    let mut out = alloc::vec![0u8; 2 * n];
    let (low, high) = out.split_at_mut(n);
    for ((c, l), h) in codes.iter().zip(low).zip(high) {
        let z = zigzag(*c);
        *l = z as u8;
        *h = (z >> 8) as u8;
    }
    out
}

/// Inverse of [`planar_encode`]; `None` for an odd length.
pub fn planar_decode(bytes: &[u8], row_values: usize, channels: usize) -> Option<Vec<u16>> {
    if !bytes.len().is_multiple_of(2) {
        return None;
    }
    let (low, high) = bytes.split_at(bytes.len() / 2);
    let mut codes: Vec<u16> = low
        .iter()
        .zip(high)
        .map(|(&l, &h)| unzigzag(u16::from_le_bytes([l, h])))
        .collect();
    row_delta_decode(&mut codes, row_values, channels);
    Some(codes)
}

/// Codes as little-endian bytes, as the wire's `CodesV1` carries them.
pub fn codes_to_le_bytes(codes: &[u16]) -> Vec<u8> {
    codes.iter().flat_map(|c| c.to_le_bytes()).collect()
}

/// Inverse of [`codes_to_le_bytes`]; `None` for an odd length.
pub fn codes_from_le_bytes(bytes: &[u8]) -> Option<Vec<u16>> {
    bytes.len().is_multiple_of(2).then(|| {
        bytes
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect()
    })
}

/// The largest response table a frame of codes may refer to (16-bit codes).
pub const MAX_RESPONSE_ENTRIES: usize = 1 << 16;

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec;

    /// 105 codes of every bit pattern (xorshift from `seed`): 7 × 5 pixels of 3 channels.
    fn any_codes(mut state: u64) -> Vec<u16> {
        (0..3 * 7 * 5)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                state as u16
            })
            .collect()
    }

    #[test]
    fn row_deltas_round_trip_for_any_codes_mono_and_rgb() {
        let codes = any_codes(0x2545_f491_4f6c_dd1d);
        for (row_values, channels) in [(7, 1), (21, 3), (1, 1), (105, 3)] {
            let mut c = codes.clone();
            row_delta_encode(&mut c, row_values, channels);
            // A row of one pixel has nothing to its left.
            assert_eq!(
                c == codes,
                row_values == channels,
                "{row_values} {channels}"
            );
            row_delta_decode(&mut c, row_values, channels);
            assert_eq!(c, codes, "{row_values} {channels}");
        }
    }

    #[test]
    fn the_planar_form_round_trips_and_folds_small_differences_to_small_values() {
        for d in [0u16, 1, 2, 100, 0x7fff, 0x8000, u16::MAX, u16::MAX - 1] {
            assert_eq!(unzigzag(zigzag(d)), d, "{d}");
        }
        assert_eq!(
            [0u16, u16::MAX, 1, u16::MAX - 1, 2].map(zigzag),
            [0, 1, 2, 3, 4],
            "0, −1, 1, −2, 2"
        );
        let codes = any_codes(0x9e37_79b9_7f4a_7c15);
        for (row_values, channels) in [(7, 1), (21, 3), (1, 1), (105, 3)] {
            let bytes = planar_encode(&mut codes.clone(), row_values, channels);
            assert_eq!(bytes.len(), 2 * codes.len());
            assert_eq!(
                planar_decode(&bytes, row_values, channels),
                Some(codes.clone())
            );
        }
        // A smooth mono row: first code 1000, then steps of +1 and −1.
        let bytes = planar_encode(&mut [1000, 1001, 1000, 1001], 4, 1);
        assert_eq!(bytes, vec![0xd0, 2, 1, 2, 0x07, 0, 0, 0]);
        assert_eq!(planar_decode(&bytes[1..], 4, 1), None);
    }

    #[test]
    fn a_smooth_row_becomes_small_differences_from_its_left_neighbour() {
        let mut c = vec![100, 200, 300, 101, 202, 303, 99, 198, 297];
        row_delta_encode(&mut c, 9, 3);
        assert_eq!(
            c,
            vec![
                100,
                200,
                300,
                1,
                2,
                3,
                u16::MAX - 1,
                u16::MAX - 3,
                u16::MAX - 5
            ]
        );
    }

    #[test]
    fn regions_fit_their_image_or_not() {
        let r = PixelRegion {
            x: 2,
            y: 1,
            width: 3,
            height: 2,
        };
        assert!(r.fits(5, 3) && !r.fits(4, 3) && !r.fits(5, 2));
        assert!(r.contains(2, 1) && r.contains(4, 2) && !r.contains(5, 2) && !r.contains(1, 1));
        assert_eq!(r.pixels(), 6);
        let huge = PixelRegion {
            x: u32::MAX,
            y: 0,
            width: 2,
            height: 1,
        };
        assert!(!huge.fits(u32::MAX, 1), "no overflow");
        assert!(!PixelRegion::whole(0, 4).fits(0, 4));
        assert_eq!(
            codes_from_le_bytes(&codes_to_le_bytes(&[1, 65535])),
            Some(vec![1, 65535])
        );
        assert_eq!(codes_from_le_bytes(&[1, 2, 3]), None);
    }
}
