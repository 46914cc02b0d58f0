//! Irradiance at a texel from directional lights, with ray-traced shadows.

use crate::lighting::DirectionalLight;
use crate::scene::{RayCaster, atlas::TexelGeometry};

/// E = Σ_j I_j · max(0, n·ω_j) · V_j, per channel.
pub fn irradiance(
    caster: &RayCaster,
    texel: &TexelGeometry,
    lights: &[DirectionalLight],
) -> [f64; 3] {
    let mut e = [0.0; 3];
    for light in lights {
        let cos = light.cosine_factor(texel.normal.dot(light.direction_world));
        if cos <= 0.0 {
            continue;
        }
        if !caster.visible_towards(
            texel.position,
            texel.normal,
            light.shadow_direction(texel.normal),
        ) {
            continue;
        }
        for c in 0..3 {
            e[c] += light.irradiance[c] * cos;
        }
    }
    e
}

/// E = Σ_j I_j · max(0, n·ω_j): the lights with no visibility term.
pub fn unshadowed(texel: &TexelGeometry, lights: &[DirectionalLight]) -> [f64; 3] {
    let mut e = [0.0; 3];
    for light in lights {
        let cos = light.cosine_factor(texel.normal.dot(light.direction_world));
        if cos > 0.0 {
            for c in 0..3 {
                e[c] += light.irradiance[c] * cos;
            }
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
