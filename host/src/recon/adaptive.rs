//! Modelling only what the scene requires: the cheapest rung of the
//! lighting ladder whose predicted albedo error is under a tolerance.
//!
//! The prediction is made from the scene itself, before and during the run.
//! A probe traces the object's visibility once (a 64² atlas, a 32 × 16
//! direction grid, and which texel each texel sees of the object). For an
//! environment it then computes, at a sample of texels, the irradiance each
//! rung would use and the exact one (the whole map with visibility and
//! three bounces from the current albedo guess). A rung that gets E wrong by a
//! factor k turns ρ into min(1, ρ/k), so its predicted error is
//! mean |min(1, ρ·E_exact/E_rung) − ρ| over the texels where it would give
//! an estimate. This counts only the lighting model's error: observation
//! noise and texturing errors come on top, the same for every rung.
//!
//! The features the issue names are reported with every choice:
//! convexity (no self-shadowing: visibility terms predict no gain), the
//! environment's SH9 residual, the sun's share of the light, and how much of
//! the light is reflected from the object itself at the current albedo.

use super::cpu::irradiance::{irradiance as traced_irradiance, unshadowed};
use super::cpu::shadowmap::ShadowMaps;
use super::prepare::Setup;
use super::{LightingModel, Reconstruction, Settings};
use crate::image::RgbaImage;
use crate::lighting::sh::{Sh9, sh9_residual};
use crate::lighting::transfer::{Interreflection, Transfer};
use crate::lighting::{Environment, envmap::luminance, extract_lights, sun::split_sun};
use crate::scene::{GeometryAtlas, Mesh, RayCaster};
use serde::{Deserialize, Serialize};

/// Probe atlas side, direction grid width and sample size: a second or
/// two of tracing once per mesh, milliseconds per analysis.
const PROBE_ATLAS: u32 = 64;
const PROBE_GRID: u32 = 32;
const PROBE_BOUNCE_GRID: u32 = 16;
const PROBE_SAMPLES: usize = 384;

/// Width of the map the per-texel prediction's reference light is
/// integrated at (see [`SceneProbe::texel_ratios`]).
pub const REFERENCE_WIDTH: u32 = 128;

/// Meshes up to this many face × vertex pairs get the exact convexity test;
/// larger ones are judged by whether any probe texel sees the object.
const EXACT_CONVEXITY_PAIRS: usize = 50_000_000;

/// The lighting-model knobs a choice sets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Rung {
    pub model: LightingModel,
    pub bounces: u32,
}

impl std::fmt::Display for Rung {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.bounces {
            0 => write!(f, "{}", self.model),
            b => write!(
                f,
                "{} + {b} bounce{}",
                self.model,
                if b > 1 { "s" } else { "" }
            ),
        }
    }
}

/// What the scene is like, as far as the choice is concerned.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SceneFeatures {
    /// Every vertex behind or on every face's plane (or, for big meshes,
    /// no probe texel sees the object).
    pub convex: bool,
    /// Share of the unshadowed irradiance the object blocks from itself.
    pub self_occlusion: f64,
    /// SH9's relative irradiance error for this environment.
    pub sh9_residual: f64,
    /// The sun's share of the environment's luminous power.
    pub sun_fraction: f64,
    /// Indirect over direct irradiance at the current albedo (one bounce).
    pub interreflection_fraction: f64,
    /// The albedo the prediction assumes (0.5 before an estimate exists).
    pub albedo: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    pub rung: Rung,
    /// Predicted mean |Δρ| from the lighting model alone.
    pub error: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Analysis {
    pub features: SceneFeatures,
    pub predictions: Vec<Prediction>,
}

/// Visibility of the object, traced once per mesh.
#[derive(Debug)]
pub struct SceneProbe {
    mesh: Mesh,
    caster: RayCaster,
    atlas: GeometryAtlas,
    transfer: Transfer,
    interreflection: Interreflection,
    sample: Vec<u32>,
    convex: bool,
    centre: glam::DVec3,
    radius: f64,
    /// Per facet (the shadow-map rung's lookups, as the backends do them).
    cones: Vec<crate::scene::UnoccludedCone>,
    /// The shadow maps' simplified caster, by tile size (as the CPU's).
    shadow_casters: std::sync::Mutex<Vec<(u32, std::sync::Arc<crate::scene::ShadowCaster>)>>,
}

/// Exact convexity: no vertex in front of any face's plane (beyond a
/// relative tolerance); None where the mesh is too big to test this way.
fn exactly_convex(mesh: &Mesh) -> Option<bool> {
    if mesh.triangles.len().saturating_mul(mesh.positions.len()) > EXACT_CONVEXITY_PAIRS {
        return None;
    }
    let (_, radius) = mesh.bounding_sphere();
    let tol = 1e-6 * radius.max(f64::MIN_POSITIVE);
    use rayon::prelude::*;
    Some((0..mesh.triangles.len()).into_par_iter().all(|t| {
        let Some(n) = mesh.face_normal(t) else {
            return true;
        };
        let p = mesh.positions[mesh.triangles[t][0] as usize];
        mesh.positions.iter().all(|v| (*v - p).dot(n) <= tol)
    }))
}

impl SceneProbe {
    pub fn new(mesh: &Mesh) -> Self {
        let caster = RayCaster::new(mesh);
        let atlas = GeometryAtlas::build(mesh, PROBE_ATLAS, PROBE_ATLAS);
        let transfer = Transfer::trace(&atlas, &caster, PROBE_GRID);
        let interreflection = Interreflection::trace(&atlas, &caster, mesh, PROBE_BOUNCE_GRID);
        let covered = atlas.covered_indices();
        let stride = covered.len().div_ceil(PROBE_SAMPLES).max(1);
        let sample = covered.iter().step_by(stride).copied().collect();
        let convex = exactly_convex(mesh).unwrap_or(interreflection.entry_count() == 0);
        let (centre, radius) = mesh.bounding_sphere();
        Self {
            mesh: mesh.clone(),
            caster,
            atlas,
            transfer,
            interreflection,
            sample,
            convex,
            centre,
            radius,
            cones: crate::scene::unoccluded_cones(mesh),
            shadow_casters: std::sync::Mutex::default(),
        }
    }

    /// The caster the CPU's shadow maps of `tile`² draw (made once a size).
    fn shadow_caster(&self, tile: u32) -> std::sync::Arc<crate::scene::ShadowCaster> {
        let mut made = self
            .shadow_casters
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((_, c)) = made.iter().find(|(t, _)| *t == tile) {
            return c.clone();
        }
        let c = std::sync::Arc::new(crate::scene::ShadowCaster::for_shadow_maps(
            &self.mesh,
            self.radius,
            tile,
        ));
        made.push((tile, c.clone()));
        c
    }

    pub fn convex(&self) -> bool {
        self.convex
    }

    /// Predicted errors of `rungs` under `env`, for an object of albedo
    /// `albedo` (a scalar: the luminance of the current mean estimate).
    pub fn analyse(
        &self,
        env: &Environment,
        settings: &Settings,
        albedo: f64,
        rungs: &[Rung],
    ) -> Analysis {
        let albedo = albedo.clamp(0.02, 1.0);
        let lit = self.light(env, settings, albedo, rungs);
        let tr = &self.transfer;
        let y = luminance;
        let reject = settings.reflectance.reject_above;
        let predictions = rungs
            .iter()
            .map(|&rung| {
                let (mut sum, mut n) = (0.0, 0usize);
                for &i in &self.sample {
                    let Some(k) = lit.ratio(self, rung, i) else {
                        continue;
                    };
                    let rho = albedo * k;
                    if rho > reject {
                        continue;
                    }
                    sum += (rho.min(1.0) - albedo).abs();
                    n += 1;
                }
                Prediction {
                    rung,
                    error: if n > 0 { sum / n as f64 } else { albedo },
                }
            })
            .collect();

        let unshadowed_total: f64 = self
            .sample
            .iter()
            .map(|&i| {
                let t = self.texel(i);
                lit.weights
                    .iter()
                    .enumerate()
                    .map(|(k, w)| {
                        let d = envmap_direction(tr, k);
                        luminance(*w) * t.normal.dot(d).max(0.0)
                    })
                    .sum::<f64>()
            })
            .sum();
        let direct_total: f64 = self.sample.iter().map(|&i| y(lit.direct[i as usize])).sum();
        let one_total: f64 = self.sample.iter().map(|&i| y(lit.one[i as usize])).sum();
        let features = SceneFeatures {
            convex: self.convex,
            self_occlusion: if unshadowed_total > 0.0 {
                (1.0 - direct_total / unshadowed_total).max(0.0)
            } else {
                0.0
            },
            sh9_residual: sh9_residual(env),
            sun_fraction: lit.sun.as_ref().map_or(0.0, |s| s.fraction),
            interreflection_fraction: if direct_total > 0.0 {
                one_total / direct_total - 1.0
            } else {
                0.0
            },
            albedo,
        };
        Analysis {
            features,
            predictions,
        }
    }

    /// Per probe texel (row-major over [`Self::atlas`], None where not
    /// covered or where the rung's E is under the ratio's floor): the
    /// factor k = E_exact/E_rung by which `rung` scales ρ under `env`
    /// (ρ_t = k·ρ). The same prediction as [`Self::analyse`], at every
    /// covered texel instead of a sample: the per-texel lighting term of the
    /// uncertainty (`recon::uncertainty`). Here the exact light is also
    /// corrected for the probe grid's own quadrature error: at each texel,
    /// by the unshadowed irradiance from the map at up to
    /// [`REFERENCE_WIDTH`] over the same from the probe grid (on a plane
    /// lit by a sharp sky, the 32-wide grid alone is off by about as much
    /// as the cheap rungs are).
    pub fn texel_ratios(
        &self,
        env: &Environment,
        settings: &Settings,
        albedo: f64,
        rung: Rung,
    ) -> Vec<Option<f64>> {
        use rayon::prelude::*;
        let albedo = albedo.clamp(0.02, 1.0);
        let lit = self.light(env, settings, albedo, &[rung]);
        let tr = &self.transfer;
        let texels = tr.texels();
        let normals: Vec<glam::DVec3> = texels.iter().map(|&i| self.texel(i).normal).collect();
        let fine = crate::lighting::sh::unshadowed_irradiance(env, &normals, REFERENCE_WIDTH);
        let dirs: Vec<(glam::DVec3, f64)> = lit
            .weights
            .iter()
            .enumerate()
            .map(|(k, w)| (envmap_direction(tr, k), luminance(*w)))
            .collect();
        // The environment rung integrates its own grid: its reference is
        // corrected from that grid's quadrature instead of the probe's.
        let own_grid = (rung.model == LightingModel::Environment).then(|| {
            crate::lighting::sh::unshadowed_irradiance(env, &normals, settings.env_grid.max(4))
        });
        let ratios: Vec<Option<f64>> = texels
            .par_iter()
            .enumerate()
            .zip(normals.par_iter().zip(fine.par_iter()))
            .map(|((k, &i), (n, f))| {
                let coarse: f64 = match &own_grid {
                    Some(g) => luminance(g[k]),
                    None => dirs.iter().map(|(d, w)| w * n.dot(*d).max(0.0)).sum(),
                };
                let q = if coarse > 0.0 {
                    luminance(*f) / coarse
                } else {
                    1.0
                };
                lit.ratio(self, rung, i).map(|k| k * q)
            })
            .collect();
        let mut out = vec![None; self.atlas.texels.len()];
        for (&i, r) in texels.iter().zip(ratios) {
            out[i as usize] = r;
        }
        out
    }

    /// The probe's geometry atlas (its texels are [`Self::texel_ratios`]'s).
    pub fn atlas(&self) -> &GeometryAtlas {
        &self.atlas
    }

    fn texel(&self, i: u32) -> crate::scene::atlas::TexelGeometry {
        self.atlas.texels[i as usize].expect("covered")
    }

    /// What every rung and the exact light need of `env`, once per analysis.
    fn light(&self, env: &Environment, settings: &Settings, albedo: f64, rungs: &[Rung]) -> Lit {
        let tr = &self.transfer;
        let weights = tr.grid_light(&tr.grid_radiance(env));
        let n_atlas = self.atlas.texels.len();
        // Exact direct light at every probe texel, then three bounces.
        let mut direct = vec![[0.0; 3]; n_atlas];
        for &i in tr.texels() {
            let row = tr.row(i as usize).expect("traced");
            direct[i as usize] = tr.texel_irradiance(row, &weights);
        }
        let bounce = |e: &[[f64; 3]]| -> Vec<[f64; 3]> {
            let radiosity: Vec<[f64; 3]> = e
                .iter()
                .map(|v| v.map(|x| albedo * x / std::f64::consts::PI))
                .collect();
            let ind = self.interreflection.irradiance(&radiosity);
            direct
                .iter()
                .zip(ind)
                .map(|(d, i)| [0, 1, 2].map(|c| d[c] + i[c]))
                .collect()
        };
        let one = bounce(&direct);
        let two = bounce(&one);
        let three = bounce(&two);
        let lights = if rungs.iter().any(|r| r.model.uses_lights()) {
            extract_lights(env, settings.lights, settings.extractor)
        } else {
            Vec::new()
        };
        let maps = rungs
            .iter()
            .any(|r| r.model == LightingModel::ShadowMaps)
            .then(|| {
                ShadowMaps::render(
                    &self.shadow_caster(settings.shadow_tile),
                    self.centre,
                    self.radius,
                    &lights,
                    settings.shadow_tile,
                )
            });
        let sun = split_sun(env);
        let max_e: f64 = weights.weights.iter().map(|w| luminance(*w)).sum();
        Lit {
            sh: Sh9::project(env),
            sun_sky: sun.as_ref().map(|s| Sh9::project(&s.sky)),
            sun,
            lights,
            maps,
            floor: max_e * settings.reflectance.min_irradiance_fraction,
            weights: weights.weights,
            direct,
            one,
            two,
            three,
        }
    }
}

/// One environment as every rung and the exact reference light the probe.
struct Lit {
    weights: Vec<[f64; 3]>,
    /// Exact direct irradiance per probe texel, then with 1, 2, 3 bounces.
    direct: Vec<[f64; 3]>,
    one: Vec<[f64; 3]>,
    two: Vec<[f64; 3]>,
    three: Vec<[f64; 3]>,
    lights: Vec<crate::lighting::DirectionalLight>,
    maps: Option<ShadowMaps>,
    sh: Sh9,
    sun: Option<crate::lighting::sun::Sun>,
    sun_sky: Option<Sh9>,
    /// The ratio's "E too small" floor.
    floor: f64,
}

impl Lit {
    /// The rung's direct irradiance (luminance) at probe texel `i`.
    fn model_direct(&self, probe: &SceneProbe, model: LightingModel, i: u32) -> f64 {
        let t = probe.texel(i);
        let y = luminance;
        match model {
            LightingModel::Sh9 => y(self.sh.irradiance(t.normal)),
            LightingModel::SunSh9 => match (&self.sun, &self.sun_sky) {
                (Some(s), Some(sky)) => {
                    y(sky.irradiance(t.normal))
                        + y(traced_irradiance(
                            &probe.caster,
                            &t,
                            std::slice::from_ref(&s.light),
                        ))
                }
                _ => 0.0,
            },
            LightingModel::Lights => y(unshadowed(&t, &self.lights)),
            LightingModel::ShadowMaps => {
                let maps = self.maps.as_ref().expect("rendered");
                self.lights
                    .iter()
                    .enumerate()
                    .map(|(j, l)| {
                        let f = l.cosine_factor(t.normal.dot(l.direction_world));
                        if f <= 0.0 {
                            0.0
                        } else {
                            luminance(l.irradiance)
                                * f
                                * maps.visibility_at_facet(
                                    j,
                                    l,
                                    probe.cones.get(t.triangle as usize),
                                    t.position,
                                    t.normal,
                                )
                        }
                    })
                    .sum()
            }
            LightingModel::RayTraced => y(traced_irradiance(&probe.caster, &t, &self.lights)),
            LightingModel::Environment => y(self.direct[i as usize]),
        }
    }

    /// E_exact/E_rung at probe texel `i` (None: E_rung under the floor).
    fn ratio(&self, probe: &SceneProbe, rung: Rung, i: u32) -> Option<f64> {
        let y = luminance;
        let i_ = i as usize;
        let exact = y(self.three[i_]);
        // Bounces add what they would add to the exact direct light.
        let bounced = match rung.bounces {
            0 => self.direct[i_],
            1 => self.one[i_],
            2 => self.two[i_],
            _ => self.three[i_],
        };
        let added = y(bounced) - y(self.direct[i_]);
        let e = self.model_direct(probe, rung.model, i) + added;
        (e > self.floor).then(|| exact / e)
    }
}

fn envmap_direction(tr: &Transfer, k: usize) -> glam::DVec3 {
    let (w, h) = (tr.width, tr.height);
    rhocap_shared::envmap::texel_direction(k as u32 % w, k as u32 / w, w, h)
}

/// A rung a backend can run, with its relative cost per frame (from the
/// trade table's measurements: only the order matters).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    pub rung: Rung,
    pub cost: f64,
}

/// The choice and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Choice {
    pub rung: Rung,
    pub predicted_error: f64,
    pub tolerance: f64,
    pub reason: String,
}

/// The cheapest candidate predicted within `tolerance`; if none is, the one
/// with the smallest predicted error.
pub fn choose(analysis: &Analysis, candidates: &[Candidate], tolerance: f64) -> Option<Choice> {
    let predicted = |r: Rung| {
        analysis
            .predictions
            .iter()
            .find(|p| p.rung == r)
            .map(|p| p.error)
    };
    let mut by_cost: Vec<(Candidate, f64)> = candidates
        .iter()
        .filter_map(|c| predicted(c.rung).map(|e| (*c, e)))
        .collect();
    by_cost.sort_by(|a, b| a.0.cost.total_cmp(&b.0.cost));
    let f = &analysis.features;
    let why = format!(
        "{}; self-occlusion {:.1}%, SH9 residual {:.1}%, sun {:.0}% of the light, interreflection {:.1}% at albedo {:.2}",
        if f.convex {
            "convex mesh"
        } else {
            "concave mesh"
        },
        100.0 * f.self_occlusion,
        100.0 * f.sh9_residual,
        100.0 * f.sun_fraction,
        100.0 * f.interreflection_fraction,
        f.albedo
    );
    if let Some((c, e)) = by_cost.iter().find(|(_, e)| *e <= tolerance) {
        let mut cheaper: Vec<String> = Vec::new();
        for (o, e) in by_cost.iter().take_while(|(o, _)| o.rung != c.rung) {
            let s = format!("{} {:.3}", o.rung, e);
            if !cheaper.contains(&s) {
                cheaper.push(s);
            }
        }
        return Some(Choice {
            rung: c.rung,
            predicted_error: *e,
            tolerance,
            reason: format!(
                "cheapest rung predicted within {tolerance}: {} at {e:.3}{}; {why}",
                c.rung,
                if cheaper.is_empty() {
                    String::new()
                } else {
                    format!(" (cheaper ones predicted: {})", cheaper.join(", "))
                }
            ),
        });
    }
    let (c, e) = by_cost.iter().min_by(|a, b| a.1.total_cmp(&b.1)).copied()?;
    Some(Choice {
        rung: c.rung,
        predicted_error: e,
        tolerance,
        reason: format!(
            "no rung is predicted within {tolerance}; the most accurate available, {} at {e:.3}; {why}",
            c.rung
        ),
    })
}

/// The rung frames are fused under while a dearer one's visibility is
/// traced (`recon::prepare`): of SH9 and the sun + SH9, the cheaper one
/// predicted within `tolerance`, else the more accurate; sun + SH9
/// without an analysis (a sun's shadow is SH9's largest error). Both cost
/// little per frame, which leaves the cores to the tracing.
pub fn interim_rung(analysis: Option<&Analysis>, tolerance: f64) -> Rung {
    let cands: Vec<Candidate> = [LightingModel::Sh9, LightingModel::SunSh9]
        .into_iter()
        .enumerate()
        .map(|(k, model)| Candidate {
            rung: Rung { model, bounces: 0 },
            cost: k as f64,
        })
        .collect();
    analysis
        .and_then(|a| choose(a, &cands, tolerance))
        .map_or(cands[1].rung, |c| c.rung)
}

/// Which GPU the GPU backend's rungs would run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GpuKind {
    None,
    /// A hardware GPU: every GPU rung is cheaper than every CPU rung.
    Hardware,
    /// A software rasterizer (lavapipe): measured no faster than the CPU
    /// backend rung for rung (docs/tradeoff), so ranked just after the
    /// CPU's same rung.
    Software,
}

/// The rungs of the CPU and the GPU backends and their relative cost: the
/// ladder's order within a backend, the backends ranked by `gpu`.
pub fn candidates_for(gpu: GpuKind, cpu: bool) -> Vec<(bool, Candidate)> {
    let mut out = Vec::new();
    let bases = [
        (
            true,
            match gpu {
                GpuKind::None => None,
                GpuKind::Hardware => Some(0.0),
                GpuKind::Software => Some(10.5),
            },
        ),
        (false, cpu.then_some(10.0)),
    ];
    for (on_gpu, base) in bases {
        let Some(base) = base else { continue };
        let rungs = LightingModel::LADDER
            .into_iter()
            .map(|model| Rung { model, bounces: 0 })
            .chain((1..=2).map(|bounces| Rung {
                model: LightingModel::Environment,
                bounces,
            }));
        for (k, rung) in rungs.enumerate() {
            out.push((
                on_gpu,
                Candidate {
                    rung,
                    cost: base + k as f64,
                },
            ));
        }
    }
    out
}

/// [`candidates_for`] with a hardware GPU where `gpu`.
pub fn candidates(gpu: bool, cpu: bool) -> Vec<(bool, Candidate)> {
    candidates_for(
        if gpu {
            GpuKind::Hardware
        } else {
            GpuKind::None
        },
        cpu,
    )
}

/// The distinct rungs among `candidates`, in order.
pub fn unique_rungs(candidates: &[(bool, Candidate)]) -> Vec<Rung> {
    let mut out: Vec<Rung> = Vec::new();
    for (_, c) in candidates {
        if !out.contains(&c.rung) {
            out.push(c.rung);
        }
    }
    out
}

/// Whether the light changed enough to choose again: what a diffuse
/// surface sees (the SH9 band energies, which do not change when the map
/// turns) moved by more than 25 %, or the sun's share by more than 0.2, or
/// a sun with at least a fifth of the light moved by more than 20° (its
/// shadows move).
#[derive(Clone, Debug)]
pub struct LightSignature {
    bands: [f64; 3],
    sun_fraction: f64,
    sun_direction: glam::DVec3,
}

impl LightSignature {
    pub fn of(env: &Environment) -> Self {
        let sh = Sh9::project(env).coefficients;
        let mut bands = [0.0; 3];
        for (k, c) in sh.iter().enumerate() {
            let band = match k {
                0 => 0,
                1..=3 => 1,
                _ => 2,
            };
            bands[band] += luminance(*c).powi(2);
        }
        let sun = split_sun(env);
        Self {
            bands: bands.map(f64::sqrt),
            sun_fraction: sun.as_ref().map_or(0.0, |s| s.fraction),
            sun_direction: sun.map_or(glam::DVec3::ZERO, |s| s.light.direction_world),
        }
    }

    pub fn changed_from(&self, earlier: &LightSignature) -> bool {
        let scale = earlier.bands[0].max(f64::MIN_POSITIVE);
        let bands = (0..3).any(|l| (self.bands[l] - earlier.bands[l]).abs() > 0.25 * scale);
        let sunny = self.sun_fraction.min(earlier.sun_fraction) > 0.2;
        let sun_moved =
            sunny && self.sun_direction.dot(earlier.sun_direction) < 20f64.to_radians().cos();
        bands || (self.sun_fraction - earlier.sun_fraction).abs() > 0.2 || sun_moved
    }
}

/// Frames after which the estimate's mean albedo replaces the prior in the
/// prediction (interreflection grows with albedo).
pub const MATURE_FRAMES: usize = 8;

/// One decision of the [`Controller`]: the choice, the analysis behind it,
/// and on which backend its rung runs.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// The frame from which on it applies.
    pub frame: usize,
    /// The chosen rung runs on the GPU backend (else the CPU's).
    pub on_gpu: bool,
    pub choice: Choice,
    pub analysis: Analysis,
    /// Whether this decision changed the model (false: the light changed
    /// or the estimate matured, and the model in use still fits).
    pub switched: bool,
    /// Why the choice was made again (first frame, light, estimate).
    pub trigger: String,
    /// The estimate's uncertainty floor when a dearer rung was weighed
    /// against the one in use ([`hold_within_floor`]).
    pub uncertainty_floor: Option<f64>,
}

/// The default of `Settings::floor_share`: a dearer rung is not switched
/// to while the rung in use is predicted under this share of the
/// estimate's uncertainty floor. In quadrature its
/// error adds at most √(1 + 0.5²) − 1 ≈ 12 % to the floor, less than a new
/// setup and dearer frames are worth.
pub const FLOOR_SHARE: f64 = 0.5;

/// The rung in use, `current`, kept instead of the dearer `choice` when its
/// predicted error is under `share` of `floor`, the estimate's
/// median σ without the lighting term (noise and resolution, which no rung
/// takes off): a better model would not show in the result. None when the
/// current rung's error is not that small (or not predicted).
///
/// Only ever holds: the floor never makes the choice descend, since the
/// frames fused under a cheaper rung keep its bias, and the floor falls as
/// frames are fused, which would bring the dearer rung (and its setup)
/// back.
pub fn hold_within_floor(
    analysis: &Analysis,
    choice: &Choice,
    current: Rung,
    floor: f64,
    share: f64,
) -> Option<Choice> {
    let error = analysis
        .predictions
        .iter()
        .find(|p| p.rung == current)?
        .error;
    (floor.is_finite() && error <= share * floor).then(|| Choice {
        rung: current,
        predicted_error: error,
        tolerance: choice.tolerance,
        reason: format!(
            "kept {current} (predicted {error:.3}): under {share} of the estimate's uncertainty floor {floor:.3} (median σ without the lighting term), so {} (predicted {:.3}) would not show; {}",
            choice.rung, choice.predicted_error, choice.reason
        ),
    })
}

/// The adaptive lighting choice over a run: the first decision, made from
/// the first usable frame's light before the backend exists
/// ([`Self::bootstrap`]), and the decisions made again when the light
/// changes or the estimate matures ([`Self::revisit`]).
#[derive(Debug)]
pub struct Controller {
    probe: SceneProbe,
    candidates: Vec<(bool, Candidate)>,
    tolerance: f64,
    signature: LightSignature,
    albedo: f64,
    matured: bool,
    /// Settings::budget_millis: a rung measured over it is not chosen.
    budget_millis: Option<f64>,
    /// What each rung measured per frame on this machine, this run.
    costs: Vec<RungCost>,
    /// The rung the last timed frame ran (its first frame is not timed:
    /// a switch's one-off work falls on it).
    last_timed: Option<(bool, Rung)>,
}

/// Frames a rung is timed over before its cost can rule it out.
pub const BUDGET_FRAMES: usize = 2;

/// A rung's measured cost per frame (reconstruction only), over the frames
/// it ran after the first.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RungCost {
    pub on_gpu: bool,
    pub rung: Rung,
    pub frames: usize,
    pub mean_millis: f64,
}

impl Controller {
    /// Probes `mesh` and chooses among the rungs of the GPU (`gpu`) and,
    /// where `cpu_allowed`, the CPU backend for the light of `env`; a
    /// choice is written into `settings` (lighting model and bounces).
    pub fn bootstrap(
        mesh: &Mesh,
        env: &Environment,
        settings: &mut Settings,
        frame: usize,
        gpu: GpuKind,
        cpu_allowed: bool,
        tolerance: f64,
    ) -> (Self, Option<Decision>) {
        let mut controller = Self {
            probe: SceneProbe::new(mesh),
            candidates: candidates_for(gpu, cpu_allowed),
            tolerance,
            signature: LightSignature::of(env),
            albedo: 0.5,
            matured: false,
            budget_millis: settings.budget_millis,
            costs: Vec::new(),
            last_timed: None,
        };
        let decision = controller.decide(env, settings, frame, None).map(|mut d| {
            d.trigger = "first frame".into();
            settings.lighting = Some(d.choice.rung.model);
            settings.bounces = d.choice.rung.bounces;
            tracing::info!("lighting: {} ({})", d.choice.rung.model, d.choice.reason);
            d
        });
        (controller, decision)
    }

    /// Before frame `frame` (after `frames_read` fused ones): chooses again
    /// when the light changed, and once the estimate's own albedo can
    /// replace the prior. Only the rungs of the backend in use (`on_gpu`):
    /// the run does not move between backends. A new rung is set on
    /// `backend` through `setup` (which may trace it in the background
    /// first) and in `settings`.
    #[allow(clippy::too_many_arguments)]
    pub fn revisit(
        &mut self,
        env: &Environment,
        settings: &mut Settings,
        frame: usize,
        frames_read: usize,
        on_gpu: bool,
        backend: &mut dyn Reconstruction,
        setup: &mut Setup,
    ) -> Option<Decision> {
        let mature = !self.matured && frames_read == MATURE_FRAMES;
        if mature {
            self.matured = true;
            if let Some(m) = mean_albedo(&backend.atlases().albedo) {
                self.albedo = m;
            }
        }
        let changed = LightSignature::of(env).changed_from(&self.signature);
        if !(mature || changed) {
            return None;
        }
        // A rung being traced for counts as the one in use.
        let current = setup.pending().unwrap_or(Rung {
            model: backend.lighting(),
            bounces: settings.bounces,
        });
        let mut d = self.decide(env, settings, frame, Some(on_gpu))?;
        if let (Some(dearer), Some(now)) =
            (self.cost(on_gpu, d.choice.rung), self.cost(on_gpu, current))
            && dearer > now
        {
            d.uncertainty_floor = backend.uncertainty_floor();
            if let Some(kept) = d.uncertainty_floor.and_then(|f| {
                hold_within_floor(&d.analysis, &d.choice, current, f, settings.floor_share)
            }) {
                d.choice = kept;
            }
        }
        d.trigger = if changed {
            "the light changed".into()
        } else {
            format!(
                "the estimate's mean albedo ({:.2}) replaces the prior",
                self.albedo
            )
        };
        Self::apply(&mut d, current, settings, frames_read, backend, setup);
        Some(d)
    }

    /// Switches `backend` (through `setup`) and `settings` to `d`'s rung
    /// where it is not `current`.
    fn apply(
        d: &mut Decision,
        current: Rung,
        settings: &mut Settings,
        frames_read: usize,
        backend: &mut dyn Reconstruction,
        setup: &mut Setup,
    ) {
        let rung = d.choice.rung;
        d.switched = rung != current;
        if !d.switched {
            return;
        }
        match setup.set_lighting(backend, rung, frames_read) {
            Ok(()) => {
                settings.lighting = Some(rung.model);
                settings.bounces = rung.bounces;
                tracing::info!(
                    "frame {}: lighting now {} ({})",
                    d.frame,
                    rung.model,
                    d.choice.reason
                );
            }
            Err(e) => {
                tracing::warn!("{e}");
                d.switched = false;
            }
        }
    }

    /// After a frame fused under `rung` (on the GPU backend where
    /// `on_gpu`) took `millis` to reconstruct: with a budget, once the
    /// rung has measured over it, chooses again among the rungs not
    /// measured over it, and switches (re-lit, so nothing fused is lost).
    #[allow(clippy::too_many_arguments)]
    pub fn timed(
        &mut self,
        (rung, on_gpu, millis): (Rung, bool, f64),
        env: &Environment,
        settings: &mut Settings,
        frame: usize,
        frames_read: usize,
        backend: &mut dyn Reconstruction,
        setup: &mut Setup,
    ) -> Option<Decision> {
        let first = self.last_timed != Some((on_gpu, rung));
        self.last_timed = Some((on_gpu, rung));
        if first || !millis.is_finite() {
            return None;
        }
        let cost = match self
            .costs
            .iter_mut()
            .find(|c| c.on_gpu == on_gpu && c.rung == rung)
        {
            Some(c) => c,
            None => {
                self.costs.push(RungCost {
                    on_gpu,
                    rung,
                    frames: 0,
                    mean_millis: 0.0,
                });
                self.costs.last_mut().expect("pushed")
            }
        };
        cost.frames += 1;
        cost.mean_millis += (millis - cost.mean_millis) / cost.frames as f64;
        let (measured, budget) = (cost.mean_millis, self.budget_millis?);
        if !self.over_budget(on_gpu, rung) || setup.pending().is_some() {
            return None;
        }
        let mut d = self.decide(env, settings, frame, Some(on_gpu))?;
        d.trigger = format!(
            "{rung} measured {measured:.1} ms per frame, over the budget of {budget:.1} ms"
        );
        Self::apply(&mut d, rung, settings, frames_read, backend, setup);
        Some(d)
    }

    /// What each rung measured per frame so far.
    pub fn costs(&self) -> &[RungCost] {
        &self.costs
    }

    /// Whether `rung` has measured over the budget (never without one).
    fn over_budget(&self, on_gpu: bool, rung: Rung) -> bool {
        let Some(budget) = self.budget_millis else {
            return false;
        };
        self.costs.iter().any(|c| {
            c.on_gpu == on_gpu
                && c.rung == rung
                && c.frames >= BUDGET_FRAMES
                && c.mean_millis > budget
        })
    }

    /// The relative cost of `rung` on the GPU (`on_gpu`) or the CPU backend.
    fn cost(&self, on_gpu: bool, rung: Rung) -> Option<f64> {
        self.candidates
            .iter()
            .find(|(g, c)| *g == on_gpu && c.rung == rung)
            .map(|(_, c)| c.cost)
    }

    /// The choice among the candidates (those of one backend where `only`
    /// says which: true the GPU's) under `env`; the light it was made
    /// under becomes the one a change is measured from.
    fn decide(
        &mut self,
        env: &Environment,
        settings: &Settings,
        frame: usize,
        only: Option<bool>,
    ) -> Option<Decision> {
        let mut cands: Vec<_> = self
            .candidates
            .iter()
            .filter(|(gpu, _)| only.is_none_or(|g| g == *gpu))
            .copied()
            .collect();
        // Rungs measured over the budget are out; the cheapest stays when
        // every one is (the budget cannot be met, the run goes on).
        let within: Vec<_> = cands
            .iter()
            .filter(|(gpu, c)| !self.over_budget(*gpu, c.rung))
            .copied()
            .collect();
        if within.is_empty() {
            cands.sort_by(|a, b| a.1.cost.total_cmp(&b.1.cost));
            cands.truncate(1);
        } else {
            cands = within;
        }
        let analysis = self
            .probe
            .analyse(env, settings, self.albedo, &unique_rungs(&cands));
        let plain: Vec<_> = cands.iter().map(|(_, c)| *c).collect();
        let choice = choose(&analysis, &plain, self.tolerance)?;
        let on_gpu = cands
            .iter()
            .filter(|(_, c)| c.rung == choice.rung)
            .min_by(|a, b| a.1.cost.total_cmp(&b.1.cost))
            .is_some_and(|(g, _)| *g);
        self.signature = LightSignature::of(env);
        Some(Decision {
            frame,
            on_gpu,
            choice,
            analysis,
            switched: true,
            trigger: String::new(),
            uncertainty_floor: None,
        })
    }
}

/// Mean luminance of the estimated texels (None before any).
fn mean_albedo(atlas: &RgbaImage) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for p in atlas.pixels.iter().filter(|p| p[3] > 0.0) {
        sum += luminance([p[0] as f64, p[1] as f64, p[2] as f64]);
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::RgbImage;
    use crate::scene::shapes::uv_sphere;
    use glam::{DMat3, DVec2, DVec3};
    use std::sync::Arc;

    fn sky(sun: Option<DVec3>) -> Environment {
        let (w, h) = (128, 64);
        let img = RgbImage::from_fn(w, h, |c, r| {
            let d = rhocap_shared::envmap::texel_direction(c, r, w, h);
            match sun {
                Some(s) if d.dot(s) > 0.998 => [3e4; 3],
                _ => [(0.3 + 0.7 * d.y.max(0.0)) as f32; 3],
            }
        });
        Environment::new(Arc::new(img), DMat3::IDENTITY)
    }

    /// A box with its lid off: concave, sees itself.
    fn open_box() -> Mesh {
        let mut m = Mesh::default();
        let mut quad = |p: [DVec3; 4], n: DVec3, k: f64| {
            let base = m.positions.len() as u32;
            m.positions.extend(p);
            m.normals.extend([n; 4]);
            let o = DVec2::new(k * 0.2, 0.0);
            m.uvs.extend([
                o,
                o + DVec2::new(0.19, 0.0),
                o + DVec2::new(0.19, 0.19),
                o + DVec2::new(0.0, 0.19),
            ]);
            m.triangles.push([base, base + 1, base + 2]);
            m.triangles.push([base, base + 2, base + 3]);
        };
        let (a, b) = (-1.0, 1.0);
        quad(
            [
                DVec3::new(a, a, b),
                DVec3::new(b, a, b),
                DVec3::new(b, a, a),
                DVec3::new(a, a, a),
            ],
            DVec3::Y,
            0.0,
        );
        quad(
            [
                DVec3::new(a, a, a),
                DVec3::new(b, a, a),
                DVec3::new(b, b, a),
                DVec3::new(a, b, a),
            ],
            DVec3::Z,
            1.0,
        );
        quad(
            [
                DVec3::new(b, a, b),
                DVec3::new(a, a, b),
                DVec3::new(a, b, b),
                DVec3::new(b, b, b),
            ],
            -DVec3::Z,
            2.0,
        );
        quad(
            [
                DVec3::new(a, a, b),
                DVec3::new(a, a, a),
                DVec3::new(a, b, a),
                DVec3::new(a, b, b),
            ],
            DVec3::X,
            3.0,
        );
        quad(
            [
                DVec3::new(b, a, a),
                DVec3::new(b, a, b),
                DVec3::new(b, b, b),
                DVec3::new(b, b, a),
            ],
            -DVec3::X,
            4.0,
        );
        m
    }

    fn predicted(a: &Analysis, model: LightingModel, bounces: u32) -> f64 {
        a.predictions
            .iter()
            .find(|p| p.rung == Rung { model, bounces })
            .unwrap()
            .error
    }

    fn rungs() -> Vec<Rung> {
        unique_rungs(&candidates(true, true))
    }

    #[test]
    fn a_convex_object_under_sky_needs_no_visibility() {
        let probe = SceneProbe::new(&uv_sphere(24));
        assert!(probe.convex());
        let a = probe.analyse(&sky(None), &Settings::default(), 0.5, &rungs());
        let err = |m| predicted(&a, m, 0);
        assert!(err(LightingModel::Lights) < 0.01, "{:?}", a.predictions);
        // Shadow rays near the terminator of a faceted sphere clip the
        // neighbouring facets: a small difference, not a visibility gain.
        assert!((err(LightingModel::Lights) - err(LightingModel::RayTraced)).abs() < 3e-3);
        assert!(a.features.self_occlusion < 0.01, "{:?}", a.features);
        assert!(a.features.interreflection_fraction < 1e-9);
        let choice = choose(
            &a,
            &candidates(true, true)
                .into_iter()
                .map(|(_, c)| c)
                .collect::<Vec<_>>(),
            0.02,
        )
        .unwrap();
        assert!(
            !choice.rung.model.has_visibility() || choice.rung.model == LightingModel::SunSh9,
            "{choice:?}"
        );
    }

    #[test]
    fn a_concave_bright_object_needs_visibility_and_bounces() {
        let probe = SceneProbe::new(&open_box());
        assert!(!probe.convex());
        let a = probe.analyse(&sky(None), &Settings::default(), 0.6, &rungs());
        assert!(a.features.self_occlusion > 0.1, "{:?}", a.features);
        assert!(
            a.features.interreflection_fraction > 0.1,
            "{:?}",
            a.features
        );
        let err = |m, b| predicted(&a, m, b);
        // (Leaving visibility out over-estimates E and bounces add to it:
        // the two errors partly cancel, so lights-without-shadows is not
        // always worse than ray-traced lights here. Both are far off.)
        assert!(
            err(LightingModel::RayTraced, 0) > 0.05,
            "{:?}",
            a.predictions
        );
        let env = |b| err(LightingModel::Environment, b);
        assert!(env(2) < env(1) && env(1) < env(0), "{:?}", a.predictions);
        let all: Vec<Candidate> = candidates(true, true).into_iter().map(|(_, c)| c).collect();
        let choice = choose(&a, &all, 0.01).unwrap();
        assert!(choice.rung.bounces > 0, "{choice:?}");
    }

    #[test]
    fn a_sun_is_seen_and_a_change_of_light_is_noticed() {
        let sun = DVec3::new(0.3, 0.9, 0.3).normalize();
        let probe = SceneProbe::new(&uv_sphere(24));
        let a = probe.analyse(&sky(Some(sun)), &Settings::default(), 0.5, &rungs());
        assert!(a.features.sun_fraction > 0.5, "{:?}", a.features);
        assert!(a.features.sh9_residual > 0.05, "{:?}", a.features);
        let overcast = LightSignature::of(&sky(None));
        let sunny = LightSignature::of(&sky(Some(sun)));
        assert!(sunny.changed_from(&overcast));
        assert!(!LightSignature::of(&sky(None)).changed_from(&overcast));
    }

    /// A backend that fuses nothing: its lighting and uncertainty floor are
    /// what the test sets.
    struct Stub {
        model: LightingModel,
        bounces: u32,
        floor: Option<f64>,
        switches: usize,
    }

    impl Reconstruction for Stub {
        fn process(&mut self, _: &super::super::Frame<'_>) -> super::super::FrameStats {
            super::super::FrameStats::default()
        }
        fn atlases(&self) -> super::super::Atlases {
            let mut albedo = RgbaImage::new(4, 4);
            albedo.pixels.fill([0.6, 0.6, 0.6, 1.0]);
            super::super::Atlases {
                uncertainty: albedo.clone(),
                statistical_uncertainty: albedo.clone(),
                confidence: albedo.clone(),
                albedo,
            }
        }
        fn uncertainty_floor(&self) -> Option<f64> {
            self.floor
        }
        fn layout_texels(&self) -> usize {
            16
        }
        fn lighting(&self) -> LightingModel {
            self.model
        }
        fn bounces(&self) -> u32 {
            self.bounces
        }
        fn supports(&self, _: LightingModel) -> bool {
            true
        }
        fn set_lighting(
            &mut self,
            model: LightingModel,
            bounces: u32,
        ) -> Result<(), super::super::Unsupported> {
            (self.model, self.bounces, self.switches) = (model, bounces, self.switches + 1);
            Ok(())
        }
    }

    /// The concave, bright box under a sky needs visibility and bounces; a
    /// run that uses SH9 climbs to them when its estimate is sharp, and
    /// keeps SH9 while the estimate's own floor hides SH9's error.
    fn revisit_sh9_on_the_box(floor: Option<f64>) -> (Decision, Stub) {
        let mesh = open_box();
        let env = sky(None);
        let mut settings = Settings::default();
        let (mut controller, _) =
            Controller::bootstrap(&mesh, &env, &mut settings, 0, GpuKind::None, true, 0.01);
        let mut stub = Stub {
            model: LightingModel::Sh9,
            bounces: 0,
            floor,
            switches: 0,
        };
        (settings.lighting, settings.bounces) = (Some(LightingModel::Sh9), 0);
        let d = controller
            .revisit(
                &env,
                &mut settings,
                8,
                MATURE_FRAMES,
                false,
                &mut stub,
                &mut Setup::new(crate::recon::prepare::SetupMode::Wait, &mesh, 8),
            )
            .expect("the matured estimate makes it choose again");
        (d, stub)
    }

    #[test]
    fn a_dearer_rung_waits_until_the_estimate_can_show_its_gain() {
        let sh9 = Rung {
            model: LightingModel::Sh9,
            bounces: 0,
        };
        let (sharp, stub) = revisit_sh9_on_the_box(Some(1e-3));
        assert!(sharp.switched && sharp.choice.rung.bounces > 0, "{sharp:?}");
        assert_eq!(stub.switches, 1);
        assert_eq!(sharp.uncertainty_floor, Some(1e-3));
        let sh9_error = predicted(&sharp.analysis, LightingModel::Sh9, 0);
        assert!(sh9_error > 0.01, "{:?}", sharp.analysis.predictions);

        // A floor at which SH9's error is just under half of it holds SH9 …
        let (noisy, stub) = revisit_sh9_on_the_box(Some(sh9_error / FLOOR_SHARE * 1.01));
        assert!(!noisy.switched, "{noisy:?}");
        assert_eq!((noisy.choice.rung, stub.switches), (sh9, 0));
        assert!(
            noisy.choice.reason.starts_with("kept sh9"),
            "{}",
            noisy.choice.reason
        );
        // … and just over it does not.
        let (edge, _) = revisit_sh9_on_the_box(Some(sh9_error / FLOOR_SHARE * 0.99));
        assert!(edge.switched, "{edge:?}");
        // Before any texel is estimated there is no floor: the choice stands.
        let (unknown, _) = revisit_sh9_on_the_box(None);
        assert!(unknown.switched && unknown.uncertainty_floor.is_none());
    }

    /// With a budget, a rung measured over it (over its frames after the
    /// first) is left for the choice among the others; without one, or
    /// within it, nothing changes. The milliseconds are given, not timed.
    #[test]
    fn a_rung_measured_over_the_budget_is_left_for_one_within_it() {
        let mesh = open_box();
        let env = sky(None);
        for budget in [None, Some(50.0)] {
            let mut settings = Settings {
                budget_millis: budget,
                ..Settings::default()
            };
            let (mut c, first) =
                Controller::bootstrap(&mesh, &env, &mut settings, 0, GpuKind::None, true, 0.01);
            let dear = first.expect("a choice").choice.rung;
            assert!(dear.bounces > 0, "the bright box wants bounces: {dear}");
            let mut stub = Stub {
                model: dear.model,
                bounces: dear.bounces,
                floor: None,
                switches: 0,
            };
            let mut setup = Setup::new(crate::recon::prepare::SetupMode::Wait, &mesh, 8);
            let mut timed = |rung, ms, n, stub: &mut Stub, settings: &mut Settings| {
                c.timed(
                    (rung, false, ms),
                    &env,
                    settings,
                    n,
                    n + 1,
                    stub,
                    &mut setup,
                )
            };
            // The first frame is not timed, the next one is one of two.
            for (n, ms) in [(0, 900.0), (1, 400.0)] {
                assert!(timed(dear, ms, n, &mut stub, &mut settings).is_none());
            }
            let d = timed(dear, 450.0, 2, &mut stub, &mut settings);
            let Some(budget) = budget else {
                assert!(d.is_none(), "no budget, no decision: {d:?}");
                continue;
            };
            let d = d.expect("two timed frames over the budget");
            assert!(d.switched, "{d:?}");
            assert_ne!(d.choice.rung, dear);
            assert!(
                d.trigger.contains(&format!(
                    "measured 425.0 ms per frame, over the budget of {budget:.1} ms"
                )),
                "{}",
                d.trigger
            );
            let now = d.choice.rung;
            assert_eq!(
                (stub.model, stub.bounces, stub.switches),
                (now.model, now.bounces, 1)
            );
            assert_eq!(settings.lighting, Some(now.model));
            // Within the budget it stays.
            for n in 3..8 {
                assert!(timed(now, 10.0, n, &mut stub, &mut settings).is_none());
            }
            let measured = |r: Rung| c.costs().iter().find(|x| x.rung == r).copied().unwrap();
            assert_eq!(
                (measured(dear).frames, measured(dear).mean_millis),
                (2, 425.0)
            );
            assert_eq!(measured(now).frames, 4);
            // A later choice leaves the rung over the budget out.
            let again = c.decide(&env, &settings, 9, Some(false)).unwrap();
            assert_ne!(again.choice.rung, dear);
        }
    }
}
