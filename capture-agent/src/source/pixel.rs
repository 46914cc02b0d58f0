//! Pixel formats cameras deliver, and their conversion to per-value sensor
//! codes for the [`crate::linearise::Lineariser`].
//!
//! Kept apart from any device code so that every conversion is tested on
//! hand-made buffers: the build machine has no V4L2 device at all.

use crate::linearise::LineariseError;

/// A camera pixel format (V4L2 fourcc or its GenICam equivalent).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// `GREY` / Mono8: one 8-bit code a pixel.
    Grey,
    /// `Y16 ` / Mono16: one little-endian 16-bit code a pixel.
    Y16,
    /// `Y12 ` / Mono12: 12 bits in the low bits of a little-endian u16.
    Y12,
    /// `Y12P`: MIPI CSI-2 packing, two pixels in three bytes:
    /// p0[11:4], p1[11:4], p1[3:0] << 4 | p0[3:0].
    Y12Mipi,
    /// GenICam Mono12Packed (a different order from MIPI's, see
    /// [`crate::linearise::unpack_mono12_packed`]).
    Mono12Packed,
    /// `YUYV`: 4:2:2 Y0 U Y1 V, BT.601 limited range; becomes 8-bit RGB.
    Yuyv,
    /// `RGB3`: 8-bit R, G, B.
    Rgb24,
    /// GenICam RGB12 (GigE Vision's RGB12Packed): R, G, B, each 12 bits
    /// in the low bits of a little-endian u16 (no V4L2 fourcc). The
    /// colour form of Mono12, for a 12-bit HDR colour camera.
    Rgb12,
}

impl PixelFormat {
    /// The V4L2 fourcc of each format (GenICam Mono12Packed has none).
    pub fn fourcc(self) -> Option<[u8; 4]> {
        Some(match self {
            Self::Grey => *b"GREY",
            Self::Y16 => *b"Y16 ",
            Self::Y12 => *b"Y12 ",
            Self::Y12Mipi => *b"Y12P",
            Self::Yuyv => *b"YUYV",
            Self::Rgb24 => *b"RGB3",
            Self::Mono12Packed | Self::Rgb12 => return None,
        })
    }

    pub fn from_fourcc(code: &[u8; 4]) -> Option<Self> {
        [
            Self::Grey,
            Self::Y16,
            Self::Y12,
            Self::Y12Mipi,
            Self::Yuyv,
            Self::Rgb24,
        ]
        .into_iter()
        .find(|f| f.fourcc().as_ref() == Some(code))
    }

    /// The format of a GenICam PFNC pixel-format value (as Aravis reports it).
    pub fn from_pfnc(value: u32) -> Option<Self> {
        Some(match value {
            0x0108_0001 => Self::Grey,         // Mono8
            0x0110_0005 => Self::Y12,          // Mono12 (in 16 bits)
            0x010C_0006 => Self::Mono12Packed, // Mono12Packed
            0x0110_0007 => Self::Y16,          // Mono16
            0x0218_0014 => Self::Rgb24,        // RGB8 (RGB8Packed)
            0x0230_001A => Self::Rgb12,        // RGB12 (RGB12Packed)
            _ => return None,
        })
    }

    /// Bits of each code after unpacking (the response model's `bits`).
    pub fn code_bits(self) -> u8 {
        match self {
            Self::Grey | Self::Yuyv | Self::Rgb24 => 8,
            Self::Y12 | Self::Y12Mipi | Self::Mono12Packed | Self::Rgb12 => 12,
            Self::Y16 => 16,
        }
    }

    /// Codes per pixel after unpacking: 1 (mono) or 3 (RGB).
    pub fn channels(self) -> u32 {
        match self {
            Self::Yuyv | Self::Rgb24 | Self::Rgb12 => 3,
            _ => 1,
        }
    }

    /// Bytes of one row without padding.
    pub fn row_bytes(self, width: u32) -> usize {
        let w = width as usize;
        match self {
            Self::Grey => w,
            Self::Y16 | Self::Y12 | Self::Yuyv => w * 2,
            Self::Rgb24 => w * 3,
            Self::Rgb12 => w * 6,
            Self::Y12Mipi | Self::Mono12Packed => w.div_ceil(2) * 3,
        }
    }

    /// The fourcc or GenICam name, for messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Grey => "GREY",
            Self::Y16 => "Y16",
            Self::Y12 => "Y12",
            Self::Y12Mipi => "Y12P",
            Self::Mono12Packed => "Mono12Packed",
            Self::Yuyv => "YUYV",
            Self::Rgb24 => "RGB3",
            Self::Rgb12 => "RGB12",
        }
    }

    /// Unpacks a frame into codes, [`Self::channels`] per pixel, row-major.
    /// `stride_bytes` is the driver's bytes per line (≥ the row's bytes;
    /// V4L2 pads rows); buffers may be longer than the image (drivers
    /// round up), never shorter.
    pub fn unpack(
        self,
        bytes: &[u8],
        width: u32,
        height: u32,
        stride_bytes: usize,
    ) -> Result<Vec<u16>, LineariseError> {
        let row = self.row_bytes(width);
        let needed = if height == 0 {
            0
        } else {
            stride_bytes * (height as usize - 1) + row
        };
        if stride_bytes < row || bytes.len() < needed {
            return Err(LineariseError::Size {
                format: self.name(),
                width,
                height,
                expected: needed.max(row * height as usize),
                got: bytes.len(),
            });
        }
        // Each row straight from the driver's buffer into its codes.
        let per_row = width as usize * self.channels() as usize;
        let mut out = vec![0u16; per_row * height as usize];
        if per_row == 0 {
            return Ok(out);
        }
        for (y, dst) in out.chunks_exact_mut(per_row).enumerate() {
            let src = &bytes[y * stride_bytes..y * stride_bytes + row];
            self.unpack_row(src, dst);
        }
        Ok(out)
    }

    /// One row: `src` holds [`Self::row_bytes`], `dst` its codes. Bytes
    /// are read as fixed-size arrays so the loops vectorise.
    fn unpack_row(self, src: &[u8], dst: &mut [u16]) {
        match self {
            Self::Grey | Self::Rgb24 => {
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d = s as u16;
                }
            }
            Self::Y16 => {
                for (d, s) in dst.iter_mut().zip(src.as_chunks::<2>().0) {
                    *d = u16::from_le_bytes(*s);
                }
            }
            // Stray high bits would read as codes above 4095: mask them.
            Self::Y12 | Self::Rgb12 => {
                for (d, s) in dst.iter_mut().zip(src.as_chunks::<2>().0) {
                    *d = u16::from_le_bytes(*s) & 0x0fff;
                }
            }
            // Packed formats pack each row on its own (an odd width pads the row).
            Self::Mono12Packed => unpack_12_packed_row(src, dst, |b| {
                [
                    ((b[0] as u16) << 4) | (b[1] as u16 & 0x0f),
                    ((b[2] as u16) << 4) | (b[1] as u16 >> 4),
                ]
            }),
            Self::Y12Mipi => unpack_12_packed_row(src, dst, |b| {
                [
                    ((b[0] as u16) << 4) | (b[2] as u16 & 0x0f),
                    ((b[1] as u16) << 4) | (b[2] as u16 >> 4),
                ]
            }),
            Self::Yuyv => yuyv_row_to_rgb(src, dst),
        }
    }
}

/// Two 12-bit codes from every three bytes; an odd width drops the last.
fn unpack_12_packed_row(src: &[u8], dst: &mut [u16], pair: impl Fn([u8; 3]) -> [u16; 2]) {
    let triples = src.as_chunks::<3>().0;
    let (pairs, last) = dst.as_chunks_mut::<2>();
    for (d, &b) in pairs.iter_mut().zip(triples) {
        *d = pair(b);
    }
    if let (Some(d), Some(&b)) = (last.first_mut(), triples.get(pairs.len())) {
        *d = pair(b)[0];
    }
}

/// BT.601 limited range (what UVC cameras send) to full-range 8-bit RGB.
fn yuyv_row_to_rgb(src: &[u8], dst: &mut [u16]) {
    for (x, out) in dst.chunks_exact_mut(3).enumerate() {
        let pair = &src[(x / 2) * 4..(x / 2) * 4 + 4];
        let y = pair[if x % 2 == 0 { 0 } else { 2 }] as f32;
        let (u, v) = (pair[1] as f32 - 128.0, pair[3] as f32 - 128.0);
        let c = 1.164 * (y - 16.0);
        for (o, value) in
            out.iter_mut()
                .zip([c + 1.596 * v, c - 0.392 * u - 0.813 * v, c + 2.017 * u])
        {
            *o = value.round().clamp(0.0, 255.0) as u16;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fourccs_round_trip_and_unknown_ones_are_refused() {
        for f in [
            PixelFormat::Grey,
            PixelFormat::Y16,
            PixelFormat::Y12,
            PixelFormat::Y12Mipi,
            PixelFormat::Yuyv,
            PixelFormat::Rgb24,
        ] {
            assert_eq!(PixelFormat::from_fourcc(&f.fourcc().unwrap()), Some(f));
        }
        assert_eq!(PixelFormat::from_fourcc(b"MJPG"), None);
        assert_eq!(PixelFormat::Mono12Packed.fourcc(), None);
        // GenICam PFNC: Mono12 is 12 bits in 16, Mono12Packed is 12.
        assert_eq!(PixelFormat::from_pfnc(0x0110_0005), Some(PixelFormat::Y12));
        assert_eq!(
            PixelFormat::from_pfnc(0x010C_0006),
            Some(PixelFormat::Mono12Packed)
        );
        assert_eq!(PixelFormat::from_pfnc(0x0108_0008), None); // BayerGR8
        assert_eq!(
            PixelFormat::from_pfnc(0x0230_001A),
            Some(PixelFormat::Rgb12)
        );
        assert_eq!(PixelFormat::Rgb12.fourcc(), None);
    }

    #[test]
    fn grey_y16_and_y12_unpack_with_row_padding() {
        // 2×2 GREY with a stride of 4: two padding bytes a row are skipped.
        let grey = [1, 2, 0xEE, 0xEE, 3, 4, 0xEE, 0xEE];
        assert_eq!(
            PixelFormat::Grey.unpack(&grey, 2, 2, 4).unwrap(),
            [1, 2, 3, 4]
        );
        // Y16 is little-endian.
        assert_eq!(
            PixelFormat::Y16
                .unpack(&[0x34, 0x12, 0xff, 0xff], 2, 1, 4)
                .unwrap(),
            [0x1234, 0xffff]
        );
        // Y12's top four bits are not part of the code.
        assert_eq!(
            PixelFormat::Y12
                .unpack(&[0xff, 0xff, 0x00, 0x08], 2, 1, 4)
                .unwrap(),
            [0x0fff, 0x0800]
        );
        // A short buffer names the format and the sizes.
        let e = PixelFormat::Y16.unpack(&[0; 7], 2, 2, 4).unwrap_err();
        assert!(e.to_string().contains("Y16"), "{e}");
        // A stride below the row's bytes is a driver error, not padding.
        assert!(PixelFormat::Grey.unpack(&grey, 2, 2, 1).is_err());
    }

    #[test]
    fn mipi_and_genicam_12_bit_packings_differ() {
        // p0 = 0xABC, p1 = 0x123.
        assert_eq!(
            PixelFormat::Y12Mipi
                .unpack(&[0xAB, 0x12, 0x3C], 2, 1, 3)
                .unwrap(),
            [0xABC, 0x123]
        );
        assert_eq!(
            PixelFormat::Mono12Packed
                .unpack(&[0xAB, 0x3C, 0x12], 2, 1, 3)
                .unwrap(),
            [0xABC, 0x123]
        );
        // An odd width: each row is packed on its own (3 bytes for 1 pixel).
        let two_rows = [0xFF, 0x00, 0x0F, 0x10, 0x00, 0x01];
        assert_eq!(
            PixelFormat::Y12Mipi.unpack(&two_rows, 1, 2, 3).unwrap(),
            [0xFFF, 0x101]
        );
    }

    #[test]
    fn yuyv_becomes_rgb() {
        // Limited-range black (16) and white (235) with neutral chroma,
        // then a saturated red (Y 81, U 90, V 240 in BT.601).
        let px = [16, 128, 235, 128, 81, 90, 81, 240];
        let rgb = PixelFormat::Yuyv.unpack(&px, 4, 1, 8).unwrap();
        assert_eq!(&rgb[..6], &[0, 0, 0, 255, 255, 255]);
        let (r, g, b) = (rgb[6], rgb[7], rgb[8]);
        assert!(r >= 250 && g <= 5 && b <= 5, "red came out {r} {g} {b}");
        assert_eq!(PixelFormat::Yuyv.channels(), 3);
        assert_eq!(
            PixelFormat::Rgb24.unpack(&[9, 8, 7], 1, 1, 3).unwrap(),
            [9, 8, 7]
        );
    }

    #[test]
    fn rgb12_is_three_12_bit_codes_in_16_bits_each() {
        // One pixel R 0xABC, G 0x001, B 0xFFF (a stray high bit on B), then
        // two bytes of row padding.
        let px = [0xBC, 0x0A, 0x01, 0x00, 0xFF, 0x1F, 0xEE, 0xEE];
        let codes = PixelFormat::Rgb12.unpack(&px, 1, 1, 8).unwrap();
        assert_eq!(codes, [0xABC, 0x001, 0xFFF]);
        assert_eq!(PixelFormat::Rgb12.channels(), 3);
        assert_eq!(PixelFormat::Rgb12.code_bits(), 12);
        assert_eq!(PixelFormat::Rgb12.row_bytes(320), 1920);
        let e = PixelFormat::Rgb12.unpack(&px[..5], 1, 1, 6).unwrap_err();
        assert!(e.to_string().contains("RGB12"), "{e}");
    }

    /// The unpacking as it was before rows were unpacked in place: a tight
    /// copy of the rows, then a pass per format.
    fn reference_unpack(
        f: PixelFormat,
        bytes: &[u8],
        width: u32,
        height: u32,
        stride_bytes: usize,
    ) -> Vec<u16> {
        use crate::linearise::{unpack_8bit, unpack_16bit_le, unpack_mono12_packed};
        let row = f.row_bytes(width);
        let tight: Vec<u8> = (0..height as usize)
            .flat_map(|y| &bytes[y * stride_bytes..y * stride_bytes + row])
            .copied()
            .collect();
        let rows = |g: &dyn Fn(&[u8]) -> Vec<u16>| -> Vec<u16> {
            tight.chunks_exact(row.max(1)).flat_map(g).collect()
        };
        match f {
            PixelFormat::Grey => unpack_8bit(&tight, width, height, 1).unwrap(),
            PixelFormat::Rgb24 => unpack_8bit(&tight, width, height, 3).unwrap(),
            PixelFormat::Y16 => unpack_16bit_le(&tight, width, height, 1).unwrap(),
            PixelFormat::Y12 => unpack_16bit_le(&tight, width, height, 1)
                .unwrap()
                .into_iter()
                .map(|c| c & 0x0fff)
                .collect(),
            PixelFormat::Rgb12 => unpack_16bit_le(&tight, width, height, 3)
                .unwrap()
                .into_iter()
                .map(|c| c & 0x0fff)
                .collect(),
            PixelFormat::Mono12Packed => rows(&|r| unpack_mono12_packed(r, width, 1).unwrap()),
            PixelFormat::Y12Mipi => rows(&|r| {
                let mut out = Vec::new();
                for b in r.chunks_exact(3) {
                    out.push(((b[0] as u16) << 4) | (b[2] as u16 & 0x0f));
                    out.push(((b[1] as u16) << 4) | (b[2] as u16 >> 4));
                }
                out.truncate(width as usize);
                out
            }),
            PixelFormat::Yuyv => rows(&|r| {
                let mut out = Vec::new();
                for x in 0..width as usize {
                    let pair = &r[(x / 2) * 4..(x / 2) * 4 + 4];
                    let y = pair[if x % 2 == 0 { 0 } else { 2 }] as f32;
                    let (u, v) = (pair[1] as f32 - 128.0, pair[3] as f32 - 128.0);
                    let c = 1.164 * (y - 16.0);
                    for value in [c + 1.596 * v, c - 0.392 * u - 0.813 * v, c + 2.017 * u] {
                        out.push(value.round().clamp(0.0, 255.0) as u16);
                    }
                }
                out
            }),
        }
    }

    #[test]
    fn every_format_unpacks_as_the_row_copying_unpacker_did() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(12);
        let formats = [
            PixelFormat::Grey,
            PixelFormat::Y16,
            PixelFormat::Y12,
            PixelFormat::Y12Mipi,
            PixelFormat::Mono12Packed,
            PixelFormat::Yuyv,
            PixelFormat::Rgb24,
            PixelFormat::Rgb12,
        ];
        for f in formats {
            for (width, height) in [(1, 1), (2, 3), (7, 5), (64, 9), (0, 4), (5, 0)] {
                // YUYV pairs pixels: odd widths are not a YUYV image.
                if f == PixelFormat::Yuyv && width % 2 == 1 {
                    continue;
                }
                for padding in [0usize, 3] {
                    let stride = f.row_bytes(width) + padding;
                    // Drivers may hand over more than the image.
                    let len = stride * height as usize + 5;
                    let bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
                    let got = f.unpack(&bytes, width, height, stride).unwrap();
                    let want = reference_unpack(f, &bytes, width, height, stride);
                    assert_eq!(got, want, "{f:?} {width}×{height} stride {stride}");
                    assert_eq!(got.len(), (width * height * f.channels()) as usize);
                }
            }
        }
    }
}
