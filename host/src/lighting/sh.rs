//! Irradiance from nine spherical-harmonic coefficients (Ramamoorthi &
//! Hanrahan 2001): the cheapest rung of the lighting ladder. The
//! environment is projected onto the real SH basis up to l = 2; convolving
//! with the clamped cosine keeps only those bands (Â₀ = π, Â₁ = 2π/3,
//! Â₂ = π/4), with an error of a few percent for smooth skies and much more
//! for a sun. There is no visibility term: a concave object is lit as if it
//! were not in its own way.

use super::envmap::{Environment, luminance};
use glam::DVec3;
use rhocap_shared::envmap;

/// The projection is done on a map at most this wide: bands up to l = 2
/// vary over tens of degrees, and a sun's energy is kept by the
/// solid-angle-weighted downsampling.
pub const PROJECTION_MAX_WIDTH: u32 = 128;

/// Nine coefficients per channel, in the order (l, m) = (0,0), (1,−1),
/// (1,0), (1,1), (2,−2), (2,−1), (2,0), (2,1), (2,2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sh9 {
    pub coefficients: [[f64; 3]; 9],
}

/// The real SH basis functions up to l = 2 at unit direction `d`.
pub fn basis(d: DVec3) -> [f64; 9] {
    let (x, y, z) = (d.x, d.y, d.z);
    [
        0.282_094_791_773_878_1,
        0.488_602_511_902_919_9 * y,
        0.488_602_511_902_919_9 * z,
        0.488_602_511_902_919_9 * x,
        1.092_548_430_592_079_2 * x * y,
        1.092_548_430_592_079_2 * y * z,
        0.315_391_565_252_520_05 * (3.0 * z * z - 1.0),
        1.092_548_430_592_079_2 * x * z,
        0.546_274_215_296_039_6 * (x * x - y * y),
    ]
}

/// The clamped-cosine convolution factor of each coefficient's band.
const BAND_FACTOR: [f64; 9] = {
    let pi = std::f64::consts::PI;
    let a1 = 2.0 * pi / 3.0;
    let a2 = pi / 4.0;
    [pi, a1, a1, a1, a2, a2, a2, a2, a2]
};

impl Sh9 {
    /// Projects the environment (world directions) onto the basis. Non-finite
    /// and negative radiance counts as 0, as in light extraction.
    pub fn project(env: &Environment) -> Self {
        let env = env.downsampled(PROJECTION_MAX_WIDTH);
        let img = &env.image;
        let (w, h) = (img.width, img.height);
        let mut coefficients = [[0.0; 3]; 9];
        for row in 0..h {
            let omega = envmap::texel_solid_angle(row, w, h);
            for col in 0..w {
                let l = clean(img.get(col, row));
                if l == [0.0; 3] {
                    continue;
                }
                let d = env.world_from_environment * envmap::texel_direction(col, row, w, h);
                for (k, y) in basis(d).into_iter().enumerate() {
                    for c in 0..3 {
                        coefficients[k][c] += l[c] * y * omega;
                    }
                }
            }
        }
        Self { coefficients }
    }

    /// Irradiance on a surface with unit normal `n`, per channel; never
    /// negative (the truncated series can dip below 0 opposite a sun).
    pub fn irradiance(&self, n: DVec3) -> [f64; 3] {
        let y = basis(n);
        let mut e = [0.0; 3];
        for k in 0..9 {
            for c in 0..3 {
                e[c] += BAND_FACTOR[k] * self.coefficients[k][c] * y[k];
            }
        }
        e.map(|v| v.max(0.0))
    }

    /// The coefficients already multiplied by their band factor (what a
    /// shader needs: E = Σ_k c_k · Y_k(n)).
    pub fn convolved(&self) -> [[f64; 3]; 9] {
        let mut out = self.coefficients;
        for (k, row) in out.iter_mut().enumerate() {
            for v in row.iter_mut() {
                *v *= BAND_FACTOR[k];
            }
        }
        out
    }
}

fn clean(rgb: [f32; 3]) -> [f64; 3] {
    let l = rgb.map(|v| f64::from(v).max(0.0));
    if l.iter().all(|v| v.is_finite()) {
        l
    } else {
        [0.0; 3]
    }
}

/// Unshadowed irradiance on a surface with normal `n`, by quadrature of the
/// whole map (at most `max_width` wide): the reference the SH and light
/// approximations are judged against.
pub fn unshadowed_irradiance(
    env: &Environment,
    normals: &[DVec3],
    max_width: u32,
) -> Vec<[f64; 3]> {
    let env = env.downsampled(max_width);
    let img = &env.image;
    let (w, h) = (img.width, img.height);
    let mut texels = Vec::with_capacity((w * h) as usize);
    for row in 0..h {
        let omega = envmap::texel_solid_angle(row, w, h);
        for col in 0..w {
            let l = clean(img.get(col, row));
            if l != [0.0; 3] {
                let d = env.world_from_environment * envmap::texel_direction(col, row, w, h);
                texels.push((d, l.map(|v| v * omega)));
            }
        }
    }
    normals
        .iter()
        .map(|n| {
            let mut e = [0.0; 3];
            for (d, p) in &texels {
                let c = n.dot(*d);
                if c > 0.0 {
                    for k in 0..3 {
                        e[k] += p[k] * c;
                    }
                }
            }
            e
        })
        .collect()
}

/// `count` unit directions spread evenly over the sphere (Fibonacci).
pub fn sphere_directions(count: usize) -> Vec<DVec3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..count)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / count as f64;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = golden * i as f64;
            DVec3::new(r * phi.cos(), r * phi.sin(), z)
        })
        .collect()
}

/// How far SH9 irradiance is from the exact unshadowed irradiance, over
/// normals in every direction: Σ|E_sh − E| / Σ E in luminance. It measures
/// the environment's frequency content where it matters for a diffuse
/// surface (0.01–0.03 for an overcast sky, 0.1+ with a sun).
pub fn sh9_residual(env: &Environment) -> f64 {
    let sh = Sh9::project(env);
    let normals = sphere_directions(256);
    let exact = unshadowed_irradiance(env, &normals, PROJECTION_MAX_WIDTH);
    let (mut num, mut den) = (0.0, 0.0);
    for (n, e) in normals.iter().zip(&exact) {
        num += (luminance(sh.irradiance(*n)) - luminance(*e)).abs();
        den += luminance(*e);
    }
    if den > 0.0 { num / den } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::RgbImage;
    use glam::DMat3;
    use std::sync::Arc;

    fn env_from(w: u32, f: impl Fn(DVec3) -> f32) -> Environment {
        let h = w / 2;
        let img = RgbImage::from_fn(w, h, |c, r| {
            let v = f(envmap::texel_direction(c, r, w, h));
            [v, v, v]
        });
        Environment::new(Arc::new(img), DMat3::IDENTITY)
    }

    #[test]
    fn a_uniform_sky_gives_pi_times_radiance_in_every_direction() {
        let env = env_from(128, |_| 2.0);
        let sh = Sh9::project(&env);
        for n in sphere_directions(32) {
            let e = sh.irradiance(n)[0];
            assert!((e - 2.0 * std::f64::consts::PI).abs() < 1e-3, "{e}");
        }
        assert!(sh9_residual(&env) < 1e-3);
    }

    #[test]
    fn a_linear_gradient_is_reproduced_exactly() {
        // L = 1 + 0.5·z lies in bands 0 and 1; E(n) = π + (π/3)·n_z exactly.
        let env = env_from(256, |d| 1.0 + 0.5 * d.z as f32);
        let sh = Sh9::project(&env);
        for n in sphere_directions(16) {
            let want = std::f64::consts::PI * (1.0 + n.z / 3.0);
            let e = sh.irradiance(n)[0];
            assert!((e - want).abs() < 5e-3 * want, "{e} vs {want}");
        }
    }

    #[test]
    fn a_sun_has_a_large_residual_and_the_series_never_goes_negative() {
        let sun = DVec3::new(0.3, 0.2, 0.93).normalize();
        let env = env_from(128, |d| if d.dot(sun) > 0.995 { 5e4 } else { 0.1 });
        assert!(sh9_residual(&env) > 0.05, "{}", sh9_residual(&env));
        let sh = Sh9::project(&env);
        assert!(sh.irradiance(-sun).iter().all(|&v| v >= 0.0));
    }

    #[test]
    fn rotation_of_the_environment_rotates_the_irradiance() {
        let env = env_from(128, |d| (1.0 + d.x).max(0.0) as f32);
        let r = DMat3::from_rotation_z(0.7);
        let rotated = Environment::new(env.image.clone(), r);
        let (a, b) = (Sh9::project(&env), Sh9::project(&rotated));
        for n in sphere_directions(8) {
            let ea = a.irradiance(n)[0];
            let eb = b.irradiance(r * n)[0];
            assert!((ea - eb).abs() < 1e-2 * ea.max(1.0), "{ea} {eb}");
        }
    }
}
