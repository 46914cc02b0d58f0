//! Irradiance at a texel from directional lights, with ray-traced shadows.

use crate::lighting::DirectionalLight;
use crate::lighting::extract::CosineFactors;
use crate::scene::{RayCaster, atlas::TexelGeometry};

/// E = Σ_j I_j · max(0, n·ω_j) · V_j, per channel.
pub fn irradiance(
    caster: &RayCaster,
    texel: &TexelGeometry,
    lights: &[DirectionalLight],
) -> [f64; 3] {
    shadowed(caster, texel, lights, exact)
}

/// As [`irradiance`], light j's cosine factor from `factors[j]` (its
/// table, where it serves the light): a frame's every texel asks it.
pub fn irradiance_tabulated(
    caster: &RayCaster,
    texel: &TexelGeometry,
    lights: &[DirectionalLight],
    factors: &[CosineFactors],
) -> [f64; 3] {
    shadowed(caster, texel, lights, tabulated(factors))
}

/// [`sum`] with a shadow ray towards each light that reaches the texel.
fn shadowed(
    caster: &RayCaster,
    texel: &TexelGeometry,
    lights: &[DirectionalLight],
    factor: impl Fn(usize, &DirectionalLight, f64) -> f64,
) -> [f64; 3] {
    sum(texel, lights, factor, |l| {
        caster.visible_towards(
            texel.position,
            texel.normal,
            l.shadow_direction(texel.normal),
        )
    })
}

/// E = Σ_j I_j · max(0, n·ω_j): the lights with no visibility term.
pub fn unshadowed(texel: &TexelGeometry, lights: &[DirectionalLight]) -> [f64; 3] {
    sum(texel, lights, exact, |_| true)
}

/// As [`unshadowed`], with the cosine factors of `factors`.
pub fn unshadowed_tabulated(
    texel: &TexelGeometry,
    lights: &[DirectionalLight],
    factors: &[CosineFactors],
) -> [f64; 3] {
    sum(texel, lights, tabulated(factors), |_| true)
}

fn exact(_: usize, light: &DirectionalLight, cos: f64) -> f64 {
    light.cosine_factor(cos)
}

fn tabulated(factors: &[CosineFactors]) -> impl Fn(usize, &DirectionalLight, f64) -> f64 + '_ {
    move |j, light, cos| match factors.get(j) {
        Some(t) if t.serves(light) => t.at(cos),
        _ => light.cosine_factor(cos),
    }
}

/// Σ_j I_j · f_j(n·ω_j) over the lights with a positive factor that `lit`.
fn sum(
    texel: &TexelGeometry,
    lights: &[DirectionalLight],
    factor: impl Fn(usize, &DirectionalLight, f64) -> f64,
    lit: impl Fn(&DirectionalLight) -> bool,
) -> [f64; 3] {
    let mut e = [0.0; 3];
    for (j, light) in lights.iter().enumerate() {
        let f = factor(j, light, texel.normal.dot(light.direction_world));
        if f <= 0.0 || !lit(light) {
            continue;
        }
        for c in 0..3 {
            e[c] += light.irradiance[c] * f;
        }
    }
    e
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Mesh;
    use glam::{DVec2, DVec3};

    /// A floor with a wall standing on it: the wall shadows half the floor
    /// from a low light.
    fn floor_and_wall() -> Mesh {
        let mut m = Mesh::default();
        let mut quad = |p: [DVec3; 4], n: DVec3| {
            let base = m.positions.len() as u32;
            m.positions.extend(p);
            m.normals.extend([n; 4]);
            m.uvs.extend([DVec2::ZERO, DVec2::X, DVec2::ONE, DVec2::Y]);
            m.triangles.push([base, base + 1, base + 2]);
            m.triangles.push([base, base + 2, base + 3]);
        };
        quad(
            [
                DVec3::new(-2.0, 0.0, 2.0),
                DVec3::new(2.0, 0.0, 2.0),
                DVec3::new(2.0, 0.0, -2.0),
                DVec3::new(-2.0, 0.0, -2.0),
            ],
            DVec3::Y,
        );
        quad(
            [
                DVec3::new(-2.0, 0.0, 0.0),
                DVec3::new(2.0, 0.0, 0.0),
                DVec3::new(2.0, 1.0, 0.0),
                DVec3::new(-2.0, 1.0, 0.0),
            ],
            DVec3::Z,
        );
        m
    }

    #[test]
    fn shadowed_texels_lose_exactly_the_blocked_light() {
        let mesh = floor_and_wall();
        let caster = RayCaster::new(&mesh);
        let from_front =
            DirectionalLight::point(DVec3::new(0.0, 1.0, 1.0).normalize(), [2.0, 1.0, 0.5]);
        let from_above = DirectionalLight::point(DVec3::Y, [1.0; 3]);
        let texel = |z: f64| TexelGeometry {
            triangle: 0,
            bary: DVec3::ONE / 3.0,
            position: DVec3::new(0.0, 0.0, z),
            normal: DVec3::Y,
        };
        let lights = [from_front, from_above];
        let c = std::f64::consts::FRAC_1_SQRT_2;
        // In front of the wall: both lights.
        let e = irradiance(&caster, &texel(0.5), &lights);
        assert!((e[0] - (2.0 * c + 1.0)).abs() < 1e-9, "{e:?}");
        // Behind the wall, within its shadow: only the light from above.
        let e = irradiance(&caster, &texel(-0.5), &lights);
        assert!((e[0] - 1.0).abs() < 1e-9, "{e:?}");
        // Light behind the surface contributes nothing.
        let below = DirectionalLight::point(-DVec3::Y, [1e9; 3]);
        assert_eq!(irradiance(&caster, &texel(0.5), &[below]), [0.0; 3]);
    }
}
