//! Procedural meshes with UV atlases: for benchmarks, tests and synthesis.

use super::Mesh;
use glam::{DVec2, DVec3};

/// A UV sphere of radius 1 at the origin: `segments` around, `segments/2`
/// from pole to pole, lat-long UVs (seam vertices split), outward normals,
/// counter-clockwise faces seen from outside. 2·s·(s/2) − 2·s triangles.
pub fn uv_sphere(segments: u32) -> Mesh {
    let segments = segments.max(3);
    let rings = (segments / 2).max(2);
    let mut mesh = Mesh::default();
    for r in 0..=rings {
        let v = 1.0 - r as f64 / rings as f64;
        let theta = std::f64::consts::PI * r as f64 / rings as f64;
        for s in 0..=segments {
            let u = s as f64 / segments as f64;
            let phi = 2.0 * std::f64::consts::PI * u;
            let p = DVec3::new(
                theta.sin() * phi.cos(),
                theta.cos(),
                -theta.sin() * phi.sin(),
            );
            mesh.positions.push(p);
            mesh.normals.push(p);
            mesh.uvs.push(DVec2::new(u, v));
        }
    }
    let stride = segments + 1;
    for r in 0..rings {
        for s in 0..segments {
            let a = r * stride + s;
            let b = a + stride;
            if r != 0 {
                mesh.triangles.push([a, b, a + 1]);
            }
            if r != rings - 1 {
                mesh.triangles.push([a + 1, b, b + 1]);
            }
        }
    }
    mesh
}

/// A band of a sphere of `radius` between polar angles `theta` (from +y),
/// `segments` around and `rings` across, its UVs filling `uv_rect`
/// (min, max); normals outward, or inward (and the winding flipped) for
/// the inside of a shell.
fn sphere_band(
    mesh: &mut Mesh,
    radius: f64,
    theta: (f64, f64),
    (segments, rings): (u32, u32),
    uv_rect: (DVec2, DVec2),
    inward: bool,
) {
    let base = mesh.positions.len() as u32;
    for r in 0..=rings {
        let t = r as f64 / rings as f64;
        let th = theta.0 + (theta.1 - theta.0) * t;
        for s in 0..=segments {
            let u = s as f64 / segments as f64;
            let phi = std::f64::consts::TAU * u;
            let n = DVec3::new(th.sin() * phi.cos(), th.cos(), -th.sin() * phi.sin());
            mesh.positions.push(n * radius);
            mesh.normals.push(if inward { -n } else { n });
            mesh.uvs
                .push(uv_rect.0 + (uv_rect.1 - uv_rect.0) * DVec2::new(u, 1.0 - t));
        }
    }
    push_grid(mesh, base, segments, rings, inward);
}

/// Two triangles per cell of a (segments + 1) × (rings + 1) vertex grid
/// starting at `base`; cells with a degenerate (pole) edge keep one.
fn push_grid(mesh: &mut Mesh, base: u32, segments: u32, rings: u32, flip: bool) {
    let stride = segments + 1;
    let degenerate = |a: u32, b: u32| {
        (mesh.positions[a as usize] - mesh.positions[b as usize]).length_squared() < 1e-24
    };
    let mut tris = Vec::new();
    for r in 0..rings {
        for s in 0..segments {
            let a = base + r * stride + s;
            let b = a + stride;
            for t in [[a, b, a + 1], [a + 1, b, b + 1]] {
                let [p, q, w] = t;
                if degenerate(p, q) || degenerate(q, w) || degenerate(w, p) {
                    continue;
                }
                tris.push(if flip { [p, w, q] } else { t });
            }
        }
    }
    mesh.triangles.extend(tris);
}

/// A concave object for benchmarks: a bowl (a unit sphere with its top
/// cap cut away, 0.15 thick, inside and outside and the rim between) around
/// a core sphere of radius 0.45, so surfaces shadow and see each other.
/// Each part has its own region of the UV atlas. About `triangles`
/// triangles (never fewer).
pub fn shader_ball(triangles: usize) -> Mesh {
    use std::f64::consts::PI;
    let cut = 50f64.to_radians();
    let count = |s: u32| {
        let band = ((s as f64 / 2.0) * (PI - cut) / PI).ceil() as usize;
        // outer + inner bands (one pole each), the rim, the core.
        2 * (2 * s as usize * band - s as usize) + 2 * s as usize + s as usize * s as usize
            - 2 * s as usize
    };
    let mut s = 8u32;
    while count(s) < triangles {
        s += 2;
    }
    let band = ((s as f64 / 2.0) * (PI - cut) / PI).ceil() as u32;
    let (inner, outer) = (0.85, 1.0);
    let uv = |a: (f64, f64), b: (f64, f64)| (DVec2::new(a.0, a.1), DVec2::new(b.0, b.1));
    let mut mesh = Mesh::default();
    sphere_band(
        &mut mesh,
        outer,
        (cut, PI),
        (s, band),
        uv((0.0, 0.0), (0.49, 1.0)),
        false,
    );
    sphere_band(
        &mut mesh,
        inner,
        (cut, PI),
        (s, band),
        uv((0.51, 0.0), (1.0, 0.45)),
        true,
    );
    // The rim: the cone at the cut between the two shells. It faces up
    // and in, towards the opening (−∂n/∂θ), wound so that the bowl is one
    // closed surface (`Mesh::closure`).
    let base = mesh.positions.len() as u32;
    for r in 0..=1u32 {
        let radius = if r == 0 { outer } else { inner };
        for i in 0..=s {
            let u = i as f64 / s as f64;
            let phi = std::f64::consts::TAU * u;
            let d = DVec3::new(cut.sin() * phi.cos(), cut.cos(), -cut.sin() * phi.sin());
            let up_in = DVec3::new(-cut.cos() * phi.cos(), cut.sin(), cut.cos() * phi.sin());
            mesh.positions.push(d * radius);
            mesh.normals.push(up_in);
            mesh.uvs
                .push(DVec2::new(0.51 + 0.49 * u, 0.47 + 0.04 * (1.0 - r as f64)));
        }
    }
    push_grid(&mut mesh, base, s, 1, true);
    sphere_band(
        &mut mesh,
        0.45,
        (0.0, PI),
        (s, s / 2),
        uv((0.51, 0.53), (1.0, 1.0)),
        false,
    );
    mesh
}

/// The segment count whose sphere has about `triangles` triangles.
pub fn sphere_segments_for(triangles: usize) -> u32 {
    // t = s² − 2s  ⇒  s = 1 + √(1 + t)
    (1.0 + (1.0 + triangles as f64).sqrt()).round() as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shader_ball_is_concave_with_a_clean_atlas() {
        let m = shader_ball(55_000);
        let n = m.triangles.len();
        assert!((55_000..60_000).contains(&n), "{n} triangles");
        m.validate().unwrap();
        // Every triangle has UV area, inside the unit square, and no two
        // parts' UV regions overlap: the geometry atlas keeps nearly every
        // triangle's texels.
        for t in &m.triangles {
            let [a, b, c] = t.map(|i| m.uvs[i as usize]);
            assert!((b - a).perp_dot(c - a).abs() > 0.0);
            for p in [a, b, c] {
                assert!((0.0..=1.0).contains(&p.x) && (0.0..=1.0).contains(&p.y));
            }
        }
        let atlas = crate::scene::GeometryAtlas::build(&m, 512, 512);
        assert_eq!(atlas.degenerate_uv_triangles, 0);
        assert!(atlas.covered() > 100_000, "{} texels", atlas.covered());
        // Concave: rays from the core outwards hit the bowl.
        let caster = crate::scene::RayCaster::new(&m);
        let down = caster.closest_hit(DVec3::new(0.0, -0.5, 0.0), -DVec3::Y, 0.0, 10.0);
        assert!(
            down.is_some_and(|h| (h.distance - 0.35).abs() < 0.01),
            "{down:?}"
        );
    }

    #[test]
    fn the_shader_ball_is_closed_and_its_normals_face_as_its_faces() {
        for triangles in [500, 55_000] {
            let m = shader_ball(triangles);
            assert_eq!(m.closure(), Some(crate::scene::Closure::Outward));
            // Each corner's normal within 30° of its face's (the rim's
            // once lay in the rim's own plane).
            for (t, tri) in m.triangles.iter().enumerate() {
                let face = m.face_normal(t).expect("no degenerate face");
                for &i in tri {
                    let cos = m.normals[i as usize].dot(face);
                    assert!(cos > 0.866, "triangle {t}, corner {i}: cos {cos}");
                }
            }
        }
    }

    #[test]
    fn sphere_triangle_counts() {
        assert_eq!(uv_sphere(12).triangles.len(), 120);
        let s = sphere_segments_for(100_000);
        let n = uv_sphere(s).triangles.len();
        assert!((n as f64 - 1e5).abs() < 1e3, "{n}");
        uv_sphere(12).validate().unwrap();
    }
}
