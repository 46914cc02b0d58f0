//! `report.json`: what a run did, assembled from what the frame loop
//! counted ([`Tally`]), the backend's atlases and the evaluation against
//! the truth ([`Report::assemble`]).

use crate::eval::{Metrics, PatchRow, UncertaintyCalibration};
use crate::image::RgbaImage;
use crate::ingest::source::Rejection;
use crate::recon::Backend;
use crate::recon::adaptive::{Decision, Prediction, SceneFeatures};
use crate::recon::{FrameStats, LightingModel, Settings};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageMillis {
    /// Reading and checking frame images.
    pub ingest: f64,
    /// Everything the backend does per frame (lights, inverse texturing,
    /// irradiance with shadows, ratio, fusion).
    pub reconstruct: f64,
    /// Building the geometry atlas and BVH (once).
    pub setup: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub format: String,
    pub capture: String,
    pub backend: Backend,
    /// The GPU adapter used, for the GPU backend.
    pub adapter: Option<String>,
    pub settings: Settings,
    pub frames_in_capture: usize,
    pub frames_read: usize,
    pub frames_rejected: Vec<Rejection>,
    /// True when the run was stopped (Ctrl-C) before the last frame.
    pub interrupted: bool,
    pub layout_texels: usize,
    pub estimated_texels: usize,
    pub coverage: f64,
    /// Milliseconds per stage, summed over frames.
    pub total_millis: StageMillis,
    /// Milliseconds per frame, mean over the frames processed.
    pub mean_frame_millis: StageMillis,
    pub texel_totals: FrameStats,
    pub warnings: Vec<String>,
    /// Present where the capture has ground truth.
    pub error: Option<Metrics>,
    /// Where the capture has ground truth: the share of texel channels whose
    /// true error `uncertainty.exr`'s σ covers (1σ, 2σ, 3σ) and the
    /// reliability diagram's bins.
    #[serde(default)]
    pub uncertainty_calibration: Option<UncertaintyCalibration>,
    /// The same for the statistical part alone
    /// (`uncertainty_statistical.exr`).
    #[serde(default)]
    pub statistical_uncertainty_calibration: Option<UncertaintyCalibration>,
    /// Present where the capture describes chart patches.
    pub patches: Option<Vec<PatchRow>>,
    /// Adaptive lighting: each choice made, when and why.
    #[serde(default)]
    pub lighting_choices: Vec<LightingChoice>,
    /// Present where the light camera did not see the whole sphere.
    #[serde(default)]
    pub environment_masked: Option<EnvironmentMasking>,
    /// Seconds from the start of the run (setup included) until a frame
    /// was first fused.
    #[serde(default)]
    pub seconds_to_first_fused_frame: Option<f64>,
    /// Each rung whose visibility was traced in the background
    /// (`--setup`): what, how long, and when it took over.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub background_setups: Vec<crate::recon::prepare::SetupRecord>,
    /// Adaptive lighting: what each rung run measured per frame
    /// (reconstruction, after its first frame), beside the predictions in
    /// `lighting_choices`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rung_millis: Vec<crate::recon::adaptive::RungCost>,
    /// Whether ρ is absolute (a radiometric match between the cameras was
    /// applied) or relative. Reports from before it say nothing: relative.
    #[serde(default)]
    pub radiometry: Radiometry,
    /// With `--view`: the wgpu device the window ran on, "shared with the
    /// reconstruction (adapter)" (the GPU backend's own device: the atlas
    /// reaches the window by a GPU-side copy) or "own (adapter)".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window_device: Option<String>,
}

/// The unit of ρ in a report.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RhoScale {
    /// A gain between the cameras was divided out: ρ is a reflectance.
    Absolute,
    /// No gain applied: ρ is right in its ratios between texels, and off
    /// in its level by whatever gain there is between the cameras.
    #[default]
    Relative,
}

/// How ρ relates to reflectance: the radiometric match applied, if any.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Radiometry {
    pub rho: RhoScale,
    /// The gain divided out, per channel (R, G, B).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<[f64; 3]>,
    /// The `rhocap-gain` file it came from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_file: Option<String>,
    /// The colour matrix applied to both cameras (rows R, G, B; linear
    /// sRGB = this · camera RGB), where the file has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_to_srgb: Option<[[f64; 3]; 3]>,
}

/// The report's warning when no gain was applied.
pub const RELATIVE_RHO_WARNING: &str = "ρ is relative: no radiometric match between the cameras was applied (measure one with `rhocap calibrate-gain`, apply it with --gain FILE); a gain between them scales every ρ by the same factor";

impl Radiometry {
    /// What `settings` applied.
    pub fn of(settings: &Settings) -> Self {
        match &settings.observation_gain {
            Some(g) => Self {
                rho: RhoScale::Absolute,
                gain: Some(g.gain),
                gain_file: Some(g.file.clone()),
                camera_to_srgb: g.camera_to_srgb,
            },
            None => Self::default(),
        }
    }
}

/// How much of the sphere the light camera did not see (its environment
/// frames' masks, filled in at ingest: `lighting::mask`), over the frames
/// read whose environment had masked texels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvironmentMasking {
    pub frames: usize,
    /// Masked solid angle over 4π: the mean and the largest of them.
    pub mean_fraction: f64,
    pub max_fraction: f64,
    pub max_frame: usize,
    /// The largest share in latitude bands the camera saw none of, filled
    /// by extrapolation (a fisheye's blind cap): a guess at the ground.
    pub max_extrapolated_fraction: f64,
}

/// Above this masked share of the sphere the report warns: the filled-in
/// light is then more guess than measurement. (A fisheye with a 95° half
/// field misses 45.6 %, so a normal rig stays below.)
pub const MASKED_FRACTION_WARNING: f64 = 0.5;

impl EnvironmentMasking {
    /// Counts frame `frame`, whose environment had `masked` of the sphere
    /// masked (`extrapolated` of it in bands seen nowhere), into `masking`;
    /// a frame with nothing masked is not counted.
    pub fn add(masking: &mut Option<Self>, frame: usize, masked: f64, extrapolated: f64) {
        // Written so that a NaN share counts as nothing masked.
        if !(masked > 0.0) {
            return;
        }
        let m = masking.get_or_insert(Self {
            frames: 0,
            mean_fraction: 0.0,
            max_fraction: 0.0,
            max_frame: frame,
            max_extrapolated_fraction: 0.0,
        });
        m.max_extrapolated_fraction = m.max_extrapolated_fraction.max(extrapolated);
        m.mean_fraction += (masked - m.mean_fraction) / (m.frames + 1) as f64;
        m.frames += 1;
        if masked > m.max_fraction {
            (m.max_fraction, m.max_frame) = (masked, frame);
        }
    }

    /// The report's warning when the largest masked share is above
    /// [`MASKED_FRACTION_WARNING`].
    pub fn warning(&self) -> Option<String> {
        (self.max_fraction > MASKED_FRACTION_WARNING).then(|| {
            format!(
                "frame {}: {:.0} % of the sphere was masked in its environment (filled from the nearest latitude bands); above {:.0} % the light is more guess than measurement",
                self.max_frame,
                self.max_fraction * 100.0,
                MASKED_FRACTION_WARNING * 100.0
            )
        })
    }
}

/// One choice of the adaptive lighting model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LightingChoice {
    /// The frame from which on it applies.
    pub frame: usize,
    pub backend: Backend,
    pub model: LightingModel,
    pub bounces: u32,
    pub predicted_error: f64,
    pub tolerance: f64,
    pub reason: String,
    pub features: SceneFeatures,
    /// Every rung's predicted error, cheapest first.
    pub predictions: Vec<Prediction>,
    /// Whether this decision changed the model (false: the light changed
    /// or the estimate matured, and the model in use still fits).
    pub switched: bool,
    /// Why the choice was made again (first frame, light, estimate).
    pub trigger: String,
    /// The estimate's median σ without the lighting term, where a dearer
    /// rung was weighed against the one in use (`adaptive::hold_within_floor`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty_floor: Option<f64>,
}

impl From<Decision> for LightingChoice {
    fn from(d: Decision) -> Self {
        Self {
            frame: d.frame,
            backend: if d.on_gpu { Backend::Gpu } else { Backend::Cpu },
            model: d.choice.rung.model,
            bounces: d.choice.rung.bounces,
            predicted_error: d.choice.predicted_error,
            tolerance: d.choice.tolerance,
            reason: d.choice.reason,
            features: d.analysis.features,
            predictions: d.analysis.predictions,
            switched: d.switched,
            trigger: d.trigger,
            uncertainty_floor: d.uncertainty_floor,
        }
    }
}

/// What the frame loop counts for the report.
#[derive(Debug, Default)]
pub struct Tally {
    pub frames_read: usize,
    pub rejected: Vec<Rejection>,
    /// Stopped (Ctrl-C) before the last frame.
    pub interrupted: bool,
    pub millis: StageMillis,
    pub totals: FrameStats,
    pub lighting_choices: Vec<LightingChoice>,
    pub masking: Option<EnvironmentMasking>,
    pub first_fused_secs: Option<f64>,
    pub setups: Vec<crate::recon::prepare::SetupRecord>,
    pub rung_costs: Vec<crate::recon::adaptive::RungCost>,
}

impl Tally {
    /// A fused frame: its texel counts and stage times.
    pub fn fused(&mut self, stats: &FrameStats, ingest_millis: f64, reconstruct_millis: f64) {
        self.millis.ingest += ingest_millis;
        self.millis.reconstruct += reconstruct_millis;
        self.frames_read += 1;
        let t = &mut self.totals;
        t.observed += stats.observed;
        t.fused += stats.fused;
        t.withheld_low_irradiance += stats.withheld_low_irradiance;
        t.withheld_implausible += stats.withheld_implausible;
        t.clamped += stats.clamped;
        t.lights = t.lights.max(stats.lights);
    }

    /// The backend's own texel counts over all frames, where it keeps them
    /// (the lights stay the loop's).
    pub fn adopt_backend_totals(&mut self, totals: Option<FrameStats>) {
        if let Some(t) = totals {
            self.totals = FrameStats {
                lights: self.totals.lights,
                ..t
            };
        }
    }
}

/// The figures against the capture's truth (all None without one).
#[derive(Debug, Default)]
pub struct Evaluation {
    pub error: Option<Metrics>,
    pub patches: Option<Vec<PatchRow>>,
    pub uncertainty_calibration: Option<UncertaintyCalibration>,
    pub statistical_uncertainty_calibration: Option<UncertaintyCalibration>,
}

/// Everything a report is made of.
#[derive(Debug)]
pub struct RunSummary<'a> {
    /// Where the frames came from.
    pub capture: String,
    pub backend: Backend,
    pub adapter: Option<String>,
    pub settings: Settings,
    /// Frames the source held (read, rejected before or while reading).
    pub frames_in_capture: usize,
    pub layout_texels: usize,
    /// The source's warnings.
    pub warnings: Vec<String>,
    pub tally: Tally,
    pub evaluation: Evaluation,
    /// The fused albedo (its estimated texels give the coverage).
    pub albedo: &'a RgbaImage,
}

impl Report {
    pub fn assemble(run: RunSummary<'_>) -> Self {
        let RunSummary {
            capture,
            backend,
            adapter,
            settings,
            frames_in_capture,
            layout_texels,
            mut warnings,
            tally,
            evaluation,
            albedo,
        } = run;
        let estimated_texels = albedo.pixels.iter().filter(|p| p[3] > 0.0).count();
        warnings.extend(tally.masking.as_ref().and_then(EnvironmentMasking::warning));
        let radiometry = Radiometry::of(&settings);
        if radiometry.rho == RhoScale::Relative {
            warnings.push(RELATIVE_RHO_WARNING.to_owned());
        }
        let per = tally.frames_read.max(1) as f64;
        Self {
            format: "rhocap-report/1".into(),
            capture,
            backend,
            adapter,
            settings,
            frames_in_capture,
            frames_read: tally.frames_read,
            frames_rejected: tally.rejected,
            interrupted: tally.interrupted,
            layout_texels,
            estimated_texels,
            coverage: if layout_texels > 0 {
                estimated_texels as f64 / layout_texels as f64
            } else {
                0.0
            },
            mean_frame_millis: StageMillis {
                ingest: tally.millis.ingest / per,
                reconstruct: tally.millis.reconstruct / per,
                setup: 0.0,
            },
            total_millis: tally.millis,
            texel_totals: tally.totals,
            warnings,
            error: evaluation.error,
            uncertainty_calibration: evaluation.uncertainty_calibration,
            statistical_uncertainty_calibration: evaluation.statistical_uncertainty_calibration,
            patches: evaluation.patches,
            lighting_choices: tally.lighting_choices,
            environment_masked: tally.masking,
            seconds_to_first_fused_frame: tally.first_fused_secs,
            background_setups: tally.setups,
            rung_millis: tally.rung_costs,
            radiometry,
            window_device: None,
        }
    }
}
