//! Observation frames that arrive as sensor codes (`ObservationFrameV2`,
//! protocol 4) become radiance images here, through the sensor response the
//! agent sent once (`SensorResponseV1`).
//!
//! Everything is checked before it is trusted: the frame's header
//! (`ObservationFrameV2::validate`: size caps, region inside the image,
//! channels) before anything is allocated; the compressed codes are
//! decompressed into a buffer of exactly the size the header implies (a
//! stream that would decompress to more is refused, so a small message
//! cannot expand into gigabytes); a code beyond the response's table is
//! refused, naming the pixel.

use crate::image::RgbImage;
use rhocap_shared::codes::{PixelRegion, codes_from_le_bytes, planar_decode, row_delta_decode};
use rhocap_shared::wire::{CodesV1, FrameValidationError, ObservationFrameV2};

/// Why a frame of codes cannot become an image; each names what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum CodesError {
    /// Beyond the caps of [`crate::image`] ("W×H is more than …").
    #[error(transparent)]
    TooLarge(#[from] super::assembler::TooLarge),
    #[error(transparent)]
    Header(#[from] FrameValidationError),
    #[error("the codes do not decompress: {0}")]
    Decompress(#[source] std::io::Error),
    #[error(
        "the codes decompress to {found} bytes, not the {expected} of a {width}x{height} region of {channels} channels"
    )]
    Length {
        found: usize,
        expected: usize,
        width: u32,
        height: u32,
        channels: usize,
    },
    #[error("an odd number of code bytes")]
    OddBytes,
    #[error("pixel ({col}, {row}): code {code} is beyond the sensor response's {entries} entries")]
    BeyondResponse {
        col: u32,
        row: u32,
        code: u16,
        entries: usize,
    },
    #[error("pixel ({col}, {row}): radiance × scale {scale} is not finite")]
    NotFinite { col: u32, row: u32, scale: f32 },
}

/// The frame's radiance as a whole image (zero outside its region) and the
/// region; errors name what is wrong.
pub fn decode(
    frame: &ObservationFrameV2,
    radiance_per_code: &[f32],
) -> Result<(RgbImage, PixelRegion), CodesError> {
    super::assembler::check_size(frame.width, frame.height)?;
    let n = frame.validate()?;
    let channels = frame.channels as usize;
    let region = frame.region;
    // Never more than the region's codes: a frame that inflates beyond
    // them is refused before it is held (a zstd bomb).
    let inflate = |bytes: &[u8]| -> Result<Vec<u8>, CodesError> {
        let out = zstd::bulk::decompress(bytes, n * 2).map_err(CodesError::Decompress)?;
        if out.len() != n * 2 {
            return Err(CodesError::Length {
                found: out.len(),
                expected: n * 2,
                width: region.width,
                height: region.height,
                channels,
            });
        }
        Ok(out)
    };
    let row_values = region.width as usize * channels;
    let codes = match &frame.codes {
        CodesV1::U16 { bytes } => codes_from_le_bytes(bytes).ok_or(CodesError::OddBytes)?,
        CodesV1::RowDeltaZstd { bytes } => {
            let mut codes = codes_from_le_bytes(&inflate(bytes)?).ok_or(CodesError::OddBytes)?;
            row_delta_decode(&mut codes, row_values, channels);
            codes
        }
        CodesV1::PlanarZstd { bytes } => {
            planar_decode(&inflate(bytes)?, row_values, channels).ok_or(CodesError::OddBytes)?
        }
    };
    let scale = frame.radiance_scale;
    let mut img = RgbImage::new(frame.width, frame.height);
    for (i, px) in codes.chunks_exact(channels).enumerate() {
        let (col, row) = (
            region.x + (i % region.width as usize) as u32,
            region.y + (i / region.width as usize) as u32,
        );
        let mut rgb = [0.0f32; 3];
        for c in 0..3 {
            let code = px[if channels == 1 { 0 } else { c }];
            let l = radiance_per_code
                .get(code as usize)
                .ok_or(CodesError::BeyondResponse {
                    col,
                    row,
                    code,
                    entries: radiance_per_code.len(),
                })?;
            rgb[c] = l * scale;
        }
        if !rgb.iter().all(|v| v.is_finite()) {
            return Err(CodesError::NotFinite { col, row, scale });
        }
        img.pixels[(row * frame.width + col) as usize] = rgb;
    }
    Ok((img, region))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhocap_shared::codes::{codes_to_le_bytes, planar_encode, row_delta_encode};

    /// How a test frame's codes travel (`CodesV1`'s variants).
    #[derive(Clone, Copy, Debug)]
    enum Form {
        U16,
        RowDelta,
        Planar,
    }
    const FORMS: [Form; 3] = [Form::U16, Form::RowDelta, Form::Planar];

    fn frame(region: PixelRegion, channels: u8, codes: &[u16], form: Form) -> ObservationFrameV2 {
        let (row_values, ch) = (region.width as usize * channels as usize, channels as usize);
        let mut c = codes.to_vec();
        let bytes = match form {
            Form::U16 => CodesV1::U16 {
                bytes: codes_to_le_bytes(codes),
            },
            Form::RowDelta => {
                row_delta_encode(&mut c, row_values, ch);
                CodesV1::RowDeltaZstd {
                    bytes: zstd::bulk::compress(&codes_to_le_bytes(&c), 1).unwrap(),
                }
            }
            Form::Planar => CodesV1::PlanarZstd {
                bytes: zstd::bulk::compress(&planar_encode(&mut c, row_values, ch), 1).unwrap(),
            },
        };
        ObservationFrameV2 {
            frame_index: 0,
            capture_time_micros: 0,
            width: 4,
            height: 3,
            region,
            channels,
            codes: bytes,
            radiance_scale: 2.0,
        }
    }

    const LUT: [f32; 8] = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5];

    #[test]
    fn codes_become_the_response_s_radiance_inside_the_region_and_zero_outside() {
        let region = PixelRegion {
            x: 1,
            y: 1,
            width: 2,
            height: 2,
        };
        for form in FORMS {
            // Mono: one code a pixel, R = G = B.
            let (img, r) = decode(&frame(region, 1, &[1, 2, 3, 7], form), &LUT).unwrap();
            assert_eq!(r, region);
            assert_eq!(img.get(1, 1), [1.0; 3]);
            assert_eq!(img.get(2, 1), [2.0; 3]);
            assert_eq!(img.get(1, 2), [3.0; 3]);
            assert_eq!(img.get(2, 2), [7.0; 3]);
            assert_eq!(img.get(0, 0), [0.0; 3]);
            assert_eq!(img.get(3, 2), [0.0; 3]);
            // RGB: three codes a pixel.
            let codes = [1, 2, 3, 4, 5, 6, 7, 6, 5, 4, 3, 2];
            let (img, _) = decode(&frame(region, 3, &codes, form), &LUT).unwrap();
            assert_eq!(img.get(2, 1), [4.0, 5.0, 6.0]);
            assert_eq!(img.get(2, 2), [4.0, 3.0, 2.0]);
            assert_eq!(img.get(1, 2), [7.0, 6.0, 5.0]);
        }
    }

    #[test]
    fn bad_frames_are_refused_with_a_reason() {
        let whole = PixelRegion::whole(4, 3);
        let outside = PixelRegion {
            x: 3,
            y: 0,
            width: 2,
            height: 1,
        };
        let cases: Vec<(ObservationFrameV2, &str)> = vec![
            (
                frame(outside, 1, &[0, 0], Form::U16),
                "outside the 4x3 image",
            ),
            (frame(whole, 2, &[0; 24], Form::U16), "2 channels"),
            (frame(whole, 1, &[0; 11], Form::U16), "expected"),
            (frame(whole, 1, &[0; 11], Form::RowDelta), "decompress"),
            (frame(whole, 1, &[0; 11], Form::Planar), "decompress"),
            (frame(whole, 1, &[8; 12], Form::U16), "code 8 is beyond"),
            (frame(whole, 1, &[8; 12], Form::Planar), "code 8 is beyond"),
            (
                ObservationFrameV2 {
                    radiance_scale: f32::NAN,
                    ..frame(whole, 1, &[0; 12], Form::U16)
                },
                "scale",
            ),
            (
                ObservationFrameV2 {
                    codes: CodesV1::RowDeltaZstd {
                        bytes: vec![1, 2, 3],
                    },
                    ..frame(whole, 1, &[0; 12], Form::RowDelta)
                },
                "decompress",
            ),
            (
                ObservationFrameV2 {
                    codes: CodesV1::PlanarZstd {
                        bytes: vec![1, 2, 3],
                    },
                    ..frame(whole, 1, &[0; 12], Form::Planar)
                },
                "decompress",
            ),
            (
                ObservationFrameV2 {
                    width: 100_000,
                    region: PixelRegion::whole(100_000, 3),
                    ..frame(whole, 1, &[0; 12], Form::U16)
                },
                "100000",
            ),
        ];
        for (f, want) in cases {
            let e = decode(&f, &LUT).unwrap_err().to_string();
            assert!(e.contains(want), "{want:?} not in {e:?}");
        }
    }

    #[test]
    fn a_stream_that_would_decompress_beyond_the_region_is_refused() {
        // A megabyte of zeros compresses to a few bytes: the frame claims 12
        // codes, and the decoder stops at 24 bytes.
        let bomb = zstd::bulk::compress(&vec![0u8; 1 << 20], 19).unwrap();
        assert!(bomb.len() < 1000);
        for codes in [
            CodesV1::RowDeltaZstd {
                bytes: bomb.clone(),
            },
            CodesV1::PlanarZstd { bytes: bomb },
        ] {
            let f = ObservationFrameV2 {
                codes,
                ..frame(PixelRegion::whole(4, 3), 1, &[0; 12], Form::U16)
            };
            assert!(
                decode(&f, &LUT)
                    .unwrap_err()
                    .to_string()
                    .contains("decompress")
            );
        }
    }
}
