//! Many rays from one point (a camera's pixels, every frame): the
//! triangles are binned by where they project on the camera's image plane,
//! so each ray tests only the few whose projection can hold it, with the
//! same f32 intersection test the BVH uses. A 55k-triangle object at
//! 1280×1024 then costs a few triangle tests a pixel instead of a BVH
//! descent.
//!
//! A triangle wholly in front of the camera is hit by a ray only where the
//! ray's point on the plane z = −1 lies in the triangle's projection, so
//! binning by the projected bounding box (padded for rounding) loses no
//! hit. Triangles reaching behind the camera cannot be projected: they are
//! tested by every ray, and a frame with many of them (the camera inside
//! the object) goes to the BVH, as do rays at or beyond 90° from the
//! optical axis (a wide fisheye's edge), and bins that would hold too much.

use super::RayCaster;
use glam::{DMat3, DVec2, DVec3, Vec3A};
use rayon::prelude::*;

/// Rays per bin, about (bins of 4×4 pixels).
const RAYS_PER_BIN: usize = 16;
/// Triangles reaching behind the camera beyond which the frame uses the BVH.
const MAX_STRADDLING: usize = 64;
/// Bin entries per ray beyond which the frame uses the BVH.
const MAX_ENTRIES_PER_RAY: usize = 64;
/// A ray this close to perpendicular to the optical axis is not binned.
const MIN_FORWARD: f64 = 1e-6;
/// Padding of a projected bounding box, relative (the f32 test's rounding).
const PAD: f64 = 1e-4;

impl RayCaster {
    /// The closest hit (t > 0) of each ray `directions_camera[i]`, `i` in
    /// `picked`, from `origin` along `world_from_camera · direction`
    /// (camera axes: looking along −z; unit directions; `None`: no ray),
    /// as (distance, triangle) of what [`Self::closest_hit`] finds (up to
    /// which of two triangles at the same distance is named). Picked by
    /// index, so that a camera's ray table is read in place.
    pub fn closest_hits_from(
        &self,
        origin: DVec3,
        world_from_camera: DMat3,
        directions_camera: &[Option<DVec3>],
        picked: &[usize],
    ) -> Vec<Option<(f32, u32)>> {
        let by_bvh = |d: Option<DVec3>| {
            d.and_then(|d| self.closest_hit(origin, world_from_camera * d, 0.0, f64::INFINITY))
                .map(|h| (h.distance as f32, h.triangle))
        };
        let rays = picked.par_iter().map(|i| directions_camera[*i]);
        match Bins::build(self, origin, world_from_camera, rays.clone()) {
            Some(bins) => rays
                .map(|d| match d {
                    Some(d) if -d.z > MIN_FORWARD => bins.closest(world_from_camera, d),
                    _ => by_bvh(d),
                })
                .collect(),
            None => rays.map(by_bvh).collect(),
        }
    }
}

/// Where a camera-space direction meets the plane z = −1.
fn on_image_plane(d: DVec3) -> DVec2 {
    DVec2::new(d.x / -d.z, d.y / -d.z)
}

/// Where a triangle falls on the image plane.
enum Placed {
    /// Behind the camera, or off the rays' part of the plane.
    Out,
    /// Reaching behind the camera: tested by every ray.
    Straddling,
    /// Its cells (columns, then rows, inclusive) and nearest depth.
    Cells([usize; 4], f32),
}

/// Triangles by image-plane cell, in compressed rows.
struct Bins {
    lo: DVec2,
    cell: DVec2,
    columns: usize,
    rows: usize,
    starts: Vec<u32>,
    /// Each cell's triangles as places in `facets`, ascending: nearest
    /// first.
    listed: Vec<u32>,
    /// The binned triangles nearest first (by their nearest vertex's
    /// depth, then index): no point of a triangle lies at a smaller depth,
    /// so a ray's search stops at the first whose depth exceeds its best
    /// hit's (the hit's distance times the ray's cosine to the axis).
    facets: Vec<Facet>,
    /// Tested by every ray, in index order.
    straddling: Vec<Facet>,
}

/// A triangle's part of the BVH's ray test (Möller–Trumbore, as obvhs's
/// `Triangle::intersect`) that does not depend on the ray, for rays from
/// one origin o: with e1 = v0 − v1, e2 = v2 − v0, c = v0 − o and
/// n = e1 × e2, a ray along d has det = n·d, u = (d × c)·e2 / det =
/// d·(c × e2) / det, v = d·(c × e1) / det and t = n·c / det. Per ray that
/// leaves three dot products and a division of the test's two cross
/// products, four dot products and a division.
#[derive(Clone, Copy, Debug)]
struct Facet {
    /// c × e2, c × e1 and n.
    u: glam::Vec3,
    v: glam::Vec3,
    n: glam::Vec3,
    /// n · c.
    t: f32,
    /// Which triangle, and the depth of its nearest vertex: held with the
    /// test so that a ray's search reads one place per triangle.
    triangle: u32,
    nearest: f32,
}

impl Facet {
    fn new(tri: &obvhs::triangle::Triangle, origin: Vec3A, triangle: u32, nearest: f32) -> Self {
        let e1 = tri.v0 - tri.v1;
        let e2 = tri.v2 - tri.v0;
        let n = e1.cross(e2);
        let c = tri.v0 - origin;
        Self {
            u: c.cross(e2).into(),
            v: c.cross(e1).into(),
            n: n.into(),
            t: n.dot(c),
            triangle,
            nearest,
        }
    }

    /// The hit distance along unit `d` (t > 0), else ∞; edges as the
    /// BVH's test takes them (a weight of −0 misses).
    fn meet(&self, d: glam::Vec3) -> f32 {
        let inv_det = 1.0 / self.n.dot(d);
        let u = d.dot(self.u) * inv_det;
        let v = d.dot(self.v) * inv_det;
        let w = 1.0 - u - v;
        let hit = u.to_bits() | v.to_bits() | w.to_bits();
        if inv_det != 0.0 && hit & 0x8000_0000 == 0 {
            let t = self.t * inv_det;
            if t >= 0.0 {
                return t;
            }
        }
        f32::INFINITY
    }
}

impl Bins {
    fn build(
        caster: &RayCaster,
        origin: DVec3,
        world_from_camera: DMat3,
        directions: impl ParallelIterator<Item = Option<DVec3>>,
    ) -> Option<Self> {
        if caster.empty {
            return None;
        }
        let none = || {
            (
                DVec2::splat(f64::INFINITY),
                DVec2::splat(f64::NEG_INFINITY),
                0,
            )
        };
        let (lo, hi, forward) = directions
            .fold(none, |(lo, hi, n), d| match d {
                Some(d) if -d.z > MIN_FORWARD => {
                    let p = on_image_plane(d);
                    (lo.min(p), hi.max(p), n + 1)
                }
                _ => (lo, hi, n),
            })
            .reduce(none, |a, b| (a.0.min(b.0), a.1.max(b.1), a.2 + b.2));
        if forward == 0 {
            return None;
        }
        let bins = (forward / RAYS_PER_BIN).max(1) as f64;
        let extent = (hi - lo).max(DVec2::splat(1e-12));
        let aspect = extent.x / extent.y;
        let columns = (bins * aspect).sqrt().ceil().clamp(1.0, 4096.0) as usize;
        let rows = (bins / aspect).sqrt().ceil().clamp(1.0, 4096.0) as usize;
        let cell = extent / DVec2::new(columns as f64, rows as f64);
        let camera_from_world = world_from_camera.transpose();
        let eye = origin - caster.centre;
        let eye_f32 = Vec3A::new(eye.x as f32, eye.y as f32, eye.z as f32);
        // Each vertex's depth and point on the image plane, once.
        let projected: Vec<(f64, DVec2)> = caster
            .points
            .par_iter()
            .map(|v| {
                let v = camera_from_world * (v.as_dvec3() - eye);
                (-v.z, on_image_plane(v))
            })
            .collect();
        // Each triangle where it falls, in one pass.
        let placed: Vec<Placed> = caster
            .corners
            .par_iter()
            .map(|corners| {
                let v = corners.map(|i| projected[i as usize]);
                let depths = v.map(|v| v.0);
                if depths.iter().all(|z| *z <= 0.0) {
                    return Placed::Out;
                }
                if depths.iter().any(|z| *z <= MIN_FORWARD) {
                    return Placed::Straddling;
                }
                let p = v.map(|v| v.1);
                let (a, b) = (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]));
                let pad = PAD
                    * (b - a)
                        .abs()
                        .max_element()
                        .max(a.abs().max_element())
                        .max(1.0);
                let (a, b) = (a - pad, b + pad);
                if b.x < lo.x || b.y < lo.y || a.x > hi.x || a.y > hi.y {
                    return Placed::Out;
                }
                let index = |x: f64, n: usize, at: f64, size: f64| {
                    // The saturating cast is the floor clamped at 0.
                    (((x - at) / size) as usize).min(n - 1)
                };
                let nearest = depths[0].min(depths[1]).min(depths[2]);
                Placed::Cells(
                    [
                        index(a.x, columns, lo.x, cell.x),
                        index(b.x, columns, lo.x, cell.x),
                        index(a.y, rows, lo.y, cell.y),
                        index(b.y, rows, lo.y, cell.y),
                    ],
                    // Rounded down: the bound must not pass a real hit.
                    (nearest * (1.0 - 1e-6)) as f32,
                )
            })
            .collect();
        let facet =
            |i: usize, nearest: f32| Facet::new(&caster.tris[i], eye_f32, i as u32, nearest);
        let straddling: Vec<Facet> = placed
            .iter()
            .enumerate()
            .filter(|(_, p)| matches!(p, Placed::Straddling))
            .map(|(i, _)| facet(i, 0.0))
            .collect();
        if straddling.len() > MAX_STRADDLING {
            return None;
        }
        // Nearest first. The depths are positive (in front of the camera),
        // so their bits sort as they do: one key of depth and index sorts
        // as integers.
        let mut order: Vec<u64> = placed
            .par_iter()
            .enumerate()
            .filter_map(|(i, p)| match p {
                Placed::Cells(_, d) => Some((u64::from(d.max(0.0).to_bits()) << 32) | i as u64),
                _ => None,
            })
            .collect();
        order.par_sort_unstable();
        let (ranges, facets): (Vec<Option<[usize; 4]>>, Vec<Facet>) = order
            .par_iter()
            .map(|k| {
                let i = *k as u32 as usize;
                let Placed::Cells(cells, nearest) = placed[i] else {
                    unreachable!("only binned triangles are ordered")
                };
                (Some(cells), facet(i, nearest))
            })
            .unzip();
        let (starts, listed) =
            super::cell_lists(columns, rows, &ranges, MAX_ENTRIES_PER_RAY * forward)?;
        Some(Self {
            lo,
            cell,
            columns,
            rows,
            starts,
            listed,
            facets,
            straddling,
        })
    }

    fn closest(&self, world_from_camera: DMat3, d_camera: DVec3) -> Option<(f32, u32)> {
        let d = d_camera;
        let p = (on_image_plane(d) - self.lo) / self.cell;
        // The saturating cast is the floor clamped at 0 (NaN: 0).
        let c = (p.x as usize).min(self.columns - 1);
        let r = (p.y as usize).min(self.rows - 1);
        let k = r * self.columns + c;
        let cell = self.starts[k] as usize..self.starts[k + 1] as usize;
        // The direction as the BVH's ray holds it (f32, −0 as +0).
        let w = world_from_camera * d + DVec3::ZERO;
        let d = glam::Vec3::new(w.x as f32, w.y as f32, w.z as f32);
        // A point at distance t along the ray lies at depth t·cos, with
        // cos = −d.z: no point of a triangle whose nearest depth exceeds
        // best·cos is nearer than the best hit.
        let cos = (-d_camera.z) as f32;
        let mut best = (f32::INFINITY, u32::MAX);
        for f in &self.straddling {
            let t = f.meet(d);
            if t < best.0 {
                best = (t, f.triangle);
            }
        }
        for &at in &self.listed[cell] {
            let f = &self.facets[at as usize];
            if f.nearest > best.0 * cos {
                break;
            }
            let t = f.meet(d);
            if t < best.0 {
                best = (t, f.triangle);
            }
        }
        (best.1 != u32::MAX).then_some(best)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::shapes::shader_ball;

    /// Every ray's hit through the bins against the BVH's own, from `eye`
    /// (in bounding radii from the object's centre) looking at the centre,
    /// over a fan of directions up to `half_angle` (radians) from the axis.
    fn check(eye: DVec3, half_angle: f64, min_hit_share: f64) -> bool {
        let mesh = shader_ball(6_000);
        let caster = RayCaster::new(&mesh);
        let (eye, world_from_camera) = super::super::camera_looking_at_centre(&mesh, eye, 0.0);
        let n = 120;
        let directions: Vec<Option<DVec3>> = (0..n * n)
            .map(|i| {
                let (u, v) = (
                    (i % n) as f64 / (n - 1) as f64,
                    (i / n) as f64 / (n - 1) as f64,
                );
                let (a, b) = ((u * 2.0 - 1.0) * half_angle, (v * 2.0 - 1.0) * half_angle);
                (i % 97 != 0)
                    .then(|| DVec3::new(a.sin(), b.sin(), -(a.cos() * b.cos())).normalize())
            })
            .collect();
        let all: Vec<usize> = (0..directions.len()).collect();
        let binned = caster.closest_hits_from(eye, world_from_camera, &directions, &all);
        let (mut hits, mut other_triangle) = (0, 0);
        for (d, got) in directions.iter().zip(&binned) {
            let want =
                d.and_then(|d| caster.closest_hit(eye, world_from_camera * d, 0.0, f64::INFINITY));
            match (want, *got) {
                (None, None) => {}
                (Some(w), Some((distance, triangle))) => {
                    hits += 1;
                    // Ties at a shared edge may name either triangle.
                    other_triangle += usize::from(w.triangle != triangle);
                    assert!(
                        (w.distance - f64::from(distance)).abs() <= 1e-5 * w.distance,
                        "{w:?} vs {distance} on {triangle}"
                    );
                }
                _ => panic!("{d:?}: BVH {want:?}, bins {got:?}"),
            }
        }
        assert!(hits as f64 > min_hit_share * (n * n) as f64, "{hits} hits");
        assert!(
            other_triangle * 1000 <= hits,
            "{other_triangle} of {hits} on another triangle"
        );
        // Whether the bins were used (or the BVH for the whole frame).
        Bins::build(
            &caster,
            eye,
            world_from_camera,
            directions.par_iter().copied(),
        )
        .is_some()
    }

    #[test]
    fn binned_rays_hit_what_the_bvh_hits() {
        // Outside, a narrow and a wide view.
        assert!(check(DVec3::new(0.5, 1.2, 3.0), 0.3, 0.5));
        assert!(check(DVec3::new(0.5, 1.2, 3.0), 1.2, 0.02));
    }

    #[test]
    fn from_inside_the_object_and_past_90_degrees_the_bvh_takes_over() {
        // Inside the bowl: triangles reach behind the camera.
        let binned = check(DVec3::new(0.0, 0.2, 0.3), 1.0, 0.5);
        eprintln!(
            "inside the bowl: {}",
            if binned { "bins" } else { "the BVH" }
        );
        // A fisheye's edge: rays beyond 90° from the axis.
        assert!(check(DVec3::new(0.5, 1.2, 3.0), 1.8, 0.01));
    }
}
