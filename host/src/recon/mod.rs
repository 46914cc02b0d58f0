//! The reconstruction stages, frame by frame, as the paper orders them:
//! inverse texturing (observed radiance L and confidence per texel), inverse
//! lighting (irradiance E from extracted lights with shadows, ρ_t = πL/E)
//! and fusion over frames. Nothing here reads or writes files: `ingest`
//! brings frames in, `output` writes what [`Reconstruction::atlases`] returns.
//!
//! [`cpu`] is the reference implementation (f64 where it matters, exact ray
//! cast visibility). A GPU backend implements the same [`Reconstruction`]
//! trait, so tests can run one frame through both and compare.

pub mod adaptive;
pub mod confidence;
pub mod cpu;
pub mod fusion;
pub mod gpu;
pub mod prepare;
pub mod relight;

/// For the window, which opens the Vulkan driver through eframe.
pub use gpu::context::keep_driver_loaded;
pub mod reflectance;
pub mod uncertainty;

use crate::image::{RgbImage, RgbaImage};
use crate::lighting::{Environment, Extractor};
use glam::DMat4;
use rhocap_shared::camera::Calibration;
use serde::{Deserialize, Serialize};

pub use confidence::ConfidenceWeights;
pub use fusion::FusionRule;
pub use reflectance::ReflectanceRules;

/// Which backend reconstructs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Backend {
    /// The reference: exact ray-cast visibility, f64.
    Cpu,
    /// wgpu: id buffer, packed shadow maps, f32.
    Gpu,
}

/// Everything that changes what the reconstruction computes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub atlas_size: u32,
    pub lights: usize,
    pub extractor: Extractor,
    pub fusion: FusionRule,
    pub confidence: ConfidenceWeights,
    pub reflectance: ReflectanceRules,
    /// GPU: texels per side of each light's shadow map.
    #[serde(default = "default_shadow_tile")]
    pub shadow_tile: u32,
    /// GPU: 3×3 percentage-closer filtering of shadow lookups.
    #[serde(default)]
    pub pcf: bool,
    /// GPU: sample the observation through its mip chain (the paper's
    /// choice against aliasing where atlas texels cover several pixels).
    /// Off by default: the wider footprint mixes in pixels of other
    /// surfaces and the background at silhouettes and occlusion edges,
    /// which the four-tap id check cannot see.
    #[serde(default)]
    pub mipmaps: bool,
    /// The irradiance model (None: the backend's own, the paper's lights
    /// with shadows: ray-traced on the CPU, shadow maps on the GPU).
    #[serde(default)]
    pub lighting: Option<LightingModel>,
    /// Bounces of light between parts of the object, from the current
    /// albedo estimate (0: direct light only).
    #[serde(default)]
    pub bounces: u32,
    /// Direction grid width of the environment model and of the bounces
    /// (height is half).
    #[serde(default = "default_env_grid")]
    pub env_grid: u32,
    /// Arithmetic and storage precision (None: the backend's own, f64 on
    /// the CPU, f32 on the GPU).
    #[serde(default)]
    pub precision: Option<Precision>,
    /// Adaptive lighting: choose the cheapest model predicted within this
    /// many reflectance units of error (None: use `lighting` as given).
    #[serde(default)]
    pub tolerance: Option<f64>,
    /// Adaptive lighting: a dearer rung is not switched to while the rung
    /// in use is predicted under this share of the estimate's uncertainty
    /// floor (`adaptive::hold_within_floor`; 0 never holds).
    #[serde(default = "default_floor_share")]
    pub floor_share: f64,
    /// Background setup: the share of the time frames may take while the
    /// accurate rungs' visibility is traced (`prepare::Setup::pace`; 1:
    /// every frame at once).
    #[serde(default = "default_interim_share")]
    pub interim_share: f64,
    /// Adaptive lighting: a rung measured over this many milliseconds of
    /// reconstruction per frame is not chosen (None: no budget).
    #[serde(default)]
    pub budget_millis: Option<f64>,
    /// GPU: where each frame's lights are extracted (None: on the host
    /// when the adapter is a CPU rasterizer, in compute passes otherwise).
    #[serde(default)]
    pub light_extraction: Option<LightExtraction>,
    /// The radiometric match: the observation camera's gain against the
    /// light camera's, per channel (`rhocap calibrate-gain`). The frame
    /// loop divides every observation by it at ingest, before either
    /// backend sees the frame, so ρ = πL/E comes out absolute (None: ρ is
    /// relative, off by whatever gain the rig has).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observation_gain: Option<ObservationGain>,
}

/// The gain between the cameras (ρ estimated = gain × ρ true), and the
/// file it was measured into.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObservationGain {
    /// Per channel (R, G, B): positive and finite.
    pub gain: [f64; 3],
    /// Linear sRGB = this · camera RGB (rows R, G, B), for both cameras'
    /// radiance: the colour matrix of a `rhocap-gain/2` file
    /// (`eval::radiometry`). `None`: the cameras' own colours.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_to_srgb: Option<[[f64; 3]; 3]>,
    /// Where it came from (a `rhocap-gain` file), for the report.
    pub file: String,
}

impl ObservationGain {
    /// Divides `observation`'s radiance by the gain, per channel (what the
    /// observation camera would have read had it matched the light
    /// camera), then applies the colour matrix.
    pub fn apply(&self, observation: &mut RgbImage) {
        let inverse = self.gain.map(|g| (1.0 / g) as f32);
        for p in &mut observation.pixels {
            for c in 0..3 {
                p[c] *= inverse[c];
            }
        }
        self.apply_colour_matrix(observation);
    }

    /// The colour matrix on the light camera's map (nothing without one).
    pub fn apply_to_environment(&self, environment: &mut std::sync::Arc<RgbImage>) {
        if self.camera_to_srgb.is_some() {
            self.apply_colour_matrix(std::sync::Arc::make_mut(environment));
        }
    }

    fn apply_colour_matrix(&self, image: &mut RgbImage) {
        let Some(m) = self.camera_to_srgb else {
            return;
        };
        let m = m.map(|row| row.map(|v| v as f32));
        for p in &mut image.pixels {
            let v = *p;
            // A mixing can take a dark channel below 0 (noise, or a colour
            // outside sRGB): radiance is not negative.
            *p = m.map(|row| (row[0] * v[0] + row[1] * v[1] + row[2] * v[2]).max(0.0));
        }
    }
}

/// Where the GPU backend extracts each frame's lights from the
/// environment. Both give the same lights up to f32 rounding (the compute
/// passes are tested against the host's extractor).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LightExtraction {
    /// Compute passes on the GPU, the lights left in its buffers (no
    /// readback).
    Compute,
    /// The host's extractor (the CPU backend's), its lights uploaded. On a
    /// CPU rasterizer (lavapipe) the compute passes share the host's cores
    /// and cost more of them: their rounds run in one workgroup each.
    Host,
}

fn default_env_grid() -> u32 {
    64
}

fn default_floor_share() -> f64 {
    adaptive::FLOOR_SHARE
}

fn default_interim_share() -> f64 {
    prepare::INTERIM_SHARE
}

/// The rungs of the lighting ladder, cheapest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LightingModel {
    /// Nine SH coefficients, no visibility (Ramamoorthi & Hanrahan 2001).
    Sh9,
    /// The sun as its own light with a shadow, the rest of the sky as SH9
    /// without visibility.
    SunSh9,
    /// N directional lights, no visibility.
    Lights,
    /// N lights with one shadow map each (the paper).
    ShadowMaps,
    /// N lights with a shadow ray per texel and light.
    RayTraced,
    /// The whole environment on a direction grid, with traced visibility.
    Environment,
}

impl LightingModel {
    pub const LADDER: [LightingModel; 6] = [
        LightingModel::Sh9,
        LightingModel::SunSh9,
        LightingModel::Lights,
        LightingModel::ShadowMaps,
        LightingModel::RayTraced,
        LightingModel::Environment,
    ];

    pub fn name(self) -> &'static str {
        match self {
            LightingModel::Sh9 => "sh9",
            LightingModel::SunSh9 => "sun-sh9",
            LightingModel::Lights => "lights",
            LightingModel::ShadowMaps => "shadow-maps",
            LightingModel::RayTraced => "ray-traced",
            LightingModel::Environment => "environment",
        }
    }

    /// Whether the model knows that the object is in its own way.
    pub fn has_visibility(self) -> bool {
        !matches!(self, LightingModel::Sh9 | LightingModel::Lights)
    }

    /// Whether it uses the N extracted lights.
    pub fn uses_lights(self) -> bool {
        matches!(
            self,
            LightingModel::Lights | LightingModel::ShadowMaps | LightingModel::RayTraced
        )
    }
}

impl std::fmt::Display for LightingModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Precision of the per-texel arithmetic and of what is kept between frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    /// Observations and the fused atlas stored as half floats (observations
    /// with a per-frame power-of-two exposure scale), arithmetic in f32.
    F16,
    /// f32 arithmetic and accumulators.
    F32,
    /// f64 throughout (the reference).
    F64,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F16 => "f16",
            Precision::F32 => "f32",
            Precision::F64 => "f64",
        }
    }

    /// `v` rounded to this precision's arithmetic type (f16 arithmetic is
    /// f32: only storage is half).
    pub fn arithmetic(self, v: f64) -> f64 {
        match self {
            Precision::F64 => v,
            Precision::F32 | Precision::F16 => v as f32 as f64,
        }
    }

    /// `v` rounded to this precision's storage type.
    pub fn storage(self, v: f64) -> f64 {
        match self {
            Precision::F64 => v,
            Precision::F32 => v as f32 as f64,
            Precision::F16 => half::f16::from_f64(v).to_f64(),
        }
    }
}

fn default_shadow_tile() -> u32 {
    128
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            atlas_size: 512,
            lights: 64,
            extractor: Extractor::Inversion,
            fusion: FusionRule::Mean,
            confidence: ConfidenceWeights::default(),
            reflectance: ReflectanceRules::default(),
            shadow_tile: default_shadow_tile(),
            pcf: false,
            mipmaps: false,
            lighting: None,
            bounces: 0,
            env_grid: default_env_grid(),
            precision: None,
            tolerance: None,
            floor_share: default_floor_share(),
            interim_share: default_interim_share(),
            budget_millis: None,
            light_extraction: None,
            observation_gain: None,
        }
    }
}

/// One synchronised moment of the capture: what both cameras saw, and where
/// the observation camera was.
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    pub index: usize,
    pub time_secs: f64,
    pub observation: &'a RgbImage,
    pub camera: &'a Calibration,
    pub environment: &'a Environment,
    /// Camera to world, OpenGL camera axes (x right, y up, looking along −z).
    pub world_from_camera: DMat4,
    /// The pixels the camera sent, where it sent only part of the image
    /// (the region the object projects into); nothing outside is observed.
    /// `None`: the whole image.
    pub observed_region: Option<rhocap_shared::codes::PixelRegion>,
}

/// What happened to one frame's texels (for progress and the report).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameStats {
    /// Texels with a usable observation (confidence > 0).
    pub observed: usize,
    /// Texels whose estimate was fused.
    pub fused: usize,
    /// Observed but withheld: irradiance too small for a stable ratio.
    pub withheld_low_irradiance: usize,
    /// Observed but withheld: ρ far above 1 (a missed shadow or highlight).
    pub withheld_implausible: usize,
    /// Estimates above 1 (up to the rejection limit) that were clamped.
    pub clamped: usize,
    pub lights: usize,
}

/// The outputs of a reconstruction, in the atlas layout of the capture spec.
#[derive(Clone, Debug)]
pub struct Atlases {
    /// ρ per channel; A = 1 where estimated, else 0 (and RGB 0).
    pub albedo: RgbaImage,
    /// The total σ per channel: the statistical part widened for few
    /// samples, with the resolution and lighting terms
    /// (`uncertainty`, docs/uncertainty.md); A as albedo. What every
    /// consumer reads.
    pub uncertainty: RgbaImage,
    /// The statistical part alone: the standard error of the fused samples
    /// per channel (`uncertainty_statistical.exr`); A as albedo.
    pub statistical_uncertainty: RgbaImage,
    /// R = summed confidence, G = number of fused observations,
    /// B = mean confidence; A as albedo.
    pub confidence: RgbaImage,
}

impl Atlases {
    /// The median over estimated texels of the channels' mean total σ
    /// (None before any texel is estimated).
    pub fn median_uncertainty(&self) -> Option<f64> {
        let mut sigmas: Vec<f64> = self
            .albedo
            .pixels
            .iter()
            .zip(&self.uncertainty.pixels)
            .filter(|(a, _)| a[3] > 0.0)
            .map(|(_, u)| (u[0] as f64 + u[1] as f64 + u[2] as f64) / 3.0)
            .filter(|s| s.is_finite())
            .collect();
        if sigmas.is_empty() {
            return None;
        }
        let mid = sigmas.len() / 2;
        let (_, m, _) = sigmas.select_nth_unstable_by(mid, f64::total_cmp);
        Some(*m)
    }
}

/// A reconstruction backend: fed frames in time order.
pub trait Reconstruction {
    fn process(&mut self, frame: &Frame<'_>) -> FrameStats;
    fn atlases(&self) -> Atlases;
    /// The estimate's uncertainty floor: the median σ without the lighting
    /// term (the statistical part widened for few samples, and the
    /// resolution term), what no lighting rung takes off. None before any
    /// texel is estimated.
    fn uncertainty_floor(&self) -> Option<f64>;
    /// Texels inside the UV layout (the denominator of coverage).
    fn layout_texels(&self) -> usize;
    /// Texel counts over all frames, where the backend keeps them itself
    /// (the GPU counts on the device instead of per frame).
    fn totals(&self) -> Option<FrameStats> {
        None
    }
    /// Whether its frames are computed on the CPU's cores (the CPU
    /// backend, a software rasterizer), which a background trace shares.
    fn computes_on_the_cpu(&self) -> bool {
        true
    }
    /// The virtual replica of the last frame processed: the mesh with the
    /// estimated albedo under that frame's lights, with shadows, over
    /// that frame's image (HDR, its scale). `observation` must be that
    /// image: the caller holds it, so that a backend keeps no copy of
    /// every frame's (16 MB a megapixel frame); a backend that has the
    /// frame's image already (the GPU's, on its device) draws over its
    /// own. None before a frame, or for an image of another size than the
    /// frame's camera.
    fn replica(&mut self, _observation: &RgbImage) -> Option<RgbImage> {
        None
    }
    /// Waits until the frames given so far are done (benchmarks time with
    /// it; the frame loop never calls it).
    fn sync(&mut self) {}
    /// The lighting model in use.
    fn lighting(&self) -> LightingModel;
    /// The bounces in use.
    fn bounces(&self) -> u32 {
        0
    }
    /// Whether this backend implements `model`.
    fn supports(&self, model: LightingModel) -> bool;
    /// Switches the lighting model and bounce count from the next frame on
    /// (the adaptive choice calls this when the light changes), tracing
    /// what the model needs and the backend does not hold (see
    /// [`Self::needs`]). The estimate fused so far is re-lit into the new
    /// model where the backend can (docs/lighting-models.md, "Background
    /// setup").
    fn set_lighting(&mut self, model: LightingModel, bounces: u32) -> Result<(), Unsupported>;
    /// What `set_lighting(model, bounces)` would trace first.
    fn needs(&self, _model: LightingModel, _bounces: u32) -> prepare::Needs {
        prepare::Needs::default()
    }
    /// Traced visibility from elsewhere (a background setup), kept for
    /// `set_lighting`.
    fn adopt(&mut self, _prepared: &prepare::Prepared) {}
    /// The fused estimate where it lives on a GPU (the window copies it
    /// from there on the same device, never through the CPU).
    fn fused_on_gpu(&self) -> Option<FusedOnGpu> {
        None
    }
}

/// A backend's fused estimate on its device: per texel (row-major, row 0
/// at the top, as the atlases) `vec4<f32>`: the mean ρ (rgb) and the summed
/// confidence; handles, cheap to clone, read by a GPU-side copy only.
#[derive(Clone, Debug)]
pub struct FusedOnGpu {
    pub device: wgpu::Device,
    pub mean: wgpu::Buffer,
    pub width: u32,
    pub height: u32,
}

/// A setting the backend does not implement.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("the {backend} backend does not implement {what}")]
pub struct Unsupported {
    pub backend: &'static str,
    pub what: String,
}
