//! Observation frames as sensor codes (protocol 4): the wire's compact form.
//!
//! A 12-bit sensor's codes are a quarter of the RGB half floats they become,
//! and differences between neighbouring codes compress far better than the
//! codes or the floats (measured in `rhocap-agent bench`'s wire budget). So
//! the agent sends, per frame, the codes of the region the object can
//! project into, row-delta filtered and compressed; the sensor's response
//! (radiance per code) travels once, in [`crate::wire::SensorResponseV1`];
//! the host linearises.
//!
//! This module holds what both ends must agree on bit for bit: the region,
//! the row-delta filter and its inverse, and the checks a received frame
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

    #[test]
    fn row_deltas_round_trip_for_any_codes_mono_and_rgb() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let codes: Vec<u16> = (0..3 * 7 * 5)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                state as u16
            })
            .collect();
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
