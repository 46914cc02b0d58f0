//! A lat-long environment map placed in the world.

use crate::image::RgbImage;
use glam::{DMat3, DVec3};
use rhocap_shared::envmap;
use std::sync::Arc;

/// Rec. 709 / sRGB luminance weights, used wherever a scalar is needed
/// (importance, thresholds); all estimates stay per channel.
pub const LUMINANCE: [f64; 3] = [0.2126, 0.7152, 0.0722];

pub fn luminance(rgb: [f64; 3]) -> f64 {
    rgb[0] * LUMINANCE[0] + rgb[1] * LUMINANCE[1] + rgb[2] * LUMINANCE[2]
}

/// The environment seen from the object: radiance arriving from each
/// direction, in the capture spec's (Mitsuba 3) lat-long convention.
#[derive(Clone, Debug)]
pub struct Environment {
    pub image: Arc<RgbImage>,
    /// Maps environment directions to world directions (a rotation).
    pub world_from_environment: DMat3,
}

impl Environment {
    pub fn new(image: Arc<RgbImage>, world_from_environment: DMat3) -> Self {
        Self {
            image,
            world_from_environment,
        }
    }

    /// Radiance arriving from world direction `towards_light` (nearest texel).
    pub fn radiance(&self, towards_light: DVec3) -> [f64; 3] {
        let d = self.world_from_environment.transpose() * towards_light;
        let uv = envmap::uv_from_direction(d);
        let w = self.image.width;
        let h = self.image.height;
        let col = ((uv.x * w as f64) as u32).min(w - 1);
        let row = ((uv.y * h as f64) as u32).min(h - 1);
        self.image.get(col, row).map(f64::from)
    }

    /// A box-filtered copy at most `max_width` wide (W = 2H kept), averaging
    /// radiance weighted by solid angle so that the integral is preserved.
    pub fn downsampled(&self, max_width: u32) -> Environment {
        let w = self.image.width;
        let h = self.image.height;
        if w <= max_width
            || !w.is_multiple_of(max_width)
            || !h.is_multiple_of((max_width / 2).max(1))
        {
            return self.clone();
        }
        let k = w / max_width;
        let (nw, nh) = (w / k, h / k);
        let mut out = RgbImage::new(nw, nh);
        for row in 0..nh {
            for col in 0..nw {
                let mut sum = [0.0f64; 3];
                let mut weight = 0.0;
                for r in row * k..(row + 1) * k {
                    let omega = envmap::texel_solid_angle(r, w, h);
                    for c in col * k..(col + 1) * k {
                        let p = self.image.get(c, r);
                        for ch in 0..3 {
                            sum[ch] += p[ch] as f64 * omega;
                        }
                        weight += omega;
                    }
                }
                out.pixels[(row * nw + col) as usize] = sum.map(|s| (s / weight) as f32);
            }
        }
        Environment::new(Arc::new(out), self.world_from_environment)
    }
}
