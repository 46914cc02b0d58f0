//! Many parallel rays (one direction, many origins: the environment rung's
//! visibility, texel by texel over a direction grid): the triangles are
//! binned by their orthographic projection along the direction, so each ray
//! tests only the few whose projection can hold it and that reach ahead of
//! its origin, with the same f32 intersection test the BVH uses. A ray's
//! projection is a point, so binning by the projected bounding box (padded
//! for rounding) loses no hit.

use super::{Hit, RayCaster};
use glam::DVec3;

/// Triangle entries per triangle beyond which the direction uses the BVH
/// (a few huge triangles spanning many cells).
const MAX_ENTRIES_PER_TRIANGLE: usize = 32;
/// Triangles per cell of the object's bounding square: fewer, larger cells
/// cost more tests a ray and less binning a direction. Measured on the
/// 55k-triangle shader ball (a 256² atlas over a 32-wide grid): 2 → 4.2 s,
/// 4 → 3.2–3.6 s, 8 → 3.1 s, 16 → 2.8 s, 32 → 3.6 s.
const TRIANGLES_PER_CELL: f64 = 12.0;
/// Padding of a projected bounding box and of the depth filter, relative
/// to the object's size (the f32 test's rounding).
const PAD: f64 = 1e-4;

/// The triangles of a [`RayCaster`] binned for rays along one direction.
#[derive(Debug)]
pub struct ParallelBins {
    direction: DVec3,
    u: DVec3,
    v: DVec3,
    lo: [f64; 2],
    cell: f64,
    columns: usize,
    rows: usize,
    pad: f64,
    starts: Vec<u32>,
    /// Each cell's triangles, with how far along the direction each reaches.
    triangles: Vec<u32>,
    far: Vec<f64>,
}

impl RayCaster {
    /// Bins for rays along unit `direction`; None where binning would not
    /// pay (no triangles, or too many entries): use the BVH.
    pub fn parallel_bins(&self, direction: DVec3) -> Option<ParallelBins> {
        if self.empty {
            return None;
        }
        let direction = direction + DVec3::ZERO;
        let u = direction.any_orthonormal_vector();
        let v = direction.cross(u);
        // Projections of every triangle: its box on the plane, and its
        // farthest reach along the direction.
        let boxes: Vec<([f64; 4], f64)> = self
            .tris
            .iter()
            .map(|t| {
                let p = [t.v0, t.v1, t.v2].map(|p| p.as_dvec3());
                let x = p.map(|p| p.dot(u));
                let y = p.map(|p| p.dot(v));
                let z = p.map(|p| p.dot(direction));
                (
                    [
                        x[0].min(x[1]).min(x[2]),
                        x[0].max(x[1]).max(x[2]),
                        y[0].min(y[1]).min(y[2]),
                        y[0].max(y[1]).max(y[2]),
                    ],
                    z[0].max(z[1]).max(z[2]),
                )
            })
            .collect();
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for (b, _) in &boxes {
            lo = [lo[0].min(b[0]), lo[1].min(b[2])];
            hi = [hi[0].max(b[1]), hi[1].max(b[3])];
        }
        let size = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(f64::MIN_POSITIVE);
        let pad = PAD * size;
        let (lo, hi) = ([lo[0] - pad, lo[1] - pad], [hi[0] + pad, hi[1] + pad]);
        // Cells over the object's square.
        let n =
            ((self.tris.len() as f64 / TRIANGLES_PER_CELL).sqrt().ceil() as usize).clamp(1, 2048);
        let cell = (hi[0] - lo[0]).max(hi[1] - lo[1]) / n as f64;
        let (columns, rows) = (
            (((hi[0] - lo[0]) / cell).ceil() as usize).clamp(1, n),
            (((hi[1] - lo[1]) / cell).ceil() as usize).clamp(1, n),
        );
        let index = |x: f64, at: f64, count: usize| {
            (((x - at) / cell).floor().max(0.0) as usize).min(count - 1)
        };
        let ranges: Vec<Option<[usize; 4]>> = boxes
            .iter()
            .map(|(b, _)| {
                Some([
                    index(b[0] - pad, lo[0], columns),
                    index(b[1] + pad, lo[0], columns),
                    index(b[2] - pad, lo[1], rows),
                    index(b[3] + pad, lo[1], rows),
                ])
            })
            .collect();
        let (counts, triangles) = super::cell_lists(
            columns,
            rows,
            &ranges,
            0..ranges.len() as u32,
            MAX_ENTRIES_PER_TRIANGLE * self.tris.len(),
        )?;
        let far = triangles.iter().map(|i| boxes[*i as usize].1).collect();
        Some(ParallelBins {
            direction,
            u,
            v,
            lo,
            cell,
            columns,
            rows,
            pad,
            starts: counts,
            triangles,
            far,
        })
    }
}

impl ParallelBins {
    /// [`RayCaster::visible_towards`] along the bins' direction: whether
    /// the surface point `point` (normal `normal`) sees the direction
    /// unblocked, with the same lift, ray and intersection test.
    pub fn visible_towards(&self, caster: &RayCaster, point: DVec3, normal: DVec3) -> bool {
        if caster.empty {
            return true;
        }
        let origin = point + normal * caster.epsilon;
        let ray = caster.ray(origin, self.direction, caster.epsilon, f64::INFINITY);
        // The ray as the test sees it (f32, relative to the mesh centre).
        let o = ray.origin.as_dvec3();
        let (x, y) = (o.dot(self.u), o.dot(self.v));
        let cx = (x - self.lo[0]) / self.cell;
        let cy = (y - self.lo[1]) / self.cell;
        if !(cx >= 0.0 && cy >= 0.0 && cx < self.columns as f64 && cy < self.rows as f64) {
            // Outside every triangle's box: nothing to meet.
            return true;
        }
        let k = cy as usize * self.columns + cx as usize;
        let z = o.dot(self.direction) - self.pad;
        let cell = self.starts[k] as usize..self.starts[k + 1] as usize;
        for (&i, &far) in self.triangles[cell.clone()].iter().zip(&self.far[cell]) {
            if far >= z && caster.tris[i as usize].intersect(&ray) < f32::INFINITY {
                return false;
            }
        }
        true
    }
}

impl ParallelBins {
    /// [`RayCaster::closest_hit`] of the ray from `origin` along the bins'
    /// direction, t in (t_min, ∞): the nearest of the triangles its cell
    /// holds (up to which of two at the same distance is named).
    pub fn closest_hit(&self, caster: &RayCaster, origin: DVec3, t_min: f64) -> Option<Hit> {
        if caster.empty {
            return None;
        }
        let ray = caster.ray(origin, self.direction, t_min, f64::INFINITY);
        let o = ray.origin.as_dvec3();
        let cx = (o.dot(self.u) - self.lo[0]) / self.cell;
        let cy = (o.dot(self.v) - self.lo[1]) / self.cell;
        if !(cx >= 0.0 && cy >= 0.0 && cx < self.columns as f64 && cy < self.rows as f64) {
            return None;
        }
        let k = cy as usize * self.columns + cx as usize;
        let z = o.dot(self.direction) - self.pad;
        let cell = self.starts[k] as usize..self.starts[k + 1] as usize;
        let mut best = (f32::INFINITY, u32::MAX);
        for (&i, &far) in self.triangles[cell.clone()].iter().zip(&self.far[cell]) {
            if far >= z {
                let t = caster.tris[i as usize].intersect(&ray);
                if t < best.0 {
                    best = (t, i);
                }
            }
        }
        (best.1 != u32::MAX).then(|| caster.hit(&ray, best.1, best.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::shapes::shader_ball;
    use crate::scene::{GeometryAtlas, Mesh};

    /// Every texel's closest hit along a direction through the bins
    /// against the BVH's: the same distance, the same triangle but for ties
    /// at shared edges (at most 1 in 1000).
    #[test]
    fn binned_parallel_closest_hits_are_the_bvh_s() {
        let mesh = shader_ball(6_000);
        let caster = RayCaster::new(&mesh);
        let atlas = GeometryAtlas::build(&mesh, 64, 64);
        let (mut hits, mut other) = (0usize, 0usize);
        for i in 0..24 {
            let z = 1.0 - (2.0 * i as f64 + 1.0) / 24.0;
            let phi = i as f64 * 2.399_963;
            let r = (1.0 - z * z).sqrt();
            let d = DVec3::new(r * phi.cos(), z, r * phi.sin());
            let bins = caster.parallel_bins(d).expect("binned");
            for t in atlas.texels.iter().flatten() {
                let origin = t.position + t.normal * caster.epsilon;
                let want = caster.closest_hit(origin, d, caster.epsilon, f64::INFINITY);
                let got = bins.closest_hit(&caster, origin, caster.epsilon);
                match (want, got) {
                    (None, None) => {}
                    (Some(w), Some(g)) => {
                        hits += 1;
                        other += usize::from(w.triangle != g.triangle);
                        assert!((w.distance - g.distance).abs() <= 1e-5 * w.distance.max(1e-3));
                    }
                    _ => panic!("{d} at {}: BVH {want:?}, bins {got:?}", t.position),
                }
            }
        }
        assert!(hits > 10_000, "{hits}");
        assert!(
            other * 1000 <= hits,
            "{other} of {hits} on another triangle"
        );
    }

    /// Every texel's answer through the bins against the BVH's own, over
    /// directions all round (the grid's poles and axes among them) on the
    /// concave shader ball, and on a mesh of two huge triangles (the BVH's
    /// fallback) and an empty one.
    #[test]
    fn binned_parallel_rays_see_what_the_bvh_sees() {
        let mesh = shader_ball(6_000);
        let caster = RayCaster::new(&mesh);
        let atlas = GeometryAtlas::build(&mesh, 64, 64);
        let mut dirs: Vec<DVec3> = (0..40)
            .map(|i| {
                let z = 1.0 - (2.0 * i as f64 + 1.0) / 40.0;
                let phi = i as f64 * 2.399_963;
                let r = (1.0 - z * z).sqrt();
                DVec3::new(r * phi.cos(), z, r * phi.sin())
            })
            .collect();
        dirs.extend([
            DVec3::X,
            DVec3::Y,
            DVec3::Z,
            -DVec3::Y,
            DVec3::new(-0.0, 1.0, 0.0),
        ]);
        let (mut tested, mut blocked) = (0, 0);
        for d in dirs {
            let bins = caster.parallel_bins(d).expect("binned");
            for t in atlas.texels.iter().flatten() {
                if t.normal.dot(d) <= 0.0 {
                    continue;
                }
                let want = caster.visible_towards(t.position, t.normal, d);
                let got = bins.visible_towards(&caster, t.position, t.normal);
                assert_eq!(got, want, "{d} at {}", t.position);
                tested += 1;
                blocked += usize::from(!want);
            }
        }
        // The bowl shadows itself: both answers are well represented.
        assert!(
            blocked * 10 > tested && blocked * 10 < tested * 9,
            "{blocked} of {tested}"
        );
        let big = Mesh {
            positions: vec![
                DVec3::new(-1.0, 0.0, -1.0),
                DVec3::new(1.0, 0.0, -1.0),
                DVec3::new(1.0, 0.0, 1.0),
                DVec3::new(-1.0, 0.0, 1.0),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ..Mesh::default()
        };
        let c = RayCaster::new(&big);
        let bins = c
            .parallel_bins(DVec3::Y)
            .expect("two triangles fill few cells");
        assert!(!bins.visible_towards(&c, DVec3::new(0.1, -0.5, 0.2), DVec3::Y));
        assert!(bins.visible_towards(&c, DVec3::new(0.1, 0.5, 0.2), DVec3::Y));
        assert!(bins.visible_towards(&c, DVec3::new(3.0, -0.5, 0.2), DVec3::Y));
        assert!(
            RayCaster::new(&Mesh::default())
                .parallel_bins(DVec3::Y)
                .is_none()
        );
    }
}
