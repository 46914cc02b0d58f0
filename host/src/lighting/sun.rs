//! A dominant sun, split from the rest of the sky.
//!
//! SH9 cannot hold a sun (its residual is 10 % and more), and a sun's hard
//! shadow is most of what visibility adds. So the "sun + SH9" rung gives the
//! sun its own light and shadow and leaves the smooth rest of the sky to
//! nine coefficients. The sun is the brightest texel and its neighbourhood
//! within [`SUN_RADIUS_DEGREES`] that is at least [`SUN_RELATIVE_RADIANCE`]
//! of its radiance: compact and far brighter than the sky.

use super::envmap::{Environment, luminance};
use super::extract::{DirectionalLight, EXTRACTION_MAX_WIDTH, lights_from_partition, texels};
use crate::image::RgbImage;
use std::sync::Arc;

/// Largest angular radius of what counts as the sun (the solar disc is
/// 0.27°; a lens and the map's texels blur it to a few degrees).
pub const SUN_RADIUS_DEGREES: f64 = 6.0;
/// Texels of the sun region are at least this fraction of its peak radiance.
pub const SUN_RELATIVE_RADIANCE: f64 = 0.05;

#[derive(Clone, Debug)]
pub struct Sun {
    pub light: DirectionalLight,
    /// The sun's share of the map's luminous power (0..1).
    pub fraction: f64,
    /// The map with the sun's texels set to zero.
    pub sky: Environment,
}

/// Splits the sun from `env`; None for a black map.
pub fn split_sun(env: &Environment) -> Option<Sun> {
    let env = env.downsampled(EXTRACTION_MAX_WIDTH);
    let (texels, w, h) = texels(&env);
    let total: f64 = texels.iter().map(|t| t.weight).sum();
    if !(total > 0.0) {
        return None;
    }
    let radiance = |i: usize| {
        let p = env.image.pixels[i];
        luminance([p[0] as f64, p[1] as f64, p[2] as f64])
    };
    let peak = (0..texels.len())
        .filter(|&i| radiance(i).is_finite())
        .max_by(|&a, &b| radiance(a).total_cmp(&radiance(b)))?;
    let peak_radiance = radiance(peak);
    let cos_radius = SUN_RADIUS_DEGREES.to_radians().cos();
    let centre = texels[peak].direction;
    let region: Vec<u32> = texels
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let in_sun = t.direction.dot(centre) >= cos_radius
                && radiance(i) >= SUN_RELATIVE_RADIANCE * peak_radiance;
            u32::from(!in_sun)
        })
        .collect();
    let sun_power: f64 = texels
        .iter()
        .zip(&region)
        .filter(|(_, r)| **r == 0)
        .map(|(t, _)| t.weight)
        .sum();
    let lights = lights_from_partition(&env, &texels, &region, total);
    // Region 0 is the sun; it is never empty (it holds the peak).
    let light = *lights.first()?;
    let mut sky = RgbImage::new(w, h);
    for (i, (p, r)) in env.image.pixels.iter().zip(&region).enumerate() {
        sky.pixels[i] = if *r == 0 { [0.0; 3] } else { *p };
    }
    Some(Sun {
        light,
        fraction: sun_power / total,
        sky: Environment::new(Arc::new(sky), env.world_from_environment),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lighting::sh::{Sh9, sh9_residual, sphere_directions, unshadowed_irradiance};
    use glam::{DMat3, DVec3};
    use rhocap_shared::envmap;

    fn sky_with_sun(sun: DVec3, sun_radiance: f32) -> Environment {
        let (w, h) = (256, 128);
        let img = RgbImage::from_fn(w, h, |c, r| {
            let d = envmap::texel_direction(c, r, w, h);
            let sky = (0.5 + 0.5 * d.y.max(0.0)) as f32;
            if d.dot(sun) > 0.9995 {
                [sun_radiance; 3]
            } else {
                [sky; 3]
            }
        });
        Environment::new(Arc::new(img), DMat3::IDENTITY)
    }

    #[test]
    fn the_sun_is_found_and_the_rest_is_smooth_enough_for_sh9() {
        let dir = DVec3::new(0.4, 0.8, 0.2).normalize();
        let env = sky_with_sun(dir, 2e5);
        let sun = split_sun(&env).unwrap();
        assert!(sun.light.direction_world.dot(dir) > 0.999);
        assert!(sun.fraction > 0.9, "{}", sun.fraction);
        assert!(sh9_residual(&env) > 0.05);
        assert!(sh9_residual(&sun.sky) < 0.03, "{}", sh9_residual(&sun.sky));
        // Sun light + SH9 of the sky reproduce the whole map's irradiance.
        let sh = Sh9::project(&sun.sky);
        let normals = sphere_directions(64);
        let exact = unshadowed_irradiance(&env, &normals, 256);
        let (mut err, mut sum) = (0.0, 0.0);
        for (n, e) in normals.iter().zip(&exact) {
            let f = sun.light.cosine_factor(n.dot(sun.light.direction_world));
            let approx = sh.irradiance(*n)[0] + sun.light.irradiance[0] * f;
            err += (approx - e[0]).abs();
            sum += e[0];
        }
        assert!(err / sum < 0.03, "{}", err / sum);
    }

    #[test]
    fn an_overcast_sky_has_no_dominant_sun_and_black_has_none() {
        let env = sky_with_sun(DVec3::Y, 1.0);
        let sun = split_sun(&env).unwrap();
        assert!(sun.fraction < 0.2, "{}", sun.fraction);
        let black = Environment::new(Arc::new(RgbImage::new(64, 32)), DMat3::IDENTITY);
        assert!(split_sun(&black).is_none());
    }
}
