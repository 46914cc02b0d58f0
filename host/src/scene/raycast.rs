//! Ray casting against the mesh through an obvhs CWBVH.
//!
//! The BVH works in f32, so triangles are stored relative to the mesh's
//! bounding-box centre: a 100 m object far from the origin keeps the same
//! relative precision as a 1 mm one at the origin. Offsets that step a ray
//! off its surface are relative to the mesh size for the same reason.

mod from_camera;
mod parallel;
mod pinhole;
mod supporting;

pub use parallel::{ParallelBins, Sense, spatial_order};
pub use pinhole::{PixelRect, drawn_distance, ray_length2};
pub use supporting::SupportingPlanes;

use super::{Closure, Mesh};
use glam::{DVec3, Vec3A};
use obvhs::{
    BvhBuildParams, cwbvh::CwBvh, cwbvh::builder::build_cwbvh_from_tris, ray::Ray, ray::RayHit,
    triangle::Triangle,
};

/// Triangles binned into a grid of `columns` × `rows` cells, in compressed
/// rows: triangle i is listed in every cell of its inclusive range
/// `ranges[i]` ([first column, last column, first row, last row]; None:
/// in none), each cell's list ascending. Returns each cell's start (one
/// more at the end) and the listed triangles; None where that would take
/// more than `max_entries` entries.
fn cell_lists(
    columns: usize,
    rows: usize,
    ranges: &[Option<[usize; 4]>],
    max_entries: usize,
) -> Option<(Vec<u32>, Vec<u32>)> {
    use rayon::prelude::*;
    let entries: usize = ranges
        .par_iter()
        .flatten()
        .map(|[c0, c1, r0, r1]| (c1 - c0 + 1) * (r1 - r0 + 1))
        .sum();
    if entries > max_entries {
        return None;
    }
    // Bands of rows, one per thread: each counts and fills only its own
    // cells (and so its own stretch of the list), in the ranges' order.
    let band_rows = rows.div_ceil(rayon::current_num_threads().max(1)).max(1);
    let bands = rows.div_ceil(band_rows);
    let band = |b: usize| b * band_rows..((b + 1) * band_rows).min(rows);
    // A range's rows within `rows`, if any.
    let clip = |r0: usize, r1: usize, rows: &std::ops::Range<usize>| {
        let (a, b) = (r0.max(rows.start), (r1 + 1).min(rows.end));
        (a < b).then_some(a..b)
    };
    let mut starts = vec![0u32; columns * rows + 1];
    starts[1..]
        .par_chunks_mut(band_rows * columns)
        .enumerate()
        .for_each(|(b, counts)| {
            let rows = band(b);
            for [c0, c1, r0, r1] in ranges.iter().flatten() {
                for r in clip(*r0, *r1, &rows).into_iter().flatten() {
                    for c in *c0..=*c1 {
                        counts[(r - rows.start) * columns + c] += 1;
                    }
                }
            }
        });
    for k in 1..starts.len() {
        starts[k] += starts[k - 1];
    }
    let mut listed = vec![0u32; entries];
    let mut parts = Vec::with_capacity(bands);
    let mut rest = listed.as_mut_slice();
    for b in 0..bands {
        let rows = band(b);
        let len = (starts[rows.end * columns] - starts[rows.start * columns]) as usize;
        let (part, tail) = rest.split_at_mut(len);
        parts.push((rows, part));
        rest = tail;
    }
    parts.into_par_iter().for_each(|(rows, part)| {
        let first = rows.start * columns;
        let base = starts[first];
        let mut fill: Vec<u32> = starts[first..rows.end * columns]
            .iter()
            .map(|s| s - base)
            .collect();
        for (i, range) in ranges.iter().enumerate() {
            let Some([c0, c1, r0, r1]) = *range else {
                continue;
            };
            for r in clip(r0, r1, &rows).into_iter().flatten() {
                for c in c0..=c1 {
                    let at = &mut fill[(r - rows.start) * columns + c];
                    part[*at as usize] = i as u32;
                    *at += 1;
                }
            }
        }
    });
    Some((starts, listed))
}

/// [`RayCaster::epsilon`] as a share of the mesh's size.
const EPSILON_OF_SIZE: f64 = 1e-4;

/// The closest intersection along a ray.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Index into `Mesh::triangles`.
    pub triangle: u32,
    /// Distance along the (unit) ray direction, metres.
    pub distance: f64,
    /// Barycentric weights of the triangle's three vertices.
    pub bary: DVec3,
}

#[derive(Debug)]
pub struct RayCaster {
    bvh: CwBvh,
    tris: Vec<Triangle>,
    /// The mesh's vertices as `tris` holds them, and each triangle's: a
    /// camera's binning projects each vertex once, not once per triangle.
    points: Vec<Vec3A>,
    corners: Vec<[u32; 3]>,
    /// The mesh's own [`Mesh::closure`]: parallel-ray bins of a closed
    /// mesh hold each ray only the faces towards its origin.
    closure: Option<Closure>,
    centre: DVec3,
    /// Offset used to leave a surface, metres (a fraction of the mesh size).
    pub epsilon: f64,
    empty: bool,
}

impl RayCaster {
    pub fn new(mesh: &Mesh) -> Self {
        let (lo, hi) = mesh.bounds();
        let centre = (lo + hi) * 0.5;
        let size = (hi - lo).max_element().max(f64::MIN_POSITIVE);
        let to_local = |p: DVec3| -> Vec3A {
            let q = p - centre;
            Vec3A::new(q.x as f32, q.y as f32, q.z as f32)
        };
        let points: Vec<Vec3A> = mesh.positions.iter().map(|p| to_local(*p)).collect();
        let tris: Vec<Triangle> = mesh
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| points[i as usize]);
                Triangle {
                    v0: a,
                    v1: b,
                    v2: c,
                }
            })
            .collect();
        let bvh = build_cwbvh_from_tris(
            &tris,
            BvhBuildParams::medium_build(),
            &mut std::time::Duration::default(),
        );
        Self {
            empty: tris.is_empty(),
            bvh,
            tris,
            points,
            corners: mesh.triangles.clone(),
            closure: mesh.closure(),
            centre,
            epsilon: size * EPSILON_OF_SIZE,
        }
    }

    /// The mesh's own [`Mesh::closure`], found once with the caster.
    pub fn closure(&self) -> Option<Closure> {
        self.closure
    }

    /// How many triangles the caster holds.
    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }

    fn ray(&self, origin: DVec3, direction: DVec3, t_min: f64, t_max: f64) -> Ray {
        let o = origin - self.centre;
        // obvhs picks slab ends by `direction < 0` but inverts -0.0 to a
        // negative infinity-like value; the two disagree and the ray misses.
        // Adding +0.0 turns -0.0 into +0.0 and changes nothing else.
        let direction = direction + DVec3::ZERO;
        Ray::new(
            Vec3A::new(o.x as f32, o.y as f32, o.z as f32),
            Vec3A::new(direction.x as f32, direction.y as f32, direction.z as f32),
            t_min as f32,
            t_max as f32,
        )
    }

    /// Closest hit of the ray `origin + t·direction`, `t` in (t_min, t_max).
    /// `direction` must be unit length.
    pub fn closest_hit(
        &self,
        origin: DVec3,
        direction: DVec3,
        t_min: f64,
        t_max: f64,
    ) -> Option<Hit> {
        if self.empty {
            return None;
        }
        let ray = self.ray(origin, direction, t_min, t_max);
        let mut hit = RayHit::none();
        let tris = &self.tris;
        let indices = &self.bvh.primitive_indices;
        if !self.bvh.ray_traverse(ray, &mut hit, |r, id| {
            tris[indices[id] as usize].intersect(r)
        }) {
            return None;
        }
        // The traversal reports the BVH's own primitive order.
        let triangle = indices[hit.primitive_id as usize];
        Some(self.hit(&ray, triangle, hit.t))
    }

    /// The hit of `ray` on `triangle` at `t`.
    fn hit(&self, ray: &Ray, triangle: u32, t: f32) -> Hit {
        let tri = &self.tris[triangle as usize];
        // Barycentrics in f64 from the hit point, robust for slivers.
        let p = ray.origin + ray.direction * t;
        let bary = barycentric(
            tri.v0.as_dvec3(),
            tri.v1.as_dvec3(),
            tri.v2.as_dvec3(),
            DVec3::new(p.x as f64, p.y as f64, p.z as f64),
        );
        Hit {
            triangle,
            distance: t as f64,
            bary,
        }
    }

    /// Whether anything blocks the segment `origin + t·direction`, t in (t_min, t_max).
    pub fn occluded(&self, origin: DVec3, direction: DVec3, t_min: f64, t_max: f64) -> bool {
        if self.empty {
            return false;
        }
        let ray = self.ray(origin, direction, t_min, t_max);
        let tris = &self.tris;
        let indices = &self.bvh.primitive_indices;
        !self
            .bvh
            .ray_traverse_miss(ray, |r, id| tris[indices[id] as usize].intersect(r))
    }

    /// Whether a surface point sees direction `direction` unblocked (to infinity).
    /// The origin is lifted off the surface along the normal `normal`.
    pub fn visible_towards(&self, point: DVec3, normal: DVec3, direction: DVec3) -> bool {
        let origin = point + normal * self.epsilon;
        !self.occluded(origin, direction, self.epsilon, f64::INFINITY)
    }

    /// Whether the straight segment from a surface point to `target` is free.
    pub fn visible_point(&self, point: DVec3, normal: DVec3, target: DVec3) -> bool {
        let origin = point + normal * self.epsilon;
        let d = target - origin;
        let len = d.length();
        if len <= self.epsilon {
            return true;
        }
        !self.occluded(origin, d / len, self.epsilon, len - self.epsilon)
    }
}

/// Barycentric weights of `p` (assumed in the triangle's plane).
pub fn barycentric(a: DVec3, b: DVec3, c: DVec3, p: DVec3) -> DVec3 {
    let v0 = b - a;
    let v1 = c - a;
    let v2 = p - a;
    let d00 = v0.dot(v0);
    let d01 = v0.dot(v1);
    let d11 = v1.dot(v1);
    let d20 = v2.dot(v0);
    let d21 = v2.dot(v1);
    let denom = d00 * d11 - d01 * d01;
    if denom.abs() <= f64::MIN_POSITIVE {
        return DVec3::new(1.0, 0.0, 0.0);
    }
    let v = (d11 * d20 - d01 * d21) / denom;
    let w = (d00 * d21 - d01 * d20) / denom;
    DVec3::new(1.0 - v - w, v, w)
}

/// A camera at `eye` (in bounding radii from `mesh`'s centre) looking at
/// the centre, rolled by `roll` radians: its position and axes (x right,
/// y up, looking along −z).
#[cfg(test)]
fn camera_looking_at_centre(mesh: &Mesh, eye: DVec3, roll: f64) -> (DVec3, glam::DMat3) {
    let (centre, radius) = mesh.bounding_sphere();
    let eye = centre + eye * radius;
    let forward = (centre - eye).normalize();
    let right = forward.cross(DVec3::Y).normalize();
    let up = right.cross(forward);
    let (right, up) = (
        right * roll.cos() + up * roll.sin(),
        up * roll.cos() - right * roll.sin(),
    );
    (eye, glam::DMat3::from_cols(right, up, -forward))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cells' lists in bands of rows, against one pass over every
    /// triangle in order: the same starts and lists for 1 to 5 bands,
    /// rows that do not divide into them, triangles in no cell, and None
    /// past the entries' bound.
    #[test]
    fn cells_listed_in_bands_match_one_pass() {
        let (columns, rows) = (7, 11);
        let mut seed = 12345u64;
        let mut next = |n: usize| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as usize % n
        };
        let ranges: Vec<Option<[usize; 4]>> = (0..300)
            .map(|i| {
                (i % 9 != 0).then(|| {
                    let (c0, r0) = (next(columns), next(rows));
                    [
                        c0,
                        (c0 + next(3)).min(columns - 1),
                        r0,
                        (r0 + next(4)).min(rows - 1),
                    ]
                })
            })
            .collect();
        // One pass: each cell's list in the ranges' order.
        let mut lists = vec![Vec::new(); columns * rows];
        for (i, range) in ranges.iter().enumerate() {
            if let Some([c0, c1, r0, r1]) = *range {
                for r in r0..=r1 {
                    for c in c0..=c1 {
                        lists[r * columns + c].push(i as u32);
                    }
                }
            }
        }
        let mut starts = vec![0u32];
        for l in &lists {
            starts.push(starts.last().unwrap() + l.len() as u32);
        }
        let listed: Vec<u32> = lists.concat();
        for threads in 1..=5 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let got = pool.install(|| cell_lists(columns, rows, &ranges, usize::MAX));
            assert_eq!(
                got,
                Some((starts.clone(), listed.clone())),
                "{threads} threads"
            );
            let over = pool.install(|| cell_lists(columns, rows, &ranges, listed.len() - 1));
            assert_eq!(over, None, "{threads} threads");
        }
    }
    use glam::DVec2;

    fn quad(z: f64, scale: f64, offset: DVec3) -> Mesh {
        let p = |x: f64, y: f64| DVec3::new(x * scale, y * scale, z * scale) + offset;
        Mesh {
            positions: vec![p(-1.0, -1.0), p(1.0, -1.0), p(1.0, 1.0), p(-1.0, 1.0)],
            normals: vec![DVec3::Z; 4],
            uvs: vec![DVec2::ZERO, DVec2::X, DVec2::ONE, DVec2::Y],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn hits_report_distance_triangle_and_barycentrics() {
        // A quad at z = 0 seen from z = 5 along -z.
        for (scale, offset) in [
            (1.0, DVec3::ZERO),
            (1e-3, DVec3::ZERO),
            (100.0, DVec3::new(1e4, 0.0, 0.0)),
        ] {
            let caster = RayCaster::new(&quad(0.0, scale, offset));
            let origin = offset + DVec3::new(0.5, -0.5, 5.0) * scale;
            let hit = caster
                .closest_hit(origin, -DVec3::Z, 0.0, f64::INFINITY)
                .unwrap_or_else(|| panic!("no hit at scale {scale}"));
            assert!(
                (hit.distance / scale - 5.0).abs() < 1e-4,
                "{scale}: {hit:?}"
            );
            assert_eq!(hit.triangle, 0);
            let mesh = quad(0.0, scale, offset);
            let p = mesh.position(hit.triangle as usize, hit.bary);
            assert!(
                (p - (offset + DVec3::new(0.5, -0.5, 0.0) * scale)).length()
                    < 1e-4 * scale.max(1.0) * 10.0
            );
            assert!(
                caster
                    .closest_hit(origin, DVec3::Z, 0.0, f64::INFINITY)
                    .is_none()
            );
            assert!(caster.occluded(origin, -DVec3::Z, 0.0, 6.0 * scale));
            assert!(!caster.occluded(origin, -DVec3::Z, 0.0, 4.0 * scale));
        }
    }

    #[test]
    fn axis_aligned_rays_with_negative_zero_components_hit() {
        let caster = RayCaster::new(&quad(0.0, 1.0, DVec3::ZERO));
        let d = -DVec3::Z; // (-0, -0, -1)
        assert!(d.x.is_sign_negative());
        assert!(
            caster
                .closest_hit(DVec3::new(0.5, -0.5, 5.0), d, 0.0, f64::INFINITY)
                .is_some()
        );
    }

    #[test]
    fn surface_points_do_not_shadow_themselves() {
        let caster = RayCaster::new(&quad(0.0, 1.0, DVec3::ZERO));
        let p = DVec3::new(0.3, 0.2, 0.0);
        let grazing = DVec3::new(1.0, 0.0, 0.01).normalize();
        assert!(caster.visible_towards(p, DVec3::Z, grazing));
        assert!(caster.visible_point(p, DVec3::Z, DVec3::new(0.0, 0.0, 3.0)));
    }
}
