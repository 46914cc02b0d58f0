//! Environment-map direction convention, identical to Mitsuba 3's `envmap` emitter so maps
//! written by rhocap render the same in Mitsuba.
//!
//! A lat-long map is W × H texels (conventionally W = 2H), row 0 at the top. Texel (col, row)
//! has its centre at u = (col + 0.5)/W, v = (row + 0.5)/H. The direction *towards the light*
//! for (u, v) is, with φ = 2πu and θ = πv,
//! d = (sin θ · sin φ, cos θ, −sin θ · cos φ):
//! +y is up (v = 0), u = 0 looks along −z and u = 0.5 along +z.

use core::f64::consts::PI;

use glam::{DVec2, DVec3};

/// Unit direction towards the light for map coordinates `uv` (u, v in [0, 1]).
pub fn direction_from_uv(uv: DVec2) -> DVec3 {
    direction_from_angles(polar_sin_cos(uv.y), azimuth_sin_cos(uv.x))
}

/// (sin θ, cos θ) of the polar angle θ = πv.
pub fn polar_sin_cos(v: f64) -> (f64, f64) {
    let theta = PI * v;
    (libm::sin(theta), libm::cos(theta))
}

/// (sin φ, cos φ) of the azimuth φ = 2πu.
pub fn azimuth_sin_cos(u: f64) -> (f64, f64) {
    let phi = 2.0 * PI * u;
    (libm::sin(phi), libm::cos(phi))
}

/// The direction from the sines and cosines of θ and φ: what
/// `direction_from_uv` gives, without the trigonometry (a map's rows share
/// θ and its columns φ, so a whole map needs W + H pairs, not W·H).
pub fn direction_from_angles((sin_t, cos_t): (f64, f64), (sin_p, cos_p): (f64, f64)) -> DVec3 {
    DVec3::new(sin_t * sin_p, cos_t, -sin_t * cos_p)
}

/// Map coordinates of direction `d` (need not be normalised): u in [0, 1), v in [0, 1].
/// The zero vector maps to (0, 0.5).
pub fn uv_from_direction(d: DVec3) -> DVec2 {
    let len = d.length();
    let cos_t = if len > 0.0 {
        (d.y / len).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    let mut u = libm::atan2(d.x, -d.z) / (2.0 * PI);
    if u < 0.0 {
        u += 1.0;
    }
    // atan2 may round to exactly 2π/2π for tiny negative angles.
    if u >= 1.0 {
        u = 0.0;
    }
    DVec2::new(u, libm::acos(cos_t) / PI)
}

/// Centre of texel (col, row) in map coordinates.
pub fn texel_center_uv(col: u32, row: u32, width: u32, height: u32) -> DVec2 {
    DVec2::new(
        (col as f64 + 0.5) / width as f64,
        (row as f64 + 0.5) / height as f64,
    )
}

/// Direction towards the light through the centre of texel (col, row).
pub fn texel_direction(col: u32, row: u32, width: u32, height: u32) -> DVec3 {
    direction_from_uv(texel_center_uv(col, row, width, height))
}

/// Exact solid angle (steradians) of any texel in `row`: (2π/W)·(cos θ_top − cos θ_bottom).
/// Rows near the poles are smaller; the whole map sums to 4π.
pub fn texel_solid_angle(row: u32, width: u32, height: u32) -> f64 {
    let theta_top = PI * row as f64 / height as f64;
    let theta_bottom = PI * (row as f64 + 1.0) / height as f64;
    2.0 * PI / width as f64 * (libm::cos(theta_top) - libm::cos(theta_bottom))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: DVec3, b: DVec3) -> bool {
        (a - b).length() < 1e-12
    }

    #[test]
    fn hand_values() {
        // φ = π, θ = π/2 → (sin π, 0, −cos π) = (0, 0, 1).
        assert!(close(direction_from_uv(DVec2::new(0.5, 0.5)), DVec3::Z));
        assert!(close(direction_from_uv(DVec2::new(0.0, 0.5)), DVec3::NEG_Z));
        // φ = π/2 → +x; φ = 3π/2 → −x.
        assert!(close(direction_from_uv(DVec2::new(0.25, 0.5)), DVec3::X));
        assert!(close(
            direction_from_uv(DVec2::new(0.75, 0.5)),
            DVec3::NEG_X
        ));
        assert!(close(direction_from_uv(DVec2::new(0.3, 0.0)), DVec3::Y));
        assert!(close(direction_from_uv(DVec2::new(0.3, 1.0)), DVec3::NEG_Y));
        // Row 0 is the top of the sky.
        let d = texel_direction(0, 0, 64, 32);
        assert!(d.y > 0.99);
        let d = texel_direction(10, 31, 64, 32);
        assert!(d.y < -0.99);
        assert_eq!(
            texel_center_uv(0, 0, 64, 32),
            DVec2::new(0.5 / 64.0, 0.5 / 32.0)
        );
        let uv = uv_from_direction(DVec3::new(0.0, 0.0, 5.0));
        assert!((uv - DVec2::new(0.5, 0.5)).length() < 1e-15);
        let uv = uv_from_direction(DVec3::NEG_Z);
        assert!((uv - DVec2::new(0.0, 0.5)).length() < 1e-15);
        let uv = uv_from_direction(DVec3::new(-1.0, 0.0, -1e-300));
        assert!(uv.x < 1.0 && (uv.x - 0.75).abs() < 1e-12);
    }

    #[test]
    fn solid_angles_sum_to_4pi() {
        for (w, h) in [(2, 1), (8, 4), (64, 32), (1024, 512), (5, 7)] {
            let total: f64 = (0..h).map(|r| texel_solid_angle(r, w, h) * w as f64).sum();
            assert!((total - 4.0 * PI).abs() < 1e-10, "{w}x{h}: {total}");
        }
        // A small equatorial texel is close to its (dφ·dθ) approximation.
        let (w, h) = (2048, 1024);
        let approx = (2.0 * PI / w as f64) * (PI / h as f64);
        assert!((texel_solid_angle(h / 2, w, h) / approx - 1.0).abs() < 1e-5);
    }

    proptest! {
        #[test]
        fn uv_round_trip(u in 0.0..1.0f64, v in 0.001..0.999f64, scale in 0.01..100.0f64) {
            let d = direction_from_uv(DVec2::new(u, v));
            prop_assert!((d.length() - 1.0).abs() < 1e-12);
            let uv = uv_from_direction(d * scale);
            // u wraps: 0 and 1 are the same meridian.
            let du = (uv.x - u).abs();
            prop_assert!(du.min(1.0 - du) < 1e-9, "{u} {v} -> {uv}");
            prop_assert!((uv.y - v).abs() < 1e-9);
            prop_assert!((0.0..1.0).contains(&uv.x));
        }

        #[test]
        fn direction_round_trip(x in -1.0..1.0f64, y in -1.0..1.0f64, z in -1.0..1.0f64) {
            let d = DVec3::new(x, y, z);
            prop_assume!(d.length() > 1e-3);
            let back = direction_from_uv(uv_from_direction(d));
            prop_assert!((back - d.normalize()).length() < 1e-9);
        }
    }
}
