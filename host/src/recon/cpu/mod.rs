//! The CPU reference backend: exact ray-cast visibility for both the
//! observation (texel → camera) and the shadows (texel → each light), f64
//! arithmetic, rayon over texels. It is the accurate end of the
//! speed/accuracy trade and the oracle the GPU backend is tested against.

pub mod irradiance;
pub mod kept;
pub mod shadowmap;
pub mod texturing;

use super::adaptive::Rung;
use super::fusion::{TexelAccumulator, atlases_from_accumulators};
use super::prepare::{Needs, Prepared};
use super::reflectance::Ratio;
use super::{
    Atlases, Frame, FrameStats, LightingModel, Precision, Reconstruction, Settings, Unsupported,
    confidence::FrameContext,
};
use crate::lighting::sh::Sh9;
use crate::lighting::transfer::{BounceOrders, Interreflection, Transfer};
use crate::lighting::{DirectionalLight, Environment, EnvironmentMean, extract_lights};
use crate::scene::{GeometryAtlas, Mesh, RayCaster};
use glam::{DMat4, DVec3};
use rayon::prelude::*;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

#[derive(Debug)]
pub struct CpuReconstruction {
    settings: Settings,
    mesh: Mesh,
    caster: RayCaster,
    geometry: GeometryAtlas,
    object_centre: DVec3,
    object_radius: f64,
    accumulators: Vec<TexelAccumulator>,
    previous_pose: Option<(f64, DMat4)>,
    /// Lights to use instead of extracting them (tests: same lights as GPU).
    pub fixed_lights: Option<Vec<DirectionalLight>>,
    /// Milliseconds per stage, summed over frames.
    pub timings: CpuStageTimings,
    /// What the replica of the last frame needs.
    last: Option<LastFrame>,
    /// With bounces, the last frame's orders of bounced light per atlas
    /// texel (1..=bounces): their sum seeds the albedo of texels seen for
    /// the first time, and order k feeds this frame's order k + 1
    /// ([`Interreflection::bounced_in_one_pass`]).
    last_orders: Option<BounceOrders>,
    model: LightingModel,
    bounces: u32,
    precision: Precision,
    /// Visibility over the direction grid, traced when a model needs it
    /// (or adopted from a background setup).
    transfer: Option<Arc<Transfer>>,
    interreflection: Option<Arc<Interreflection>>,
    /// The mean light of the frames fused so far, for re-lighting.
    environment_mean: EnvironmentMean,
    /// Per facet, its unoccluded cone (the shadow-map model, as the GPU).
    cones: Option<Vec<crate::scene::UnoccludedCone>>,
    /// What the shadow maps draw: the mesh simplified to half a texel
    /// (made with the rung, or when another rung's re-lighting needs it).
    shadow_caster: std::sync::OnceLock<crate::scene::ShadowCaster>,
    /// What dim lights' maps draw: simplified for their side.
    dim_shadow_caster: std::sync::OnceLock<crate::scene::ShadowCaster>,
    /// The lighting term of the uncertainty (sampled frames' light).
    systematic: super::uncertainty::SystematicLighting,
    /// The observation camera's pixel rays, for the depth image.
    pixel_rays: texturing::PixelRays,
    /// The mesh's facets as the depth image's tap test asks of them.
    facets: texturing::FacetTable,
    /// The last frame's depth image, drawn over by the next.
    depth_image: std::sync::Mutex<texturing::DepthImage>,
    /// The last frame's shadow maps: a light that has not moved keeps its
    /// map ([`shadowmap::REUSE_TEXELS`]).
    shadow_maps: std::sync::Mutex<Option<Arc<shadowmap::ShadowMaps>>>,
    /// The last frame's extracted lights, for an unchanged environment.
    extracted_lights: kept::KeptLights,
    /// Shadow maps kept rather than rendered, over the run (the benchmark's).
    pub shadow_maps_reused: std::sync::atomic::AtomicUsize,
    /// Direct E per texel while the lights stay the same (N lights' rungs).
    kept_irradiance: Option<kept::KeptIrradiance>,
}

/// One frame's light, in the form the chosen model integrates.
enum FrameLight {
    Sh(Sh9),
    SunSh {
        sky: Sh9,
        sun: DirectionalLight,
    },
    Lights {
        lights: Vec<DirectionalLight>,
        /// Their cosine factors, tabulated across the horizon.
        factors: Vec<crate::lighting::extract::CosineFactors>,
        shadows: Visibility,
    },
    Environment {
        weights: crate::lighting::transfer::GridLight,
    },
}

enum Visibility {
    None,
    ShadowMaps(Arc<shadowmap::ShadowMaps>),
    Rays,
}

struct LastFrame {
    /// The frame's light as its rung models it, for the replica.
    light: FrameLight,
    /// Its irradiance per atlas texel where the frame computed one (zero elsewhere).
    irradiance: Vec<[f64; 3]>,
    camera: rhocap_shared::camera::Calibration,
    world_from_camera: DMat4,
}

impl std::fmt::Debug for LastFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LastFrame")
            .field("camera", &self.camera)
            .field("world_from_camera", &self.world_from_camera)
            .finish_non_exhaustive()
    }
}

/// Where the CPU backend's time goes (the texel pass fuses inverse
/// texturing, shadowed irradiance, the ratio and fusion per texel).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CpuStageTimings {
    pub lights: f64,
    /// The per-pixel id-and-depth image.
    pub id_buffer: f64,
    pub texels: f64,
    pub frames: usize,
}

impl CpuReconstruction {
    pub fn new(mesh: Mesh, settings: Settings) -> Self {
        let (model, bounces) = (settings_model(&settings), settings.bounces);
        let precision = settings.precision.unwrap_or(Precision::F64);
        let caster = RayCaster::new(&mesh);
        let facets = texturing::FacetTable::new(&mesh);
        let geometry = GeometryAtlas::build(&mesh, settings.atlas_size, settings.atlas_size);
        let (object_centre, object_radius) = mesh.bounding_sphere();
        let texels = geometry.texels.len();
        let systematic = super::uncertainty::SystematicLighting::new(&mesh);
        let mut me = Self {
            settings,
            mesh,
            caster,
            geometry,
            object_centre,
            object_radius,
            accumulators: vec![TexelAccumulator::default(); texels],
            previous_pose: None,
            pixel_rays: texturing::PixelRays::default(),
            facets,
            depth_image: std::sync::Mutex::default(),
            shadow_maps: std::sync::Mutex::default(),
            shadow_maps_reused: std::sync::atomic::AtomicUsize::new(0),
            kept_irradiance: None,
            extracted_lights: kept::KeptLights::default(),
            fixed_lights: None,
            timings: CpuStageTimings::default(),
            last: None,
            last_orders: None,
            model,
            bounces,
            precision,
            transfer: None,
            interreflection: None,
            cones: None,
            shadow_caster: std::sync::OnceLock::new(),
            dim_shadow_caster: std::sync::OnceLock::new(),
            environment_mean: EnvironmentMean::default(),
            systematic,
        };
        me.prepare_model();
        me
    }

    /// Traces what the model and bounces need and do not have yet.
    fn prepare_model(&mut self) {
        if self.model == LightingModel::ShadowMaps && self.cones.is_none() {
            self.cones = Some(crate::scene::unoccluded_cones(&self.mesh));
        }
        if self.model == LightingModel::ShadowMaps {
            self.shadow_caster();
            let tile = self.settings.shadow_tile;
            if shadowmap::dim_tile(tile) < tile {
                self.dim_shadow_caster();
            }
        }
        let needs = self.needs(self.model, self.bounces);
        if needs.is_empty() {
            return;
        }
        let never = AtomicBool::new(false);
        let size = self.settings.atlas_size;
        let traced = Prepared::trace(&self.mesh, size, needs, &never).expect("never stopped");
        self.adopt(&traced);
    }

    /// The frame's light in the current model's form, and the largest
    /// irradiance it can give (the reference for "E too small").
    fn frame_light(&self, env: &Environment) -> (FrameLight, [f64; 3], Vec<DirectionalLight>) {
        self.frame_light_for(self.model, env)
    }

    /// As [`Self::frame_light`], in `model`'s form.
    fn frame_light_for(
        &self,
        model: LightingModel,
        env: &Environment,
    ) -> (FrameLight, [f64; 3], Vec<DirectionalLight>) {
        let s = &self.settings;
        let lights = || match &self.fixed_lights {
            Some(l) => l.clone(),
            None => self
                .extracted_lights
                .get_or_extract(env, s.lights, s.extractor, || {
                    extract_lights(env, s.lights, s.extractor)
                }),
        };
        let total = |lights: &[DirectionalLight]| {
            let mut t = [0.0f64; 3];
            for l in lights {
                for c in 0..3 {
                    t[c] += l.irradiance[c];
                }
            }
            t
        };
        match model {
            LightingModel::Sh9 => {
                let sh = Sh9::project(env);
                // ∫L dΩ = L₀₀ / Y₀₀: the most any surface can receive.
                let max = sh.coefficients[0].map(|v| v / 0.282_094_791_773_878_1);
                (FrameLight::Sh(sh), max, Vec::new())
            }
            LightingModel::SunSh9 => match crate::lighting::sun::split_sun(env) {
                Some(sun) => {
                    let sky = Sh9::project(&sun.sky);
                    let max = [0, 1, 2].map(|c| {
                        sky.coefficients[0][c] / 0.282_094_791_773_878_1 + sun.light.irradiance[c]
                    });
                    (
                        FrameLight::SunSh {
                            sky,
                            sun: sun.light,
                        },
                        max,
                        vec![sun.light],
                    )
                }
                None => (FrameLight::Sh(Sh9::project(env)), [0.0; 3], Vec::new()),
            },
            LightingModel::Environment => {
                let tr = self.transfer.as_ref().expect("prepared");
                let weights = tr.grid_light(&tr.grid_radiance(env));
                let mut max = [0.0; 3];
                for w in &weights.weights {
                    for c in 0..3 {
                        max[c] += w[c];
                    }
                }
                (FrameLight::Environment { weights }, max, Vec::new())
            }
            m => {
                let lights = lights();
                let shadows = match m {
                    LightingModel::Lights => Visibility::None,
                    LightingModel::ShadowMaps => {
                        let mut kept = self
                            .shadow_maps
                            .lock()
                            .unwrap_or_else(std::sync::PoisonError::into_inner);
                        let (maps, reused) = shadowmap::ShadowMaps::render_reusing(
                            kept.as_deref(),
                            self.shadow_caster(),
                            // (None where a dim map would be as large.)
                            (shadowmap::dim_tile(s.shadow_tile) < s.shadow_tile)
                                .then(|| self.dim_shadow_caster()),
                            self.object_centre,
                            self.object_radius,
                            &lights,
                            s.shadow_tile,
                            self.geometry.texels.len(),
                        );
                        self.shadow_maps_reused
                            .fetch_add(reused, std::sync::atomic::Ordering::Relaxed);
                        let maps = Arc::new(maps);
                        *kept = Some(maps.clone());
                        Visibility::ShadowMaps(maps)
                    }
                    _ => Visibility::Rays,
                };
                let max = total(&lights);
                (
                    FrameLight::Lights {
                        // The shadow maps hold their own.
                        factors: match shadows {
                            Visibility::ShadowMaps(_) => Vec::new(),
                            _ => lights
                                .iter()
                                .map(crate::lighting::extract::CosineFactors::new)
                                .collect(),
                        },
                        lights: lights.clone(),
                        shadows,
                    },
                    max,
                    lights,
                )
            }
        }
    }

    /// Direct E at each atlas texel `i` where `wanted(i)` (zero
    /// elsewhere), in batches of texels, so that shadow maps are read light
    /// by light over a batch ([`Self::direct_many`]). `kept`: the E kept
    /// for these lights, taken where it holds one and filled where not.
    fn direct_atlas(
        &self,
        light: &FrameLight,
        wanted: impl Fn(usize) -> bool + Sync,
        kept: Option<&mut kept::KeptIrradiance>,
    ) -> Vec<[f64; 3]> {
        const BATCH: usize = 256;
        let texels = &self.geometry.texels;
        // Each batch writes its part of the atlas in place.
        let batch_e = |first: usize,
                       batch: &[Option<crate::scene::atlas::TexelGeometry>],
                       mut slots: Option<kept::Slots<'_>>,
                       e: &mut [[f64; 3]]| {
            let mut fresh = Vec::new();
            for (k, t) in batch.iter().enumerate() {
                let Some(t) = t.as_ref().filter(|_| wanted(first + k)) else {
                    continue;
                };
                match slots.as_ref().and_then(|s| s.kept(k)) {
                    Some(kept) => e[k] = kept,
                    None => fresh.push((first + k, t)),
                }
            }
            for ((i, _), v) in fresh.iter().zip(self.direct_many(light, &fresh)) {
                if let Some(slots) = slots.as_mut() {
                    slots.keep(i - first, v);
                }
                e[i - first] = v;
            }
        };
        let mut e = vec![[0.0; 3]; texels.len()];
        let batches = e.par_chunks_mut(BATCH).zip(texels.par_chunks(BATCH));
        match kept {
            Some(kept) => batches
                .zip(kept.runs(BATCH))
                .enumerate()
                .for_each(|(b, ((e, batch), slots))| batch_e(b * BATCH, batch, Some(slots), e)),
            None => batches
                .enumerate()
                .for_each(|(b, (e, batch))| batch_e(b * BATCH, batch, None, e)),
        }
        e
    }

    /// [`Self::direct`] at each of `texels` (index, geometry): under
    /// shadow maps light by light over all of them
    /// ([`shadowmap::ShadowMaps::irradiance_at_texels`]), else texel by texel.
    fn direct_many(
        &self,
        light: &FrameLight,
        texels: &[(usize, &crate::scene::atlas::TexelGeometry)],
    ) -> Vec<[f64; 3]> {
        if texels.is_empty() {
            return Vec::new();
        }
        if let FrameLight::Lights {
            lights,
            shadows: Visibility::ShadowMaps(maps),
            ..
        } = light
        {
            let at: Vec<shadowmap::TexelAt<'_>> = texels
                .iter()
                .map(|(texel, t)| shadowmap::TexelAt {
                    texel: *texel,
                    cone: self.cones.as_ref().map(|c| &c[t.triangle as usize]),
                    p: t.position,
                    n: t.normal,
                })
                .collect();
            return maps.irradiance_at_texels(&at, lights);
        }
        texels
            .iter()
            .map(|(i, t)| self.direct(light, *i, t))
            .collect()
    }

    /// Direct irradiance at covered texel `index` under `light`.
    fn direct(
        &self,
        light: &FrameLight,
        index: usize,
        t: &crate::scene::atlas::TexelGeometry,
    ) -> [f64; 3] {
        match light {
            FrameLight::Sh(sh) => sh.irradiance(t.normal),
            FrameLight::SunSh { sky, sun } => {
                let mut e = sky.irradiance(t.normal);
                let direct = irradiance::irradiance(&self.caster, t, std::slice::from_ref(sun));
                for c in 0..3 {
                    e[c] += direct[c];
                }
                e
            }
            FrameLight::Environment { weights } => {
                let tr = self.transfer.as_ref().expect("prepared");
                tr.row(index)
                    .map_or([0.0; 3], |r| tr.texel_irradiance(r, weights))
            }
            FrameLight::Lights {
                lights,
                factors,
                shadows,
            } => match shadows {
                Visibility::Rays => {
                    irradiance::irradiance_tabulated(&self.caster, t, lights, factors)
                }
                Visibility::None => irradiance::unshadowed_tabulated(t, lights, factors),
                Visibility::ShadowMaps(maps) => {
                    let cone = self.cones.as_ref().map(|c| &c[t.triangle as usize]);
                    maps.irradiance_at_texel(index, lights, cone, t.position, t.normal)
                }
            },
        }
    }

    /// `frame`'s confidence context (after the previous frame's pose).
    fn frame_context(&self, frame: &Frame<'_>) -> FrameContext {
        FrameContext::new(
            &frame.world_from_camera,
            self.previous_pose,
            frame.time_secs,
            self.object_centre,
            self.object_radius,
            frame.camera.width,
            frame.camera.height,
        )
    }

    /// `frame`'s view of the atlas's texels: projected, rated, and its
    /// depth image cast where they read it.
    fn view<'a>(&'a self, frame: &'a Frame<'a>, ctx: &FrameContext) -> texturing::View<'a> {
        texturing::View::new(
            frame,
            &self.caster,
            &self.facets,
            &self.pixel_rays,
            &self.geometry.texels,
            ctx,
            &self.settings.confidence,
            std::mem::take(
                &mut *self
                    .depth_image
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner),
            ),
        )
    }

    /// The shadow maps' caster's triangles, once the shadow-map rung made it.
    pub fn shadow_caster_triangles(&self) -> Option<usize> {
        self.shadow_caster.get().map(|c| c.triangles.len())
    }

    /// The dim lights' maps' caster's triangles, once made.
    pub fn dim_shadow_caster_triangles(&self) -> Option<usize> {
        self.dim_shadow_caster.get().map(|c| c.triangles.len())
    }

    fn shadow_caster(&self) -> &crate::scene::ShadowCaster {
        self.shadow_caster.get_or_init(|| {
            crate::scene::ShadowCaster::for_shadow_maps(
                &self.mesh,
                self.object_radius,
                self.settings.shadow_tile,
            )
        })
    }

    /// The caster of dim lights' coarser maps (`shadowmap::dim_tile`).
    fn dim_shadow_caster(&self) -> &crate::scene::ShadowCaster {
        self.dim_shadow_caster.get_or_init(|| {
            crate::scene::ShadowCaster::for_shadow_maps(
                &self.mesh,
                self.object_radius,
                shadowmap::dim_tile(self.settings.shadow_tile),
            )
        })
    }

    pub fn geometry(&self) -> &GeometryAtlas {
        &self.geometry
    }

    pub fn mesh(&self) -> &Mesh {
        &self.mesh
    }

    pub fn caster(&self) -> &RayCaster {
        &self.caster
    }

    /// One frame's per-texel terms without fusing them (for comparing
    /// stages with another backend): the observation where there is one,
    /// and the irradiance from `lights`.
    pub fn frame_terms(
        &self,
        frame: &Frame<'_>,
        lights: &[DirectionalLight],
    ) -> Vec<Option<(texturing::Observation, [f64; 3])>> {
        let ctx = self.frame_context(frame);
        let view = self.view(frame, &ctx);
        let terms = self
            .geometry
            .texels
            .par_iter()
            .enumerate()
            .map(|(i, t)| {
                let t = t.as_ref()?;
                let obs = view.observe(i, t, &ctx)?;
                Some((obs, irradiance::irradiance(&self.caster, t, lights)))
            })
            .collect();
        *self
            .depth_image
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = view.into_depth();
        terms
    }
}

impl Reconstruction for CpuReconstruction {
    fn process(&mut self, frame: &Frame<'_>) -> FrameStats {
        let t0 = std::time::Instant::now();
        self.systematic.observe(
            frame.environment,
            super::adaptive::Rung {
                model: self.model,
                bounces: self.bounces,
            },
        );
        self.environment_mean.add(frame.environment);
        let (light, max_irradiance, lights) = self.frame_light(frame.environment);
        let ctx = self.frame_context(frame);
        self.previous_pose = Some((frame.time_secs, frame.world_from_camera));
        let t1 = std::time::Instant::now();
        let view = self.view(frame, &ctx);
        let t2 = std::time::Instant::now();
        let precision = self.precision;
        // f16 observations carry the frame's power-of-two exposure scale,
        // as on the wire and in the GPU upload, so that 10⁹ does not
        // overflow the half float.
        let f16_scale =
            (precision == Precision::F16).then(|| f16_exposure_scale(frame.observation));
        let observations: Vec<Option<texturing::Observation>> = self
            .geometry
            .texels
            .par_iter()
            .enumerate()
            .map(|(i, t)| {
                let mut obs = view.observe(i, t.as_ref()?, &ctx)?;
                obs.radiance = obs.radiance.map(|l| match f16_scale {
                    Some(k) => half::f16::from_f64(l * k).to_f64() / k,
                    None => precision.arithmetic(l),
                });
                Some(obs)
            })
            .collect();
        *self
            .depth_image
            .get_mut()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = view.into_depth();
        let last_orders = self.last_orders.take();
        let mut kept = match &light {
            FrameLight::Lights {
                lights, shadows, ..
            } => Some(kept::KeptIrradiance::renew(
                self.kept_irradiance.take(),
                self.model,
                lights,
                match shadows {
                    Visibility::ShadowMaps(m) => Some(m),
                    _ => None,
                },
                self.geometry.texels.len(),
            )),
            _ => None,
        };
        let (irradiance, orders) = self.irradiance_atlas(
            &light,
            &observations,
            max_irradiance,
            last_orders,
            kept.as_mut(),
        );
        self.kept_irradiance = kept;
        self.last_orders = orders;
        let s = &self.settings;
        let stats = self
            .accumulators
            .par_iter_mut()
            .zip(observations.par_iter().zip(irradiance.par_iter()))
            .map(|(acc, (obs, e))| {
                let mut st = FrameStats::default();
                let Some(obs) = obs else { return st };
                st.observed = 1;
                let e = e.map(|v| precision.arithmetic(v));
                match s.reflectance.ratio(obs.radiance, e, max_irradiance) {
                    Ratio::Estimate { rho, clamped } => {
                        acc.add(
                            s.fusion,
                            rho.map(|v| precision.arithmetic(v)),
                            obs.confidence,
                        );
                        acc.round_to(precision);
                        st.fused = 1;
                        st.clamped = clamped as usize;
                    }
                    Ratio::LowIrradiance => st.withheld_low_irradiance = 1,
                    Ratio::Implausible => st.withheld_implausible = 1,
                }
                st
            })
            .reduce(FrameStats::default, |a, b| FrameStats {
                observed: a.observed + b.observed,
                fused: a.fused + b.fused,
                withheld_low_irradiance: a.withheld_low_irradiance + b.withheld_low_irradiance,
                withheld_implausible: a.withheld_implausible + b.withheld_implausible,
                clamped: a.clamped + b.clamped,
                lights: 0,
            });
        let t3 = std::time::Instant::now();
        let ms = |a: std::time::Instant, b: std::time::Instant| (b - a).as_secs_f64() * 1e3;
        self.timings.lights += ms(t0, t1);
        self.timings.id_buffer += ms(t1, t2);
        self.timings.texels += ms(t2, t3);
        self.timings.frames += 1;
        let n_lights = lights.len();
        self.last = Some(LastFrame {
            light,
            irradiance,
            camera: *frame.camera,
            world_from_camera: frame.world_from_camera,
        });
        FrameStats {
            lights: n_lights,
            ..stats
        }
    }

    fn lighting(&self) -> LightingModel {
        self.model
    }

    fn bounces(&self) -> u32 {
        self.bounces
    }

    fn supports(&self, _model: LightingModel) -> bool {
        true
    }

    fn set_lighting(&mut self, model: LightingModel, bounces: u32) -> Result<(), Unsupported> {
        let from = Rung {
            model: self.model,
            bounces: self.bounces,
        };
        self.model = model;
        self.bounces = bounces;
        self.prepare_model();
        if from != (Rung { model, bounces }) {
            // Another rung's bounced light seeds nothing of this one's.
            self.last_orders = None;
            let r = self.relight(from);
            tracing::info!(
                "re-lit {} fused texels from {from} into {}; {} withdrawn (too little light or an implausible ratio in the new model), {} kept as they were",
                r.relit,
                Rung { model, bounces },
                r.withdrawn,
                r.kept
            );
        }
        Ok(())
    }

    fn needs(&self, model: LightingModel, bounces: u32) -> Needs {
        let g = self.settings.env_grid;
        Needs {
            transfer_grid: (model == LightingModel::Environment && self.transfer.is_none())
                .then_some(g.max(4)),
            links_grid: (bounces > 0 && self.interreflection.is_none())
                .then_some(crate::lighting::transfer::links_grid(g)),
        }
    }

    fn adopt(&mut self, prepared: &Prepared) {
        if self.transfer.is_none()
            && let Some(t) = prepared.transfer.as_ref()
            && t.width == self.settings.env_grid.max(4)
        {
            self.transfer = Some(t.clone());
        }
        if self.interreflection.is_none() {
            self.interreflection.clone_from(&prepared.interreflection);
        }
    }

    fn atlases(&self) -> Atlases {
        let mut atlases = self.atlases_without_lighting_term();
        self.systematic.add_to(&mut atlases, &self.settings);
        atlases
    }

    fn uncertainty_floor(&self) -> Option<f64> {
        self.atlases_without_lighting_term().median_uncertainty()
    }

    fn layout_texels(&self) -> usize {
        self.geometry.covered()
    }

    fn replica(&mut self, observation: &crate::image::RgbImage) -> Option<crate::image::RgbImage> {
        let this = &*self;
        let last = this.last.as_ref()?;
        if (observation.width, observation.height) != (last.camera.width, last.camera.height) {
            return None;
        }
        // The albedo alone: the uncertainty's lighting term is not needed.
        let albedo = atlases_from_accumulators(
            this.settings.atlas_size,
            this.settings.atlas_size,
            &this.accumulators,
            this.settings.fusion,
        )
        .albedo;
        let width = this.geometry.width;
        // The frame's own E where it computed one (its observed texels, or
        // every texel with bounces); elsewhere the same model at the texel.
        let irradiance_at = |col: u32, row: u32| {
            let i = (row * width + col) as usize;
            let e = *last.irradiance.get(i)?;
            if e != [0.0; 3] {
                return Some(e);
            }
            let t = this.geometry.texels.get(i)?.as_ref()?;
            Some(this.direct(&last.light, i, t))
        };
        Some(crate::render::cpu_replica(
            &this.mesh,
            &this.caster,
            &albedo,
            &last.camera,
            &last.world_from_camera,
            observation,
            irradiance_at,
        ))
    }
}

fn settings_model(s: &Settings) -> LightingModel {
    s.lighting.unwrap_or(LightingModel::RayTraced)
}

/// The power of two that brings the frame's brightest finite value to
/// about 2¹⁴ in half floats (as `rhocap_shared::radiance` does on the wire).
fn f16_exposure_scale(img: &crate::image::RgbImage) -> f64 {
    let max = img
        .pixels
        .iter()
        .flatten()
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, &v| m.max(v)) as f64;
    if max > 0.0 {
        2f64.powi(14 - max.log2().ceil() as i32)
    } else {
        1.0
    }
}

impl CpuReconstruction {
    /// The fused atlases with the statistical and resolution terms of the
    /// uncertainty (the lighting term is added on top).
    fn atlases_without_lighting_term(&self) -> Atlases {
        atlases_from_accumulators(
            self.settings.atlas_size,
            self.settings.atlas_size,
            &self.accumulators,
            self.settings.fusion,
        )
    }

    /// Irradiance per atlas texel where it is needed: at the observed texels
    /// for direct light only; with bounces, the direct light everywhere
    /// (every texel reflects onto others) plus `bounces` orders of the
    /// light reflected from the current albedo estimate.
    ///
    /// Returns the orders of bounced light too (with bounces), which the
    /// next frame takes as `last_orders`: with them a frame reads the
    /// links once ([`Interreflection::bounced_in_one_pass`]).
    ///
    /// `kept`: the direct E of the frames before under the same lights
    /// (taken where it is known, and added to where it is computed).
    fn irradiance_atlas(
        &self,
        light: &FrameLight,
        observations: &[Option<texturing::Observation>],
        max_irradiance: [f64; 3],
        last_orders: Option<BounceOrders>,
        kept: Option<&mut kept::KeptIrradiance>,
    ) -> (Vec<[f64; 3]>, Option<BounceOrders>) {
        let bounced = self.interreflection.as_ref().filter(|_| self.bounces > 0);
        // Direct E at covered texel i, where it is needed: with bounces at
        // every texel, else where the frame observed one.
        let wanted = |i: usize| bounced.is_some() || observations[i].is_some();
        let direct = self.direct_atlas(light, wanted, kept);
        let Some(ir) = bounced else {
            return (direct, None);
        };
        let last_orders = last_orders.filter(|o| {
            o.len() == self.bounces as usize && o.iter().all(|k| k.len() == direct.len())
        });
        // The albedo that reflects: the fused estimate where there is one;
        // else this frame's own estimate, under the direct light and the
        // last frame's bounced light; else the mean of what is known (0.5
        // before anything is). Without a last frame's bounced light, a
        // second pass refines this frame's own estimates with the first
        // pass's: the light moves little from one frame to the next, and a
        // pass over every link is most of the rung's frame (measured on
        // the object: 229 ms a frame with two rounds of passes).
        let prior = self.prior_albedo();
        // Every texel's, on every thread (4.7 ms a frame on the object on
        // one thread).
        let mut rho: Vec<[f64; 3]> = self
            .accumulators
            .par_iter()
            .zip(observations)
            .zip(&direct)
            .enumerate()
            .map(|(i, ((a, o), e))| {
                if a.count > 0 {
                    return a.mean;
                }
                let seed = match &last_orders {
                    Some(orders) => {
                        [0, 1, 2].map(|c| e[c] + orders.iter().map(|k| k[i][c]).sum::<f64>())
                    }
                    None => *e,
                };
                match o.as_ref().map(|o| {
                    self.settings
                        .reflectance
                        .ratio(o.radiance, seed, max_irradiance)
                }) {
                    Some(Ratio::Estimate { rho, .. }) => rho,
                    _ => prior,
                }
            })
            .collect();
        let mut last_orders = last_orders;
        if last_orders.is_none()
            && self
                .accumulators
                .iter()
                .zip(observations)
                .any(|(a, o)| a.count == 0 && o.is_some())
        {
            // The refining pass's orders stand in for a last frame's: the
            // second pass reads the links once.
            let (total, orders) = ir.bounced_in_one_pass(&direct, &rho, self.bounces, None);
            last_orders = Some(orders);
            for ((r, (a, o)), e) in rho
                .iter_mut()
                .zip(self.accumulators.iter().zip(observations))
                .zip(&total)
            {
                if a.count == 0
                    && let Some(o) = o
                    && let Ratio::Estimate { rho: est, .. } =
                        self.settings
                            .reflectance
                            .ratio(o.radiance, *e, max_irradiance)
                {
                    *r = est;
                }
            }
        }
        let (total, orders) = ir.bounced_in_one_pass(&direct, &rho, self.bounces, last_orders);
        (total, Some(orders))
    }

    /// Re-lights another backend's fused estimate (`accumulators`, in
    /// this atlas's layout) from rung `from` into the rung in use, under
    /// `environment_mean`, as [`Reconstruction::set_lighting`] re-lights
    /// this one's.
    pub fn relight_accumulators(
        &mut self,
        accumulators: Vec<TexelAccumulator>,
        environment_mean: &EnvironmentMean,
        from: Rung,
    ) -> Vec<TexelAccumulator> {
        self.accumulators = accumulators;
        self.environment_mean = environment_mean.clone();
        if from.model == LightingModel::ShadowMaps && self.cones.is_none() {
            self.cones = Some(crate::scene::unoccluded_cones(&self.mesh));
        }
        self.relight(from);
        std::mem::take(&mut self.accumulators)
    }

    /// The mean of the fused estimate (0.5 before anything is fused): the
    /// albedo of texels without an estimate, for the light they reflect.
    fn prior_albedo(&self) -> [f64; 3] {
        let mut known = [0.0; 3];
        let mut n = 0usize;
        for a in self.accumulators.iter().filter(|a| a.count > 0) {
            for c in 0..3 {
                known[c] += a.mean[c];
            }
            n += 1;
        }
        if n > 0 {
            known.map(|v| v / n as f64)
        } else {
            [0.5; 3]
        }
    }

    /// E under `light` with `bounces` of the light the fused estimate
    /// reflects: at the fused texels, or with bounces at every texel.
    fn irradiance_of_estimate(&self, light: &FrameLight, bounces: u32) -> Vec<[f64; 3]> {
        let ir = self.interreflection.as_ref().filter(|_| bounces > 0);
        let direct = self.direct_atlas(
            light,
            |i| self.accumulators[i].count > 0 || ir.is_some(),
            None,
        );
        let Some(ir) = ir else { return direct };
        let prior = self.prior_albedo();
        let rho: Vec<[f64; 3]> = self
            .accumulators
            .iter()
            .map(|a| if a.count > 0 { a.mean } else { prior })
            .collect();
        ir.bounced(&direct, &rho, bounces)
    }

    /// Re-lights the fused estimate from rung `from` into the current one,
    /// under the mean light of the frames fused so far: each texel's ρ and
    /// spread are scaled by E_from/E_to (and its square). While the light
    /// is static this is exact: every fused ρ_t = πL_t/E_from scales by the
    /// same factor, so their weighted mean and spread do. A texel the new
    /// model gives too little light for a stable ratio, or a ratio above
    /// its plausible limit, is withdrawn, as the new model would have
    /// withheld its frames; one the old model
    /// gives too little is kept as it was.
    fn relight(&mut self, from: Rung) -> Relit {
        // The mean light's maps replace the frames' (`frame_light_for`).
        self.kept_irradiance = None;
        let mut out = Relit::default();
        let Some(env) = self.environment_mean.mean() else {
            return out;
        };
        if self.accumulators.iter().all(|a| a.count == 0) {
            return out;
        }
        let (light_from, max_from, _) = self.frame_light_for(from.model, &env);
        let (light_to, max_to, _) = self.frame_light_for(self.model, &env);
        let e_from = self.irradiance_of_estimate(&light_from, from.bounces);
        let e_to = self.irradiance_of_estimate(&light_to, self.bounces);
        let fraction = self.settings.reflectance.min_irradiance_fraction;
        let lit = |e: f64, max: f64| e.is_finite() && e > (max * fraction).max(f64::MIN_POSITIVE);
        let precision = self.precision;
        for ((acc, ef), et) in self.accumulators.iter_mut().zip(&e_from).zip(&e_to) {
            if acc.count == 0 {
                continue;
            }
            // The new model withholds such a texel, for too little light or
            // an implausible ratio: so does its estimate.
            let reject = self.settings.reflectance.reject_above;
            let implausible =
                (0..3).any(|c| lit(ef[c], max_from[c]) && acc.mean[c] * ef[c] / et[c] > reject);
            if implausible || !(0..3).all(|c| lit(et[c], max_to[c])) {
                *acc = TexelAccumulator::default();
                out.withdrawn += 1;
                continue;
            }
            if !(0..3).all(|c| lit(ef[c], max_from[c])) {
                out.kept += 1;
                continue;
            }
            for c in 0..3 {
                let k = ef[c] / et[c];
                acc.mean[c] = (acc.mean[c] * k).clamp(0.0, 1.0);
                acc.spread[c] *= k * k;
            }
            acc.round_to(precision);
            out.relit += 1;
        }
        out
    }
}

/// What a re-lighting did to the fused texels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct Relit {
    relit: usize,
    /// Too little light in the new model, or a ratio it finds
    /// implausible: withheld, as it would be.
    withdrawn: usize,
    /// Too little in the old one to scale from: kept as they were.
    kept: usize,
}

#[cfg(test)]
mod tests {
    use super::texturing::tests::{frame_from, white_sky};
    use super::*;
    use crate::image::RgbImage;
    use rhocap_shared::camera::Calibration;

    /// The replica is drawn over the image its caller hands in, the last
    /// frame's: off the object it is that image. None before a frame, and
    /// for an image of another size than the frame's camera.
    #[test]
    fn the_replica_is_drawn_over_the_callers_image_of_the_last_frame() {
        let settings = Settings {
            atlas_size: 32,
            lights: 4,
            ..Settings::default()
        };
        let mut cpu = CpuReconstruction::new(crate::scene::shapes::uv_sphere(24), settings);
        let camera = Calibration::pinhole(64, 48, 60.0, 60.0, 32.0, 24.0);
        let observation = RgbImage::from_fn(64, 48, |c, r| [0.1 + 0.001 * (c + 2 * r) as f32; 3]);
        assert!(cpu.replica(&observation).is_none(), "no frame yet");
        let environment = white_sky();
        let eye = DVec3::new(0.0, 0.5, 4.0);
        let stats = cpu.process(&frame_from(0, &observation, &camera, &environment, eye));
        assert!(stats.fused > 0, "{stats:?}");
        let replica = cpu.replica(&observation).expect("a frame was processed");
        assert_eq!((replica.width, replica.height), (64, 48));
        for (c, r) in [(0, 0), (63, 0), (0, 47), (63, 47)] {
            assert_eq!(replica.get(c, r), observation.get(c, r), "({c}, {r})");
        }
        assert_ne!(replica.get(32, 24), observation.get(32, 24), "the object");
        let smaller = RgbImage::from_fn(32, 24, |_, _| [0.1; 3]);
        assert!(cpu.replica(&smaller).is_none(), "another size");
    }
}
