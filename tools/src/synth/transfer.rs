//! Ground-truth irradiance: the whole environment map integrated with
//! ray-traced visibility, per atlas texel.
//!
//! Every texel of the (small) integration map is a direction with its exact
//! solid angle. Visibility of each direction from each texel is traced once
//! (the object does not move) and kept as a bit mask; each frame then sums
//! L(d)·cos·dΩ over the visible directions. This is exact quadrature of the
//! map the capture contains, with no light model in between, so the
//! reconstruction's lights-and-shadow-maps approximation is measured
//! honestly against it.

use glam::DVec3;
use rayon::prelude::*;
use rhocap_host::image::RgbImage;
use rhocap_host::scene::{GeometryAtlas, RayCaster};
use rhocap_shared::envmap;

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
}

impl Transfer {
    /// Traces visibility for every covered texel of `atlas` over a `width` ×
    /// `width/2` direction grid (world = environment coordinates).
    pub fn trace(atlas: &GeometryAtlas, caster: &RayCaster, width: u32) -> Self {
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
        let texels = atlas.covered_indices();
        let geo: Vec<_> = texels
            .iter()
            .map(|&i| atlas.texels[i as usize].unwrap())
            .collect();
        let masks: Vec<u64> = geo
            .par_iter()
            .flat_map_iter(|t| {
                let mut m = vec![0u64; words];
                for (k, d) in directions.iter().enumerate() {
                    if t.normal.dot(*d) > 0.0 && caster.visible_towards(t.position, t.normal, *d) {
                        m[k / 64] |= 1 << (k % 64);
                    }
                }
                m
            })
            .collect();
        Self {
            width,
            height,
            directions,
            solid_angles,
            words_per_texel: words,
            masks,
            normals: geo.iter().map(|t| t.normal).collect(),
            texels,
        }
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
        let env = &env;
        let per: Vec<[f64; 3]> = (0..self.texels.len())
            .into_par_iter()
            .map(|i| {
                let mask = &self.masks[i * self.words_per_texel..(i + 1) * self.words_per_texel];
                let n = self.normals[i];
                let mut e = [0.0; 3];
                for (w, &bits) in mask.iter().enumerate() {
                    let mut b = bits;
                    while b != 0 {
                        let k = w * 64 + b.trailing_zeros() as usize;
                        b &= b - 1;
                        let weight = n.dot(self.directions[k]) * self.solid_angles[k];
                        let l = env.pixels[k];
                        for c in 0..3 {
                            e[c] += l[c] as f64 * weight;
                        }
                    }
                }
                e
            })
            .collect();
        let mut out = vec![[0.0; 3]; atlas_texels];
        for (i, &t) in self.texels.iter().enumerate() {
            out[t as usize] = per[i];
        }
        out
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

/// Fills texels outside the layout from their covered neighbours, a few
/// rings deep, so that bilinear lookups at chart borders never mix in zeros.
pub fn dilate(values: &mut [[f64; 3]], covered: &[bool], width: u32, height: u32, rings: u32) {
    let mut known = covered.to_vec();
    for _ in 0..rings {
        let mut next = known.clone();
        let snapshot = values.to_vec();
        for row in 0..height as i64 {
            for col in 0..width as i64 {
                let i = (row * width as i64 + col) as usize;
                if known[i] {
                    continue;
                }
                let mut sum = [0.0; 3];
                let mut n = 0.0;
                for (dr, dc) in [
                    (-1, 0),
                    (1, 0),
                    (0, -1),
                    (0, 1),
                    (-1, -1),
                    (1, 1),
                    (-1, 1),
                    (1, -1),
                ] {
                    let (r, c) = (row + dr, col + dc);
                    if r < 0 || c < 0 || r >= height as i64 || c >= width as i64 {
                        continue;
                    }
                    let j = (r * width as i64 + c) as usize;
                    if known[j] {
                        for k in 0..3 {
                            sum[k] += snapshot[j][k];
                        }
                        n += 1.0;
                    }
                }
                if n > 0.0 {
                    values[i] = sum.map(|s| s / n);
                    next[i] = true;
                }
            }
        }
        known = next;
    }
}

/// One bounce of light between parts of the object: for every texel, the
/// directions (on a coarse grid: indirect light is smooth) in which it
/// sees the object itself, and which texel it sees there.
#[derive(Debug)]
pub struct Interreflection {
    /// Per covered texel (in the transfer's order): its entries' start.
    offsets: Vec<u32>,
    /// (texel seen, cos θ · dΩ of the direction).
    entries: Vec<(u32, f32)>,
    texels: Vec<u32>,
}

impl Interreflection {
    pub fn trace(
        atlas: &GeometryAtlas,
        caster: &RayCaster,
        mesh: &rhocap_host::scene::Mesh,
        grid_width: u32,
    ) -> Self {
        let grid_height = grid_width / 2;
        let mut dirs = Vec::new();
        for row in 0..grid_height {
            for col in 0..grid_width {
                dirs.push((
                    envmap::texel_direction(col, row, grid_width, grid_height),
                    envmap::texel_solid_angle(row, grid_width, grid_height),
                ));
            }
        }
        let texels = atlas.covered_indices();
        let (w, h) = (atlas.width, atlas.height);
        let per: Vec<Vec<(u32, f32)>> = texels
            .par_iter()
            .map(|&i| {
                let t = atlas.texels[i as usize].unwrap();
                let mut out = Vec::new();
                for &(d, omega) in &dirs {
                    let cos = t.normal.dot(d);
                    // Below the facet's own plane the facet itself is in the
                    // way; it reflects nothing onto itself.
                    let below_facet = mesh
                        .face_normal(t.triangle as usize)
                        .is_none_or(|f| f.dot(d) <= 0.0);
                    if cos <= 0.0 || below_facet {
                        continue;
                    }
                    let origin = t.position + t.normal * caster.epsilon;
                    let Some(hit) = caster.closest_hit(origin, d, caster.epsilon, f64::INFINITY)
                    else {
                        continue;
                    };
                    let uv = mesh.uv(hit.triangle as usize, hit.bary);
                    let c = rhocap_shared::atlas::texel_coords_from_uv(uv, w, h);
                    let col = (c.x.floor().max(0.0) as u32).min(w - 1);
                    let row = (c.y.floor().max(0.0) as u32).min(h - 1);
                    let seen = row * w + col;
                    // Only the front of a surface reflects; the backs of
                    // single-sided walls are inside closed volumes.
                    let front = mesh
                        .face_normal(hit.triangle as usize)
                        .is_some_and(|n| n.dot(d) < 0.0);
                    if front && atlas.texels[seen as usize].is_some() {
                        out.push((seen, (cos * omega) as f32));
                    }
                }
                out
            })
            .collect();
        let mut offsets = Vec::with_capacity(per.len() + 1);
        let mut entries = Vec::new();
        for p in per {
            offsets.push(entries.len() as u32);
            entries.extend(p);
        }
        offsets.push(entries.len() as u32);
        Self {
            offsets,
            entries,
            texels,
        }
    }

    /// Indirect irradiance per atlas texel from the radiosity B = ρE/π of
    /// the texels each one sees.
    pub fn irradiance(&self, radiosity: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let mut out = vec![[0.0; 3]; radiosity.len()];
        let per: Vec<[f64; 3]> = (0..self.texels.len())
            .into_par_iter()
            .map(|k| {
                let mut e = [0.0; 3];
                for &(seen, weight) in
                    &self.entries[self.offsets[k] as usize..self.offsets[k + 1] as usize]
                {
                    let b = radiosity[seen as usize];
                    for c in 0..3 {
                        e[c] += b[c] * weight as f64;
                    }
                }
                e
            })
            .collect();
        for (k, &t) in self.texels.iter().enumerate() {
            out[t as usize] = per[k];
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::scenes;

    #[test]
    fn bright_split_adds_up_to_the_full_integral() {
        let obj = scenes::convex_sphere(32);
        let caster = RayCaster::new(&obj.mesh);
        let atlas = GeometryAtlas::build(&obj.mesh, 32, 32);
        let tr = Transfer::trace(&atlas, &caster, 32);
        let env = RgbImage::from_fn(32, 16, |c, r| {
            if (c, r) == (5, 4) {
                [500.0; 3]
            } else {
                [1.0 + c as f32 * 0.1, 1.0, 2.0]
            }
        });
        let full = tr.irradiance(&env, &[], 1024);
        let bright = tr.bright_directions(&env, 0.5, 8);
        assert!(!bright.is_empty());
        let rest = tr.irradiance(&env, &bright, 1024);
        for (i, t) in atlas.texels.iter().enumerate() {
            let Some(t) = t else { continue };
            let mut e = rest[i];
            for b in &bright {
                let cos = t.normal.dot(b.direction);
                if cos > 0.0 && caster.visible_towards(t.position, t.normal, b.direction) {
                    for c in 0..3 {
                        e[c] += b.radiance_solid_angle[c] * cos;
                    }
                }
            }
            for c in 0..3 {
                assert!(
                    (e[c] - full[i][c]).abs() < 1e-9 * full[i][c].max(1.0),
                    "texel {i}: {e:?} vs {:?}",
                    full[i]
                );
            }
        }
    }

    #[test]
    fn a_convex_object_sees_none_of_itself_and_pillars_see_the_plate() {
        let sphere = scenes::convex_sphere(24);
        let caster = RayCaster::new(&sphere.mesh);
        let atlas = GeometryAtlas::build(&sphere.mesh, 32, 32);
        let ir = Interreflection::trace(&atlas, &caster, &sphere.mesh, 16);
        assert!(
            ir.entries.is_empty(),
            "{} self-hits on a sphere",
            ir.entries.len()
        );

        let pillars = scenes::concave_pillars();
        let caster = RayCaster::new(&pillars.mesh);
        let atlas = GeometryAtlas::build(&pillars.mesh, 64, 64);
        let ir = Interreflection::trace(&atlas, &caster, &pillars.mesh, 16);
        assert!(!ir.entries.is_empty());
        // A uniform radiosity of 1 everywhere gives each texel the cosine-
        // weighted solid angle it sees of the object: between 0 and π.
        let e = ir.irradiance(&vec![[1.0; 3]; 64 * 64]);
        let max = e.iter().map(|v| v[0]).fold(0.0, f64::max);
        assert!(max > 0.3 && max < std::f64::consts::PI, "{max}");
    }
}
