//! Atlases as textures an engine can sample: empty texels dilated across
//! seams, linear ρ encoded with the sRGB transfer function, PNG bytes.
//!
//! An atlas is estimated only inside the UV layout (and only where a frame
//! saw it); everything else is A = 0. A renderer samples bilinearly and
//! from mipmaps, so a texel on a seam reads its empty neighbours too: the
//! dilation copies the estimate outwards a few texels (each pass fills an
//! empty texel with the mean of its filled 8-neighbours), and what is still
//! empty after that gets the mean estimate, so coarse mip levels do not
//! fade to black.

use crate::image::RgbaImage;

/// Texels the estimate is grown outwards by, by default: covers bilinear
/// sampling at mip level 3 (8 texels of the base level per texel there).
pub const DEFAULT_DILATION_TEXELS: u32 = 8;

/// Whether an atlas texel holds an estimate.
fn estimated(p: &[f32; 4]) -> bool {
    p[3] > 0.0
}

/// The atlas with every empty texel filled: up to `passes` rings from an
/// estimate by neighbour means, the rest with the mean estimate (black when
/// nothing was estimated). Estimated texels are unchanged; A becomes 1
/// everywhere.
pub fn dilate(atlas: &RgbaImage, passes: u32) -> RgbaImage {
    let (w, h) = (atlas.width as usize, atlas.height as usize);
    let mut out = atlas.clone();
    let mut filled: Vec<bool> = atlas.pixels.iter().map(estimated).collect();
    // The frontier only: each pass looks at the empty texels next to a
    // filled one, so a pass costs the border, not the whole atlas.
    let mut frontier: Vec<usize> = (0..w * h)
        .filter(|&i| !filled[i] && neighbours(i, w, h).any(|j| filled[j]))
        .collect();
    for _ in 0..passes {
        if frontier.is_empty() {
            break;
        }
        let values: Vec<(usize, [f32; 4])> = frontier
            .iter()
            .map(|&i| {
                let (mut sum, mut n) = ([0.0f32; 3], 0u32);
                for j in neighbours(i, w, h).filter(|&j| filled[j]) {
                    for c in 0..3 {
                        sum[c] += out.pixels[j][c];
                    }
                    n += 1;
                }
                let n = n.max(1) as f32;
                (i, [sum[0] / n, sum[1] / n, sum[2] / n, 1.0])
            })
            .collect();
        for &(i, v) in &values {
            out.pixels[i] = v;
            filled[i] = true;
        }
        let mut next: Vec<usize> = values
            .iter()
            .flat_map(|&(i, _)| neighbours(i, w, h))
            .filter(|&j| !filled[j])
            .collect();
        next.sort_unstable();
        next.dedup();
        frontier = next;
    }
    let (mut sum, mut n) = ([0.0f64; 3], 0usize);
    for p in atlas.pixels.iter().filter(|p| estimated(p)) {
        for c in 0..3 {
            sum[c] += p[c] as f64;
        }
        n += 1;
    }
    let n = n.max(1) as f64;
    let mean = [
        (sum[0] / n) as f32,
        (sum[1] / n) as f32,
        (sum[2] / n) as f32,
        1.0,
    ];
    for (p, f) in out.pixels.iter_mut().zip(&filled) {
        if *f {
            p[3] = 1.0;
        } else {
            *p = mean;
        }
    }
    out
}

fn neighbours(i: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let (x, y) = ((i % w) as isize, (i / w) as isize);
    (-1isize..=1)
        .flat_map(move |dy| (-1isize..=1).map(move |dx| (dx, dy)))
        .filter(|&(dx, dy)| dx != 0 || dy != 0)
        .filter_map(move |(dx, dy)| {
            let (nx, ny) = (x + dx, y + dy);
            (nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h)
                .then(|| ny as usize * w + nx as usize)
        })
}

/// The sRGB transfer function (IEC 61966-2-1) of a linear value in [0, 1];
/// values outside are clamped, NaN reads as 0.
pub fn srgb_from_linear(v: f32) -> f32 {
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    if v >= 1.0 {
        1.0 // exactly: 1.055 − 0.055 is 0.99999994 in f32
    } else if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// Inverse of [`srgb_from_linear`].
pub fn linear_from_srgb(s: f32) -> f32 {
    if s <= 0.040_45 {
        s / 12.92
    } else {
        ((s + 0.055) / 1.055).powf(2.4)
    }
}

/// Sample depth of a PNG.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Depth {
    Eight,
    Sixteen,
}

impl Depth {
    fn max(self) -> f32 {
        match self {
            Depth::Eight => 255.0,
            Depth::Sixteen => 65535.0,
        }
    }
}

/// Values in [0, 1] (row-major, `channels` per pixel) as PNG samples,
/// rounded to nearest; 16-bit samples big-endian as PNG stores them.
fn quantise(values: impl Iterator<Item = f32>, depth: Depth) -> Vec<u8> {
    let max = depth.max();
    let q = move |v: f32| (v.clamp(0.0, 1.0) * max + 0.5) as u16;
    match depth {
        Depth::Eight => values.map(|v| q(v) as u8).collect(),
        Depth::Sixteen => values.flat_map(|v| q(v).to_be_bytes()).collect(),
    }
}

/// An RGB PNG of the atlas's ρ, sRGB-encoded (the glTF `baseColorTexture`
/// convention). The atlas should be [`dilate`]d first.
pub fn albedo_png(atlas: &RgbaImage, depth: Depth) -> Vec<u8> {
    let samples = quantise(
        atlas
            .pixels
            .iter()
            .flat_map(|p| [p[0], p[1], p[2]].map(srgb_from_linear)),
        depth,
    );
    encode_png(
        atlas.width,
        atlas.height,
        png::ColorType::Rgb,
        depth,
        &samples,
    )
}

/// A greyscale PNG of one value per texel in [0, 1] (linear: data, not
/// colour).
pub fn grey_png(width: u32, height: u32, values: &[f32], depth: Depth) -> Vec<u8> {
    let samples = quantise(values.iter().copied(), depth);
    encode_png(width, height, png::ColorType::Grayscale, depth, &samples)
}

fn encode_png(
    width: u32,
    height: u32,
    colour: png::ColorType,
    depth: Depth,
    samples: &[u8],
) -> Vec<u8> {
    let mut bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut bytes, width, height);
    enc.set_color(colour);
    enc.set_depth(match depth {
        Depth::Eight => png::BitDepth::Eight,
        Depth::Sixteen => png::BitDepth::Sixteen,
    });
    // Writing into memory with a sample count that matches the header
    // cannot fail; the sizes come from the atlas itself.
    let mut w = enc.write_header().expect("PNG header into memory");
    w.write_image_data(samples)
        .expect("PNG data of the header's size");
    w.finish().expect("PNG end into memory");
    bytes
}

#[cfg(test)]
mod tests {
    use super::*;

    fn atlas(w: u32, h: u32, estimated: &[(u32, u32, [f32; 3])]) -> RgbaImage {
        let mut a = RgbaImage::new(w, h);
        for &(x, y, c) in estimated {
            a.pixels[(y * w + x) as usize] = [c[0], c[1], c[2], 1.0];
        }
        a
    }

    #[test]
    fn dilation_grows_the_estimate_ring_by_ring_and_fills_the_rest_with_the_mean() {
        let a = atlas(16, 1, &[(0, 0, [0.2, 0.4, 0.6]), (15, 0, [0.6, 0.4, 0.2])]);
        let d = dilate(&a, 3);
        // Estimates kept; three texels grown from each end; the middle
        // gets the mean of the two estimates.
        assert_eq!(d.get(0, 0), [0.2, 0.4, 0.6, 1.0]);
        assert_eq!(d.get(3, 0), [0.2, 0.4, 0.6, 1.0]);
        assert_eq!(d.get(12, 0), [0.6, 0.4, 0.2, 1.0]);
        for x in 4..12 {
            let p = d.get(x, 0);
            assert!(
                (p[0] - 0.4).abs() < 1e-6 && (p[2] - 0.4).abs() < 1e-6,
                "{x}: {p:?}"
            );
        }
        assert!(d.pixels.iter().all(|p| p[3] == 1.0));
    }

    #[test]
    fn a_texel_between_two_estimates_gets_their_mean() {
        let a = atlas(3, 1, &[(0, 0, [0.0; 3]), (2, 0, [1.0; 3])]);
        assert_eq!(dilate(&a, 1).get(1, 0), [0.5, 0.5, 0.5, 1.0]);
    }

    #[test]
    fn an_empty_atlas_dilates_to_black_not_nan() {
        let d = dilate(&RgbaImage::new(4, 4), 8);
        assert!(d.pixels.iter().all(|p| *p == [0.0, 0.0, 0.0, 1.0]));
    }

    #[test]
    fn srgb_round_trips_and_clamps() {
        for i in 0..=1000 {
            let v = i as f32 / 1000.0;
            assert!(
                (linear_from_srgb(srgb_from_linear(v)) - v).abs() < 1e-5,
                "{v}"
            );
        }
        assert_eq!(srgb_from_linear(-1.0), 0.0);
        assert_eq!(srgb_from_linear(f32::NAN), 0.0);
        assert_eq!(srgb_from_linear(7.0), 1.0);
        // The standard's fixed points: 18 % grey is about 118 of 255.
        assert_eq!((srgb_from_linear(0.18) * 255.0 + 0.5) as u8, 118);
    }

    #[test]
    fn pngs_decode_to_the_quantised_values() {
        let a = atlas(2, 1, &[(0, 0, [0.18, 1.0, 0.0]), (1, 0, [0.5, 0.25, 0.75])]);
        for depth in [Depth::Eight, Depth::Sixteen] {
            let bytes = albedo_png(&a, depth);
            let dec = png::Decoder::new(std::io::Cursor::new(bytes));
            let mut r = dec.read_info().unwrap();
            let mut buf = vec![0; r.output_buffer_size().unwrap()];
            let info = r.next_frame(&mut buf).unwrap();
            assert_eq!((info.width, info.height), (2, 1));
            let samples: Vec<f32> = match depth {
                Depth::Eight => buf.iter().map(|&b| b as f32 / 255.0).collect(),
                Depth::Sixteen => buf
                    .chunks_exact(2)
                    .map(|b| u16::from_be_bytes([b[0], b[1]]) as f32 / 65535.0)
                    .collect(),
            };
            let step = 1.0 / depth.max();
            for (i, p) in a.pixels.iter().enumerate() {
                for c in 0..3 {
                    let want = srgb_from_linear(p[c]);
                    assert!((samples[i * 3 + c] - want).abs() <= step / 2.0 + 1e-6);
                }
            }
        }
    }
}
