//! The CPU reference backend: exact ray-cast visibility for both the
//! observation (texel → camera) and the shadows (texel → each light), f64
//! arithmetic, rayon over texels. It is the accurate end of the
//! speed/accuracy trade and the oracle the GPU backend is tested against.

pub mod irradiance;
pub mod texturing;

use super::fusion::TexelAccumulator;
use super::reflectance::Ratio;
use super::{Atlases, Frame, FrameStats, Reconstruction, Settings, confidence::FrameContext};
use crate::image::RgbaImage;
use crate::lighting::{DirectionalLight, extract_lights};
use crate::scene::{GeometryAtlas, Mesh, RayCaster};
use glam::{DMat4, DVec3};
use rayon::prelude::*;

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
}

#[derive(Debug)]
struct LastFrame {
    lights: Vec<DirectionalLight>,
    camera: rhocap_shared::camera::Calibration,
    world_from_camera: DMat4,
    observation: crate::image::RgbImage,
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
        let caster = RayCaster::new(&mesh);
        let geometry = GeometryAtlas::build(&mesh, settings.atlas_size, settings.atlas_size);
        let (object_centre, object_radius) = mesh.bounding_sphere();
        let texels = geometry.texels.len();
        Self {
            settings,
            mesh,
            caster,
            geometry,
            object_centre,
            object_radius,
            accumulators: vec![TexelAccumulator::default(); texels],
            previous_pose: None,
            fixed_lights: None,
            timings: CpuStageTimings::default(),
            last: None,
        }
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
        let ctx = FrameContext::new(
            &frame.world_from_camera,
            self.previous_pose,
            frame.time_secs,
            self.object_centre,
            self.object_radius,
            frame.camera.width,
            frame.camera.height,
        );
        let view = texturing::View::new(frame, &self.caster, &self.mesh);
        self.geometry
            .texels
            .par_iter()
            .map(|t| {
                let t = t.as_ref()?;
                let obs = view.observe(t, &ctx, &self.settings.confidence)?;
                Some((obs, irradiance::irradiance(&self.caster, t, lights)))
            })
            .collect()
    }
}

impl Reconstruction for CpuReconstruction {
    fn process(&mut self, frame: &Frame<'_>) -> FrameStats {
        let t0 = std::time::Instant::now();
        let s = &self.settings;
        let lights = match &self.fixed_lights {
            Some(l) => l.clone(),
            None => extract_lights(frame.environment, s.lights, s.extractor),
        };
        let mut max_irradiance = [0.0f64; 3];
        for l in &lights {
            for c in 0..3 {
                max_irradiance[c] += l.irradiance[c];
            }
        }
        let ctx = FrameContext::new(
            &frame.world_from_camera,
            self.previous_pose,
            frame.time_secs,
            self.object_centre,
            self.object_radius,
            frame.camera.width,
            frame.camera.height,
        );
        self.previous_pose = Some((frame.time_secs, frame.world_from_camera));
        let t1 = std::time::Instant::now();
        let view = texturing::View::new(frame, &self.caster, &self.mesh);
        let t2 = std::time::Instant::now();
        let (geometry, caster) = (&self.geometry, &self.caster);
        let stats = self
            .accumulators
            .par_iter_mut()
            .zip(geometry.texels.par_iter())
            .map(|(acc, texel)| {
                let mut st = FrameStats::default();
                let Some(texel) = texel else { return st };
                let Some(obs) = view.observe(texel, &ctx, &s.confidence) else {
                    return st;
                };
                st.observed = 1;
                let e = irradiance::irradiance(caster, texel, &lights);
                match s.reflectance.ratio(obs.radiance, e, max_irradiance) {
                    Ratio::Estimate { rho, clamped } => {
                        acc.add(s.fusion, rho, obs.confidence);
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
        self.last = Some(LastFrame {
            lights: lights.clone(),
            camera: *frame.camera,
            world_from_camera: frame.world_from_camera,
            observation: frame.observation.clone(),
        });
        FrameStats {
            lights: lights.len(),
            ..stats
        }
    }

    fn atlases(&self) -> Atlases {
        atlases_from_accumulators(
            self.settings.atlas_size,
            self.settings.atlas_size,
            &self.accumulators,
            self.settings.fusion,
        )
    }

    fn layout_texels(&self) -> usize {
        self.geometry.covered()
    }

    fn replica(&mut self) -> Option<crate::image::RgbImage> {
        let last = self.last.as_ref()?;
        let albedo = self.atlases().albedo;
        Some(crate::render::cpu_replica(
            &self.mesh,
            &self.caster,
            &albedo,
            &last.lights,
            &last.camera,
            &last.world_from_camera,
            &last.observation,
        ))
    }
}

/// The output images of a set of per-texel accumulators.
pub fn atlases_from_accumulators(
    width: u32,
    height: u32,
    accumulators: &[TexelAccumulator],
    rule: super::FusionRule,
) -> Atlases {
    let mut albedo = RgbaImage::new(width, height);
    let mut uncertainty = RgbaImage::new(width, height);
    let mut confidence = RgbaImage::new(width, height);
    for (i, acc) in accumulators.iter().enumerate() {
        if acc.count == 0 {
            continue;
        }
        let m = acc.mean.map(|v| v as f32);
        let se = acc.standard_error(rule).map(|v| v as f32);
        albedo.pixels[i] = [m[0], m[1], m[2], 1.0];
        uncertainty.pixels[i] = [se[0], se[1], se[2], 1.0];
        confidence.pixels[i] = [
            acc.weight as f32,
            acc.count as f32,
            (acc.weight / acc.count as f64) as f32,
            1.0,
        ];
    }
    Atlases {
        albedo,
        uncertainty,
        confidence,
    }
}
