//! Shadow maps on the CPU: the same orthographic depth maps, biases and
//! lookup as the GPU's packed shadow atlas (one `tile`² map per light over
//! the mesh's bounding sphere), so that the shadow-map rung of the lighting
//! ladder exists on both backends and its resolution error can be measured
//! against ray-traced visibility on one backend.

use crate::lighting::DirectionalLight;
use crate::scene::{Mesh, UnoccludedCone};
use glam::DVec3;
use rayon::prelude::*;
use std::sync::Arc;

/// A light's map is kept for the next frame while the light has turned by
/// less than this share of a shadow texel at the bounding sphere's rim: a
/// static environment (a light camera on a tripod, the usual rig) renders
/// its maps once.
pub const REUSE_TEXELS: f64 = 0.1;

#[derive(Debug)]
pub struct ShadowMaps {
    tile: u32,
    centre: DVec3,
    radius: f64,
    normal_offset: f64,
    depth_bias: f64,
    /// Per light: its basis (u, v, towards the light) and depth map.
    maps: Vec<([DVec3; 3], Arc<Vec<f32>>)>,
}

/// The GPU's light basis (common.wgsl `light_basis`).
fn basis(w: DVec3) -> [DVec3; 3] {
    let up = if w.y.abs() > 0.99 { DVec3::X } else { DVec3::Y };
    let u = up.cross(w).normalize();
    [u, w.cross(u), w]
}

impl ShadowMaps {
    /// Renders one depth map per light of `lights`, `tile` texels a side,
    /// `mesh` bounded by the sphere (`centre`, `radius`).
    pub fn render(
        mesh: &Mesh,
        centre: DVec3,
        radius: f64,
        lights: &[DirectionalLight],
        tile: u32,
    ) -> Self {
        Self::render_reusing(None, mesh, centre, radius, lights, tile).0
    }

    /// As [`Self::render`], keeping light j's map of `previous` where
    /// light j has turned by less than [`REUSE_TEXELS`] of a texel since
    /// (same mesh, sphere and tile); how many were kept.
    pub fn render_reusing(
        previous: Option<&ShadowMaps>,
        mesh: &Mesh,
        centre: DVec3,
        radius: f64,
        lights: &[DirectionalLight],
        tile: u32,
    ) -> (Self, usize) {
        // As the GPU: a 1 % margin, a 1.5-texel normal offset and a depth
        // bias of one depth step per texel row.
        let radius = radius * 1.01;
        let texel = 2.0 * radius / tile as f64;
        // Turning by δ moves the rim by radius · δ, a texel is 2 radius / tile.
        let min_cos = (REUSE_TEXELS * 2.0 / tile as f64).cos();
        let previous =
            previous.filter(|p| p.tile == tile && p.centre == centre && p.radius == radius);
        let kept = |j: usize, l: &DirectionalLight| {
            previous
                .and_then(|p| p.maps.get(j))
                .filter(|(b, _)| b[2].dot(l.direction_world) >= min_cos)
                .cloned()
        };
        let reused = lights
            .iter()
            .enumerate()
            .filter(|(j, l)| kept(*j, l).is_some())
            .count();
        let maps = lights
            .par_iter()
            .enumerate()
            .map(|(j, l)| {
                if let Some(map) = kept(j, l) {
                    return map;
                }
                let b = basis(l.direction_world);
                let mut depth = vec![f32::INFINITY; (tile * tile) as usize];
                let t = tile as f64;
                let project = |p: DVec3| {
                    let q = p - centre;
                    let (x, y) = (q.dot(b[0]) / radius, q.dot(b[1]) / radius);
                    let z = (radius - q.dot(b[2])) / (2.0 * radius);
                    DVec3::new((x * 0.5 + 0.5) * t, (0.5 - y * 0.5) * t, z)
                };
                for tri in &mesh.triangles {
                    let [a, bb, c] = tri.map(|i| project(mesh.positions[i as usize]));
                    rasterize(&mut depth, tile, a, bb, c);
                }
                (b, Arc::new(depth))
            })
            .collect();
        (
            Self {
                tile,
                centre,
                radius,
                normal_offset: 1.5 * texel,
                depth_bias: 1.0 / tile as f64,
                maps,
            },
            reused,
        )
    }

    /// 1 where light `j` reaches point `p` with normal `n`, else 0.
    /// `visibility` where the facet's unoccluded cone does not decide it,
    /// as the GPU: 1 for a light whose centre (the direction the map is
    /// taken along) lies inside the cone, 0 for one whose cap lies wholly
    /// below the facet into a closed mesh (every direction meets the mesh
    /// again).
    pub fn visibility_at_facet(
        &self,
        j: usize,
        light: &DirectionalLight,
        cone: Option<&UnoccludedCone>,
        p: DVec3,
        n: DVec3,
    ) -> f64 {
        if cone.is_some_and(|c| c.frees(light.direction_world, 0.0)) {
            1.0
        } else if cone.is_some_and(|c| c.darkens(light.direction_world, light.sin2_half_angle)) {
            0.0
        } else {
            self.visibility(j, p, n)
        }
    }

    pub fn visibility(&self, j: usize, p: DVec3, n: DVec3) -> f64 {
        let (b, depth) = &self.maps[j];
        let q = p + n * self.normal_offset - self.centre;
        let t = self.tile as f64;
        let x = ((q.dot(b[0]) / self.radius) * 0.5 + 0.5) * t;
        let y = (0.5 - (q.dot(b[1]) / self.radius) * 0.5) * t;
        let z = (self.radius - q.dot(b[2])) / (2.0 * self.radius) - self.depth_bias;
        let col = (x.floor() as i64).clamp(0, self.tile as i64 - 1) as u32;
        let row = (y.floor() as i64).clamp(0, self.tile as i64 - 1) as u32;
        let stored = depth[(row * self.tile + col) as usize] as f64;
        if z <= stored { 1.0 } else { 0.0 }
    }
}

/// Minimum depth of triangle (a, b, c) (pixel x, y; depth z) at each pixel
/// centre it covers. Orthographic: depth is affine in screen space.
fn rasterize(depth: &mut [f32], tile: u32, a: DVec3, b: DVec3, c: DVec3) {
    let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
    if !(area.abs() > 1e-12) {
        return;
    }
    let min_x = a.x.min(b.x).min(c.x).floor().max(0.0) as u32;
    let min_y = a.y.min(b.y).min(c.y).floor().max(0.0) as u32;
    let max_x = (a.x.max(b.x).max(c.x).ceil().min(tile as f64) as u32).min(tile);
    let max_y = (a.y.max(b.y).max(c.y).ceil().min(tile as f64) as u32).min(tile);
    for py in min_y..max_y {
        for px in min_x..max_x {
            let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
            let w0 = ((b.x - x) * (c.y - y) - (b.y - y) * (c.x - x)) / area;
            let w1 = ((c.x - x) * (a.y - y) - (c.y - y) * (a.x - x)) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let z = (w0 * a.z + w1 * b.z + w2 * c.z) as f32;
            let d = &mut depth[(py * tile + px) as usize];
            if z < *d {
                *d = z;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec2;

    /// A floor (y = 0) and a wall (z = 0, 1 m high) standing on it.
    fn floor_and_wall() -> Mesh {
        let mut m = Mesh::default();
        let mut quad = |p: [DVec3; 4]| {
            let base = m.positions.len() as u32;
            m.positions.extend(p);
            m.normals.extend([DVec3::Y; 4]);
            m.uvs.extend([DVec2::ZERO, DVec2::X, DVec2::ONE, DVec2::Y]);
            m.triangles.push([base, base + 1, base + 2]);
            m.triangles.push([base, base + 2, base + 3]);
        };
        quad([
            DVec3::new(-2.0, 0.0, 2.0),
            DVec3::new(2.0, 0.0, 2.0),
            DVec3::new(2.0, 0.0, -2.0),
            DVec3::new(-2.0, 0.0, -2.0),
        ]);
        quad([
            DVec3::new(-2.0, 0.0, 0.0),
            DVec3::new(2.0, 0.0, 0.0),
            DVec3::new(2.0, 1.0, 0.0),
            DVec3::new(-2.0, 1.0, 0.0),
        ]);
        m
    }

    #[test]
    fn a_wall_shadows_the_floor_behind_it_and_not_in_front() {
        let m = floor_and_wall();
        let (centre, radius) = m.bounding_sphere();
        let light = DirectionalLight::point(DVec3::new(0.0, 1.0, 1.0).normalize(), [1.0; 3]);
        let maps = ShadowMaps::render(&m, centre, radius, &[light], 256);
        // The shadow of a 1 m wall under a 45° light reaches z = −1.
        assert_eq!(maps.visibility(0, DVec3::new(0.0, 0.0, 0.5), DVec3::Y), 1.0);
        assert_eq!(
            maps.visibility(0, DVec3::new(0.0, 0.0, -0.5), DVec3::Y),
            0.0
        );
        assert_eq!(
            maps.visibility(0, DVec3::new(1.0, 0.0, -1.5), DVec3::Y),
            1.0
        );
    }

    /// The same lights again keep every map; a light turned by less than a
    /// tenth of a texel keeps its own; one turned by a degree gets a new
    /// map, the same as a fresh render's.
    #[test]
    fn maps_are_kept_while_their_light_stays_within_a_tenth_of_a_texel() {
        let m = floor_and_wall();
        let (centre, radius) = m.bounding_sphere();
        let tile = 256;
        let towards = |deg: f64| {
            let a = deg.to_radians();
            DirectionalLight::point(DVec3::new(0.0, a.cos(), a.sin()), [1.0; 3])
        };
        let lights = [towards(45.0), towards(60.0), towards(30.0)];
        let first = ShadowMaps::render(&m, centre, radius, &lights, tile);
        let (again, kept) =
            ShadowMaps::render_reusing(Some(&first), &m, centre, radius, &lights, tile);
        assert_eq!(kept, 3);
        assert!(Arc::ptr_eq(&again.maps[0].1, &first.maps[0].1));
        // A tenth of a texel is 0.2 / 256 rad = 0.045°.
        let nudged = [towards(45.02), towards(61.0), towards(30.0)];
        let (next, kept) =
            ShadowMaps::render_reusing(Some(&again), &m, centre, radius, &nudged, tile);
        assert_eq!(kept, 2);
        assert!(Arc::ptr_eq(&next.maps[0].1, &first.maps[0].1));
        let fresh = ShadowMaps::render(&m, centre, radius, &nudged, tile);
        assert_eq!(next.maps[1].1, fresh.maps[1].1);
        // The kept map still answers for the nudged light.
        for z in [0.5, -0.5, -0.9, -1.1] {
            let p = DVec3::new(0.3, 0.0, z);
            assert_eq!(
                next.visibility(0, p, DVec3::Y),
                fresh.visibility(0, p, DVec3::Y),
                "{z}"
            );
        }
        // Another tile size keeps nothing.
        let (_, kept) = ShadowMaps::render_reusing(Some(&next), &m, centre, radius, &nudged, 128);
        assert_eq!(kept, 0);
    }
}
