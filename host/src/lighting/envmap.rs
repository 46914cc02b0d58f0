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

/// The running mean of a run's environment maps, an equal weight per
/// frame: the light that frames fused so far were estimated under, for
/// re-lighting their estimate in another model
/// (`recon::cpu::CpuReconstruction::set_lighting`). A map of another size
/// or placement starts the mean again from itself.
#[derive(Clone, Debug, Default)]
pub struct EnvironmentMean {
    sum: Vec<[f64; 3]>,
    width: u32,
    height: u32,
    world_from_environment: DMat3,
    frames: usize,
}

impl EnvironmentMean {
    pub fn add(&mut self, env: &Environment) {
        let img = &env.image;
        let same = self.frames > 0
            && (img.width, img.height) == (self.width, self.height)
            && env.world_from_environment == self.world_from_environment;
        if !same {
            *self = Self {
                sum: vec![[0.0; 3]; img.pixels.len()],
                width: img.width,
                height: img.height,
                world_from_environment: env.world_from_environment,
                frames: 0,
            };
        }
        for (s, p) in self.sum.iter_mut().zip(&img.pixels) {
            for c in 0..3 {
                // A non-finite texel would poison every later mean: it counts
                // as no light.
                if p[c].is_finite() {
                    s[c] += p[c] as f64;
                }
            }
        }
        self.frames += 1;
    }

    /// Frames in the mean.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The mean map (None before any frame).
    pub fn mean(&self) -> Option<Environment> {
        if self.frames == 0 {
            return None;
        }
        let n = self.frames as f64;
        let pixels = self.sum.iter().map(|s| s.map(|v| (v / n) as f32)).collect();
        Some(Environment::new(
            Arc::new(RgbImage {
                width: self.width,
                height: self.height,
                pixels,
            }),
            self.world_from_environment,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn uniform(w: u32, v: f32) -> Environment {
        let mut img = RgbImage::new(w, w / 2);
        img.pixels
            .iter_mut()
            .for_each(|p| *p = [v, 2.0 * v, f32::NAN]);
        Environment::new(Arc::new(img), DMat3::IDENTITY)
    }

    #[test]
    fn the_mean_of_maps_is_per_texel_and_restarts_on_a_new_size() {
        let mut m = EnvironmentMean::default();
        assert!(m.mean().is_none());
        m.add(&uniform(8, 1.0));
        m.add(&uniform(8, 3.0));
        let mean = m.mean().unwrap();
        assert_eq!(m.frames(), 2);
        // NaN texels count as no light: the blue channel stays 0.
        assert_eq!(mean.image.get(3, 2), [2.0, 4.0, 0.0]);
        m.add(&uniform(16, 5.0));
        assert_eq!(m.frames(), 1);
        assert_eq!(m.mean().unwrap().image.get(15, 7), [5.0, 10.0, 0.0]);
    }
}
