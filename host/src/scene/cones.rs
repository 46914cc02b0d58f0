//! Unoccluded cones: per facet, a cone around its geometric normal from
//! which nothing of the mesh can shadow any point of the facet. A light
//! whose whole cap lies inside the cone lights the facet fully, so the
//! shadow-map rung skips its lookup there (exact visibility instead of a
//! depth comparison, and on software rasterizers most of the irradiance
//! pass's time). On a closed convex mesh every cone is the whole
//! hemisphere; a facet beside a wall gets a narrower one.
//!
//! The bound: a ray from a point of facet f in a direction θ from f's
//! normal reaches a point x of another triangle g only if x lies above f's
//! plane, at height h ≤ h_max(g) and horizontal distance d ≥ d_min(f, g),
//! so tan θ = d/h ≥ d_min/h_max. Directions closer to the normal than
//! atan(d_min/h_max) for every g are unoccluded. d_min is bounded below by
//! the distance between the two triangles' bounding circles in f's plane.

use super::Mesh;
use glam::DVec3;
use rayon::prelude::*;

/// Meshes above this many facets get empty cones (every lookup made): the
/// bound compares every pair of facets.
pub const MAX_FACETS: usize = 8192;

/// Slack on the containment test, as a cosine: a light within this of the
/// cone's edge is looked up (f32 rounding on the GPU, and the triangles
/// taken as coplanar below `PLANAR_HEIGHT`).
pub const COS_MARGIN: f64 = 1e-3;

/// A triangle at most this far above a facet's plane (× the mesh's
/// bounding radius) is taken as lying in it (coplanar neighbours).
const PLANAR_HEIGHT: f64 = 1e-6;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UnoccludedCone {
    /// Unit geometric normal of the facet, on the side of its vertex
    /// normals.
    pub normal: DVec3,
    /// Half-angle (radians, 0 to π/2); 0 is an empty cone.
    pub half_angle: f64,
    /// The mesh is closed and its inside lies below this facet (against
    /// `normal`): a ray from the facet into that half-space must meet the
    /// mesh again.
    pub inside_below: bool,
}

impl UnoccludedCone {
    pub const EMPTY: Self = Self {
        normal: DVec3::Z,
        half_angle: 0.0,
        inside_below: false,
    };

    /// Does every ray from the facet into a light's cap (towards
    /// `direction`, unit, sin² half-angle `sin2_half_angle`) certainly meet
    /// the mesh: the whole cap below the facet into a closed mesh, with the
    /// margin? The same arithmetic as irradiance.wgsl's `cone_darkens`.
    pub fn darkens(&self, direction: DVec3, sin2_half_angle: f64) -> bool {
        let sin_a = sin2_half_angle.max(0.0).sqrt();
        self.inside_below && self.normal.dot(direction) <= -sin_a - COS_MARGIN
    }

    /// Does a light towards `direction` (unit) whose cap has
    /// sin² half-angle `sin2_half_angle` lie wholly inside the cone, with
    /// the margin? The same arithmetic as irradiance.wgsl's `cone_frees`.
    pub fn frees(&self, direction: DVec3, sin2_half_angle: f64) -> bool {
        // An empty cone (every facet of a mesh over `MAX_FACETS`) frees
        // nothing: no sine and cosine per (texel, light) pair.
        if self.half_angle <= 0.0 {
            return false;
        }
        let (sin_t, cos_t) = self.half_angle.sin_cos();
        let sin_a = sin2_half_angle.max(0.0).sqrt();
        let cos_a = (1.0 - sin2_half_angle).max(0.0).sqrt();
        // θ ≥ α, and the angle to the normal at most θ − α.
        cos_t <= cos_a && self.normal.dot(direction) >= cos_t * cos_a + sin_t * sin_a + COS_MARGIN
    }
}

/// One cone per triangle of `mesh` (`UnoccludedCone::EMPTY` for degenerate
/// triangles and for meshes over `MAX_FACETS`).
pub fn unoccluded_cones(mesh: &Mesh) -> Vec<UnoccludedCone> {
    let n = mesh.triangles.len();
    if n > MAX_FACETS {
        return vec![UnoccludedCone::EMPTY; n];
    }
    let (_, radius) = mesh.bounding_sphere();
    let closure = mesh.closure();
    let planar = PLANAR_HEIGHT * radius.max(f64::MIN_POSITIVE);
    let corners: Vec<[DVec3; 3]> = mesh
        .triangles
        .iter()
        .map(|t| t.map(|i| mesh.positions[i as usize]))
        .collect();
    // Bounding circle: centroid and the farthest corner from it.
    let circles: Vec<(DVec3, f64)> = corners
        .iter()
        .map(|c| {
            let centroid = (c[0] + c[1] + c[2]) / 3.0;
            let r = c.iter().map(|p| p.distance(centroid)).fold(0.0, f64::max);
            (centroid, r)
        })
        .collect();
    (0..n)
        .into_par_iter()
        .map(|f| {
            let c = corners[f];
            let geometric = (c[1] - c[0]).cross(c[2] - c[0]);
            let Some(mut normal) = geometric.try_normalize() else {
                return UnoccludedCone::EMPTY;
            };
            let shading: DVec3 = mesh.triangles[f]
                .iter()
                .map(|&i| mesh.normals[i as usize])
                .sum();
            // The winding's normal points out of an outward closed mesh.
            let winding_out = match closure {
                Some(crate::scene::Closure::Outward) => Some(true),
                Some(crate::scene::Closure::Inward) => Some(false),
                None => None,
            };
            if normal.dot(shading) < 0.0 {
                normal = -normal;
            }
            let along_winding = normal.dot(geometric) > 0.0;
            let inside_below = winding_out == Some(along_winding);
            let (centre_f, r_f) = circles[f];
            let mut tan_min = f64::INFINITY;
            for (g, cg) in corners.iter().enumerate() {
                if g == f {
                    continue;
                }
                let h_max = cg
                    .iter()
                    .map(|p| normal.dot(*p - c[0]))
                    .fold(f64::NEG_INFINITY, f64::max);
                if h_max <= planar {
                    continue;
                }
                let (centre_g, r_g) = circles[g];
                let offset = centre_g - centre_f;
                let horizontal = (offset - normal * normal.dot(offset)).length();
                let d_min = (horizontal - r_f - r_g).max(0.0);
                tan_min = tan_min.min(d_min / h_max);
                if tan_min == 0.0 {
                    break;
                }
            }
            UnoccludedCone {
                normal,
                half_angle: tan_min.atan(),
                inside_below,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{RayCaster, shapes};

    /// Directions inside each cone, from points spread over its facet:
    /// no shadow ray hits the mesh.
    fn check_rays_escape(mesh: &Mesh) -> usize {
        let cones = unoccluded_cones(mesh);
        let caster = RayCaster::new(mesh);
        let (_, radius) = mesh.bounding_sphere();
        let mut rays = 0;
        for (f, cone) in cones.iter().enumerate() {
            if cone.half_angle <= 1e-3 {
                continue;
            }
            let c = mesh.triangles[f].map(|i| mesh.positions[i as usize]);
            let u = cone.normal.any_orthonormal_vector();
            let v = cone.normal.cross(u);
            for k in 0..24 {
                let (a, b) = ((k % 5) as f64 / 5.0 + 0.1, (k % 7) as f64 / 7.0 + 0.05);
                let (a, b) = if a + b > 1.0 {
                    (1.0 - a, 1.0 - b)
                } else {
                    (a, b)
                };
                let p = c[0] + (c[1] - c[0]) * a + (c[2] - c[0]) * b;
                // Up to the cone's edge, less the margin's angle.
                let theta = (cone.half_angle - 2e-3).max(0.0) * (k % 4 + 1) as f64 / 4.0;
                let phi = k as f64 * 2.39996;
                let dir = cone.normal * theta.cos() + (u * phi.cos() + v * phi.sin()) * theta.sin();
                let origin = p + cone.normal * 1e-7 * radius;
                assert!(
                    caster
                        .closest_hit(origin, dir, 1e-6 * radius, f64::INFINITY)
                        .is_none(),
                    "facet {f}: a ray {theta:.3} rad from the normal inside the cone ({:.3}) hits the mesh",
                    cone.half_angle
                );
                rays += 1;
            }
        }
        rays
    }

    #[test]
    fn a_convex_mesh_has_hemispheres_and_darkens_below_every_facet() {
        let mesh = shapes::uv_sphere(8);
        let cones = unoccluded_cones(&mesh);
        for c in &cones {
            assert!(
                (c.half_angle - std::f64::consts::FRAC_PI_2).abs() < 1e-12,
                "{c:?}"
            );
            assert!(c.inside_below, "{c:?}");
        }
        assert!(check_rays_escape(&mesh) > 1000);
        // Rays into the closed sphere from its facets meet it again.
        let caster = RayCaster::new(&mesh);
        for (f, c) in cones.iter().enumerate() {
            let t = mesh.triangles[f].map(|i| mesh.positions[i as usize]);
            let p = (t[0] + t[1] + t[2]) / 3.0;
            let u = c.normal.any_orthonormal_vector();
            for k in 0..8 {
                let phi = k as f64 * 0.785;
                let dir =
                    (-c.normal * 0.3 + (u * phi.cos() + c.normal.cross(u) * phi.sin())).normalize();
                assert!(c.darkens(dir, 0.0));
                assert!(!c.darkens(dir, 0.5));
                assert!(
                    caster
                        .closest_hit(p + dir * 1e-6, dir, 0.0, f64::INFINITY)
                        .is_some(),
                    "facet {f}: a ray into the sphere escapes"
                );
            }
            assert!(!c.darkens(c.normal, 0.0));
        }
        // The winding turned inward, normals still out: the enclosed volume
        // is still below every facet.
        let mut wound_in = mesh.clone();
        for t in &mut wound_in.triangles {
            t.swap(1, 2);
        }
        assert!(unoccluded_cones(&wound_in).iter().all(|c| c.inside_below));
        // Normals turned inward (the inside of a room seen from within):
        // below a facet is outside, nothing darkens, whatever the winding.
        for mut m in [mesh.clone(), wound_in] {
            for n in &mut m.normals {
                *n = -*n;
            }
            assert!(unoccluded_cones(&m).iter().all(|c| !c.inside_below));
        }
    }

    /// An n×n grid of quads spanning `origin` + [0,1]²·(u, v), normal u×v.
    fn grid(mesh: &mut Mesh, origin: DVec3, u: DVec3, v: DVec3, n: u32) {
        let base = mesh.positions.len() as u32;
        let normal = u.cross(v).normalize();
        for j in 0..=n {
            for i in 0..=n {
                let (a, b) = (i as f64 / n as f64, j as f64 / n as f64);
                mesh.positions.push(origin + u * a + v * b);
                mesh.normals.push(normal);
                mesh.uvs.push(glam::DVec2::new(a, b));
            }
        }
        for j in 0..n {
            for i in 0..n {
                let k = base + j * (n + 1) + i;
                mesh.triangles.push([k, k + 1, k + n + 2]);
                mesh.triangles.push([k, k + n + 2, k + n + 1]);
            }
        }
    }

    #[test]
    fn a_floor_beside_a_wall_has_narrower_cones_that_rays_confirm() {
        let mut mesh = Mesh::default();
        // Floor (normal +y, z from 0 to −1) and a wall rising from its
        // edge at z = 0, facing the floor (normal −z).
        grid(&mut mesh, DVec3::ZERO, DVec3::X, DVec3::Z * -1.0, 8);
        grid(&mut mesh, DVec3::ZERO, DVec3::Y * 0.5, DVec3::X, 4);
        let cones = unoccluded_cones(&mesh);
        let narrow = cones
            .iter()
            .filter(|c| c.half_angle < std::f64::consts::FRAC_PI_2 - 1e-6)
            .count();
        let open = cones.iter().filter(|c| c.half_angle > 0.2).count();
        assert!(narrow > 0 && open > 0, "narrow {narrow}, open {open}");
        // Open: no facet has an inside.
        assert!(cones.iter().all(|c| !c.inside_below));
        assert!(check_rays_escape(&mesh) > 100);
    }

    #[test]
    fn containment_takes_the_cap_and_the_margin() {
        let cone = UnoccludedCone {
            normal: DVec3::Z,
            half_angle: 0.5,
            inside_below: false,
        };
        assert!(cone.frees(DVec3::Z, 0.0));
        let at = |theta: f64| DVec3::new(theta.sin(), 0.0, theta.cos());
        assert!(cone.frees(at(0.45), 0.0));
        assert!(!cone.frees(at(0.5), 0.0), "on the edge: margin");
        // A cap of half-angle 0.2 fits only 0.3 from the normal.
        let s2 = 0.2f64.sin().powi(2);
        assert!(cone.frees(at(0.25), s2));
        assert!(!cone.frees(at(0.35), s2));
        // Wider than the cone: never.
        assert!(!cone.frees(DVec3::Z, 0.6f64.sin().powi(2)));
        assert!(!UnoccludedCone::EMPTY.frees(DVec3::Z, 0.0));
    }
}
