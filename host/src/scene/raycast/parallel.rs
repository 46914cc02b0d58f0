//! Many parallel rays (one direction, many origins: the environment rung's
//! visibility, texel by texel over a direction grid): the triangles are
//! binned by their orthographic projection along the direction, so each ray
//! tests only the few whose projection can hold it and that reach ahead of
//! its origin. A ray's projection is a point, so binning by the projected
//! bounding box (padded for rounding) loses no hit.
//!
//! Along one direction a ray test is a 2-D one: is the ray's point inside
//! the triangle's projection, and is the triangle's depth there ahead of
//! the origin. So each cell holds its triangles as [`Facet`]s, the
//! projection's barycentric coefficients and the depth plane, copied in
//! cell order and eight to a [`Block`] (one f32 lane each): a ray reads
//! its cell's blocks in one run of memory and tests eight facets at once
//! without a branch, where a 3-D test read each triangle from wherever it
//! lies in the mesh and branched on every outcome. The answers are the
//! 3-D test's but for points within f32 rounding of an edge or of the
//! ray's start (the tests bound them).
//!
//! A closed mesh ([`crate::scene::Mesh::closure`]) is binned in two sets
//! of cells: the faces that look against the direction, the first that a
//! ray along it from outside can meet, and those that look along it, for
//! the rays against it. A ray then reads only its set, half the blocks,
//! and its answers are the whole mesh's for every origin outside the
//! solid (a ray into the surface starts inside it and is never asked), on
//! a surface that does not pass through itself (which the closure does
//! not check; the pinhole draw culls on the same terms).

use super::{Hit, RayCaster};
use crate::scene::Closure;
use glam::DVec3;
use wide::{CmpGe, CmpGt, CmpLe, CmpLt, f32x8};

/// Triangle entries per triangle beyond which the direction uses the BVH
/// (a few huge triangles spanning many cells).
const MAX_ENTRIES_PER_TRIANGLE: usize = 32;
/// Triangles per cell of the object's bounding square: fewer, larger cells
/// cost more tests a ray and less binning a direction. Measured with the
/// facet blocks on the 55k-triangle shader ball (the environment rung's
/// setup, 512² atlas, 64-wide grid): 4 → 29.2 s, 8 → 17.5 s, 12 → 17.0 s,
/// 24 → 19.1 s, 48 → 21.9 s. With a closed mesh's two sets a cell holds
/// half as many blocks for each ray, so larger cells pay: one thread,
/// 8 directions, the build / every texel's visibility / its closest hits
/// per direction and its opposite: 12 → 5.2 / 11.3 / 18.0 ms,
/// 24 → 4.5 / 11.5 / 18.7 ms, 36 → 4.1 / 12.0 / 19.9 ms,
/// 48 → 4.0 / 12.5 / 20.6 ms.
const TRIANGLES_PER_CELL: f64 = 24.0;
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
    /// 1 / a cell's side: a ray's cell is found as the triangles' boxes
    /// were binned, by a product (a query's two divisions were a few per
    /// cent of it).
    per_cell: f64,
    columns: usize,
    rows: usize,
    /// Where the cells of the rays against the direction start: a closed
    /// mesh's faces are binned in two sets, those facing against the
    /// direction (the first a ray along it can meet from outside) from 0,
    /// those facing along it from `against`; an open mesh's all from 0,
    /// and `against` is 0.
    against: usize,
    pad: f64,
    /// The caster's centre: the facets' coordinates are relative to it.
    centre: DVec3,
    starts: Vec<u32>,
    /// Each cell's facets, eight to a block; `starts` counts blocks.
    blocks: Vec<Block>,
    /// Per block, the farthest its facets reach along the direction and
    /// against it: a ray skips a block wholly behind its start without
    /// reading it (a block's facets are neighbours in the mesh, often
    /// all behind).
    reach: Vec<[f32; 2]>,
    /// The build's own buffers, kept for the next direction's.
    scratch: Scratch,
}

/// A build's buffers: every direction's bins need the same sizes, so a
/// run of directions allocates (and the OS zeroes) them once.
#[derive(Debug, Default)]
struct Scratch {
    /// Each vertex across the direction and along it.
    projected: Vec<[f64; 3]>,
    boxes: Vec<[f64; 4]>,
    facets: Vec<Facet>,
    /// Per triangle, its cells' columns and rows, and its set's first cell.
    ranges: Vec<([u32; 4], u32)>,
    /// Per cell, its first entry in `listed` (one more at the end).
    entry_starts: Vec<u32>,
    cursor: Vec<u32>,
    listed: Vec<u32>,
}

/// Lanes of a [`Block`].
const LANES: usize = 8;

/// Eight facets of a cell, field by field, one f32 lane each (the layout
/// that vectorises); unused lanes reach nowhere (`far` −∞, `near` +∞).
#[derive(Clone, Copy, Debug)]
struct Block {
    x0: f32x8,
    y0: f32x8,
    a1: f32x8,
    c1: f32x8,
    a2: f32x8,
    c2: f32x8,
    z0: f32x8,
    dz1: f32x8,
    dz2: f32x8,
    far: f32x8,
    near: f32x8,
    /// The facets' triangles, as the bits of each lane (u32::MAX in
    /// unused lanes): a closest hit selects them lane-wise with its t.
    triangle: f32x8,
}

impl Block {
    const EMPTY: Self = Self {
        x0: f32x8::ZERO,
        y0: f32x8::ZERO,
        a1: f32x8::ZERO,
        c1: f32x8::ZERO,
        a2: f32x8::ZERO,
        c2: f32x8::ZERO,
        z0: f32x8::ZERO,
        dz1: f32x8::ZERO,
        dz2: f32x8::ZERO,
        far: f32x8::new([f32::NEG_INFINITY; LANES]),
        near: f32x8::new([f32::INFINITY; LANES]),
        triangle: f32x8::new([f32::from_bits(u32::MAX); LANES]),
    };

    /// Puts triangle `i`'s facet into lane `lane`.
    fn set(&mut self, lane: usize, facet: &Facet, i: u32) {
        let fields = [
            (&mut self.x0, facet.x0),
            (&mut self.y0, facet.y0),
            (&mut self.a1, facet.a1),
            (&mut self.c1, facet.c1),
            (&mut self.a2, facet.a2),
            (&mut self.c2, facet.c2),
            (&mut self.z0, facet.z0),
            (&mut self.dz1, facet.dz1),
            (&mut self.dz2, facet.dz2),
            (&mut self.far, facet.far),
            (&mut self.near, facet.near),
        ];
        for (field, v) in fields {
            field.as_array_mut()[lane] = v;
        }
        self.triangle.as_array_mut()[lane] = f32::from_bits(i);
    }

    /// Per lane, the distance along the ray from (x, y, z) at which it
    /// meets the facet beyond `t_min`, else +∞ (so is every lane whose
    /// facet lies wholly behind the ray's start, `pad` included). The ray
    /// goes along the bins' direction, or against it where `sense` is
    /// [`Sense::Against`]: the same projection with the depths negated,
    /// so one set of bins serves a direction and its opposite.
    #[inline(always)]
    fn meet(&self, [x, y, z]: [f32; 3], sense: Sense, pad: f32, t_min: f32) -> f32x8 {
        let (dx, dy) = (f32x8::splat(x) - self.x0, f32x8::splat(y) - self.y0);
        // Products and sums, not fused: the same bits on every target.
        let b1 = self.a1 * dx + self.c1 * dy;
        let b2 = self.a2 * dx + self.c2 * dy;
        let depth = self.z0 + b1 * self.dz1 + b2 * self.dz2 - f32x8::splat(z);
        let zero = f32x8::ZERO;
        let inside = b1.cmp_ge(zero) & b2.cmp_ge(zero) & (b1 + b2).cmp_le(f32x8::ONE);
        let (d, ahead) = match sense {
            Sense::Along => (depth, self.far.cmp_ge(f32x8::splat(z - pad))),
            Sense::Against => (-depth, self.near.cmp_le(f32x8::splat(z + pad))),
        };
        let met = inside & d.cmp_gt(f32x8::splat(t_min)) & ahead;
        met.blend(d, f32x8::splat(f32::INFINITY))
    }
}

/// Whether a block of reach `r` (see [`ParallelBins`]) can hold a facet
/// ahead of a ray's start at depth `z`: [`Block::meet`]'s own test, on
/// the block's farthest facet, so a block it fails meets nothing.
#[inline(always)]
fn ahead(r: &[f32; 2], z: f32, sense: Sense, pad: f32) -> bool {
    match sense {
        Sense::Along => r[0] >= z - pad,
        Sense::Against => r[1] <= z + pad,
    }
}

/// Which way a ray goes through [`ParallelBins`]: along their direction
/// or against it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sense {
    Along,
    Against,
}

/// A triangle as rays along one direction see it, relative to the
/// caster's centre: a point (x, y) of the plane across the direction is
/// inside where b1 = a1·dx + c1·dy ≥ 0, b2 = a2·dx + c2·dy ≥ 0 and
/// b1 + b2 ≤ 1 (dx, dy from vertex 0), at depth z0 + b1·dz1 + b2·dz2
/// along the direction.
#[derive(Clone, Copy, Debug)]
struct Facet {
    x0: f32,
    y0: f32,
    a1: f32,
    c1: f32,
    a2: f32,
    c2: f32,
    z0: f32,
    dz1: f32,
    dz2: f32,
    /// How far along the direction it reaches (−∞: seen edge-on, never hit).
    far: f32,
    /// How far against it (+∞: seen edge-on).
    near: f32,
    /// The projection's signed area (the face's side towards the
    /// direction; only its sign is read).
    signed_area: f32,
}

impl Facet {
    /// The triangle whose vertices project to (x, y) with depths z, of an
    /// object of `size`.
    fn new(x: [f64; 3], y: [f64; 3], z: [f64; 3], size: f64) -> Self {
        let (ex1, ey1, ex2, ey2) = (x[1] - x[0], y[1] - y[0], x[2] - x[0], y[2] - y[0]);
        let det = ex1 * ey2 - ex2 * ey1;
        let inv = 1.0 / det;
        let facet = Self {
            x0: x[0] as f32,
            y0: y[0] as f32,
            a1: (ey2 * inv) as f32,
            c1: (-ex2 * inv) as f32,
            a2: (-ey1 * inv) as f32,
            c2: (ex1 * inv) as f32,
            z0: z[0] as f32,
            dz1: (z[1] - z[0]) as f32,
            dz2: (z[2] - z[0]) as f32,
            far: z[0].max(z[1]).max(z[2]) as f32,
            near: z[0].min(z[1]).min(z[2]) as f32,
            signed_area: det as f32,
        };
        // Edge-on (the 3-D test's parallel-ray rejection), or too thin
        // for f32 coefficients: no ray along the direction meets it.
        let finite = [facet.a1, facet.c1, facet.a2, facet.c2]
            .iter()
            .all(|c| c.is_finite());
        if det.abs() <= 1e-12 * size * size || !finite {
            return Self {
                far: f32::NEG_INFINITY,
                near: f32::INFINITY,
                ..facet
            };
        }
        facet
    }
}

impl RayCaster {
    /// Bins for rays along unit `direction` (and against it); None where
    /// binning would not pay (no triangles, or too many entries): use the
    /// BVH.
    pub fn parallel_bins(&self, direction: DVec3) -> Option<ParallelBins> {
        self.parallel_bins_reusing(direction, None)
    }

    /// As [`RayCaster::parallel_bins`], in the buffers of `spent` (bins
    /// no longer needed, of this caster): a run of directions allocates
    /// them once.
    pub fn parallel_bins_reusing(
        &self,
        direction: DVec3,
        spent: Option<ParallelBins>,
    ) -> Option<ParallelBins> {
        if self.empty {
            return None;
        }
        let (mut starts, mut blocks, mut reach, mut scratch) = spent
            .map(|b| (b.starts, b.blocks, b.reach, b.scratch))
            .unwrap_or_default();
        let direction = direction + DVec3::ZERO;
        let u = direction.any_orthonormal_vector();
        let v = direction.cross(u);
        // Projections of every triangle: its box on the plane, and its facet.
        let object = self.epsilon / super::EPSILON_OF_SIZE;
        let Scratch {
            projected,
            boxes,
            facets,
            ranges,
            entry_starts,
            cursor,
            listed,
        } = &mut scratch;
        // Each vertex once: a vertex serves about six triangles.
        projected.clear();
        projected.extend(self.points.iter().map(|p| {
            let p = p.as_dvec3();
            [p.dot(u), p.dot(v), p.dot(direction)]
        }));
        boxes.clear();
        facets.clear();
        for corners in &self.corners {
            let [a, b, c] = corners.map(|i| projected[i as usize]);
            let (x, y, z) = ([a[0], b[0], c[0]], [a[1], b[1], c[1]], [a[2], b[2], c[2]]);
            boxes.push([
                x[0].min(x[1]).min(x[2]),
                x[0].max(x[1]).max(x[2]),
                y[0].min(y[1]).min(y[2]),
                y[0].max(y[1]).max(y[2]),
            ]);
            facets.push(Facet::new(x, y, z, object));
        }
        // The projection's signed area is the face normal's component along
        // the direction (u × v = direction): negative, a counter-clockwise
        // face looks against the direction. Along a ray from outside a
        // closed mesh, the first face met looks towards the ray's origin.
        let along_looks = match self.closure {
            Some(Closure::Outward) => Some(-1.0),
            Some(Closure::Inward) => Some(1.0),
            None => None,
        };
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for b in boxes.iter() {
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
        let per_cell = 1.0 / cell;
        // A cast truncates towards zero and saturates below: for x ≥ at
        // the floor, for x < at the first cell, as the floor clamped was.
        let index =
            |x: f64, at: f64, count: usize| (((x - at) * per_cell) as usize).min(count - 1) as u32;
        // Each triangle's cells, counted per cell (entry_starts[k + 1]).
        let cells = columns * rows;
        let against = if along_looks.is_some() { cells } else { 0 };
        let sets = cells + against;
        entry_starts.clear();
        entry_starts.resize(sets + 1, 0);
        let mut entries = 0usize;
        let max_entries = MAX_ENTRIES_PER_TRIANGLE * self.tris.len();
        ranges.clear();
        for (b, f) in boxes.iter().zip(facets.iter()) {
            // Seen edge-on, a facet meets no ray: not binned.
            if f.far == f32::NEG_INFINITY {
                ranges.push(([1, 0, 1, 0], 0));
                continue;
            }
            let base = match along_looks {
                Some(sign) if f.signed_area * sign < 0.0 => against as u32,
                _ => 0,
            };
            let r = [
                index(b[0] - pad, lo[0], columns),
                index(b[1] + pad, lo[0], columns),
                index(b[2] - pad, lo[1], rows),
                index(b[3] + pad, lo[1], rows),
            ];
            // Given up as soon as binning would not pay.
            entries += ((r[1] - r[0] + 1) * (r[3] - r[2] + 1)) as usize;
            if entries > max_entries {
                return None;
            }
            for row in r[2]..=r[3] {
                let at = base as usize + row as usize * columns + 1;
                for c in &mut entry_starts[at + r[0] as usize..=at + r[1] as usize] {
                    *c += 1;
                }
            }
            ranges.push((r, base));
        }
        // Block starts from the counts, then entry starts.
        starts.clear();
        starts.push(0u32);
        for k in 0..sets {
            starts.push(starts[k] + entry_starts[k + 1].div_ceil(LANES as u32));
            entry_starts[k + 1] += entry_starts[k];
        }
        // Each cell's triangles in triangle order (four bytes an entry, a
        // scatter that stays in cache), then each cell's facets gathered
        // into whole blocks of its own, written in order.
        cursor.clear();
        cursor.extend_from_slice(&entry_starts[..sets]);
        listed.clear();
        listed.resize(entries, 0);
        for (i, (r, base)) in ranges.iter().enumerate() {
            for row in r[2]..=r[3] {
                let at = *base as usize + row as usize * columns;
                for k in at + r[0] as usize..=at + r[1] as usize {
                    listed[cursor[k] as usize] = i as u32;
                    cursor[k] += 1;
                }
            }
        }
        blocks.clear();
        blocks.reserve(starts[sets] as usize);
        reach.clear();
        reach.reserve(starts[sets] as usize);
        for k in 0..sets {
            let cell = &listed[entry_starts[k] as usize..entry_starts[k + 1] as usize];
            for group in cell.chunks(LANES) {
                blocks.push(Block::EMPTY);
                let block = blocks.last_mut().expect("just pushed");
                let mut r = [f32::NEG_INFINITY, f32::INFINITY];
                for (lane, &i) in group.iter().enumerate() {
                    let f = &facets[i as usize];
                    block.set(lane, f, i);
                    r = [r[0].max(f.far), r[1].min(f.near)];
                }
                reach.push(r);
            }
        }
        Some(ParallelBins {
            direction,
            u,
            v,
            lo,
            per_cell,
            columns,
            rows,
            against,
            pad,
            centre: self.centre,
            starts,
            blocks,
            reach,
            scratch,
        })
    }
}

impl ParallelBins {
    /// [`RayCaster::visible_towards`] along the bins' direction (or
    /// against it): whether the surface point `point` (normal `normal`)
    /// sees that way unblocked, with the same lift, ray and intersection
    /// test.
    pub fn visible_towards(
        &self,
        caster: &RayCaster,
        point: DVec3,
        normal: DVec3,
        sense: Sense,
    ) -> bool {
        self.visible_from(caster, point + normal * caster.epsilon, sense)
    }

    /// As [`ParallelBins::visible_towards`], from the already lifted
    /// `origin`.
    pub fn visible_from(&self, caster: &RayCaster, origin: DVec3, sense: Sense) -> bool {
        if caster.empty {
            return true;
        }
        let Some((k, at)) = self.locate(origin) else {
            // Outside every triangle's box: nothing to meet.
            return true;
        };
        let (pad, t_min) = (self.pad as f32, caster.epsilon as f32);
        let k = self.set(k, sense);
        let cell = self.starts[k] as usize..self.starts[k + 1] as usize;
        !self.blocks[cell.clone()]
            .iter()
            .zip(&self.reach[cell])
            .any(|(b, r)| {
                ahead(r, at[2], sense, pad)
                    && b.meet(at, sense, pad, t_min).cmp_lt(f32::INFINITY).any()
            })
    }

    /// Cell `k` of the set of faces a ray going `sense` can meet first.
    fn set(&self, k: usize, sense: Sense) -> usize {
        match sense {
            Sense::Along => k,
            Sense::Against => self.against + k,
        }
    }

    /// The bins' direction, or its opposite.
    pub fn direction(&self, sense: Sense) -> DVec3 {
        match sense {
            Sense::Along => self.direction,
            Sense::Against => -self.direction,
        }
    }

    /// The cell of the ray from `origin` and its origin in the bins'
    /// frame (x, y across the direction, z along it; f32, relative to the
    /// caster's centre); None outside every cell.
    // Inlined: the cell's search follows at once. Called, it cost every
    // texel's visibility 11.2–11.3 → 9.9 ms a direction and its opposite
    // (one thread, 8 directions, the object).
    #[inline(always)]
    fn locate(&self, origin: DVec3) -> Option<(usize, [f32; 3])> {
        let o = origin - self.centre;
        let (x, y) = (o.dot(self.u), o.dot(self.v));
        let cx = (x - self.lo[0]) * self.per_cell;
        let cy = (y - self.lo[1]) * self.per_cell;
        if !(cx >= 0.0 && cy >= 0.0 && cx < self.columns as f64 && cy < self.rows as f64) {
            return None;
        }
        let k = cy as usize * self.columns + cx as usize;
        Some((k, [x as f32, y as f32, o.dot(self.direction) as f32]))
    }
}

/// Indices of `points` along a Morton curve over their bounding box:
/// points near in space come near in the order, so the rays from them
/// along any one direction fall into the same few cells, whose facets
/// stay in cache (measured on the object's transfer: see
/// `Transfer::trace`).
pub fn spatial_order(points: &[DVec3]) -> Vec<u32> {
    let (mut lo, mut hi) = (DVec3::INFINITY, DVec3::NEG_INFINITY);
    for p in points {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let scale = 1023.0 / (hi - lo).max_element().max(f64::MIN_POSITIVE);
    // Ten bits an axis, spread to every third bit.
    let spread = |v: f64| {
        let mut x = (v * scale).clamp(0.0, 1023.0) as u32;
        x = (x | (x << 16)) & 0x0300_00ff;
        x = (x | (x << 8)) & 0x0300_f00f;
        x = (x | (x << 4)) & 0x030c_30c3;
        (x | (x << 2)) & 0x0924_9249
    };
    let mut keyed: Vec<(u32, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let q = *p - lo;
            (spread(q.x) | spread(q.y) << 1 | spread(q.z) << 2, i as u32)
        })
        .collect();
    keyed.sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

impl ParallelBins {
    /// [`RayCaster::closest_hit`] of the ray from `origin` along the bins'
    /// direction (or against it), t in (t_min, ∞): the nearest of the
    /// triangles its cell holds (up to which of two at the same distance
    /// is named).
    pub fn closest_hit(
        &self,
        caster: &RayCaster,
        origin: DVec3,
        t_min: f64,
        sense: Sense,
    ) -> Option<Hit> {
        if caster.empty {
            return None;
        }
        let (k, at) = self.locate(origin)?;
        let (pad, t_min) = (self.pad as f32, t_min as f32);
        let k = self.set(k, sense);
        let cell = self.starts[k] as usize..self.starts[k + 1] as usize;
        // Each lane's nearest, then the nearest lane (a tie: the lower
        // triangle).
        let (mut t, mut triangle) = (f32x8::splat(f32::INFINITY), f32x8::ZERO);
        for (b, r) in self.blocks[cell.clone()].iter().zip(&self.reach[cell]) {
            if !ahead(r, at[2], sense, pad) {
                continue;
            }
            let met = b.meet(at, sense, pad, t_min);
            let nearer = met.cmp_lt(t);
            t = nearer.blend(met, t);
            triangle = nearer.blend(b.triangle, triangle);
        }
        let mut best = (f32::INFINITY, u32::MAX);
        for (t, i) in t.to_array().into_iter().zip(triangle.to_array()) {
            let i = i.to_bits();
            if t < best.0 || (t == best.0 && t < f32::INFINITY && i < best.1) {
                best = (t, i);
            }
        }
        let ray = caster.ray(origin, self.direction(sense), t_min as f64, f64::INFINITY);
        (best.1 != u32::MAX).then(|| caster.hit(&ray, best.1, best.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::shapes::shader_ball;
    use crate::scene::{GeometryAtlas, Mesh};

    /// The shader ball, closed (its bins hold each ray the faces towards
    /// it) and with one triangle taken out (open: every face).
    fn closed_and_open_balls() -> [(Mesh, &'static str); 2] {
        let closed = shader_ball(6_000);
        let mut open = closed.clone();
        open.triangles.swap_remove(0);
        assert!(closed.closure().is_some() && open.closure().is_none());
        [(closed, "closed"), (open, "open")]
    }

    /// Every texel's closest hit along a direction away from its surface
    /// through the bins against the BVH's: the same distance within f32
    /// rounding, the same triangle but for ties at shared edges (at most 1
    /// in 1000), except where a surface just past the ray's start is met
    /// by one test and not the other (at most 1 in 1000).
    #[test]
    fn binned_parallel_closest_hits_are_the_bvh_s() {
        for (mesh, what) in closed_and_open_balls() {
            check_closest_hits(&mesh, what);
        }
    }

    fn check_closest_hits(mesh: &Mesh, what: &str) {
        let caster = RayCaster::new(mesh);
        let atlas = GeometryAtlas::build(mesh, 64, 64);
        let (mut hits, mut other) = (0usize, 0usize);
        let (mut worst, mut at_start) = (0f64, 0usize);
        for d in crate::lighting::sh::sphere_directions(24) {
            let bins = caster.parallel_bins(d).expect("binned");
            for (t, sense) in atlas
                .texels
                .iter()
                .flatten()
                .flat_map(|t| [(t, Sense::Along), (t, Sense::Against)])
            {
                let origin = t.position + t.normal * caster.epsilon;
                let d = bins.direction(sense);
                // Into the surface, a ray starts inside a closed mesh.
                if t.normal.dot(d) <= 0.0 {
                    continue;
                }
                let want = caster.closest_hit(origin, d, caster.epsilon, f64::INFINITY);
                let got = bins.closest_hit(&caster, origin, caster.epsilon, sense);
                match (want, got) {
                    (None, None) => {}
                    (Some(w), Some(g)) => {
                        hits += 1;
                        other += usize::from(w.triangle != g.triangle);
                        let off = (w.distance - g.distance).abs();
                        if off > 1e-4 {
                            // Where a surface lies just past the ray's
                            // start, f32 rounding decides whether it is
                            // met: then one hit is at the start.
                            let start = w.distance.min(g.distance);
                            assert!(
                                start < caster.epsilon * 1.001,
                                "{what}: {d} at {}: BVH {w:?}, bins {g:?}",
                                t.position
                            );
                            at_start += 1;
                        } else {
                            worst = worst.max(off);
                        }
                    }
                    _ => panic!("{what}: {d} at {}: BVH {want:?}, bins {got:?}", t.position),
                }
            }
        }
        assert!(hits > 10_000, "{what}: {hits}");
        // Both tests round in f32; where a ray grazes a facet the depth
        // is ill-conditioned in either. 1e-4 of the ball's unit radius is
        // a hundredth of a 512² atlas's texel.
        assert!(worst < 1e-4, "{what}: distances apart by up to {worst}");
        assert!(
            at_start * 1000 <= hits,
            "{what}: {at_start} of {hits} decided at the start"
        );
        assert!(
            other * 1000 <= hits,
            "{what}: {other} of {hits} on another triangle"
        );
    }

    /// Every texel's answer through the bins against the BVH's own, over
    /// directions all round (the grid's poles and axes among them) on the
    /// concave shader ball, closed and open, and on a mesh of two huge
    /// triangles (the BVH's fallback) and an empty one. A ray reads about
    /// half the blocks of the closed ball's bins that it reads of the
    /// open one's.
    #[test]
    fn binned_parallel_rays_see_what_the_bvh_sees() {
        let [closed, open] = closed_and_open_balls().map(|(m, what)| check_visible(&m, what));
        assert!(
            closed * 10 < open * 6 && closed * 10 > open * 4,
            "blocks read: closed {closed}, open {open}"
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
        let along = |p, sense| bins.visible_towards(&c, p, DVec3::Y, sense);
        assert!(!along(DVec3::new(0.1, -0.5, 0.2), Sense::Along));
        assert!(along(DVec3::new(0.1, 0.5, 0.2), Sense::Along));
        assert!(along(DVec3::new(3.0, -0.5, 0.2), Sense::Along));
        assert!(!along(DVec3::new(0.1, 0.5, 0.2), Sense::Against));
        assert!(along(DVec3::new(0.1, -0.5, 0.2), Sense::Against));
        assert!(
            RayCaster::new(&Mesh::default())
                .parallel_bins(DVec3::Y)
                .is_none()
        );
    }

    /// [`binned_parallel_rays_see_what_the_bvh_sees`] on `mesh`: the
    /// blocks the rays' cells hold.
    fn check_visible(mesh: &Mesh, what: &str) -> u32 {
        let caster = RayCaster::new(mesh);
        let atlas = GeometryAtlas::build(mesh, 64, 64);
        let mut dirs = crate::lighting::sh::sphere_directions(40);
        dirs.extend([
            DVec3::X,
            DVec3::Y,
            DVec3::Z,
            -DVec3::Y,
            DVec3::new(-0.0, 1.0, 0.0),
        ]);
        let (mut tested, mut blocked, mut read) = (0, 0, 0);
        for d in dirs {
            let bins = caster.parallel_bins(d).expect("binned");
            for (t, sense) in atlas
                .texels
                .iter()
                .flatten()
                .flat_map(|t| [(t, Sense::Along), (t, Sense::Against)])
            {
                let d = bins.direction(sense);
                if t.normal.dot(d) <= 0.0 {
                    continue;
                }
                let want = caster.visible_towards(t.position, t.normal, d);
                let got = bins.visible_towards(&caster, t.position, t.normal, sense);
                assert_eq!(got, want, "{what}: {d} at {}", t.position);
                tested += 1;
                blocked += usize::from(!want);
                let origin = t.position + t.normal * caster.epsilon;
                if let Some((k, _)) = bins.locate(origin) {
                    let k = bins.set(k, sense);
                    read += bins.starts[k + 1] - bins.starts[k];
                }
            }
        }
        // The bowl shadows itself: both answers are well represented.
        assert!(
            blocked * 10 > tested && blocked * 10 < tested * 9,
            "{what}: {blocked} of {tested}"
        );
        read
    }
}
