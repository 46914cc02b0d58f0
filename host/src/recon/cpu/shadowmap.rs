//! Shadow maps on the CPU: the same orthographic depth maps, biases and
//! lookup as the GPU's packed shadow atlas (one `tile`² map per light over
//! the mesh's bounding sphere; dim lights' at half the tile, below), so
//! that the shadow-map rung of the lighting ladder exists on both backends
//! and its resolution error can be measured against ray-traced visibility
//! on one backend.
//!
//! Two things keep a still sky cheap: a light's map is kept while the light
//! turns by less than [`REUSE_TEXELS`], and each texel's lookup of a kept
//! map is remembered ([`Lookups`]), so a frame under an unchanged sky only
//! sums the lights a texel saw. The maps are drawn from a simplified
//! caster ([`ShadowCaster::for_shadow_maps`]).
//!
//! Under a moving sky every map is drawn every frame, its texels look
//! them up eight at a time in f32 lanes, and a map's cost is
//! mostly its caster's triangles. A sky's lights are far from equal (a
//! sun's few carry most of the light, the rest of the sky's many a
//! fraction of a percent each), so the CPU draws a dim light's map
//! ([`DIM_SHARE`]) at half the tile from a caster simplified for that
//! tile ([`ShadowMaps::render_reusing`]'s `dim_caster`); the GPU, whose
//! maps cost little, draws every map at the full tile.

use crate::lighting::DirectionalLight;
use crate::lighting::extract::{CosineFactors, CosineFactorsF32};
use crate::scene::cones::COS_MARGIN;
use crate::scene::{ShadowCaster, UnoccludedCone};
use glam::{DVec3, Vec3};
use rayon::prelude::*;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use wide::{CmpGe, CmpLe, CmpLt, f32x8};

/// A light's map is kept for the next frame while the light has turned by
/// less than this share of a shadow texel at the bounding sphere's rim: a
/// static environment (a light camera on a tripod, the usual rig) renders
/// its maps once.
pub const REUSE_TEXELS: f64 = 0.1;

/// The most memory the remembered lookups may take (two bits per texel and
/// light); beyond it (a 2048² atlas under 256 lights) every frame looks up.
const MAX_LOOKUP_BYTES: usize = 64 << 20;

/// A light whose irradiance (summed over channels) is below this share of
/// the frame's mean light's is dim: its map is drawn at [`dim_tile`]. Under
/// the bench's sky with a sun, 6 of 64 lights carry 93 % of the light; the
/// other 58 at most 0.15 % each, a tenth of the mean.
pub const DIM_SHARE: f64 = 0.25;

/// A dim light's map side for full maps of side `tile`: half, at least 16
/// texels (never more than `tile`). On the 55k-triangle shader ball at
/// 128² under the bench's sky, 64 maps took 7.2 ms instead of 14.6 (a
/// quarter: 4.8 ms), and moved E by 0.15 % (a quarter: 0.33 %) where the
/// full maps are 2.5 % off shadow rays.
pub fn dim_tile(tile: u32) -> u32 {
    (tile / 2).max(16).min(tile)
}

/// One light's depth map and how it is looked up.
#[derive(Clone, Debug)]
struct Map {
    /// u, v, towards the light.
    basis: [DVec3; 3],
    depth: Arc<Vec<f32>>,
    tile: u32,
    lookup: Lookup,
}

/// How a point finds its cell and depth in a map, in f32 as the GPU's
/// lookup (irradiance.wgsl): a point q relative to the sphere's centre in
/// its radii, with unit normal n, lifted to p = q + n · `offset`, lies at
/// column p·`u` + t/2, row t/2 − p·`v` and depth `far` − p·`w`. Straight
/// f32 arithmetic, which a batch of texels runs eight lanes at a time
/// ([`Self::cells8`], per (texel, light) pair under a moving sky).
#[derive(Clone, Copy, Debug)]
struct Lookup {
    /// The basis u and v times half the tile, w times a half.
    u: Vec3,
    v: Vec3,
    w: Vec3,
    half_tile: f32,
    /// The last column and row, as f32.
    last: f32,
    tile: u32,
    /// A half less the depth bias (as the GPU's, one depth step per texel
    /// row).
    far: f32,
    /// As the GPU's: 1.5 of this map's texels along the normal, in radii.
    offset: f32,
}

impl Lookup {
    fn new(basis: &[DVec3; 3], tile: u32) -> Self {
        let t = tile as f64;
        Self {
            u: (basis[0] * (0.5 * t)).as_vec3(),
            v: (basis[1] * (0.5 * t)).as_vec3(),
            w: (basis[2] * 0.5).as_vec3(),
            half_tile: (0.5 * t) as f32,
            last: (tile - 1) as f32,
            tile,
            far: (0.5 - 1.0 / t) as f32,
            offset: (1.5 * 2.0 / t) as f32,
        }
    }

    /// The cell (row-major) and depth of point `q` with normal `n`. The
    /// clamp keeps NaN at 0 (f32::max ignores it), and truncation is the
    /// floor of what it keeps.
    #[inline(always)]
    fn cell(&self, q: Vec3, n: Vec3) -> (u32, f32) {
        let o = self.offset;
        let p = [q.x + n.x * o, q.y + n.y * o, q.z + n.z * o];
        let dot = |a: Vec3| p[0] * a.x + p[1] * a.y + p[2] * a.z;
        let x = (dot(self.u) + self.half_tile).max(0.0).min(self.last);
        let y = (self.half_tile - dot(self.v)).max(0.0).min(self.last);
        let z = self.far - dot(self.w);
        (y as u32 * self.tile + x as u32, z)
    }

    /// [`Self::cell`] of eight points at once (x, y, z of the points and
    /// of their normals): the same f32 operations lane by lane.
    fn cells8(&self, q: &[f32x8; 3], n: &[f32x8; 3]) -> ([i32; 8], [f32; 8]) {
        let o = f32x8::splat(self.offset);
        let p = [q[0] + n[0] * o, q[1] + n[1] * o, q[2] + n[2] * o];
        let dot = |a: Vec3| p[0] * a.x + p[1] * a.y + p[2] * a.z;
        let (half, zero, last) = (
            f32x8::splat(self.half_tile),
            f32x8::ZERO,
            f32x8::splat(self.last),
        );
        // max and min as f32's: NaN gives the other operand.
        let x = (dot(self.u) + half).max(zero).min(last);
        let y = (half - dot(self.v)).max(zero).min(last);
        let z = f32x8::splat(self.far) - dot(self.w);
        // In range after the clamp: truncation without saturation.
        let cell = y.fast_trunc_int() * self.tile as i32 + x.fast_trunc_int();
        (cell.to_array(), z.to_array())
    }
}

/// A light as a batch of texels sums it, in f32 as the GPU: its
/// direction, its cap's sin² half-angle and its irradiance.
struct LightF32 {
    d: Vec3,
    sin2: f32,
    irradiance: [f32; 3],
    /// A cone's normal at most this cosine to `d` has the cap wholly
    /// below its facet ([`UnoccludedCone::darkens`]).
    dark_at: f32,
}

impl LightF32 {
    fn new(l: &DirectionalLight) -> Self {
        let sin_a = l.sin2_half_angle.max(0.0).sqrt();
        Self {
            d: l.direction_world.as_vec3(),
            sin2: l.sin2_half_angle as f32,
            irradiance: l.irradiance.map(|v| v as f32),
            dark_at: (-sin_a - COS_MARGIN) as f32,
        }
    }

    /// Wholly below the horizon at cosine `cos` (its factor is 0).
    #[inline(always)]
    fn below(&self, cos: f32) -> bool {
        cos <= 0.0 && cos * cos >= self.sin2
    }
}

/// A facet's unoccluded cone as the sums test it, in f32 as the GPU's
/// `cone_frees`: a light whose centre is at least `free_at` in cosine from
/// the facet's normal is lit ([`UnoccludedCone::frees`], the light's
/// centre being the direction its map is taken along), one at most its
/// `dark_at` is dark where the mesh's inside lies below the facet
/// ([`UnoccludedCone::darkens`]); the margin is a thousandth in cosine, far
/// over f32's rounding.
#[derive(Clone, Copy, Debug)]
struct ConeF32 {
    normal: Vec3,
    free_at: f32,
    inside_below: bool,
}

impl ConeF32 {
    /// None for a cone that decides nothing (an empty one, not closed).
    fn new(c: &UnoccludedCone) -> Option<Self> {
        (c.half_angle > 0.0 || c.inside_below).then(|| Self {
            normal: c.normal.as_vec3(),
            free_at: if c.half_angle > 0.0 {
                (c.half_angle.cos() + COS_MARGIN) as f32
            } else {
                f32::INFINITY
            },
            inside_below: c.inside_below,
        })
    }

    /// Lit or dark where the cone decides light `l`, else None.
    #[inline(always)]
    fn decides(&self, l: &LightF32) -> Option<bool> {
        let cos = self.normal.x * l.d.x + self.normal.y * l.d.y + self.normal.z * l.d.z;
        if cos >= self.free_at {
            Some(true)
        } else if self.inside_below && cos <= l.dark_at {
            Some(false)
        } else {
            None
        }
    }
}

/// The cosine factor at `cos` of light `l` (in f32 `l32`, its f32
/// table): max(cos, 0) where the cap is wholly above or below the horizon
/// (by the f32 test, as the lanes take it), else the table's (or the
/// exact form's).
#[inline(always)]
fn factor(l: &DirectionalLight, l32: &LightF32, table: Option<&CosineFactorsF32>, cos: f32) -> f32 {
    if cos * cos >= l32.sin2 {
        cos.max(0.0)
    } else {
        match table {
            Some(t) => t.at(cos),
            None => l.cosine_factor(cos as f64) as f32,
        }
    }
}

#[derive(Debug)]
pub struct ShadowMaps {
    tile: u32,
    centre: DVec3,
    radius: f64,
    /// Per light, its map.
    maps: Vec<Map>,
    /// Per light: its cosine factor, tabulated across the horizon (in
    /// f32, as the sums take it).
    factors: Vec<CosineFactorsF32>,
    /// This set's remembered lookups, while it is the newest set that
    /// holds them (a later set takes them over).
    lookups: Option<(u64, Arc<Lookups>)>,
    /// Whether every map is the previous set's.
    all_kept: bool,
}

/// Per texel and light, the lookup's result while the light's map is kept:
/// bit j of a texel's `known` words says light j's visibility there is
/// known, bit j of its `lit` words what it is. Only the newest maps use
/// them (`owner`): an older set's maps may differ.
#[derive(Debug)]
pub struct Lookups {
    words: usize,
    known: Vec<AtomicU64>,
    lit: Vec<AtomicU64>,
    owner: AtomicU64,
}

/// Each set of maps its own number, for [`Lookups::owner`].
static GENERATION: AtomicU64 = AtomicU64::new(1);

/// The GPU's light basis (common.wgsl `light_basis`).
fn basis(w: DVec3) -> [DVec3; 3] {
    let up = if w.y.abs() > 0.99 { DVec3::X } else { DVec3::Y };
    let u = up.cross(w).normalize();
    [u, w.cross(u), w]
}

/// A texel as [`ShadowMaps::irradiance_at_texels`] takes it: its index
/// (below the `texels` the maps were rendered for), its facet's cone, its
/// point and its unit normal.
#[derive(Clone, Copy, Debug)]
pub struct TexelAt<'a> {
    pub texel: usize,
    pub cone: Option<&'a UnoccludedCone>,
    pub p: DVec3,
    pub n: DVec3,
}

/// A texel's part of [`ShadowMaps::irradiance_at_texels`]: its lookups,
/// and the current word of lights' known and lit bits (and the known ones
/// on entry).
struct Pending<'a> {
    lookups: Option<(&'a Lookups, usize)>,
    known: u64,
    lit: u64,
    was_known: u64,
}

impl ShadowMaps {
    /// Renders one depth map per light of `lights`, `tile` texels a side,
    /// of `caster` bounded by the sphere (`centre`, `radius`).
    pub fn render(
        caster: &ShadowCaster,
        centre: DVec3,
        radius: f64,
        lights: &[DirectionalLight],
        tile: u32,
    ) -> Self {
        Self::render_reusing(None, caster, None, centre, radius, lights, tile, 0).0
    }

    /// As [`Self::render`], keeping light j's map of `previous` where
    /// light j has turned by less than [`REUSE_TEXELS`] of its map's texel
    /// since (same caster, sphere and tile, and the same map side); how
    /// many were kept. With a `dim_caster` (simplified for [`dim_tile`]),
    /// a dim light's map ([`DIM_SHARE`]) is drawn from it at that side.
    /// `texels`: how many texels will look the maps up by index
    /// ([`Self::irradiance_at_texel`]); their lookups of kept maps carry
    /// over from `previous`.
    #[allow(clippy::too_many_arguments)]
    pub fn render_reusing(
        previous: Option<&ShadowMaps>,
        caster: &ShadowCaster,
        dim_caster: Option<&ShadowCaster>,
        centre: DVec3,
        radius: f64,
        lights: &[DirectionalLight],
        tile: u32,
        texels: usize,
    ) -> (Self, usize) {
        // As the GPU: a 1 % margin.
        let radius = radius * 1.01;
        let power = |l: &DirectionalLight| l.irradiance.iter().sum::<f64>();
        let mean = lights.iter().map(power).sum::<f64>() / lights.len().max(1) as f64;
        // A light's map side and caster, and whether it is dim.
        let side = |l: &DirectionalLight| match dim_caster {
            Some(c) if power(l) < DIM_SHARE * mean => (dim_tile(tile), c, true),
            _ => (tile, caster, false),
        };
        let previous =
            previous.filter(|p| p.tile == tile && p.centre == centre && p.radius == radius);
        let kept = |j: usize, l: &DirectionalLight| {
            let t = side(l).0;
            // Turning by δ moves the rim by radius · δ, a texel is 2 radius / t.
            let min_cos = (REUSE_TEXELS * 2.0 / t as f64).cos();
            previous
                .and_then(|p| p.maps.get(j))
                .filter(|m| m.tile == t && m.basis[2].dot(l.direction_world) >= min_cos)
                .cloned()
        };
        let keep: Vec<bool> = lights
            .iter()
            .enumerate()
            .map(|(j, l)| kept(j, l).is_some())
            .collect();
        let reused = keep.iter().filter(|k| **k).count();
        // A closed caster's first surface along the light faces it (as the
        // GPU's culling): the faces turned away are drawn over, never
        // nearest, about half the triangles. Per triangle, the normal of
        // the side it faces out of the volume.
        let facing = |c: &ShadowCaster| -> Option<Vec<DVec3>> {
            c.closure.map(|closure| {
                let side = match closure {
                    crate::scene::Closure::Outward => 1.0,
                    crate::scene::Closure::Inward => -1.0,
                };
                c.triangles
                    .iter()
                    .map(|t| {
                        let [p0, p1, p2] = t.map(|i| c.positions[i as usize]);
                        (p1 - p0).cross(p2 - p0) * side
                    })
                    .collect()
            })
        };
        let facing_full = facing(caster);
        let facing_dim = dim_caster.and_then(facing);
        let maps = lights
            .par_iter()
            .enumerate()
            .map(|(j, l)| {
                if let Some(map) = kept(j, l) {
                    return map;
                }
                let (tile, caster, dim) = side(l);
                let facing = if dim { &facing_dim } else { &facing_full }.as_ref();
                let b = basis(l.direction_world);
                let mut depth = vec![f32::INFINITY; (tile * tile) as usize];
                let t = tile as f64;
                let projected: Vec<DVec3> = caster
                    .positions
                    .iter()
                    .map(|p| {
                        let q = *p - centre;
                        let (x, y) = (q.dot(b[0]) / radius, q.dot(b[1]) / radius);
                        let z = (radius - q.dot(b[2])) / (2.0 * radius);
                        DVec3::new((x * 0.5 + 0.5) * t, (0.5 - y * 0.5) * t, z)
                    })
                    .collect();
                for (k, tri) in caster.triangles.iter().enumerate() {
                    if facing.is_some_and(|f| f[k].dot(b[2]) < 0.0) {
                        continue;
                    }
                    let [a, bb, c] = tri.map(|i| projected[i as usize]);
                    rasterize(&mut depth, tile, a, bb, c);
                }
                Map {
                    lookup: Lookup::new(&b, tile),
                    basis: b,
                    depth: Arc::new(depth),
                    tile,
                }
            })
            .collect();
        let generation = GENERATION.fetch_add(1, Ordering::Relaxed);
        // A set that keeps none of the last one's maps (a moving sky) is
        // unlikely to be kept itself: it remembers nothing, and its texels
        // are summed eight at once ([`Self::irradiance_in_lanes`]).
        let lookups = (previous.is_none() || reused > 0)
            .then(|| {
                Lookups::carried(
                    previous.and_then(|p| p.lookups.as_ref()),
                    &keep,
                    texels,
                    generation,
                )
            })
            .flatten();
        (
            Self {
                tile,
                centre,
                radius,
                maps,
                // A table depends on the light's cap alone: the last set's
                // where the cap is the same (a still sky's every frame).
                factors: lights
                    .iter()
                    .enumerate()
                    .map(|(j, l)| {
                        previous
                            .and_then(|p| p.factors.get(j))
                            .filter(|t| t.serves(l))
                            .cloned()
                            .unwrap_or_else(|| CosineFactorsF32::new(&CosineFactors::new(l)))
                    })
                    .collect(),
                lookups: lookups.map(|l| (generation, l)),
                all_kept: reused == lights.len(),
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
        let cone = cone.and_then(ConeF32::new);
        let lit = self.lit_at_facet(
            j,
            cone.as_ref(),
            &LightF32::new(light),
            self.in_radii(p),
            n.as_vec3(),
        );
        if lit { 1.0 } else { 0.0 }
    }

    /// [`Self::visibility_at_facet`] of the point `q` (in the maps' frame,
    /// [`Self::in_radii`]) with unit normal `n` under light `j` (`l`):
    /// the cone's where it decides, else the map's.
    #[inline(always)]
    fn lit_at_facet(
        &self,
        j: usize,
        cone: Option<&ConeF32>,
        l: &LightF32,
        q: Vec3,
        n: Vec3,
    ) -> bool {
        cone.and_then(|c| c.decides(l))
            .unwrap_or_else(|| self.lit(j, q, n))
    }

    /// A point relative to the sphere's centre, in its radii, f32: as the
    /// maps' [`Lookup`] takes it.
    fn in_radii(&self, p: DVec3) -> Vec3 {
        ((p - self.centre) / self.radius).as_vec3()
    }

    /// This set's lookups and texel `texel`'s first word in them, while
    /// this set owns them.
    fn lookups_of(&self, texel: usize, lights: usize) -> Option<(&Lookups, usize)> {
        let (g, l) = self.lookups.as_ref()?;
        (l.owner.load(Ordering::Relaxed) == *g
            && lights <= l.words * 64
            && (texel + 1) * l.words <= l.known.len())
        .then_some((l, texel * l.words))
    }

    /// E = Σ_j I_j · f_j(n·ω_j) · V_j at texel `texel` (an index below the
    /// `texels` these maps were rendered for; point `p`, normal `n`, its
    /// facet's `cone`) under `lights`, the lights the maps were rendered
    /// for. V_j is [`Self::visibility_at_facet`]'s, remembered while light
    /// j's map is kept; a light found dark costs no cosine factor, and a
    /// lit one's comes from its table ([`CosineFactors`]). The lookup and
    /// the sum are in f32, as the GPU's (7 digits, where the maps
    /// themselves are a few percent off shadow rays).
    pub fn irradiance_at_texel(
        &self,
        texel: usize,
        lights: &[DirectionalLight],
        cone: Option<&UnoccludedCone>,
        p: DVec3,
        n: DVec3,
    ) -> [f64; 3] {
        self.irradiance_at_texels(&[TexelAt { texel, cone, p, n }], lights)[0]
    }

    /// [`Self::irradiance_at_texel`] for each of `texels` (distinct), the
    /// same sums in the same order, light by light over all of them: one
    /// light's map then stays in cache while every texel reads it, where
    /// texel by texel the reads of 64 maps mostly missed it (a quarter of
    /// this function's time under a moving sky was that one load). Where
    /// nothing is remembered (a moving sky), eight texels at once.
    pub fn irradiance_at_texels(
        &self,
        texels: &[TexelAt<'_>],
        lights: &[DirectionalLight],
    ) -> Vec<[f64; 3]> {
        let lights32: Vec<LightF32> = lights.iter().map(LightF32::new).collect();
        // Only a facet's non-empty cone can decide a light (a mesh over
        // `MAX_FACETS` has none).
        let cones: Vec<Option<ConeF32>> = texels
            .iter()
            .map(|t| t.cone.and_then(ConeF32::new))
            .collect();
        if !texels
            .iter()
            .any(|t| self.lookups_of(t.texel, lights.len()).is_some())
        {
            return self.irradiance_in_lanes(texels, &cones, lights, &lights32);
        }
        let points: Vec<(Vec3, Vec3)> = texels
            .iter()
            .map(|t| (self.in_radii(t.p), t.n.as_vec3()))
            .collect();
        let mut e = vec![[0f32; 3]; texels.len()];
        let mut state: Vec<Pending<'_>> = texels
            .iter()
            .map(|t| Pending {
                lookups: self.lookups_of(t.texel, lights.len()),
                known: 0,
                lit: 0,
                was_known: 0,
            })
            .collect();
        for (w, chunk) in lights.chunks(64).enumerate() {
            // One texel is looked up by one thread at a time: relaxed order.
            for s in &mut state {
                (s.known, s.lit) = s.lookups.map_or((0, 0), |(l, base)| {
                    (
                        l.known[base + w].load(Ordering::Relaxed),
                        l.lit[base + w].load(Ordering::Relaxed),
                    )
                });
                s.was_known = s.known;
            }
            for (k, l) in chunk.iter().enumerate() {
                let j = w * 64 + k;
                let (l32, bit) = (&lights32[j], 1u64 << k);
                let table = self.factors.get(j).filter(|t| t.serves(l));
                for (((cone, s), e), (q, n)) in
                    cones.iter().zip(&mut state).zip(&mut e).zip(&points)
                {
                    let cos = n.x * l32.d.x + n.y * l32.d.y + n.z * l32.d.z;
                    if l32.below(cos) {
                        continue;
                    }
                    let lit_here = if s.known & bit != 0 {
                        s.lit & bit != 0
                    } else {
                        let v = self.lit_at_facet(j, cone.as_ref(), l32, *q, *n);
                        s.known |= bit;
                        s.lit = (s.lit & !bit) | (u64::from(v) << k);
                        v
                    };
                    if lit_here {
                        let f = factor(l, l32, table, cos);
                        for c in 0..3 {
                            e[c] += l32.irradiance[c] * f;
                        }
                    }
                }
            }
            for s in &state {
                if let Some((l, base)) = s.lookups
                    && s.known != s.was_known
                {
                    l.lit[base + w].store(s.lit, Ordering::Relaxed);
                    l.known[base + w].store(s.known, Ordering::Relaxed);
                }
            }
        }
        e.into_iter().map(|e| e.map(f64::from)).collect()
    }

    /// [`Self::irradiance_at_texels`] where no texel has a remembered
    /// lookup: eight texels at once (with their facets' `cones`), every
    /// lane through the same f32 operations as one texel alone, so the
    /// sums are the same bit for bit. A lane below the horizon or in
    /// shadow adds 0.
    fn irradiance_in_lanes(
        &self,
        texels: &[TexelAt<'_>],
        cones: &[Option<ConeF32>],
        lights: &[DirectionalLight],
        lights32: &[LightF32],
    ) -> Vec<[f64; 3]> {
        let groups = texels.len().div_ceil(8);
        // Per group of eight: the points' and normals' x, y, z lanes, and
        // which lanes hold a texel.
        let mut q = vec![[f32x8::ZERO; 3]; groups];
        let mut n = vec![[f32x8::ZERO; 3]; groups];
        let mut filled = vec![f32x8::ZERO; groups];
        // The cones' normals, where they free a light and whether they
        // darken one (a lane without a cone: never, and never).
        let any_cone = cones.iter().any(Option::is_some);
        let mut cone_lanes = vec![([f32x8::ZERO; 3], f32x8::ZERO, f32x8::ZERO); groups];
        for (g, (chunk, cones)) in texels.chunks(8).zip(cones.chunks(8)).enumerate() {
            let mut lanes = [[0f32; 8]; 7];
            let mut cone = [[0f32; 8]; 5];
            for (k, (t, c)) in chunk.iter().zip(cones).enumerate() {
                let (p, m) = (self.in_radii(t.p), t.n.as_vec3());
                for (lane, v) in lanes.iter_mut().zip([p.x, p.y, p.z, m.x, m.y, m.z, 1.0]) {
                    lane[k] = v;
                }
                let (normal, free_at, below) = c.map_or((Vec3::ZERO, f32::INFINITY, 0.0), |c| {
                    (c.normal, c.free_at, f32::from(u8::from(c.inside_below)))
                });
                for (lane, v) in cone
                    .iter_mut()
                    .zip([normal.x, normal.y, normal.z, free_at, below])
                {
                    lane[k] = v;
                }
            }
            q[g] = [0, 1, 2].map(|a| f32x8::from(lanes[a]));
            n[g] = [3, 4, 5].map(|a| f32x8::from(lanes[a]));
            filled[g] = f32x8::from(lanes[6]).cmp_ge(f32x8::ONE);
            cone_lanes[g] = (
                [0, 1, 2].map(|a| f32x8::from(cone[a])),
                f32x8::from(cone[3]),
                f32x8::from(cone[4]).cmp_ge(f32x8::ONE),
            );
        }
        let mut e = vec![[f32x8::ZERO; 3]; groups];
        for (j, (l, l32)) in lights.iter().zip(lights32).enumerate() {
            let table = self.factors.get(j).filter(|t| t.serves(l));
            let map = &self.maps[j];
            let [dx, dy, dz] = [l32.d.x, l32.d.y, l32.d.z].map(f32x8::splat);
            let sin2 = f32x8::splat(l32.sin2);
            let irradiance = l32.irradiance.map(f32x8::splat);
            for g in 0..groups {
                let [nx, ny, nz] = n[g];
                let cos = nx * dx + ny * dy + nz * dz;
                let cos2 = cos * cos;
                let below = cos.cmp_le(f32x8::ZERO) & cos2.cmp_ge(sin2);
                let active = filled[g] & !below;
                let mask = active.move_mask();
                if mask == 0 {
                    continue;
                }
                let (cells, z) = map.lookup.cells8(&q[g], &n[g]);
                let mut lit = [0f32; 8];
                for k in 0..8 {
                    // A lane without a texel or below the horizon still
                    // has a cell in range (clamped): read, then masked.
                    lit[k] = if z[k] <= map.depth[cells[k] as usize] {
                        1.0
                    } else {
                        0.0
                    };
                }
                let mut lit = f32x8::from(lit);
                if any_cone {
                    // Lit where the cone frees the light, else dark where
                    // it darkens it, else the map's.
                    let ([cx, cy, cz], free_at, inside_below) = cone_lanes[g];
                    let cone_cos = cx * dx + cy * dy + cz * dz;
                    let frees = cone_cos.cmp_ge(free_at);
                    let darkens = inside_below & cone_cos.cmp_le(f32x8::splat(l32.dark_at));
                    lit = frees.blend(f32x8::ONE, darkens.blend(f32x8::ZERO, lit));
                }
                let mut f = cos.max(f32x8::ZERO);
                // Lanes whose cap crosses the horizon: the table's factor.
                let band = (cos2.cmp_lt(sin2) & active).move_mask();
                if band != 0 {
                    let (mut fs, cs) = (f.to_array(), cos.to_array());
                    for k in 0..8 {
                        if band & (1 << k) != 0 {
                            fs[k] = factor(l, l32, table, cs[k]);
                        }
                    }
                    f = f32x8::from(fs);
                }
                let w = active.blend(f * lit, f32x8::ZERO);
                for c in 0..3 {
                    e[g][c] += irradiance[c] * w;
                }
            }
        }
        e.iter()
            .flat_map(|group| {
                let [r, g, b] = group.map(f32x8::to_array);
                (0..8).map(move |k| [r[k], g[k], b[k]].map(f64::from))
            })
            .take(texels.len())
            .collect()
    }

    /// Whether every light's map was kept from the previous set
    /// ([`Self::render_reusing`]).
    pub fn all_kept(&self) -> bool {
        self.all_kept
    }

    pub fn visibility(&self, j: usize, p: DVec3, n: DVec3) -> f64 {
        if self.lit(j, self.in_radii(p), n.as_vec3()) {
            1.0
        } else {
            0.0
        }
    }

    /// The side of light `j`'s map (the full tile, or [`dim_tile`]).
    pub fn map_tile(&self, j: usize) -> Option<u32> {
        self.maps.get(j).map(|m| m.tile)
    }

    /// Whether light `j`'s map sees the point `q` (in the maps' frame,
    /// [`Self::in_radii`]) with unit normal `n`, lifted off its surface by
    /// the map's normal offset ([`Lookup::cell`]).
    fn lit(&self, j: usize, q: Vec3, n: Vec3) -> bool {
        let m = &self.maps[j];
        let (cell, z) = m.lookup.cell(q, n);
        z <= m.depth[cell as usize]
    }
}

impl Lookups {
    /// The lookups for a new set of maps of `keep.len()` lights over
    /// `texels` texels: `previous`'s, where it matches, with the lights
    /// not kept (`keep[j]` false) forgotten; else none known. None where
    /// there is nothing to remember or it would take too much memory.
    fn carried(
        previous: Option<&(u64, Arc<Lookups>)>,
        keep: &[bool],
        texels: usize,
        generation: u64,
    ) -> Option<Arc<Lookups>> {
        let words = keep.len().div_ceil(64);
        let len = texels.checked_mul(words)?;
        if len == 0 || len.checked_mul(16)? > MAX_LOOKUP_BYTES {
            return None;
        }
        let mut forget = vec![u64::MAX; words];
        for (j, k) in keep.iter().enumerate() {
            if !k {
                forget[j / 64] &= !(1u64 << (j % 64));
            }
        }
        if let Some((g, l)) = previous
            && l.words == words
            && l.known.len() == len
            && l.owner
                .compare_exchange(*g, generation, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
        {
            if forget.iter().any(|w| *w != u64::MAX) {
                l.known
                    .par_iter()
                    .enumerate()
                    .for_each(|(i, k)| _ = k.fetch_and(forget[i % words], Ordering::Relaxed));
            }
            return Some(l.clone());
        }
        let zeros = || (0..len).map(|_| AtomicU64::new(0)).collect();
        Some(Arc::new(Lookups {
            words,
            known: zeros(),
            lit: zeros(),
            owner: AtomicU64::new(generation),
        }))
    }
}

/// Minimum depth of triangle (a, b, c) (pixel x, y; depth z) at each pixel
/// centre it covers (edges included, up to f32's rounding). Orthographic:
/// depth is affine in screen space, so a pixel's weights and depth are its
/// row start's plus a multiple of their step (a row's start: the row
/// above's plus a step down), a few multiply-adds a pixel,
/// eight pixels at once: the maps of a rotating sky are drawn every frame,
/// 64 of them.
fn rasterize(depth: &mut [f32], tile: u32, a: DVec3, b: DVec3, c: DVec3) {
    let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
    if !(area.abs() > 1e-12) {
        return;
    }
    // Floor and ceiling of non-negative values by truncation: without
    // SSE4.1 `floor` and `ceil` are library calls, four a triangle.
    let floor = |v: f64| v.max(0.0) as u32;
    let ceil = |v: f64| {
        let v = v.clamp(0.0, tile as f64);
        let t = v as u32;
        (t + u32::from((t as f64) < v)).min(tile)
    };
    let min_x = floor(a.x.min(b.x).min(c.x));
    let min_y = floor(a.y.min(b.y).min(c.y));
    let max_x = ceil(a.x.max(b.x).max(c.x));
    let max_y = ceil(a.y.max(b.y).max(c.y));
    if min_x >= max_x || min_y >= max_y {
        return;
    }
    // Along a row the barycentric weights and the depth step by constants;
    // the first row starts from the weights evaluated at its first pixel
    // centre, relative to the triangle (no large constant terms to cancel).
    let inv = 1.0 / area;
    let (ax, bx) = ((b.y - c.y) * inv, (c.y - a.y) * inv);
    let zx = ax * (a.z - c.z) + bx * (b.z - c.z);
    // The steps in f32 lanes, eight pixels at a time: the weights and
    // depth of a row's start in f64, relative to the triangle, then f32
    // from there (a row is at most a tile long, so the f32 steps are off
    // by a few 10⁻⁷ of a weight, as the GPU's rasterizer is).
    let lane = f32x8::from([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]);
    let (ax8, bx8, zx8) = (
        f32x8::splat(ax as f32),
        f32x8::splat(bx as f32),
        f32x8::splat(zx as f32),
    );
    let n = (max_x - min_x) as usize;
    // The first row's start, then a step down per row (f64: a 2048-row
    // tile's steps stay within 10⁻¹² of a weight): the rows of a map's
    // small triangles cost their f64 setup more than their pixels.
    let (x, y) = (min_x as f64 + 0.5, min_y as f64 + 0.5);
    let mut w0 = ((b.x - x) * (c.y - y) - (b.y - y) * (c.x - x)) * inv;
    let mut w1 = ((c.x - x) * (a.y - y) - (c.y - y) * (a.x - x)) * inv;
    let (ay, by) = ((c.x - b.x) * inv, (a.x - c.x) * inv);
    let zy = ay * (a.z - c.z) + by * (b.z - c.z);
    let mut z = w0 * a.z + w1 * b.z + (1.0 - w0 - w1) * c.z;
    for py in min_y..max_y {
        if py > min_y {
            (w0, w1, z) = (w0 + ay, w1 + by, z + zy);
        }
        let (w0, w1, z) = (
            f32x8::splat(w0 as f32),
            f32x8::splat(w1 as f32),
            f32x8::splat(z as f32),
        );
        let row = &mut depth[(py * tile + min_x) as usize..((py + 1) * tile) as usize];
        // Without a branch per pixel: a box's pixels in and out of the
        // triangle cost no mispredictions. The last group may reach past
        // the box (masked) but not past the tile's row.
        let mut k = 0;
        while k < n {
            let kf = f32x8::splat(k as f32) + lane;
            let (u, v) = (w0 + ax8 * kf, w1 + bx8 * kf);
            let inside = u.cmp_ge(f32x8::ZERO)
                & v.cmp_ge(f32x8::ZERO)
                & (f32x8::ONE - u - v).cmp_ge(f32x8::ZERO)
                & kf.cmp_lt(f32x8::splat(n as f32));
            let zf = z + zx8 * kf;
            let nearer = |old: f32x8| (inside & zf.cmp_lt(old)).blend(zf, old);
            match row.get_mut(k..k + 8) {
                Some(group) => {
                    let group: &mut [f32; 8] = group.try_into().expect("eight");
                    *group = nearer(f32x8::from(*group)).to_array();
                }
                None => {
                    // The tile's last pixels.
                    let end = row.len();
                    let mut old = [f32::INFINITY; 8];
                    old[..end - k].copy_from_slice(&row[k..end]);
                    row[k..end].copy_from_slice(&nearer(f32x8::from(old)).to_array()[..end - k]);
                }
            }
            k += 8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Mesh;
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

    /// A closed caster's maps drawn from the faces towards the light only
    /// are the maps of every face: two spheres, one shadowing the other,
    /// under 24 lights all round, wound outwards and inwards. An open mesh
    /// is not closed, so all its faces are drawn.
    #[test]
    fn a_closed_casters_maps_need_only_the_faces_towards_the_light() {
        use crate::scene::{Closure, shapes};
        let mut mesh = shapes::uv_sphere(48);
        let mut other = mesh.clone();
        for p in &mut other.positions {
            *p = *p * 0.6 + DVec3::new(1.8, 0.3, 0.0);
        }
        mesh.append(&other);
        let (centre, radius) = mesh.bounding_sphere();
        let caster = ShadowCaster::for_shadow_maps(&mesh, radius, 128);
        assert_eq!(caster.closure, Some(Closure::Outward));
        let lights: Vec<DirectionalLight> = crate::lighting::sh::sphere_directions(24)
            .into_iter()
            .map(|d| DirectionalLight::point(d, [1.0; 3]))
            .collect();
        let every_face = ShadowCaster {
            closure: None,
            ..caster.clone()
        };
        let inward = ShadowCaster {
            triangles: caster
                .triangles
                .iter()
                .map(|[a, b, c]| [*a, *c, *b])
                .collect(),
            closure: Some(Closure::Inward),
            ..caster.clone()
        };
        let want = ShadowMaps::render(&every_face, centre, radius, &lights, 128);
        for (what, c) in [("outward", &caster), ("inward", &inward)] {
            let got = ShadowMaps::render(c, centre, radius, &lights, 128);
            let (mut differ, mut drawn) = (0, 0);
            for (g, w) in got.maps.iter().zip(&want.maps) {
                for (a, b) in g.depth.iter().zip(w.depth.iter()) {
                    differ += usize::from(a != b);
                    drawn += usize::from(b.is_finite());
                }
            }
            assert!(drawn > 24 * 4000, "{what}: {drawn} pixels drawn");
            assert_eq!(differ, 0, "{what}: {differ} of {drawn} pixels differ");
        }
        // Culling the wrong faces would change them: the test can fail.
        let wrong = ShadowCaster {
            closure: Some(Closure::Inward),
            ..caster.clone()
        };
        let got = ShadowMaps::render(&wrong, centre, radius, &lights, 128);
        assert!(
            got.maps
                .iter()
                .zip(&want.maps)
                .any(|(g, w)| g.depth != w.depth)
        );
        assert_eq!(ShadowCaster::exact(&floor_and_wall()).closure, None);
    }

    /// The stepped rasterizer against the weights evaluated afresh at each
    /// pixel centre: the same pixels (but for centres within f32's
    /// rounding of an edge) and depths (to f32), on triangles of
    /// every size and winding, partly outside the tile, degenerate, and
    /// with vertices on pixel centres (edges through them, along rows).
    #[test]
    fn the_stepped_rasterizer_is_the_pixel_by_pixel_one() {
        fn reference(depth: &mut [f32], tile: u32, a: DVec3, b: DVec3, c: DVec3) {
            let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
            if !(area.abs() > 1e-12) {
                return;
            }
            // Every pixel centre near the triangle (beyond, no weight is ≥ 0).
            let near = |lo: f64, hi: f64| {
                (lo.floor() - 2.0).clamp(0.0, tile as f64) as u32
                    ..(hi.ceil() + 2.0).clamp(0.0, tile as f64) as u32
            };
            for py in near(a.y.min(b.y).min(c.y), a.y.max(b.y).max(c.y)) {
                for px in near(a.x.min(b.x).min(c.x), a.x.max(b.x).max(c.x)) {
                    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
                    let w0 = ((b.x - x) * (c.y - y) - (b.y - y) * (c.x - x)) / area;
                    let w1 = ((c.x - x) * (a.y - y) - (c.y - y) * (a.x - x)) / area;
                    let w2 = 1.0 - w0 - w1;
                    // Centres within rounding of an edge may go either way
                    // (the steps are f32's).
                    if w0.min(w1).min(w2) < 1e-6 {
                        continue;
                    }
                    let z = (w0 * a.z + w1 * b.z + w2 * c.z) as f32;
                    let d = &mut depth[(py * tile + px) as usize];
                    *d = d.min(z);
                }
            }
        }
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut drawn, mut covered) = (0, 0);
        for k in 0..600 {
            // A 40² tile, and small triangles far from the origin of a
            // 2048² one (large coordinates).
            let (tile, lo) = if k < 400 {
                (40u32, -5.0)
            } else {
                (2048, 2008.0)
            };
            let span = [0.5, 4.0, 20.0, 60.0][k % 4];
            let centre = DVec3::new(lo + next() * 50.0, lo + next() * 50.0, 0.0);
            let mut p =
                || centre + DVec3::new((next() - 0.5) * span, (next() - 0.5) * span, next());
            let (a, b, mut c) = (p(), p(), p());
            let (mut a, mut b) = (a, b);
            if k % 50 == 0 {
                c = a + (b - a) * 0.5; // degenerate: draws nothing
            } else if k % 5 == 3 {
                // On pixel centres: edges through centres, along rows.
                for v in [&mut a, &mut b, &mut c] {
                    (v.x, v.y) = ((v.x * 2.0).floor() * 0.5 + 0.5, v.y.floor() + 0.5);
                }
            }
            let mut got = vec![f32::INFINITY; (tile * tile) as usize];
            let mut want = got.clone();
            rasterize(&mut got, tile, a, b, c);
            reference(&mut want, tile, a, b, c);
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                if w.is_finite() {
                    assert!((g - w).abs() <= 1e-6, "triangle {k}, pixel {i}: {g} {w}");
                    covered += 1;
                } else if g.is_finite() {
                    // Only a centre within rounding of an edge.
                    let (x, y) = (
                        (i as u32 % tile) as f64 + 0.5,
                        (i as u32 / tile) as f64 + 0.5,
                    );
                    let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
                    let w0 = ((b.x - x) * (c.y - y) - (b.y - y) * (c.x - x)) / area;
                    let w1 = ((c.x - x) * (a.y - y) - (c.y - y) * (a.x - x)) / area;
                    let least = w0.min(w1).min(1.0 - w0 - w1);
                    assert!(
                        least > -1e-6 && least < 1e-6,
                        "triangle {k}, pixel {i}: {least}"
                    );
                }
            }
            drawn += usize::from(got.iter().any(|d| d.is_finite()));
        }
        assert!(
            drawn > 200 && covered > 10_000,
            "{drawn} drawn, {covered} pixels"
        );
    }

    #[test]
    fn a_wall_shadows_the_floor_behind_it_and_not_in_front() {
        let m = floor_and_wall();
        let (centre, radius) = m.bounding_sphere();
        let light = DirectionalLight::point(DVec3::new(0.0, 1.0, 1.0).normalize(), [1.0; 3]);
        let maps = ShadowMaps::render(&ShadowCaster::exact(&m), centre, radius, &[light], 256);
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
        let mesh = floor_and_wall();
        let (centre, radius) = mesh.bounding_sphere();
        let m = ShadowCaster::exact(&mesh);
        let tile = 256;
        let towards = |deg: f64| {
            let a = deg.to_radians();
            DirectionalLight::point(DVec3::new(0.0, a.cos(), a.sin()), [1.0; 3])
        };
        let lights = [towards(45.0), towards(60.0), towards(30.0)];
        let first = ShadowMaps::render(&m, centre, radius, &lights, tile);
        let (again, kept) =
            ShadowMaps::render_reusing(Some(&first), &m, None, centre, radius, &lights, tile, 0);
        assert_eq!(kept, 3);
        assert!(Arc::ptr_eq(&again.maps[0].depth, &first.maps[0].depth));
        // A tenth of a texel is 0.2 / 256 rad = 0.045°.
        let nudged = [towards(45.02), towards(61.0), towards(30.0)];
        let (next, kept) =
            ShadowMaps::render_reusing(Some(&again), &m, None, centre, radius, &nudged, tile, 0);
        assert_eq!(kept, 2);
        assert!(Arc::ptr_eq(&next.maps[0].depth, &first.maps[0].depth));
        let fresh = ShadowMaps::render(&m, centre, radius, &nudged, tile);
        assert_eq!(next.maps[1].depth, fresh.maps[1].depth);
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
        let (_, kept) =
            ShadowMaps::render_reusing(Some(&next), &m, None, centre, radius, &nudged, 128, 0);
        assert_eq!(kept, 0);
    }

    /// A dim light's map is drawn at [`dim_tile`] from the dim caster, kept
    /// while the light turns by less than a tenth of *its* texel, and
    /// redrawn at the full tile (its remembered lookups forgotten) once the
    /// light brightens past [`DIM_SHARE`] of the mean.
    #[test]
    fn a_dim_lights_map_is_kept_at_its_own_side_and_redrawn_when_it_brightens() {
        let mesh = floor_and_wall();
        let (centre, radius) = mesh.bounding_sphere();
        let (full, dim) = (ShadowCaster::exact(&mesh), ShadowCaster::exact(&mesh));
        let tile = 256;
        let towards = |deg: f64, power: f64| {
            let a = deg.to_radians();
            DirectionalLight::point(DVec3::new(0.0, a.cos(), a.sin()), [power; 3])
        };
        // Light 1 is dim (0.1 against a mean of 3.4).
        let lights = [towards(45.0, 10.0), towards(60.0, 0.1), towards(-30.0, 0.1)];
        let render = |prev: Option<&ShadowMaps>, l: &[DirectionalLight]| {
            ShadowMaps::render_reusing(prev, &full, Some(&dim), centre, radius, l, tile, 1)
        };
        let (first, _) = render(None, &lights);
        assert_eq!(first.map_tile(0), Some(tile));
        assert_eq!(first.map_tile(1), Some(dim_tile(tile)));
        // The floor point behind the wall, as light 1 sees it (remembered).
        let (p, n) = (DVec3::new(0.3, 0.0, -0.5), DVec3::Y);
        let e = first.irradiance_at_texel(0, &lights, None, p, n);
        // Turned by 0.06° (0.2 / 256 rad is 0.045°, a tenth of a full
        // texel; a tenth of a dim one is 0.09°): light 1's map is kept.
        let nudged = [lights[0], towards(60.06, 0.1), lights[2]];
        let (next, kept) = render(Some(&first), &nudged);
        assert_eq!(kept, 3);
        assert!(Arc::ptr_eq(&next.maps[1].depth, &first.maps[1].depth));
        assert_eq!(next.irradiance_at_texel(0, &nudged, None, p, n), e);
        // Brightened: light 1 is no longer dim and gets a full map.
        let bright = [lights[0], towards(60.06, 10.0), lights[2]];
        let (last, kept) = render(Some(&next), &bright);
        assert_eq!(kept, 2);
        assert_eq!(last.map_tile(1), Some(tile));
        let fresh =
            ShadowMaps::render_reusing(None, &full, Some(&dim), centre, radius, &bright, tile, 0).0;
        assert_eq!(last.maps[1].depth, fresh.maps[1].depth);
        assert_eq!(
            last.irradiance_at_texel(0, &bright, None, p, n),
            fresh.irradiance_at_texel(0, &bright, None, p, n)
        );
    }

    /// Texels taken in a batch, light by light, get what each gets alone,
    /// bit for bit: over two words of lights (70, every other one a cap,
    /// some crossing a texel's horizon), with the lookups remembered by the
    /// first pass and read by the second, on the floor behind and before
    /// the wall and on the wall itself, with and without their facets'
    /// cones; and so do maps that remember nothing, whose batches go eight
    /// texels at once (60 texels, and runs that are not a multiple of
    /// eight).
    #[test]
    fn a_batch_of_texels_sums_what_each_texel_alone_does() {
        let mesh = floor_and_wall();
        let (centre, radius) = mesh.bounding_sphere();
        let m = ShadowCaster::exact(&mesh);
        let lights: Vec<DirectionalLight> = (0..70)
            .map(|j| {
                let (a, b) = (j as f64 * 2.4, 0.2 + 1.3 * (j % 7) as f64 / 7.0);
                let d = DVec3::new(a.cos() * b.cos(), b.sin(), a.sin() * b.cos());
                let mut l = DirectionalLight::point(d, [1.0 + j as f64, 2.0, 0.5]);
                if j % 2 == 1 {
                    l.sin2_half_angle = 0.02 + 0.3 * (j % 5) as f64 / 5.0;
                }
                l
            })
            .collect();
        let texels: Vec<(DVec3, DVec3)> = (0..60)
            .map(|i| {
                let (u, v) = ((i % 10) as f64 / 9.0 - 0.5, (i / 10) as f64 / 5.0 - 0.5);
                if i % 3 == 0 {
                    (DVec3::new(u * 0.8, 0.1 + v.abs() * 0.4, 0.02), DVec3::Z)
                } else {
                    (DVec3::new(u * 0.8, 0.0, v * 1.6), DVec3::Y)
                }
            })
            .collect();
        let render = || {
            ShadowMaps::render_reusing(None, &m, None, centre, radius, &lights, 128, texels.len()).0
        };
        let (batched, alone) = (render(), render());
        // Cones: none, the mesh's own (empty: the wall stands on the
        // floor), and two that darken the lights below their facet (the
        // mesh is open: made up, as a closed mesh's facets would have
        // them), one of them freeing those within 0.6 rad of the normal.
        let mesh_cones = crate::scene::unoccluded_cones(&mesh);
        let made_up = |n: DVec3, half_angle: f64| UnoccludedCone {
            normal: n,
            half_angle,
            inside_below: true,
        };
        let cones: Vec<Option<UnoccludedCone>> = texels
            .iter()
            .enumerate()
            .map(|(i, (_, n))| match i % 4 {
                0 => None,
                1 => Some(mesh_cones[if *n == DVec3::Y { 0 } else { 2 }]),
                2 => Some(made_up(*n, 0.6)),
                _ => Some(made_up(*n, 0.0)),
            })
            .collect();
        let at: Vec<TexelAt<'_>> = texels
            .iter()
            .zip(&cones)
            .enumerate()
            .map(|(texel, ((p, n), cone))| TexelAt {
                texel,
                cone: cone.as_ref(),
                p: *p,
                n: *n,
            })
            .collect();
        let want: Vec<[f64; 3]> = at
            .iter()
            .map(|t| alone.irradiance_at_texel(t.texel, &lights, t.cone, t.p, t.n))
            .collect();
        // The cones decide some (texel, light) pairs both ways.
        let (mut freed, mut darkened) = (0, 0);
        for (t, c) in texels.iter().zip(&cones) {
            for (j, l) in lights.iter().enumerate() {
                let by_cone = alone.visibility_at_facet(j, l, c.as_ref(), t.0, t.1);
                if c.is_some_and(|c| c.frees(l.direction_world, 0.0)) {
                    assert_eq!(by_cone, 1.0);
                    freed += 1;
                } else if c.is_some_and(|c| c.darkens(l.direction_world, l.sin2_half_angle)) {
                    assert_eq!(by_cone, 0.0);
                    darkened += 1;
                }
            }
        }
        assert!(
            freed > 100 && darkened > 100,
            "{freed} freed, {darkened} darkened"
        );
        // Pairs of texel and light above the horizon, in shadow and not.
        let (mut shadowed, mut lit) = (0, 0);
        for (p, n) in &texels {
            for (j, l) in lights.iter().enumerate() {
                if n.dot(l.direction_world) > 0.0 {
                    let v = alone.visibility(j, *p, *n);
                    (shadowed, lit) =
                        (shadowed + usize::from(v == 0.0), lit + usize::from(v > 0.0));
                }
            }
        }
        assert!(
            shadowed > 100 && lit > 100,
            "{shadowed} shadowed, {lit} lit"
        );
        assert!(batched.irradiance_at_texels(&at, &lights) == want);
        // Remembered now: the same again.
        assert!(batched.irradiance_at_texels(&at, &lights) == want);
        assert!(batched.irradiance_at_texels(&at[7..9], &lights) == want[7..9]);
        // Caps across a texel's horizon: the lanes take the table's factor.
        let crossing = texels
            .iter()
            .flat_map(|(_, n)| lights.iter().map(move |l| n.dot(l.direction_world)))
            .zip(lights.iter().cycle())
            .filter(|(cos, l)| cos * cos < l.sin2_half_angle)
            .count();
        assert!(crossing > 20, "{crossing} pairs across the horizon");
        let forgetful =
            ShadowMaps::render_reusing(None, &m, None, centre, radius, &lights, 128, 0).0;
        assert!(forgetful.lookups.is_none());
        assert!(forgetful.irradiance_at_texels(&at, &lights) == want);
        for run in [1..2, 3..16, 5..60] {
            assert!(forgetful.irradiance_at_texels(&at[run.clone()], &lights) == want[run]);
        }
    }

    /// A texel's remembered lookups answer as the maps do: kept for a kept
    /// light, looked up again for a turned one (the floor point behind the
    /// wall is lit from one side and dark from the other), and the texel's
    /// irradiance equals the sum over the maps' own lookups.
    #[test]
    fn remembered_lookups_follow_the_maps_they_were_made_with() {
        let mesh = floor_and_wall();
        let (centre, radius) = mesh.bounding_sphere();
        let m = ShadowCaster::exact(&mesh);
        let towards = |deg: f64, i: f64| {
            let a = deg.to_radians();
            DirectionalLight::point(DVec3::new(0.0, a.cos(), a.sin()), [i; 3])
        };
        // Texel 0 behind the wall, texel 1 in front of it.
        let points = [DVec3::new(0.2, 0.0, -0.5), DVec3::new(0.2, 0.0, 0.5)];
        let check = |maps: &ShadowMaps, lights: &[DirectionalLight], lit: [[f64; 2]; 2]| {
            for _ in 0..2 {
                for (t, p) in points.iter().enumerate() {
                    let e = maps.irradiance_at_texel(t, lights, None, *p, DVec3::Y)[0];
                    let mut from_maps = 0.0;
                    let mut expected = 0.0;
                    for (j, l) in lights.iter().enumerate() {
                        let f = l.cosine_factor(l.direction_world.y);
                        from_maps += l.irradiance[0] * f * maps.visibility(j, *p, DVec3::Y);
                        expected += l.irradiance[0] * f * lit[j][t];
                    }
                    // The sums are f32's, as the GPU's.
                    assert!(
                        (e - from_maps).abs() <= 1e-6 * from_maps,
                        "texel {t}: {e} {from_maps}"
                    );
                    assert!(
                        (e - expected).abs() <= 1e-6 * expected,
                        "texel {t}: {e} {expected}"
                    );
                }
            }
        };
        let lights = [towards(45.0, 1.0), towards(70.0, 2.0)];
        let (first, _) =
            ShadowMaps::render_reusing(None, &m, None, centre, radius, &lights, 256, 2);
        check(&first, &lights, [[0.0, 1.0], [0.0, 1.0]]);
        let known = |maps: &ShadowMaps| {
            let l = &maps.lookups.as_ref().unwrap().1;
            l.known[0].load(Ordering::Relaxed)
        };
        assert_eq!(known(&first), 0b11);
        // Light 1 swings to the wall's other side: texel 0 is now lit; and
        // light 0 changes its intensity only, which needs no new lookup.
        let turned = [towards(45.0, 3.0), towards(-70.0, 2.0)];
        let (next, kept) =
            ShadowMaps::render_reusing(Some(&first), &m, None, centre, radius, &turned, 256, 2);
        assert_eq!(kept, 1);
        assert_eq!(known(&next), 0b01, "the turned light is forgotten");
        check(&next, &turned, [[0.0, 1.0], [1.0, 0.0]]);
        // The older set no longer reads them (its light 1 differs): texel 0
        // behind the wall stays dark to it.
        let p = points[0];
        assert_eq!(
            first.irradiance_at_texel(0, &lights, None, p, DVec3::Y),
            [0.0; 3]
        );
        // Another texel count starts afresh.
        let (other, _) =
            ShadowMaps::render_reusing(Some(&next), &m, None, centre, radius, &turned, 256, 3);
        assert_eq!(known(&other), 0);
    }

    /// Dim lights' coarser maps: under the bench's sky with a sun, most
    /// lights are dim and get a half-tile map of their own caster, the
    /// sun's get full ones; the irradiance the coarser maps move is a small
    /// share of E and of the full maps' own error against shadow rays.
    #[test]
    fn dim_lights_coarser_maps_move_a_small_share_of_the_irradiance() {
        use crate::lighting::extract::{Extractor, extract_lights};
        use crate::scene::{GeometryAtlas, RayCaster, shapes};
        let mesh = shapes::shader_ball(55_000);
        let (centre, radius) = mesh.bounding_sphere();
        let tile = 128;
        let full = ShadowCaster::for_shadow_maps(&mesh, radius, tile);
        let dim = ShadowCaster::for_shadow_maps(&mesh, radius, dim_tile(tile));
        assert!(dim.triangles.len() < full.triangles.len());
        let env = crate::cli::bench::procedural_sky(256, 0.3);
        let lights = extract_lights(&env, 64, Extractor::Inversion);
        let uniform = ShadowMaps::render(&full, centre, radius, &lights, tile);
        let (mixed, _) =
            ShadowMaps::render_reusing(None, &full, Some(&dim), centre, radius, &lights, tile, 0);
        let power = |l: &DirectionalLight| l.irradiance.iter().sum::<f64>();
        let mean = lights.iter().map(power).sum::<f64>() / lights.len() as f64;
        let mut dims = 0;
        for (j, l) in lights.iter().enumerate() {
            let want = if power(l) < DIM_SHARE * mean {
                dims += 1;
                dim_tile(tile)
            } else {
                tile
            };
            assert_eq!(mixed.map_tile(j), Some(want), "light {j}");
            assert_eq!(uniform.map_tile(j), Some(tile), "light {j}");
        }
        assert!(dims >= lights.len() / 2, "{dims} dim lights");
        let rays = RayCaster::new(&mesh);
        let atlas = GeometryAtlas::build(&mesh, 128, 128);
        let (mut total, mut moved, mut maps_error) = (0.0, 0.0, 0.0);
        for t in atlas.texels.iter().flatten() {
            let (mut u, mut m, mut r) = (0.0, 0.0, 0.0);
            for (j, l) in lights.iter().enumerate() {
                let f = l.cosine_factor(t.normal.dot(l.direction_world)) * l.irradiance[1];
                if f <= 0.0 {
                    continue;
                }
                u += f * uniform.visibility(j, t.position, t.normal);
                m += f * mixed.visibility(j, t.position, t.normal);
                if rays.visible_towards(t.position, t.normal, l.direction_world) {
                    r += f;
                }
            }
            total += u;
            moved += (m - u).abs();
            maps_error += (u - r).abs();
        }
        eprintln!(
            "{dims} of {} lights dim ({} of {} caster triangles): E moved {:.5}, the full maps against rays {:.5}",
            lights.len(),
            dim.triangles.len(),
            full.triangles.len(),
            moved / total,
            maps_error / total
        );
        // Measured: 58 of 64 dim, 920 of 1878 triangles, E moved 0.00085,
        // the full maps 0.0081 off rays.
        assert!(moved / total < 0.002, "{moved} of {total}");
        assert!(moved < 0.15 * maps_error, "{moved} against {maps_error}");
    }

    /// The simplified caster's shadow error, bounded against the maps' own:
    /// on the 55k-triangle shader ball under 48 lights all round, the
    /// share of (texel, light) pairs whose visibility the simplified
    /// caster's maps decide otherwise than the whole mesh's, against the
    /// share the whole mesh's maps decide otherwise than shadow rays (their
    /// resolution error); and the irradiance it moves.
    #[test]
    fn the_simplified_caster_adds_a_small_share_of_the_maps_own_shadow_error() {
        use crate::scene::{GeometryAtlas, RayCaster, shapes};
        let mesh = shapes::shader_ball(55_000);
        let (centre, radius) = mesh.bounding_sphere();
        let tile = 128;
        let exact = ShadowCaster::exact(&mesh);
        let simple = ShadowCaster::for_shadow_maps(&mesh, radius, tile);
        assert!(simple.triangles.len() * 4 < mesh.triangles.len());
        // Fibonacci directions over the whole sphere.
        let n = 48;
        let lights: Vec<DirectionalLight> = (0..n)
            .map(|i| {
                let z = 1.0 - (2.0 * i as f64 + 1.0) / n as f64;
                let phi = i as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                let r = (1.0 - z * z).sqrt();
                DirectionalLight::point(DVec3::new(r * phi.cos(), z, r * phi.sin()), [1.0; 3])
            })
            .collect();
        let maps_exact = ShadowMaps::render(&exact, centre, radius, &lights, tile);
        let maps_simple = ShadowMaps::render(&simple, centre, radius, &lights, tile);
        let rays = RayCaster::new(&mesh);
        let atlas = GeometryAtlas::build(&mesh, 128, 128);
        let (mut pairs, mut vs_rays, mut vs_exact) = (0usize, 0usize, 0usize);
        let (mut e_exact, mut e_moved) = (0.0, 0.0);
        for t in atlas.texels.iter().flatten() {
            let (mut ex, mut si) = (0.0, 0.0);
            for (j, l) in lights.iter().enumerate() {
                let cos = t.normal.dot(l.direction_world);
                if cos <= 0.05 {
                    continue;
                }
                pairs += 1;
                let x = maps_exact.visibility(j, t.position, t.normal);
                let s = maps_simple.visibility(j, t.position, t.normal);
                let r = rays.visible_towards(t.position, t.normal, l.direction_world);
                vs_rays += ((x > 0.0) != r) as usize;
                vs_exact += (x != s) as usize;
                ex += cos * x;
                si += cos * s;
            }
            e_exact += ex;
            e_moved += (si - ex).abs();
        }
        let share = |k: usize| k as f64 / pairs as f64;
        eprintln!(
            "caster {} of {} triangles ({:.2} mm): maps against rays {:.4}, simplified against whole {:.4}, E moved {:.4}",
            simple.triangles.len(),
            mesh.triangles.len(),
            simple.deviation_m * 1e3,
            share(vs_rays),
            share(vs_exact),
            e_moved / e_exact
        );
        // Measured: 1878 of 55200 triangles (8.8 mm); 0.0048 against
        // rays, 0.0008 added, E moved by 0.0011 (a quarter texel: 3818
        // triangles, 0.0004 added, 0.0006 moved; `CASTER_DEVIATION_TEXELS`).
        assert!(
            share(vs_exact) < 0.25 * share(vs_rays),
            "{vs_exact} {vs_rays} of {pairs}"
        );
        assert!(share(vs_exact) < 0.002, "{vs_exact} of {pairs}");
        assert!(e_moved / e_exact < 0.002, "{e_moved} of {e_exact}");
    }
}
