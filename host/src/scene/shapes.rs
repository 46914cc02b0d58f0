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

/// The segment count whose sphere has about `triangles` triangles.
pub fn sphere_segments_for(triangles: usize) -> u32 {
    // t = s² − 2s  ⇒  s = 1 + √(1 + t)
    (1.0 + (1.0 + triangles as f64).sqrt()).round() as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_triangle_counts() {
        assert_eq!(uv_sphere(12).triangles.len(), 120);
        let s = sphere_segments_for(100_000);
        let n = uv_sphere(s).triangles.len();
        assert!((n as f64 - 1e5).abs() < 1e3, "{n}");
        uv_sphere(12).validate().unwrap();
    }
}
