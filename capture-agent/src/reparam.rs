//! The light camera's fisheye image → a lat-long environment map in the
//! object frame, through a lookup table built once per calibration.
//!
//! For every lat-long texel the table holds the fisheye pixel that sees
//! its direction (`world_from_light_camera` rotates the camera into the
//! object frame; translation is irrelevant for distant light). Directions
//! the lens does not see — beyond its field of view or outside the image —
//! are masked, not zero-filled: black is a measurement, "not seen" is not.

use glam::{DMat3, DVec2};
use rhocap_shared::camera::Calibration;
use rhocap_shared::envmap;

/// Default lat-long size sent on the link: 256×128 (1.4° texels).
pub const DEFAULT_WIDTH: u32 = 256;

#[derive(Clone, Debug)]
pub struct LatLongTable {
    pub width: u32,
    pub height: u32,
    /// Per texel, row-major: the fisheye pixel position, or None (masked).
    source: Vec<Option<DVec2>>,
    /// The same texels' bilinear taps, worked out once.
    taps: Vec<Option<Tap>>,
    image_width: u32,
    image_height: u32,
}

impl LatLongTable {
    /// `half_fov_radians`: the lens's field of view from its axis (e.g.
    /// 95° for a 190° fisheye); `width`: of the lat-long map (W = 2H).
    pub fn new(
        camera: &Calibration,
        world_from_light_camera: DMat3,
        half_fov_radians: f64,
        width: u32,
    ) -> Self {
        let height = (width / 2).max(1);
        let width = height * 2;
        let camera_from_world = world_from_light_camera.transpose();
        let (w, h) = (camera.width as f64, camera.height as f64);
        let cos_limit = half_fov_radians.min(std::f64::consts::PI).cos();
        let mut source = Vec::with_capacity((width * height) as usize);
        for row in 0..height {
            for col in 0..width {
                let d = camera_from_world * envmap::texel_direction(col, row, width, height);
                // The camera looks along its −z (OpenGL axes).
                let seen = -d.z >= cos_limit;
                let px = if seen { camera.project(d) } else { None };
                source.push(
                    px.filter(|p| p.x >= 0.5 && p.y >= 0.5 && p.x <= w - 0.5 && p.y <= h - 0.5),
                );
            }
        }
        let (iw, ih) = (camera.width as usize, camera.height as usize);
        let taps = source
            .iter()
            .map(|s| s.map(|p| Tap::new(p, iw, ih)))
            .collect();
        Self {
            width,
            height,
            source,
            taps,
            image_width: camera.width,
            image_height: camera.height,
        }
    }

    /// Fraction of the sphere's texels the lens sees.
    pub fn coverage(&self) -> f64 {
        self.source.iter().filter(|s| s.is_some()).count() as f64 / self.source.len() as f64
    }

    /// Resamples an interleaved RGB image (bilinear). Returns the map and
    /// its per-texel validity.
    pub fn apply(&self, rgb: &[f32]) -> (Vec<f32>, Vec<bool>) {
        let (iw, ih) = (self.image_width as usize, self.image_height as usize);
        assert_eq!(
            rgb.len(),
            iw * ih * 3,
            "image size differs from the calibration's"
        );
        self.resample(|p| [rgb[p * 3], rgb[p * 3 + 1], rgb[p * 3 + 2]])
    }

    /// [`Self::apply`] on the RGB image that `radiance[code]` makes of
    /// interleaved codes (`channels` 1: mono, repeated into R, G, B; or 3),
    /// reading only the pixels the taps need. Codes beyond the table read its
    /// last entry, as [`crate::linearise::Lineariser::apply`] clamps them.
    pub fn apply_codes(
        &self,
        codes: &[u16],
        channels: u32,
        radiance: &[f32],
    ) -> (Vec<f32>, Vec<bool>) {
        let (iw, ih) = (self.image_width as usize, self.image_height as usize);
        assert_eq!(
            codes.len(),
            iw * ih * channels as usize,
            "image size differs from the calibration's"
        );
        let top = radiance.len() - 1;
        let at = |i: usize| radiance[(codes[i] as usize).min(top)];
        if channels == 3 {
            self.resample(|p| [at(p * 3), at(p * 3 + 1), at(p * 3 + 2)])
        } else {
            self.resample(|p| {
                let v = at(p);
                [v, v, v]
            })
        }
    }

    /// Bilinear resampling of an image given as `pixel(index)` → RGB.
    fn resample(&self, pixel: impl Fn(usize) -> [f32; 3]) -> (Vec<f32>, Vec<bool>) {
        let mut out = vec![0.0; self.taps.len() * 3];
        let mut valid = vec![false; self.taps.len()];
        for (i, t) in self.taps.iter().enumerate() {
            let Some(t) = t else { continue };
            let [p00, p10, p01, p11] = t.pixels.map(&pixel);
            for c in 0..3 {
                let top = p00[c] * (1.0 - t.tx) + p10[c] * t.tx;
                let bottom = p01[c] * (1.0 - t.tx) + p11[c] * t.tx;
                out[i * 3 + c] = top * (1.0 - t.ty) + bottom * t.ty;
            }
            valid[i] = true;
        }
        (out, valid)
    }
}

/// A texel's four neighbouring pixels (row-major indices: (x0, y0), (x1,
/// y0), (x0, y1), (x1, y1)) and its weights.
#[derive(Clone, Copy, Debug)]
struct Tap {
    pixels: [usize; 4],
    tx: f32,
    ty: f32,
}

impl Tap {
    fn new(p: DVec2, iw: usize, ih: usize) -> Self {
        let fx = (p.x - 0.5).clamp(0.0, iw as f64 - 1.0);
        let fy = (p.y - 0.5).clamp(0.0, ih as f64 - 1.0);
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(iw - 1), (y0 + 1).min(ih - 1));
        Self {
            pixels: [y0 * iw + x0, y0 * iw + x1, y1 * iw + x0, y1 * iw + x1],
            tx: (fx - x0 as f64) as f32,
            ty: (fy - y0 as f64) as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;
    use rhocap_shared::camera::CameraModel;

    /// An equidistant 180° fisheye (r = f·θ) looking straight up.
    fn upward_fisheye(size: u32) -> (Calibration, DMat3) {
        let f = (size as f64 / 2.0) / std::f64::consts::FRAC_PI_2;
        let cam = Calibration {
            model: CameraModel::OpenCvFisheye {
                k1: 0.0,
                k2: 0.0,
                k3: 0.0,
                k4: 0.0,
            },
            width: size,
            height: size,
            fl_x: f,
            fl_y: f,
            cx: size as f64 / 2.0,
            cy: size as f64 / 2.0,
        };
        // Camera −z (its view) → world +y: columns are the camera axes in the world.
        (cam, DMat3::from_cols(DVec3::X, DVec3::Z, -DVec3::Y))
    }

    #[test]
    fn the_upper_hemisphere_is_seen_and_the_lower_is_masked() {
        let (cam, r) = upward_fisheye(256);
        let t = LatLongTable::new(&cam, r, std::f64::consts::FRAC_PI_2, 64);
        assert_eq!((t.width, t.height), (64, 32));
        for row in 0..t.height {
            for col in 0..t.width {
                let d = envmap::texel_direction(col, row, t.width, t.height);
                let seen = t.source[(row * t.width + col) as usize].is_some();
                if d.y > 0.05 {
                    assert!(seen, "upper texel ({col},{row}) {d} masked");
                }
                if d.y < 0.0 {
                    assert!(!seen, "lower texel ({col},{row}) {d} seen");
                }
            }
        }
        assert!((t.coverage() - 0.5).abs() < 0.05, "{}", t.coverage());
    }

    #[test]
    fn each_texel_reads_the_pixel_that_sees_its_direction() {
        // An image whose every pixel holds the world direction it sees.
        let (cam, r) = upward_fisheye(256);
        let mut rgb = vec![0.0f32; 256 * 256 * 3];
        for y in 0..256 {
            for x in 0..256 {
                let d = cam
                    .unproject(DVec2::new(x as f64 + 0.5, y as f64 + 0.5))
                    .map(|d| r * d)
                    .unwrap_or(DVec3::ZERO);
                let i = (y * 256 + x) * 3;
                rgb[i..i + 3].copy_from_slice(&[d.x as f32, d.y as f32, d.z as f32]);
            }
        }
        let t = LatLongTable::new(&cam, r, 1.5, 64);
        let (map, valid) = t.apply(&rgb);
        let mut checked = 0;
        for row in 0..t.height {
            for col in 0..t.width {
                let i = (row * t.width + col) as usize;
                if !valid[i] {
                    continue;
                }
                let want = envmap::texel_direction(col, row, t.width, t.height);
                let got = DVec3::new(
                    map[i * 3] as f64,
                    map[i * 3 + 1] as f64,
                    map[i * 3 + 2] as f64,
                );
                // Bilinear interpolation of directions: within a pixel's angle.
                assert!(
                    got.normalize().dot(want) > 0.999,
                    "({col},{row}): {got} vs {want}"
                );
                checked += 1;
            }
        }
        assert!(checked > 500);
    }

    #[test]
    fn a_narrower_lens_masks_more_and_rotation_moves_the_view() {
        let (cam, r) = upward_fisheye(128);
        let wide = LatLongTable::new(&cam, r, std::f64::consts::FRAC_PI_2, 64).coverage();
        let narrow = LatLongTable::new(&cam, r, 0.5, 64).coverage();
        // Texel counts, not solid angle: the polar cap spans whole rows.
        assert!(narrow < 0.4 * wide, "{narrow} vs {wide}");
        // The same camera looking down sees the lower hemisphere instead.
        let down = DMat3::from_cols(DVec3::X, -DVec3::Z, DVec3::Y);
        let t = LatLongTable::new(&cam, down, std::f64::consts::FRAC_PI_2, 64);
        let bottom_row = (t.height - 1) * t.width;
        assert!(t.source[bottom_row as usize].is_some() && t.source[0].is_none());
    }

    #[test]
    fn sampling_codes_gives_the_map_of_the_linearised_image() {
        use crate::linearise::{Lineariser, Response};
        use rhocap_shared::radiance::LogResponse;
        let (cam, r) = upward_fisheye(96);
        let t = LatLongTable::new(&cam, r, 1.6, 64);
        let lin = Lineariser::new(&Response::Log(LogResponse {
            min_radiance: 1e-3,
            max_radiance: 1e9,
            bits: 12,
        }))
        .unwrap();
        for channels in [1usize, 3] {
            // Every code, and some above the top (they read as the top).
            let codes: Vec<u16> = (0..96 * 96 * channels)
                .map(|i| match i % 1009 {
                    7 => u16::MAX,
                    _ => ((i * 2654435761) >> 9) as u16 & 0x0fff,
                })
                .collect();
            let linear = lin.apply(&codes, 96, 96, channels as u32).values;
            let rgb: Vec<f32> = if channels == 3 {
                linear
            } else {
                linear.iter().flat_map(|v| [*v, *v, *v]).collect()
            };
            let want = t.apply(&rgb);
            let got = t.apply_codes(&codes, channels as u32, lin.table());
            assert_eq!(got.1, want.1);
            let bits = |m: &[f32]| m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got.0), bits(&want.0), "{channels} channels");
        }
    }
}
