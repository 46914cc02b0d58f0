//! The geometry atlas: for every atlas texel whose centre lies inside a
//! triangle of the UV layout, the triangle, barycentrics, world position and
//! unit normal there. Built once per mesh and atlas size; every per-texel
//! stage (inverse texturing, irradiance, fusion) iterates over it.

use super::Mesh;
use glam::{DVec2, DVec3};
use rhocap_shared::atlas::texel_coords_from_uv;

/// What one covered texel knows about the surface.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TexelGeometry {
    pub triangle: u32,
    pub bary: DVec3,
    pub position: DVec3,
    pub normal: DVec3,
}

#[derive(Clone, Debug)]
pub struct GeometryAtlas {
    pub width: u32,
    pub height: u32,
    /// Row-major, row 0 at the top (v ≈ 1), `None` outside the UV layout.
    pub texels: Vec<Option<TexelGeometry>>,
    /// Triangles skipped because their UV area is (numerically) zero.
    pub degenerate_uv_triangles: usize,
}

impl GeometryAtlas {
    pub fn build(mesh: &Mesh, width: u32, height: u32) -> Self {
        let mut texels = vec![None; width as usize * height as usize];
        let mut degenerate = 0;
        for (ti, tri) in mesh.triangles.iter().enumerate() {
            let uv = tri.map(|i| texel_coords_from_uv(mesh.uvs[i as usize], width, height));
            let area2 = (uv[1] - uv[0]).perp_dot(uv[2] - uv[0]);
            // Less than a millionth of a texel: no texel centre can be inside
            // in a stable way, and barycentrics would divide by ~0.
            if area2.abs() < 2e-6 {
                degenerate += 1;
                continue;
            }
            let lo = uv[0].min(uv[1]).min(uv[2]);
            let hi = uv[0].max(uv[1]).max(uv[2]);
            let c0 = (lo.x - 0.5).floor().max(0.0) as u32;
            let r0 = (lo.y - 0.5).floor().max(0.0) as u32;
            let c1 = ((hi.x - 0.5).ceil().max(0.0) as u32).min(width - 1);
            let r1 = ((hi.y - 0.5).ceil().max(0.0) as u32).min(height - 1);
            for row in r0..=r1 {
                for col in c0..=c1 {
                    let p = DVec2::new(col as f64 + 0.5, row as f64 + 0.5);
                    let w1 = (p - uv[0]).perp_dot(uv[2] - uv[0]) / area2;
                    let w2 = (uv[1] - uv[0]).perp_dot(p - uv[0]) / area2;
                    let w0 = 1.0 - w1 - w2;
                    const EDGE: f64 = -1e-9;
                    if w0 < EDGE || w1 < EDGE || w2 < EDGE {
                        continue;
                    }
                    let slot = &mut texels[(row * width + col) as usize];
                    if slot.is_some() {
                        continue; // shared edge: the first triangle keeps it
                    }
                    let bary = DVec3::new(w0, w1, w2).max(DVec3::ZERO);
                    let bary = bary / bary.element_sum();
                    *slot = Some(TexelGeometry {
                        triangle: ti as u32,
                        bary,
                        position: mesh.position(ti, bary),
                        normal: mesh.shading_normal(ti, bary),
                    });
                }
            }
        }
        Self {
            width,
            height,
            texels,
            degenerate_uv_triangles: degenerate,
        }
    }

    /// Number of texels inside the UV layout.
    pub fn covered(&self) -> usize {
        self.texels.iter().filter(|t| t.is_some()).count()
    }

    /// Indices of covered texels (the work list of every per-texel stage).
    pub fn covered_indices(&self) -> Vec<u32> {
        self.texels
            .iter()
            .enumerate()
            .filter_map(|(i, t)| t.map(|_| i as u32))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad() -> Mesh {
        Mesh {
            positions: vec![
                DVec3::new(0.0, 0.0, 0.0),
                DVec3::new(2.0, 0.0, 0.0),
                DVec3::new(2.0, 0.0, -2.0),
                DVec3::new(0.0, 0.0, -2.0),
            ],
            normals: vec![DVec3::Y; 4],
            uvs: vec![DVec2::ZERO, DVec2::X, DVec2::ONE, DVec2::Y],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn full_square_covers_every_texel_once_with_exact_positions() {
        let atlas = GeometryAtlas::build(&quad(), 8, 4);
        assert_eq!(atlas.covered(), 32);
        // Texel (col 0, row 0) is at u = 1/16, v = 1 - 1/8: world x = 2u, z = -2v.
        let t = atlas.texels[0].unwrap();
        assert!((t.position - DVec3::new(2.0 / 16.0, 0.0, -2.0 * (1.0 - 0.125))).length() < 1e-12);
        assert_eq!(t.normal, DVec3::Y);
    }

    #[test]
    fn zero_area_and_sliver_uv_triangles_are_safe() {
        let mut m = quad();
        // A zero-area UV triangle (collinear) and a sliver.
        m.uvs.push(DVec2::new(0.1, 0.1));
        m.uvs.push(DVec2::new(0.2, 0.2));
        m.uvs.push(DVec2::new(0.3, 0.3));
        m.positions.extend([DVec3::ZERO, DVec3::X, DVec3::Z]);
        m.normals.extend([DVec3::Y; 3]);
        m.triangles.push([4, 5, 6]);
        let atlas = GeometryAtlas::build(&m, 64, 64);
        assert_eq!(atlas.degenerate_uv_triangles, 1);
        for t in atlas.texels.iter().flatten() {
            assert!(t.position.is_finite() && t.normal.is_finite());
        }
    }
}
