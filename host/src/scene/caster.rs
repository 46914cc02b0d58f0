//! The shadow maps' caster: the mesh welded by position (UV seams split
//! vertices; a shadow needs only the surface) and simplified with
//! meshoptimizer while its surface stays within a bound of the mesh's. A
//! 128² shadow map of a 55k-triangle object holds several triangles per
//! texel; the silhouette a texel can resolve needs far fewer.

use super::Mesh;
use glam::DVec3;
use meshopt::SimplifyOptions;

/// How far (in shadow texels) the shadow maps' caster's surface may lie
/// from the mesh's: well inside the lookup's 1.5-texel normal offset, so it
/// adds no self-shadowing, and below what a texel resolves. Half a texel
/// rather than a quarter halves the (closed) shader ball's caster (3818 →
/// 1878 triangles) for 0.0011 of E moved instead of 0.0006 (the 128² maps'
/// own error: 0.0048 of texel-light pairs against shadow rays), and a
/// rotating sky's maps, all drawn every frame, took 6.2 ms instead of 8.5.
pub const CASTER_DEVIATION_TEXELS: f64 = 0.5;

#[derive(Clone, Debug, PartialEq)]
pub struct ShadowCaster {
    pub positions: Vec<DVec3>,
    pub triangles: Vec<[u32; 3]>,
    /// The simplifier's bound on how far the caster's surface lies from
    /// the mesh's, metres (0 for the mesh itself).
    pub deviation_m: f64,
    /// The caster's own [`Mesh::closure`]: where it is closed, a shadow map
    /// needs only the faces towards the light.
    pub closure: Option<super::Closure>,
}

impl ShadowCaster {
    /// The caster for `tile`² shadow maps over a mesh of bounding radius
    /// `radius` (their 1 % margin included): simplified to
    /// [`CASTER_DEVIATION_TEXELS`].
    pub fn for_shadow_maps(mesh: &Mesh, radius: f64, tile: u32) -> Self {
        let texel = 2.0 * radius * 1.01 / tile.max(1) as f64;
        Self::simplified(mesh, CASTER_DEVIATION_TEXELS * texel)
    }

    /// The mesh itself, welded.
    pub fn exact(mesh: &Mesh) -> Self {
        Self::simplified(mesh, 0.0)
    }

    /// The mesh welded, then simplified while its surface stays within
    /// `max_deviation_m` of the mesh's (0: welded only).
    pub fn simplified(mesh: &Mesh, max_deviation_m: f64) -> Self {
        if mesh.triangles.is_empty() {
            return Self {
                positions: Vec::new(),
                triangles: Vec::new(),
                deviation_m: 0.0,
                closure: None,
            };
        }
        let (lo, hi) = mesh.bounds();
        // Relative to the box centre in f32 (as the ray caster): the
        // simplifier works in f32.
        let centre = (lo + hi) * 0.5;
        // Snapped to a billionth of the mesh's size first, as
        // `Mesh::closure` welds: seams of generated meshes differ in the
        // last bits, and near 0 those bits survive f32 (sin 2π is 2·10⁻¹⁶,
        // not 0), which left a closed mesh's caster open along them.
        let cell = (hi - lo).max_element().max(f64::MIN_POSITIVE) * 1e-9;
        let local: Vec<[f32; 3]> = mesh
            .positions
            .iter()
            // (+0 so that −0 and 0, bytes apart, weld too.)
            .map(|p| {
                (((*p - centre) / cell).round() * cell + DVec3::ZERO)
                    .as_vec3()
                    .to_array()
            })
            .collect();
        let indices: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
        let (count, remap) = meshopt::generate_vertex_remap(&local, Some(&indices));
        let indices = meshopt::remap_index_buffer(Some(&indices), count, &remap);
        let welded = meshopt::remap_vertex_buffer(&local, count, &remap);
        let (indices, deviation_m) = if max_deviation_m > 0.0 && max_deviation_m.is_finite() {
            let mut error = 0.0f32;
            let kept = meshopt::simplify_decoder(
                &indices,
                &welded,
                0,
                max_deviation_m as f32,
                SimplifyOptions::ErrorAbsolute,
                Some(&mut error),
            );
            (kept, error as f64)
        } else {
            (indices, 0.0)
        };
        // Only the vertices the kept triangles use, in the order they are
        // first used: the simplifier leaves the others in place, and every
        // shadow map projects every vertex (28 238 for 5107 triangles of
        // the shader ball, half a rotating sky's map time).
        let mut indices = indices;
        let welded = meshopt::optimize_vertex_fetch(&mut indices, &welded);
        let positions: Vec<DVec3> = welded
            .iter()
            .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64) + centre)
            .collect();
        let triangles: Vec<[u32; 3]> = indices
            .chunks_exact(3)
            .map(|t| [t[0], t[1], t[2]])
            .collect();
        let surface = Mesh {
            positions,
            triangles,
            ..Mesh::default()
        };
        let closure = surface.closure();
        Self {
            positions: surface.positions,
            triangles: surface.triangles,
            deviation_m,
            closure,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::shapes;

    /// The shader ball of the object benchmark: welded, it keeps every
    /// triangle; simplified to 2 mm (a quarter of a 128² shadow texel on
    /// it), it keeps a small share of them, within the bound the
    /// simplifier reports, and every kept corner is a corner of the mesh.
    #[test]
    fn the_simplified_caster_stays_within_its_bound_and_is_much_smaller() {
        let mesh = shapes::shader_ball(55_000);
        let exact = ShadowCaster::exact(&mesh);
        assert_eq!(exact.triangles.len(), mesh.triangles.len());
        assert!(exact.positions.len() < mesh.positions.len());
        let simple = ShadowCaster::simplified(&mesh, 2e-3);
        assert!(simple.deviation_m <= 2e-3, "{}", simple.deviation_m);
        // Every vertex is used, by both casters.
        for caster in [&exact, &simple] {
            let mut used = vec![false; caster.positions.len()];
            caster
                .triangles
                .iter()
                .flatten()
                .for_each(|&i| used[i as usize] = true);
            assert!(used.iter().all(|u| *u), "{} vertices", used.len());
        }
        assert!(
            simple.triangles.len() * 5 < mesh.triangles.len(),
            "{} of {}",
            simple.triangles.len(),
            mesh.triangles.len()
        );
        let (lo, hi) = mesh.bounds();
        let ulp = (hi - lo).max_element() * 1e-6;
        for t in &simple.triangles {
            for &i in t {
                let p = simple.positions[i as usize];
                assert!(
                    exact.positions.iter().any(|q| (*q - p).length() <= ulp),
                    "{p}"
                );
            }
        }
        assert_eq!(ShadowCaster::exact(&Mesh::default()).triangles.len(), 0);
    }
}
