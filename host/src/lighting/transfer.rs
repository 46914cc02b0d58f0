//! Exact irradiance: the whole environment map integrated with ray-traced
//! visibility, per atlas texel (the synthesis's ground truth, and the two
//! most accurate rungs of the reconstruction's lighting ladder).
//!
//! Every texel of the (small) integration map is a direction with its exact
//! solid angle. Visibility of each direction from each texel is traced once
//! (the object does not move) and kept as a bit mask; each frame then sums
//! L(d)·cos·dΩ over the visible directions. This is exact quadrature of the
//! map the capture contains, with no light model in between, so the
//! reconstruction's lights-and-shadow-maps approximation is measured
//! honestly against it.
//!
//! The per-frame sum is made short by two rewrites, both exact: cos =
//! n·d, so E_c = n · Σ_visible d·w_c (one 3-vector sum per channel); and
//! a texel's visible directions, in the grid's row-major order, are a few
//! runs (each latitude row crosses the visible region in one or two), so
//! with the frame's running sums P_k = Σ_{j<k} d_j·w_j ([`GridLight`])
//! the sum is Σ over runs of P_end − P_start: tens of runs a texel
//! instead of a thousand directions.

use crate::image::RgbImage;
use crate::scene::raycast::Sense;
use crate::scene::{GeometryAtlas, RayCaster};
use glam::DVec3;
use rayon::prelude::*;
use rhocap_shared::envmap;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Debug)]
pub struct Transfer {
    pub width: u32,
    pub height: u32,
    directions: Vec<DVec3>,
    solid_angles: Vec<f64>,
    words_per_texel: usize,
    /// Per covered texel (in `texels` order): visibility bits over directions.
    masks: Vec<u64>,
    texels: Vec<u32>,
    normals: Vec<DVec3>,
    /// Per atlas texel: its row in `texels`, u32::MAX where not traced.
    rows: Vec<u32>,
    /// Per traced texel: its runs' start in `runs`, and one past the last
    /// texel's end.
    run_offsets: Vec<u32>,
    /// Runs of visible directions, [start, end) in grid order.
    runs: Vec<(u16, u16)>,
}

/// A frame's radiance × solid angle per grid direction, with the running
/// sums the texels' runs are summed from.
#[derive(Clone, Debug)]
pub struct GridLight {
    /// Per direction, per channel (what [`Transfer::weights`] gives).
    pub weights: Vec<[f64; 3]>,
    /// prefix[k][3c + a] = Σ_{j<k} d_j[a] · w_j[c]; one more than directions.
    prefix: Vec<[f64; 9]>,
}

impl GridLight {
    /// The running sums: `[k][3c + a]` = Σ_{j<k} d_j[a] · w_j[c], one
    /// more than the directions (what a texel's runs are differences of).
    pub fn prefix(&self) -> &[[f64; 9]] {
        &self.prefix
    }
}

/// The runs of set bits of `mask` (bits past `directions` are never set).
fn runs_of(mask: &[u64], out: &mut Vec<(u16, u16)>) {
    let mut start: Option<usize> = None;
    for (w, &word) in mask.iter().enumerate() {
        // Whole words of one value are the common case: skip them.
        match (word, start) {
            (0, None) => continue,
            (u64::MAX, Some(_)) => continue,
            _ => {}
        }
        for b in 0..64 {
            let k = w * 64 + b;
            match (word >> b & 1 == 1, start) {
                (true, None) => start = Some(k),
                (false, Some(s)) => {
                    out.push((s as u16, k as u16));
                    start = None;
                }
                _ => {}
            }
        }
    }
    if let Some(s) = start {
        out.push((s as u16, (mask.len() * 64) as u16));
    }
}

/// What the tasks of one batch of a transfer's trace may hold beside its
/// masks (see `Transfer::trace_texels_linking`).
const BATCH_BYTES: usize = 512 << 20;

/// The links a transfer traces with its visibility
/// ([`Transfer::trace_with_links_until`]).
struct Linking<'a> {
    mesh: &'a crate::scene::Mesh,
    grid: LinksGrid,
    block: u32,
}

/// What a texel sees along one direction, if anything: the texel seen
/// and cos θ · dΩ.
type Link = Option<(u32, f32)>;

/// The direction of a `width` × `height` grid opposite direction `k`: the
/// lat-long grid is symmetric (row r ↔ height − 1 − r, column c ↔ c +
/// width/2). An odd width has no opposite column: `k` itself, so nothing
/// is paired.
fn opposite(k: usize, width: usize, height: usize) -> usize {
    if !width.is_multiple_of(2) {
        return k;
    }
    let (row, col) = (k / width, k % width);
    (height - 1 - row) * width + (col + width / 2) % width
}

impl Transfer {
    /// Traces visibility for every covered texel of `atlas` over a `width` ×
    /// `width/2` direction grid (world = environment coordinates).
    pub fn trace(atlas: &GeometryAtlas, caster: &RayCaster, width: u32) -> Self {
        Self::trace_texels(atlas, caster, width, atlas.covered_indices())
    }

    /// As [`Transfer::trace`], given up (None) once `stop` is set: a
    /// background setup that the run no longer needs.
    pub fn trace_until(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        width: u32,
        stop: &AtomicBool,
    ) -> Option<Self> {
        Self::trace_texels_until(atlas, caster, width, atlas.covered_indices(), stop)
    }

    /// As [`Transfer::trace`], for the covered texels `texels` (atlas
    /// indices) only: scene analysis traces a sample.
    pub fn trace_texels(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        width: u32,
        texels: Vec<u32>,
    ) -> Self {
        Self::trace_texels_until(atlas, caster, width, texels, &AtomicBool::new(false))
            .expect("never stopped")
    }

    fn trace_texels_until(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        width: u32,
        texels: Vec<u32>,
        stop: &AtomicBool,
    ) -> Option<Self> {
        Some(Self::trace_texels_linking(atlas, caster, width, texels, None, stop)?.0)
    }

    /// As [`Transfer::trace_until`], with the bounces' links over `grid`
    /// (of this grid's width: its directions are the transfer's) gathered
    /// in `block`² blocks, traced through the same bins: a gathering
    /// texel's closest hit along a link's direction is also its
    /// visibility there, and no bins are built for the links alone. The
    /// links are [`Interreflection::trace_until`]'s (each texel's in
    /// another order) where that too traces through bins; where it takes
    /// the BVH (fewer than one gathering texel in 8 triangles) they may
    /// differ at ties on shared edges, as the two do.
    pub fn trace_with_links_until(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        mesh: &crate::scene::Mesh,
        grid: LinksGrid,
        block: u32,
        stop: &AtomicBool,
    ) -> Option<(Self, Interreflection)> {
        let linking = Linking { mesh, grid, block };
        let (transfer, links) = Self::trace_texels_linking(
            atlas,
            caster,
            grid.width,
            atlas.covered_indices(),
            Some(linking),
            stop,
        )?;
        let links = match links {
            Some(l) => l,
            // Too few texels for bins: the BVH's rays, one trace each.
            None => Interreflection::trace_until(atlas, caster, mesh, grid, block, stop)?,
        };
        Some((transfer, links))
    }

    fn trace_texels_linking(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        width: u32,
        texels: Vec<u32>,
        linking: Option<Linking>,
        stop: &AtomicBool,
    ) -> Option<(Self, Option<Interreflection>)> {
        let height = width / 2;
        let mut directions = Vec::new();
        let mut solid_angles = Vec::new();
        for row in 0..height {
            for col in 0..width {
                directions.push(envmap::texel_direction(col, row, width, height));
                solid_angles.push(envmap::texel_solid_angle(row, width, height));
            }
        }
        let words = directions.len().div_ceil(64);
        let mut rows = vec![u32::MAX; atlas.texels.len()];
        for (k, &i) in texels.iter().enumerate() {
            rows[i as usize] = k as u32;
        }
        let geo: Vec<_> = texels
            .iter()
            .map(|&i| atlas.texels[i as usize].unwrap())
            .collect();
        let mut links = None;
        let masks: Vec<u64> = if geo.len() * 8 >= caster.triangle_count() {
            // Direction by direction through parallel-ray bins (the same
            // answers as the BVH's, a few triangle tests a ray). A task per
            // mask word and the word of its opposite directions, so each
            // writes its own words of every texel, and one set of bins
            // serves a direction and its opposite; as many tasks at a time
            // as threads within a budget (below), so the words in flight
            // beside the masks stay few.
            let mut masks = vec![0u64; geo.len() * words];
            // The rays' lifted origins and normals, compact and in space
            // order (cache-friendly cells; see `spatial_order`): where
            // linking, the gathering texels' first.
            let order = crate::scene::raycast::spatial_order(
                &geo.iter().map(|t| t.position).collect::<Vec<_>>(),
            );
            let gathering = linking
                .as_ref()
                .map(|l| gathering_texels(atlas, l.block.max(1)));
            // Whether transfer row `r` is a gathering texel (its own gatherer).
            let gathers = |r: u32| {
                gathering.as_ref().is_some_and(|(g_texels, g_rows)| {
                    let i = texels[r as usize];
                    let g = g_rows[i as usize];
                    g != u32::MAX && g_texels[g as usize] == i
                })
            };
            let (mut order, rest): (Vec<u32>, Vec<u32>) =
                order.into_iter().partition(|&r| gathers(r));
            let linked = order.len();
            order.extend(rest);
            let linker = linking.as_ref().map(|l| Linker::new(atlas, l.mesh));
            // Per gathering ray: its texel, and its links so far.
            let link_geo: Vec<_> = order[..linked].iter().map(|&r| geo[r as usize]).collect();
            let mut found: Vec<Vec<(u32, f32)>> = vec![Vec::new(); linked];
            // With the escape normal where the whole mesh is behind the
            // texel's facet: its rays away from that plane are not traced.
            let planes = caster.supporting_planes();
            let rays: Vec<(DVec3, DVec3, Option<DVec3>)> = order
                .iter()
                .map(|&i| {
                    let t = &geo[i as usize];
                    let origin = t.position + t.normal * caster.epsilon;
                    (origin, t.normal, planes.escape(t.triangle, origin))
                })
                .collect();
            let (w, h) = (width as usize, height as usize);
            let tasks: Vec<Vec<usize>> = (0..words)
                .filter_map(|word| {
                    let partner = opposite(word * 64, w, h) / 64;
                    match partner.cmp(&word) {
                        std::cmp::Ordering::Less => None,
                        std::cmp::Ordering::Equal => Some(vec![word]),
                        std::cmp::Ordering::Greater => Some(vec![word, partner]),
                    }
                })
                .collect();
            // A word whose opposites lie in a word that pairs elsewhere
            // (grids whose rows do not fill whole words) is a task of its
            // own, its directions binned one by one.
            let mut tasked = vec![false; words];
            let mut tasks: Vec<Vec<usize>> = tasks
                .into_iter()
                .filter(|t| {
                    let free = t.iter().all(|&x| !tasked[x]);
                    if free {
                        t.iter().for_each(|&x| tasked[x] = true);
                    }
                    free
                })
                .collect();
            tasks.extend((0..words).filter(|&x| !tasked[x]).map(|x| vec![x]));
            // A link's direction: one of each pair of opposites in a
            // quincunx, so each set of bins serves one.
            let link_weights: Vec<Option<f64>> = (0..directions.len())
                .map(|j| {
                    let grid = linking.as_ref()?.grid;
                    grid.direction(j).map(|(_, omega)| omega)
                })
                .collect();
            let link_weight = |j: usize| link_weights[j];
            // As many tasks at a time as threads, within a budget for what
            // they hold until the batch is written: each its words of every
            // ray and a column of texels seen per link direction (at 2048²,
            // 64 MB and 116 MB a task; a task's rays run on every thread).
            let per_task = tasks
                .iter()
                .map(|t| {
                    let links = t
                        .iter()
                        .flat_map(|&x| x * 64..((x + 1) * 64).min(directions.len()))
                        .filter(|&j| link_weight(j).is_some())
                        .count();
                    geo.len() * 16 + linked * 4 * links
                })
                .max()
                .unwrap_or(1);
            let at_once =
                (BATCH_BYTES / per_task.max(1)).clamp(1, rayon::current_num_threads().max(1));
            for batch in tasks.chunks(at_once) {
                // Per task: its words of every ray, and per link direction
                // (in the order traced) the texel each gathering ray sees.
                type Traced = (Vec<[u64; 2]>, Vec<(usize, Vec<u32>)>);
                let columns: Vec<Traced> = batch
                    .par_iter()
                    .map(|task| {
                        let mut column = vec![[0u64; 2]; geo.len()];
                        let mut link_columns = Vec::new();
                        // Direction k's word within the task (0 or 1).
                        let slot = |k: usize| task.iter().position(|&x| x == k / 64);
                        let ks = task
                            .iter()
                            .flat_map(|&x| x * 64..((x + 1) * 64).min(directions.len()));
                        let mut spent = None;
                        for k in ks {
                            if stop.load(Ordering::Relaxed) {
                                break;
                            }
                            let back = opposite(k, w, h);
                            let paired = back != k && slot(back).is_some();
                            if paired && back < k {
                                continue; // served with `back`
                            }
                            let bins = caster.parallel_bins_reusing(directions[k], spent.take());
                            let mut served = vec![(k, Sense::Along)];
                            if paired {
                                served.push((back, Sense::Against));
                            }
                            let served: Vec<(DVec3, usize, u64, Sense, bool)> = served
                                .into_iter()
                                .map(|(j, sense)| {
                                    let at = slot(j).expect("in the task");
                                    let link = link_weight(j).is_some();
                                    (directions[j], at, 1u64 << (j % 64), sense, link)
                                })
                                .collect();
                            let visible = |o: DVec3, d: DVec3, sense| match &bins {
                                Some(b) => b.visible_from(caster, o, sense),
                                None => !caster.occluded(o, d, caster.epsilon, f64::INFINITY),
                            };
                            // A ray's bits, and where it gathers, what it
                            // sees along each served link direction.
                            let trace = |m: &mut [u64; 2],
                                         &(o, n, free): &(DVec3, DVec3, Option<DVec3>),
                                         mut gathers: Option<(
                                &crate::scene::atlas::TexelGeometry,
                                &mut [u32; 2],
                            )>| {
                                for (s, &(d, at, bit, sense, link)) in served.iter().enumerate() {
                                    if n.dot(d) <= 0.0 {
                                        continue;
                                    }
                                    let seen = free.is_some_and(|f| f.dot(d) > 0.0)
                                        || match (&mut gathers, &linker) {
                                            (Some((t, seen)), Some(linker))
                                                if link && linker.traced(t, free, d) =>
                                            {
                                                let hit = match &bins {
                                                    Some(b) => b.closest_hit(
                                                        caster,
                                                        o,
                                                        caster.epsilon,
                                                        sense,
                                                    ),
                                                    None => caster.closest_hit(
                                                        o,
                                                        d,
                                                        caster.epsilon,
                                                        f64::INFINITY,
                                                    ),
                                                };
                                                if let Some(hit) = hit {
                                                    seen[s] =
                                                        linker.seen(hit, d).unwrap_or(u32::MAX);
                                                }
                                                hit.is_none()
                                            }
                                            _ => visible(o, d, sense),
                                        };
                                    if seen {
                                        m[at] |= bit;
                                    }
                                }
                            };
                            let mut seen = vec![[u32::MAX; 2]; linked];
                            let (head, tail) = column.split_at_mut(linked);
                            head.par_iter_mut()
                                .zip(&rays[..linked])
                                .zip(&link_geo)
                                .zip(&mut seen)
                                .for_each(|(((m, ray), t), l)| trace(m, ray, Some((t, l))));
                            tail.par_iter_mut()
                                .zip(&rays[linked..])
                                .for_each(|(m, ray)| trace(m, ray, None));
                            for (s, &(.., link)) in served.iter().enumerate() {
                                if link && linked > 0 {
                                    let j = if s == 0 { k } else { back };
                                    link_columns.push((j, seen.iter().map(|l| l[s]).collect()));
                                }
                            }
                            spent = bins;
                        }
                        (column, link_columns)
                    })
                    .collect();
                for (task, (column, _)) in batch.iter().zip(&columns) {
                    for (&t, m) in order.iter().zip(column) {
                        for (i, &word) in task.iter().enumerate() {
                            masks[t as usize * words + word] = m[i];
                        }
                    }
                }
                // Every thread appends the batch's links to its own rays.
                found.par_iter_mut().enumerate().for_each(|(a, l)| {
                    let normal = link_geo[a].normal;
                    for (_, link_columns) in &columns {
                        for (j, seen) in link_columns {
                            if seen[a] != u32::MAX {
                                let omega = link_weight(*j).expect("a link's direction");
                                l.push((seen[a], (normal.dot(directions[*j]) * omega) as f32));
                            }
                        }
                    }
                });
            }
            if let Some((g_texels, g_rows)) = gathering {
                let mut per = vec![Vec::new(); g_texels.len()];
                for (&r, l) in order.iter().zip(found) {
                    per[g_rows[texels[r as usize] as usize] as usize] = l;
                }
                links = Some(Interreflection::from_links(per, g_texels, g_rows));
            }
            masks
        } else {
            // A sample of texels (scene analysis): a BVH ray each costs
            // less than binning the mesh for every direction.
            geo.par_iter()
                .flat_map_iter(|t| {
                    let mut m = vec![0u64; words];
                    if stop.load(Ordering::Relaxed) {
                        return m;
                    }
                    for (k, d) in directions.iter().enumerate() {
                        if t.normal.dot(*d) > 0.0
                            && caster.visible_towards(t.position, t.normal, *d)
                        {
                            m[k / 64] |= 1 << (k % 64);
                        }
                    }
                    m
                })
                .collect()
        };
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        // Run ends are u16: a grid of more directions is not traced.
        assert!(
            words * 64 <= usize::from(u16::MAX),
            "a direction grid of {} is too fine",
            directions.len()
        );
        let per_texel: Vec<Vec<(u16, u16)>> = masks
            .par_chunks(words.max(1))
            .map(|m| {
                let mut r = Vec::new();
                runs_of(m, &mut r);
                r
            })
            .collect();
        let mut run_offsets = Vec::with_capacity(per_texel.len() + 1);
        let mut runs = Vec::new();
        for r in per_texel {
            run_offsets.push(runs.len() as u32);
            runs.extend(r);
        }
        run_offsets.push(runs.len() as u32);
        let transfer = Self {
            width,
            height,
            directions,
            solid_angles,
            words_per_texel: words,
            masks,
            normals: geo.iter().map(|t| t.normal).collect(),
            texels,
            rows,
            run_offsets,
            runs,
        };
        Some((transfer, links))
    }

    /// The environment resampled onto this transfer's direction grid, in
    /// world directions: solid-angle box filtering where the map is an
    /// integer multiple of the grid and unrotated, else nearest texels of
    /// the finest such filtering.
    pub fn grid_radiance(&self, env: &crate::lighting::Environment) -> RgbImage {
        let coarse = env.downsampled(self.width);
        if coarse.image.width == self.width
            && coarse.image.height == self.height
            && coarse.world_from_environment == glam::DMat3::IDENTITY
        {
            return coarse.image.as_ref().clone();
        }
        RgbImage::from_fn(self.width, self.height, |c, r| {
            let d = self.directions[(r * self.width + c) as usize];
            coarse.radiance(d).map(|v| v as f32)
        })
    }

    /// Radiance × solid angle per grid direction, non-finite and negative
    /// radiance counted as 0 (what [`Transfer::texel_irradiance`] sums).
    pub fn weights(&self, grid: &RgbImage) -> Vec<[f64; 3]> {
        assert_eq!((grid.width, grid.height), (self.width, self.height));
        grid.pixels
            .iter()
            .zip(&self.solid_angles)
            .map(|(l, &omega)| {
                let l = l.map(|v| f64::from(v).max(0.0));
                if l.iter().all(|v| v.is_finite()) {
                    l.map(|v| v * omega)
                } else {
                    [0.0; 3]
                }
            })
            .collect()
    }

    /// The frame's [`GridLight`] for a grid radiance (see [`Self::weights`]).
    pub fn grid_light(&self, grid: &RgbImage) -> GridLight {
        let weights = self.weights(grid);
        let mut prefix = Vec::with_capacity(weights.len() + 1);
        let mut sum = [0.0; 9];
        prefix.push(sum);
        for (w, d) in weights.iter().zip(&self.directions) {
            for c in 0..3 {
                sum[3 * c] += d.x * w[c];
                sum[3 * c + 1] += d.y * w[c];
                sum[3 * c + 2] += d.z * w[c];
            }
            prefix.push(sum);
        }
        GridLight { weights, prefix }
    }

    /// Runs of visible directions per traced texel, on average (the
    /// per-frame sum's length).
    pub fn mean_runs(&self) -> f64 {
        self.runs.len() as f64 / self.texels.len().max(1) as f64
    }

    /// The row of atlas texel `index` (None: not traced).
    pub fn row(&self, index: usize) -> Option<usize> {
        self.rows
            .get(index)
            .filter(|&&r| r != u32::MAX)
            .map(|&r| r as usize)
    }

    /// Exact irradiance of traced row `row` for a frame's light: the sum
    /// over the texel's runs (see the module's text).
    pub fn texel_irradiance(&self, row: usize, light: &GridLight) -> [f64; 3] {
        let runs = &self.runs[self.run_offsets[row] as usize..self.run_offsets[row + 1] as usize];
        let mut v = [0.0; 9];
        for &(start, end) in runs {
            let (a, b) = (&light.prefix[start as usize], &light.prefix[end as usize]);
            for i in 0..9 {
                v[i] += b[i] - a[i];
            }
        }
        let n = self.normals[row];
        [0, 1, 2].map(|c| n.x * v[3 * c] + n.y * v[3 * c + 1] + n.z * v[3 * c + 2])
    }

    /// The same sum direction by direction over the mask's bits: the
    /// reference the runs are tested and timed against.
    pub fn texel_irradiance_by_bits(&self, row: usize, weights: &[[f64; 3]]) -> [f64; 3] {
        let mask = &self.masks[row * self.words_per_texel..(row + 1) * self.words_per_texel];
        let n = self.normals[row];
        let mut e = [0.0; 3];
        for (w, &bits) in mask.iter().enumerate() {
            let mut b = bits;
            while b != 0 {
                let k = w * 64 + b.trailing_zeros() as usize;
                b &= b - 1;
                let cos = n.dot(self.directions[k]);
                for c in 0..3 {
                    e[c] += weights[k][c] * cos;
                }
            }
        }
        e
    }

    /// Atlas indices of the traced texels, in row order.
    pub fn texels(&self) -> &[u32] {
        &self.texels
    }

    /// The grid's unit directions (world), row-major over the grid.
    pub fn directions(&self) -> &[DVec3] {
        &self.directions
    }

    /// 64-bit mask words per traced texel.
    pub fn words_per_texel(&self) -> usize {
        self.words_per_texel
    }

    /// Visibility bits, `words_per_texel` words per traced texel in row
    /// order; bit k of a texel's words: direction k is visible.
    pub fn masks(&self) -> &[u64] {
        &self.masks
    }

    /// Per traced texel, where its runs start in [`Self::runs`]; one more
    /// than the texels (the last texel's end).
    pub fn run_offsets(&self) -> &[u32] {
        &self.run_offsets
    }

    /// Runs of visible directions, [start, end) in grid order.
    pub fn runs(&self) -> &[(u16, u16)] {
        &self.runs
    }

    /// Bytes held for the visibility masks (for the trade table).
    pub fn mask_bytes(&self) -> usize {
        self.masks.len() * 8
    }

    /// The directions that carry the most energy in `env` (a sun, lamps):
    /// the smallest set holding `fraction` of the total luminance × solid
    /// angle, at most `max` directions. The renderer traces these per pixel
    /// so that hard shadows are exact, not interpolated between texels.
    pub fn bright_directions(
        &self,
        env: &RgbImage,
        fraction: f64,
        max: usize,
    ) -> Vec<BrightDirection> {
        let power = |k: usize| {
            let l = env.pixels[k];
            (0.2126 * l[0] as f64 + 0.7152 * l[1] as f64 + 0.0722 * l[2] as f64)
                * self.solid_angles[k]
        };
        let total: f64 = (0..self.directions.len()).map(power).sum();
        let mut order: Vec<usize> = (0..self.directions.len()).collect();
        order.sort_by(|&a, &b| power(b).total_cmp(&power(a)));
        let mut acc = 0.0;
        let mut out = Vec::new();
        for k in order {
            if acc >= fraction * total || out.len() >= max || !(power(k) > 0.0) {
                break;
            }
            acc += power(k);
            let l = env.pixels[k];
            out.push(BrightDirection {
                index: k,
                direction: self.directions[k],
                radiance_solid_angle: [0, 1, 2].map(|c| l[c] as f64 * self.solid_angles[k]),
            });
        }
        out
    }

    /// Irradiance per atlas texel (row-major, atlas size) for environment
    /// `env`, which must be `width × height`, leaving out the directions in
    /// `exclude`. Uncovered texels are 0.
    pub fn irradiance(
        &self,
        env: &RgbImage,
        exclude: &[BrightDirection],
        atlas_texels: usize,
    ) -> Vec<[f64; 3]> {
        assert_eq!((env.width, env.height), (self.width, self.height));
        let mut env = env.clone();
        for b in exclude {
            env.pixels[b.index] = [0.0; 3];
        }
        let light = self.grid_light(&env);
        let per: Vec<[f64; 3]> = (0..self.texels.len())
            .into_par_iter()
            .map(|i| self.texel_irradiance(i, &light))
            .collect();
        let mut out = vec![[0.0; 3]; atlas_texels];
        for (i, &t) in self.texels.iter().enumerate() {
            out[t as usize] = per[i];
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(bits: &[usize], words: usize, expect: &[(u16, u16)]) {
        let mut mask = vec![0u64; words];
        for &k in bits {
            mask[k / 64] |= 1 << (k % 64);
        }
        let mut runs = Vec::new();
        runs_of(&mask, &mut runs);
        assert_eq!(runs, expect, "{bits:?}");
    }

    #[test]
    fn runs_cover_the_set_bits_across_words_and_to_the_end() {
        check(&[], 2, &[]);
        check(&[0], 1, &[(0, 1)]);
        check(&[3, 4, 5, 9], 1, &[(3, 6), (9, 10)]);
        // Across a word boundary, and a whole word inside a run.
        let long: Vec<usize> = (60..140).collect();
        check(&long, 3, &[(60, 140)]);
        // To the last bit of the last word.
        check(&[126, 127], 2, &[(126, 128)]);
        let all: Vec<usize> = (0..128).collect();
        check(&all, 2, &[(0, 128)]);
    }

    #[test]
    fn opposite_directions_of_the_grid_are_opposite() {
        assert_eq!(opposite(7, 5, 2), 7, "an odd width pairs nothing");
        for width in [4usize, 16, 20, 64, 128] {
            let height = width / 2;
            for k in 0..width * height {
                let (a, b) = (k % width, k / width);
                let back = opposite(k, width, height);
                let d = envmap::texel_direction(a as u32, b as u32, width as u32, height as u32);
                let e = envmap::texel_direction(
                    (back % width) as u32,
                    (back / width) as u32,
                    width as u32,
                    height as u32,
                );
                assert!((d + e).length() < 1e-12, "{width}: {k} ↔ {back}");
                assert_eq!(opposite(back, width, height), k);
            }
        }
    }

    /// Links gathered in blocks: the gathering texels are the block centres
    /// (and the texels with no centre on their surface), each traced as
    /// every texel is alone; every covered texel takes its gatherer's
    /// sums, only from a gatherer on its own surface, nearby, and gathers
    /// alone only where its centre is not such a gatherer. Even and odd
    /// atlas sides (the last blocks clamped to the edge), blocks of 2 and 3.
    #[test]
    fn texels_gathered_in_blocks_take_their_block_centres_sums() {
        use crate::scene::shapes::shader_ball;
        let mesh = shader_ball(3_000);
        let caster = RayCaster::new(&mesh);
        let check = |side: u32, block: u32| {
            let atlas = GeometryAtlas::build(&mesh, side, side);
            let every = Interreflection::trace(&atlas, &caster, &mesh, 16);
            let blocks = Interreflection::trace_in_blocks(
                &atlas,
                &caster,
                &mesh,
                LinksGrid::every(16),
                block,
            );
            let covered = atlas.covered_indices();
            assert_eq!(every.gathering_texels(), covered.len());
            let (gathering, n) = (blocks.gathering_texels(), covered.len());
            let what = format!("{side}², blocks of {block}");
            // The atlas's median spacing along rows, for the reach.
            let mut spacing: Vec<f64> = covered
                .iter()
                .filter_map(|&i| {
                    let a = atlas.texels[i as usize]?;
                    let b = atlas.texels.get(i as usize + 1)?.as_ref()?;
                    ((i + 1) % side != 0).then(|| a.position.distance(b.position))
                })
                .collect();
            spacing.sort_by(f64::total_cmp);
            let reach = BLOCK_REACH * block as f64 * spacing[spacing.len() / 2];
            let field: Vec<[f64; 3]> = (0..atlas.texels.len())
                .map(|i| {
                    let v = ((i * 7) % 11) as f64 + 0.5;
                    [v, 2.0 * v, 0.1 * v]
                })
                .collect();
            let (e_every, e_blocks) = (every.irradiance(&field), blocks.irradiance(&field));
            let (mut copies, mut alone) = (0, 0);
            for (i, t) in atlas.texels.iter().enumerate() {
                let Some(t) = t else {
                    assert_eq!(blocks.rows()[i], u32::MAX, "{what}");
                    assert_eq!(e_blocks[i], [0.0; 3], "{what}");
                    continue;
                };
                let g = blocks.texels[blocks.rows()[i] as usize];
                let (x, y) = (i as u32 % side, i as u32 / side);
                let at = |v: u32| (v / block * block + block / 2).min(side - 1);
                let centre = at(y) * side + at(x);
                let c = atlas.texels[centre as usize];
                let serves = c.is_some_and(|c| {
                    c.normal.dot(t.normal) >= BLOCK_SAME_SURFACE_COSINE
                        && c.position.distance(t.position) <= reach
                });
                if g as usize == i {
                    // Alone only where the centre could not serve it.
                    alone += usize::from(i as u32 != centre);
                    assert!(i as u32 == centre || !serves, "{what}, texel {i}");
                } else {
                    copies += 1;
                    assert_eq!(g, centre, "{what}, texel {i}");
                    assert!(serves, "{what}, texel {i}");
                }
                // The gatherer's own sums, as every texel's trace has them.
                assert_eq!(e_blocks[i], e_every[g as usize], "{what}, texel {i}");
            }
            eprintln!(
                "{what}: {gathering} of {n} texels gather; {copies} take a centre's sums, {alone} off-centre gather alone"
            );
            let share = (gathering * (block * block) as usize) as f64 / n as f64;
            assert!(share > 0.75 && share < 1.6, "{what}: {gathering} of {n}");
            assert!(copies > n / 2 && alone > 0, "{what}: {copies} {alone}");
            // Each gatherer's links are what every texel's trace has for it.
            fn own(ir: &Interreflection, r: usize) -> &[(u32, f32)] {
                &ir.entries[ir.offsets[r] as usize..ir.offsets[r + 1] as usize]
            }
            for (k, &g) in blocks.texels.iter().enumerate() {
                let row = every.rows()[g as usize] as usize;
                assert_eq!(own(&blocks, k), own(&every, row), "{what}, gatherer {g}");
            }
        };
        check(64, 2);
        check(63, 2);
        check(63, 3);
    }

    /// The orders of bounced light in one pass over the links: from the
    /// last frame's orders they are the iterated orders' sums wherever the
    /// light stood still, and order k + 1 is order k's of the frame before
    /// where it moved; without usable last orders they are iterated; the
    /// links' own sums (f64, link by link) agree with the f32 lanes.
    #[test]
    fn one_pass_gathers_each_order_from_the_last_frames_order_before() {
        use crate::scene::shapes::shader_ball;
        let mesh = shader_ball(3_000);
        let caster = RayCaster::new(&mesh);
        let atlas = GeometryAtlas::build(&mesh, 48, 48);
        let ir = Interreflection::trace(&atlas, &caster, &mesh, 16);
        let n = atlas.texels.len();
        assert!(ir.entry_count() > 1000, "{} links", ir.entry_count());
        let field = |k: usize| -> Vec<[f64; 3]> {
            (0..n)
                .map(|i| {
                    let v = ((i * 7 + k * 13) % 11) as f64 + 0.5;
                    [v, 2.0 * v, 0.1 * v + k as f64]
                })
                .collect()
        };
        let rho: Vec<[f64; 3]> = (0..n)
            .map(|i| [0.2 + (i % 5) as f64 * 0.15, 0.5, 0.9])
            .collect();
        let close = |a: &[[f64; 3]], b: &[[f64; 3]], what: &str| {
            let scale = b.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 0.0, "{what}: nothing bounced");
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                for c in 0..3 {
                    assert!(
                        (x[c] - y[c]).abs() <= 1e-5 * scale,
                        "{what}, texel {i}: {x:?} {y:?}"
                    );
                }
            }
        };
        // The links' sums in f64, link by link.
        let by_links = |radiosity: &[[f64; 3]]| -> Vec<[f64; 3]> {
            let mut out = vec![[0.0; 3]; n];
            for (k, &t) in ir.texels.iter().enumerate() {
                for &(seen, w) in &ir.entries[ir.offsets[k] as usize..ir.offsets[k + 1] as usize] {
                    for c in 0..3 {
                        out[t as usize][c] += radiosity[seen as usize][c] * f64::from(w);
                    }
                }
            }
            out
        };
        let reflect = |e: &[[f64; 3]]| -> Vec<[f64; 3]> {
            e.iter()
                .zip(&rho)
                .map(|(e, r)| [0, 1, 2].map(|c| r[c] * e[c] / std::f64::consts::PI))
                .collect()
        };
        let (before, now) = (field(0), field(1));
        for bounces in [1u32, 2, 3, 6] {
            let b = bounces as usize;
            // Iterated: order k from order k − 1 of the same frame.
            let (_, last) = ir.bounced_in_one_pass(&before, &rho, bounces, None);
            let mut expect = vec![by_links(&reflect(&before))];
            for k in 1..b {
                expect.push(by_links(&reflect(&expect[k - 1])));
            }
            for k in 0..b {
                close(
                    &last[k],
                    &expect[k],
                    &format!("{bounces} bounces, iterated order {}", k + 1),
                );
            }
            // The light stood still: the iterated total again, in one pass.
            let (total, again) = ir.bounced_in_one_pass(&before, &rho, bounces, Some(last.clone()));
            let iterated = ir.bounced(&before, &rho, bounces);
            close(
                &total,
                &iterated,
                &format!("{bounces} bounces, still light"),
            );
            for k in 0..b {
                close(
                    &again[k],
                    &expect[k],
                    &format!("{bounces} bounces, still order {}", k + 1),
                );
            }
            // The light moved: order 1 from this frame's light, order k + 1
            // from the last frame's order k.
            let (total, moved) = ir.bounced_in_one_pass(&now, &rho, bounces, Some(last.clone()));
            close(&moved[0], &by_links(&reflect(&now)), "order 1 after a move");
            for k in 1..b {
                close(
                    &moved[k],
                    &by_links(&reflect(&last[k - 1])),
                    "a lagging order",
                );
            }
            let sum: Vec<[f64; 3]> = (0..n)
                .map(|i| [0, 1, 2].map(|c| now[i][c] + moved.iter().map(|o| o[i][c]).sum::<f64>()))
                .collect();
            close(&total, &sum, "the total is direct plus the orders");
            // Last orders of another count or size are not used.
            for (what, wrong) in [
                ("another count", vec![vec![[9.0; 3]; n]; b + 1]),
                ("another size", vec![vec![[9.0; 3]; n - 1]; b]),
            ] {
                let (_, fresh) = ir.bounced_in_one_pass(&now, &rho, bounces, Some(wrong));
                close(&fresh[0], &by_links(&reflect(&now)), what);
                if b > 1 {
                    close(&fresh[1], &by_links(&reflect(&fresh[0])), what);
                }
            }
        }
        assert_eq!(ir.bounced_in_one_pass(&now, &rho, 0, None).0, now);
    }

    /// The transfer's masks (bins shared by opposite directions, rays let
    /// go by supporting planes) against the BVH ray by ray, on grids whose
    /// rows fill whole mask words and on one whose do not.
    #[test]
    fn the_traced_transfer_is_the_bvh_s_ray_by_ray() {
        use crate::scene::shapes::shader_ball;
        let mesh = shader_ball(3_000);
        let caster = RayCaster::new(&mesh);
        let atlas = GeometryAtlas::build(&mesh, 48, 48);
        for width in [16u32, 20, 64] {
            let transfer = Transfer::trace(&atlas, &caster, width);
            let words = transfer.words_per_texel();
            let (mut seen, mut hidden) = (0, 0);
            for (row, &i) in transfer.texels().iter().enumerate() {
                let t = atlas.texels[i as usize].unwrap();
                for (k, &d) in transfer.directions().iter().enumerate() {
                    let want =
                        t.normal.dot(d) > 0.0 && caster.visible_towards(t.position, t.normal, d);
                    let got = transfer.masks()[row * words + k / 64] >> (k % 64) & 1 == 1;
                    assert_eq!(got, want, "grid {width}, texel {i}, direction {k} ({d})");
                    seen += usize::from(want);
                    hidden += usize::from(!want && t.normal.dot(d) > 0.0);
                }
            }
            // The bins, not the BVH, traced them; both answers are common.
            assert!(transfer.texels().len() * 8 >= caster.triangle_count());
            assert!(
                hidden * 20 > seen && seen > hidden,
                "{seen} seen, {hidden} hidden"
            );
        }
    }

    /// The links traced through parallel-ray bins (directions paired with
    /// their opposites, rays let go by supporting planes, each chunk's
    /// columns appended texel by texel) against the BVH's closest hit ray
    /// by ray: every gathering texel links to what it sees, with its
    /// weight, and to nothing else; over a whole grid, over its quincunx
    /// (each direction alone), and traced with the transfer.
    #[test]
    fn the_traced_links_are_the_bvh_s_ray_by_ray() {
        use crate::scene::shapes::shader_ball;
        let mesh = shader_ball(3_000);
        let caster = RayCaster::new(&mesh);
        let (side, width) = (48u32, 16u32);
        let atlas = GeometryAtlas::build(&mesh, side, side);
        let quincunx = LinksGrid {
            width,
            quincunx: true,
        };
        let never = AtomicBool::new(false);
        let (_, with_transfer) =
            Transfer::trace_with_links_until(&atlas, &caster, &mesh, quincunx, 1, &never).unwrap();
        for (grid, links) in [
            (
                LinksGrid::every(width),
                Interreflection::trace(&atlas, &caster, &mesh, width),
            ),
            (
                quincunx,
                Interreflection::trace_in_blocks(&atlas, &caster, &mesh, quincunx, 1),
            ),
            (quincunx, with_transfer),
        ] {
            check_links_against_the_bvh(&mesh, &caster, &atlas, grid, &links);
        }
    }

    fn check_links_against_the_bvh(
        mesh: &crate::scene::Mesh,
        caster: &RayCaster,
        atlas: &GeometryAtlas,
        grid: LinksGrid,
        links: &Interreflection,
    ) {
        let side = atlas.width;
        // The bins, not the BVH, traced them.
        assert!(links.gathering_texels() * 8 >= caster.triangle_count());
        let (mut total, mut differ) = (0usize, 0usize);
        for (row, &i) in links.texels.iter().enumerate() {
            let t = atlas.texels[i as usize].unwrap();
            let face = mesh.face_normal(t.triangle as usize).unwrap();
            let mut want = Vec::new();
            for k in 0..(grid.width * grid.width / 2) as usize {
                let Some((d, omega)) = grid.direction(k) else {
                    continue;
                };
                let cos = t.normal.dot(d);
                if cos <= 0.0 || face.dot(d) <= 0.0 {
                    continue;
                }
                let origin = t.position + t.normal * caster.epsilon;
                let Some(hit) = caster.closest_hit(origin, d, caster.epsilon, f64::INFINITY) else {
                    continue;
                };
                let front = mesh
                    .face_normal(hit.triangle as usize)
                    .is_some_and(|n| n.dot(d) < 0.0);
                let uv = mesh.uv(hit.triangle as usize, hit.bary);
                let at = rhocap_shared::atlas::texel_coords_from_uv(uv, side, side);
                let (x, y) = (
                    (at.x.floor().max(0.0) as u32).min(side - 1),
                    (at.y.floor().max(0.0) as u32).min(side - 1),
                );
                let seen = y * side + x;
                if front && atlas.texels[seen as usize].is_some() {
                    want.push((seen, ((cos * omega) as f32).to_bits()));
                }
            }
            let range = links.offsets[row] as usize..links.offsets[row + 1] as usize;
            let mut got: Vec<(u32, u32)> = links.entries[range]
                .iter()
                .map(|&(seen, w)| (seen, w.to_bits()))
                .collect();
            want.sort_unstable();
            got.sort_unstable();
            // A ray through a shared edge may meet either triangle.
            differ += want.len().abs_diff(got.len())
                + want
                    .iter()
                    .filter(|l| got.binary_search(l).is_err())
                    .count();
            total += want.len();
        }
        let grid = format!("{grid}");
        assert!(total > 5_000, "{grid}: {total} links");
        assert!(
            differ * 1000 <= total,
            "{grid}: {differ} of {total} links differ"
        );
        eprintln!("{grid}: {differ} of {total} links differ");
    }

    /// Traced together, the transfer and the links are what each traces
    /// alone: the same masks and runs, and every gathering texel the same
    /// links (in another order), in blocks and not, on grids whose rows
    /// fill whole mask words and on one whose do not.
    #[test]
    fn traced_together_the_transfer_and_links_are_each_traced_alone() {
        use crate::scene::shapes::shader_ball;
        let mesh = shader_ball(3_000);
        let caster = RayCaster::new(&mesh);
        let atlas = GeometryAtlas::build(&mesh, 48, 48);
        let never = AtomicBool::new(false);
        // Quincunxes, and whole grids: two links a set of bins, and on an
        // odd width none paired.
        for (grid, block) in [
            (links_grid(16), 1u32),
            (links_grid(16), 3),
            (links_grid(20), 2),
            (links_grid(64), 2),
            (LinksGrid::every(16), 2),
            (links_grid(15), 1),
        ] {
            let width = grid.width;
            let what = format!("{grid}, blocks of {block}");
            let (transfer, links) =
                Transfer::trace_with_links_until(&atlas, &caster, &mesh, grid, block, &never)
                    .unwrap();
            let alone = Transfer::trace(&atlas, &caster, width);
            assert_eq!(transfer.masks(), alone.masks(), "{what}");
            assert_eq!(transfer.runs(), alone.runs(), "{what}");
            assert_eq!(transfer.run_offsets(), alone.run_offsets(), "{what}");
            let want = Interreflection::trace_in_blocks(&atlas, &caster, &mesh, grid, block);
            assert_eq!(links.texels, want.texels, "{what}");
            assert_eq!(links.rows, want.rows, "{what}");
            assert_eq!(links.entry_count(), want.entry_count(), "{what}");
            assert!(
                links.entry_count() > 1000,
                "{what}: {}",
                links.entry_count()
            );
            for r in 0..links.texels.len() {
                let sorted = |ir: &Interreflection| {
                    let mut e: Vec<(u32, u32)> = ir.entries
                        [ir.offsets[r] as usize..ir.offsets[r + 1] as usize]
                        .iter()
                        .map(|&(t, w)| (t, w.to_bits()))
                        .collect();
                    e.sort_unstable();
                    e
                };
                assert_eq!(sorted(&links), sorted(&want), "{what}, gathering texel {r}");
            }
        }
    }
}

/// An environment direction traced per pixel by the renderer.
#[derive(Clone, Copy, Debug)]
pub struct BrightDirection {
    pub index: usize,
    pub direction: DVec3,
    /// Radiance × solid angle of its texel, per channel.
    pub radiance_solid_angle: [f64; 3],
}

/// Per order of bounced light (1, 2, … bounces), its irradiance per atlas
/// texel ([`Interreflection::bounced_in_one_pass`]).
pub type BounceOrders = Vec<Vec<[f64; 3]>>;

/// One bounce of light between parts of the object: for every texel, the
/// directions (on a coarse grid: indirect light is smooth) in which it
/// sees the object itself, and which texel it sees there.
///
/// Gathered in blocks ([`Interreflection::trace_in_blocks`]): the texel at
/// the centre of each `block`² block of the atlas gathers for the block's
/// texels on its own smooth surface, so the links (the tracing, and a
/// frame's passes over them) are a `block`² share. Every texel is still a
/// source: what the gathering texels see is the whole atlas.
#[derive(Debug)]
pub struct Interreflection {
    /// Per gathering texel: its entries' start; one more at the end.
    offsets: Vec<u32>,
    /// (texel seen, cos θ · dΩ of the direction).
    entries: Vec<(u32, f32)>,
    /// The gathering texels (atlas indices, in atlas order).
    texels: Vec<u32>,
    /// Per atlas texel, the gathering texel (its index in `texels`) whose
    /// sums it takes; `u32::MAX` outside the layout.
    rows: Vec<u32>,
}

/// The directions a texel's links are traced in: a `width` × `width/2`
/// lat-long grid, every direction of it or its quincunx (the directions
/// whose row + column is even, each weighted with its own cell and its
/// row neighbour's, the same solid angle in all).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LinksGrid {
    pub width: u32,
    pub quincunx: bool,
}

impl LinksGrid {
    /// Every direction of a `width`-wide grid.
    pub fn every(width: u32) -> Self {
        Self {
            width,
            quincunx: false,
        }
    }

    /// Direction `k` of the grid, its weight (its solid angle, or two
    /// cells' in a quincunx), None where the quincunx leaves it out.
    fn direction(&self, k: usize) -> Option<(DVec3, f64)> {
        let (w, h) = (self.width, self.width / 2);
        let (row, col) = ((k / w as usize) as u32, (k % w as usize) as u32);
        let cells = if !self.quincunx {
            1.0
        } else if (row + col).is_multiple_of(2) {
            2.0
        } else {
            return None;
        };
        Some((
            envmap::texel_direction(col, row, w, h),
            cells * envmap::texel_solid_angle(row, w, h),
        ))
    }
}

impl std::fmt::Display for LinksGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (w, h) = (self.width, self.width / 2);
        match self.quincunx {
            false => write!(f, "{w}×{h} grid"),
            true => write!(f, "{w}×{h} grid's quincunx"),
        }
    }
}

/// The bounces' gathering block side for an `atlas_side`² atlas
/// ([`Interreflection::trace_in_blocks`]): from 512² a ninth of the
/// texels gather. The direction grid's sampling, more than the gathering
/// texels, is the links' error. Measured on the 55k-triangle shader ball
/// at 512² under a sky (ρ = 0.8, one bounce), against every texel's links
/// on the 128-wide grid (377 M links), as the mean of |ΔE| / E per texel
/// and its 95th percentile: the 48-wide grid in blocks of 2 (13.5 M
/// links, used before) 0.0028 and 0.0156; the 64-wide grid's quincunx in
/// blocks of 2 (12.0 M) 0.0026 and 0.0143, in blocks of 3 (5.5 M) 0.0029
/// and 0.0162, every texel alone (47.1 M) 0.0017 and 0.0091. A coarser
/// atlas's texels are larger, its blocks span more of the object, and
/// its tracing is cheap.
pub fn links_block(atlas_side: u32) -> u32 {
    if atlas_side >= 512 { 3 } else { 1 }
}

/// The bounces' directions for an environment grid `env_grid` wide (both
/// backends): that grid's quincunx, at most 64 wide (see [`links_block`];
/// indirect light is smooth). On the environment's own grid the links are
/// traced with its visibility, through the same bins
/// ([`Transfer::trace_with_links_until`]).
pub fn links_grid(env_grid: u32) -> LinksGrid {
    let width = env_grid.clamp(4, 64);
    LinksGrid {
        width,
        // An odd row has no quincunx of equal weights.
        quincunx: width.is_multiple_of(2),
    }
}

/// A block's texel takes its gathering texel's sums only on one smooth
/// surface: normals within 15° ...
const BLOCK_SAME_SURFACE_COSINE: f64 = 0.966;
/// ... and within this many block sides (in the atlas's median texel
/// spacing) of it: a chart packed beside another in the atlas is not
/// beside it on the object.
const BLOCK_REACH: f64 = 2.0;

/// The gathering texels of `atlas` in `block`² blocks, and per atlas
/// texel the row (index among them) whose sums it takes (see
/// [`Interreflection`]): each block's centre texel gathers for the
/// block's texels on its surface; a texel with no such centre gathers for
/// itself.
fn gathering_texels(atlas: &GeometryAtlas, block: u32) -> (Vec<u32>, Vec<u32>) {
    let (w, h) = (atlas.width, atlas.height);
    let covered = atlas.covered_indices();
    let mut gatherer: Vec<u32> = (0..atlas.texels.len() as u32).collect();
    if block > 1 {
        // The atlas's median spacing between neighbours along a row.
        let mut spacing: Vec<f64> = covered
            .iter()
            .filter(|&&i| (i + 1) % w != 0)
            .filter_map(|&i| {
                let a = atlas.texels[i as usize]?;
                let b = atlas.texels[i as usize + 1]?;
                Some(a.position.distance(b.position))
            })
            .collect();
        let reach = if spacing.is_empty() {
            0.0
        } else {
            let mid = spacing.len() / 2;
            let (_, m, _) = spacing.select_nth_unstable_by(mid, f64::total_cmp);
            BLOCK_REACH * block as f64 * *m
        };
        for &i in &covered {
            let (x, y) = (i % w, i / w);
            let cx = ((x / block) * block + block / 2).min(w - 1);
            let cy = ((y / block) * block + block / 2).min(h - 1);
            let c = cy * w + cx;
            let t = atlas.texels[i as usize].expect("covered");
            if atlas.texels[c as usize].is_some_and(|g| {
                g.normal.dot(t.normal) >= BLOCK_SAME_SURFACE_COSINE
                    && g.position.distance(t.position) <= reach
            }) {
                gatherer[i as usize] = c;
            }
        }
    }
    let texels: Vec<u32> = covered
        .iter()
        .copied()
        .filter(|&i| gatherer[i as usize] == i)
        .collect();
    let mut rows = vec![u32::MAX; atlas.texels.len()];
    for (k, &i) in texels.iter().enumerate() {
        rows[i as usize] = k as u32;
    }
    for &i in &covered {
        rows[i as usize] = rows[gatherer[i as usize] as usize];
    }
    (texels, rows)
}

/// What a link needs of the mesh and atlas: which rays a texel traces,
/// and which texel a hit is.
struct Linker<'a> {
    mesh: &'a crate::scene::Mesh,
    /// Looked up for every hit: a byte a texel, not the atlas's 88.
    covered: Vec<bool>,
    /// Asked twice a (texel, direction): made once.
    faces: Vec<Option<DVec3>>,
    width: u32,
    height: u32,
}

impl<'a> Linker<'a> {
    fn new(atlas: &GeometryAtlas, mesh: &'a crate::scene::Mesh) -> Self {
        Self {
            mesh,
            covered: atlas.texels.iter().map(Option::is_some).collect(),
            faces: (0..mesh.triangles.len())
                .map(|i| mesh.face_normal(i))
                .collect(),
            width: atlas.width,
            height: atlas.height,
        }
    }

    /// Whether texel `t` (escape normal `escape`, see `SupportingPlanes`)
    /// traces a link along `d`: above its own facet (below it the facet
    /// itself is in the way, and reflects nothing onto itself), and not
    /// away from a plane with the whole mesh behind it.
    fn traced(
        &self,
        t: &crate::scene::atlas::TexelGeometry,
        escape: Option<DVec3>,
        d: DVec3,
    ) -> bool {
        t.normal.dot(d) > 0.0
            && self.faces[t.triangle as usize].is_some_and(|f| f.dot(d) > 0.0)
            && !escape.is_some_and(|m| m.dot(d) > 0.0)
    }

    /// The texel a ray along `d` sees at `hit`: only the front of a
    /// surface reflects (the backs of single-sided walls are inside
    /// closed volumes), and only a covered texel.
    fn seen(&self, hit: crate::scene::Hit, d: DVec3) -> Option<u32> {
        let (w, h) = (self.width, self.height);
        let uv = self.mesh.uv(hit.triangle as usize, hit.bary);
        let c = rhocap_shared::atlas::texel_coords_from_uv(uv, w, h);
        let col = (c.x.floor().max(0.0) as u32).min(w - 1);
        let row = (c.y.floor().max(0.0) as u32).min(h - 1);
        let seen = row * w + col;
        let front = self.faces[hit.triangle as usize].is_some_and(|n| n.dot(d) < 0.0);
        (front && self.covered[seen as usize]).then_some(seen)
    }
}

impl Interreflection {
    /// Every covered texel's links over a `grid_width` × `grid_width/2`
    /// direction grid.
    pub fn trace(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        mesh: &crate::scene::Mesh,
        grid_width: u32,
    ) -> Self {
        Self::trace_in_blocks(atlas, caster, mesh, LinksGrid::every(grid_width), 1)
    }

    /// As [`Interreflection::trace`], over `grid`, gathered in `block`²
    /// blocks (see [`Interreflection`]; 1: every texel gathers for itself).
    pub fn trace_in_blocks(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        mesh: &crate::scene::Mesh,
        grid: LinksGrid,
        block: u32,
    ) -> Self {
        Self::trace_until(atlas, caster, mesh, grid, block, &AtomicBool::new(false))
            .expect("never stopped")
    }

    /// As [`Interreflection::trace_in_blocks`], given up (None) once
    /// `stop` is set.
    pub fn trace_until(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        mesh: &crate::scene::Mesh,
        grid: LinksGrid,
        block: u32,
        stop: &AtomicBool,
    ) -> Option<Self> {
        let (grid_width, grid_height) = (grid.width, grid.width / 2);
        // The whole grid, weight 0 where the quincunx leaves a direction out.
        let dirs: Vec<(DVec3, f64)> = (0..(grid_width * grid_height) as usize)
            .map(|k| grid.direction(k).unwrap_or((DVec3::Z, 0.0)))
            .collect();
        let (texels, rows) = gathering_texels(atlas, block.max(1));
        let geo: Vec<_> = texels
            .iter()
            .map(|&i| atlas.texels[i as usize].unwrap())
            .collect();
        let linker = Linker::new(atlas, mesh);
        // What texel `t` sees along direction `d` (its hit), if anything.
        // (`escape`: the texel's escape normal, see `SupportingPlanes`.)
        let link = |t: &crate::scene::atlas::TexelGeometry,
                    escape: Option<DVec3>,
                    d: DVec3,
                    omega: f64,
                    hit: &dyn Fn(DVec3) -> Option<crate::scene::Hit>|
         -> Option<(u32, f32)> {
            if omega == 0.0 || !linker.traced(t, escape, d) {
                return None;
            }
            let seen = linker.seen(hit(t.position + t.normal * caster.epsilon)?, d)?;
            Some((seen, (t.normal.dot(d) * omega) as f32))
        };
        let per: Vec<Vec<(u32, f32)>> = if geo.len() * 8 >= caster.triangle_count() {
            // Direction by direction through parallel-ray bins, a few
            // pairs of opposite directions at a time (each texel's links in
            // the order of the pairs; the chunk bounds the memory: two
            // directions' links a pair, for the texels left to trace).
            let order = crate::scene::raycast::spatial_order(
                &geo.iter().map(|t| t.position).collect::<Vec<_>>(),
            );
            // The texels themselves in that order, read front to back.
            let ordered: Vec<_> = order.iter().map(|&i| geo[i as usize]).collect();
            // Rays away from a plane with the whole mesh behind it see
            // nothing of the object: not traced.
            let planes = caster.supporting_planes();
            // The texels with a direction left to trace (the others link
            // to nothing), with their escape normals, in that order.
            let active: Vec<(u32, _, Option<DVec3>)> = order
                .par_iter()
                .zip(&ordered)
                .filter_map(|(&i, t)| {
                    let escape = planes.escape(t.triangle, t.position + t.normal * caster.epsilon);
                    dirs.iter()
                        .any(|&(d, omega)| omega > 0.0 && linker.traced(t, escape, d))
                        .then_some((i, *t, escape))
                })
                .collect();
            // A direction and its opposite share one set of bins (in a
            // quincunx the opposite is left out: a direction alone).
            let (gw, gh) = (grid_width as usize, grid_height as usize);
            let units: Vec<(usize, Option<usize>)> = (0..dirs.len())
                .filter(|&k| dirs[k].1 > 0.0)
                .filter_map(|k| {
                    let back = opposite(k, gw, gh);
                    if dirs[back].1 == 0.0 {
                        return Some((k, None));
                    }
                    match back.cmp(&k) {
                        std::cmp::Ordering::Less => None,
                        std::cmp::Ordering::Equal => Some((k, None)),
                        std::cmp::Ordering::Greater => Some((k, Some(back))),
                    }
                })
                .collect();
            // Each active texel's links, in `active`'s order: every
            // thread appends a chunk's columns to its own texels.
            let mut links: Vec<Vec<(u32, f32)>> = vec![Vec::new(); active.len()];
            // Spent bins, their buffers taken up by the next directions.
            let pool = std::sync::Mutex::new(Vec::new());
            for chunk in units.chunks(rayon::current_num_threads().max(1) * 2) {
                if stop.load(Ordering::Relaxed) {
                    return None;
                }
                let found: Vec<Vec<[Link; 2]>> = chunk
                    .par_iter()
                    .map(|&(k, back)| {
                        let spent = pool.lock().ok().and_then(|mut p| p.pop());
                        let bins = caster.parallel_bins_reusing(dirs[k].0, spent);
                        let trace = |t, escape, j: usize, sense| {
                            let (d, omega) = dirs[j];
                            link(t, escape, d, omega, &|o| match &bins {
                                Some(b) => b.closest_hit(caster, o, caster.epsilon, sense),
                                None => caster.closest_hit(o, d, caster.epsilon, f64::INFINITY),
                            })
                        };
                        let column: Vec<_> = active
                            .par_iter()
                            .map(|(_, t, escape)| {
                                let escape = *escape;
                                [
                                    trace(t, escape, k, Sense::Along),
                                    back.and_then(|j| trace(t, escape, j, Sense::Against)),
                                ]
                            })
                            .collect();
                        if let (Some(b), Ok(mut p)) = (bins, pool.lock()) {
                            p.push(b);
                        }
                        column
                    })
                    .collect();
                links.par_iter_mut().enumerate().for_each(|(a, l)| {
                    for column in &found {
                        l.extend(column[a].iter().flatten());
                    }
                });
            }
            let mut per = vec![Vec::new(); geo.len()];
            for ((i, _, _), l) in active.iter().zip(links) {
                per[*i as usize] = l;
            }
            per
        } else {
            geo.par_iter()
                .map(|t| {
                    if stop.load(Ordering::Relaxed) {
                        return Vec::new();
                    }
                    dirs.iter()
                        .filter_map(|&(d, omega)| {
                            link(t, None, d, omega, &|o| {
                                caster.closest_hit(o, d, caster.epsilon, f64::INFINITY)
                            })
                        })
                        .collect()
                })
                .collect()
        };
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        Some(Self::from_links(per, texels, rows))
    }

    /// The links `per` gathering texel (`texels`, with the atlas's `rows`
    /// of [`gathering_texels`]) in one array.
    fn from_links(per: Vec<Vec<(u32, f32)>>, texels: Vec<u32>, rows: Vec<u32>) -> Self {
        let mut offsets = Vec::with_capacity(per.len() + 1);
        let mut entries = Vec::with_capacity(per.iter().map(Vec::len).sum());
        for p in per {
            offsets.push(entries.len() as u32);
            entries.extend(p);
        }
        offsets.push(entries.len() as u32);
        Self {
            offsets,
            entries,
            texels,
            rows,
        }
    }

    /// Per atlas texel, the gathering texel whose entries it sums (an
    /// index into [`Self::offsets`]; `u32::MAX` outside the layout).
    pub fn rows(&self) -> &[u32] {
        &self.rows
    }

    /// How many texels gather (the rest take a gathering texel's sums).
    pub fn gathering_texels(&self) -> usize {
        self.texels.len()
    }

    /// The same links with every covered texel gathering for itself (its
    /// gatherer's entries copied): the same sums, without what the blocks
    /// save; for checking a pass that shares rows against one that does not.
    pub fn expanded(&self) -> Self {
        let mut offsets = vec![0u32];
        let mut entries = Vec::new();
        let mut texels = Vec::new();
        let mut rows = vec![u32::MAX; self.rows.len()];
        for (i, &r) in self.rows.iter().enumerate() {
            if r == u32::MAX {
                continue;
            }
            let r = r as usize;
            entries.extend_from_slice(
                &self.entries[self.offsets[r] as usize..self.offsets[r + 1] as usize],
            );
            offsets.push(entries.len() as u32);
            rows[i] = texels.len() as u32;
            texels.push(i as u32);
        }
        Self {
            offsets,
            entries,
            texels,
            rows,
        }
    }

    /// Per gathering texel (in row order), where its entries start; one
    /// more at the end.
    pub fn offsets(&self) -> &[u32] {
        &self.offsets
    }

    /// (atlas index of the texel seen, cos θ · dΩ), grouped by texel.
    pub fn entries(&self) -> &[(u32, f32)] {
        &self.entries
    }

    /// How many (texel, texel seen) pairs there are: 0 for a convex object.
    pub fn entry_count(&self) -> usize {
        self.entries.len()
    }

    /// `direct` plus `bounces` orders of the light reflected by albedo
    /// `rho` (per atlas texel) through these links: order k is
    /// (K ρ/π)^k `direct`, a pass over the links each.
    pub fn bounced(&self, direct: &[[f64; 3]], rho: &[[f64; 3]], bounces: u32) -> Vec<[f64; 3]> {
        self.bounced_in_one_pass(direct, rho, bounces, None).0
    }

    /// As [`Self::bounced`], in one pass over the links instead of
    /// `bounces`: order 1 of the bounced light comes from `direct`, order
    /// k > 1 from `last`'s order k − 1 (the last frame's). Returns the
    /// total and this frame's orders 1..=`bounces` (in `last`'s buffers),
    /// the next frame's `last`. Without a `last` of `bounces` orders the
    /// size of `direct`, each order is a pass of its own from the order
    /// before, as in [`Self::bounced`].
    ///
    /// Under a still light and albedo this is [`Self::bounced`]'s sum; under
    /// a moving one order k lags k − 1 frames, and the orders past the
    /// first are a small part of E. A pass over every link is most of an
    /// accurate frame, and gathering every order on one read of the links
    /// costs little more than one order (two orders over the object's
    /// 23.6 M links: 21–24 ms, against 52–58 ms in two f64 passes before).
    /// It keeps `bounces` orders of the atlas (24 bytes a texel each) and
    /// packs up to four at a time (16 bytes a texel each).
    pub fn bounced_in_one_pass(
        &self,
        direct: &[[f64; 3]],
        rho: &[[f64; 3]],
        bounces: u32,
        last: Option<BounceOrders>,
    ) -> (Vec<[f64; 3]>, BounceOrders) {
        let n = bounces as usize;
        let radiosity = |e: [f64; 3], t: usize| {
            [0, 1, 2].map(|c| (rho[t][c] * e[c] / std::f64::consts::PI) as f32)
        };
        let last = last.filter(|l| l.len() == n && l.iter().all(|o| o.len() == direct.len()));
        let orders = match last {
            Some(mut orders) if n > 0 => {
                // Orders k..k+4 at a time from the orders before them, the
                // highest first: each group reads orders the groups after
                // it overwrite.
                let starts: Vec<usize> = (0..n).step_by(4).collect();
                for &first in starts.iter().rev() {
                    let group = (n - first).min(4);
                    let source = |j: usize, t: usize| match first + j {
                        0 => direct[t],
                        k => orders[k - 1][t],
                    };
                    let fill = |t: usize, p: &mut [f32]| {
                        for j in 0..group {
                            p[4 * j..4 * j + 3].copy_from_slice(&radiosity(source(j, t), t));
                        }
                    };
                    let n_atlas = direct.len();
                    let out = first..first + group;
                    match group {
                        1 => self.gather(&pack::<4>(n_atlas, fill), &mut orders[out]),
                        2 => self.gather(&pack::<8>(n_atlas, fill), &mut orders[out]),
                        3 => self.gather(&pack::<12>(n_atlas, fill), &mut orders[out]),
                        _ => self.gather(&pack::<16>(n_atlas, fill), &mut orders[out]),
                    }
                }
                orders
            }
            _ => {
                let mut orders: BounceOrders = Vec::with_capacity(n);
                for _ in 0..n {
                    let from = orders.last().map_or(direct, Vec::as_slice);
                    let packed = pack::<4>(direct.len(), |t, p| {
                        p[..3].copy_from_slice(&radiosity(from[t], t));
                    });
                    let mut order = vec![[0.0; 3]; direct.len()];
                    self.gather(&packed, std::slice::from_mut(&mut order));
                    orders.push(order);
                }
                orders
            }
        };
        let total = direct
            .par_iter()
            .enumerate()
            .map(|(t, d)| [0, 1, 2].map(|c| d[c] + orders.iter().map(|o| o[t][c]).sum::<f64>()))
            .collect();
        (total, orders)
    }

    /// Indirect irradiance per atlas texel from the radiosity B = ρE/π of
    /// the texels each one sees.
    pub fn irradiance(&self, radiosity: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let packed = pack::<4>(radiosity.len(), |t, p| {
            for c in 0..3 {
                p[c] = radiosity[t][c] as f32;
            }
        });
        let mut out = vec![[0.0; 3]; radiosity.len()];
        self.gather(&packed, std::slice::from_mut(&mut out));
        out
    }

    /// The links' sums of [`pack`]'s radiosities into `out` (one per
    /// radiosity, atlas-sized): each covered texel's gathering texel's, 0
    /// elsewhere.
    fn gather<const S: usize>(&self, packed: &[[f32; S]], out: &mut [Vec<[f64; 3]>]) {
        let sums: Vec<[f32; S]> = (0..self.texels.len())
            .into_par_iter()
            .map(|k| {
                let mut e = [0f32; S];
                for &(seen, weight) in
                    &self.entries[self.offsets[k] as usize..self.offsets[k + 1] as usize]
                {
                    let b = &packed[seen as usize];
                    for j in 0..S {
                        e[j] += b[j] * weight;
                    }
                }
                e
            })
            .collect();
        for (j, o) in out.iter_mut().enumerate() {
            debug_assert_eq!(o.len(), self.rows.len(), "an atlas of another size");
            o.par_iter_mut().zip(&self.rows).for_each(|(o, &k)| {
                *o = match sums.get(k as usize) {
                    Some(s) => [0, 1, 2].map(|c| f64::from(s[4 * j + c])),
                    None => [0.0; 3],
                };
            });
        }
    }
}

/// Per atlas texel (`n`), the lanes `fill` gives it: S / 4 radiosities
/// side by side, four lanes each (RGB and a pad, so that a texel's lanes
/// are whole SIMD words), for [`Interreflection::gather`].
///
/// They are looked up at random, once a link: in f32 they take half the
/// cache, side by side one line holds them all, and the sums vectorise.
/// f32 sums of a texel's ~100 positive terms hold its bounced light (a
/// small part of its E) to ~10⁻⁶; in f64 the conversions made the gather
/// of two orders cost 2.6× as much (the object's links, scratch timing:
/// 42 ms against 16 ms).
fn pack<const S: usize>(n: usize, fill: impl Fn(usize, &mut [f32]) + Sync) -> Vec<[f32; S]> {
    let mut packed = vec![[0f32; S]; n];
    packed
        .par_iter_mut()
        .enumerate()
        .for_each(|(t, p)| fill(t, p));
    packed
}
