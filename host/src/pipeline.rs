//! The loop that drives the stages: the only place that knows their order.
//! A capture (or, later, a live stream) becomes frames; each frame goes
//! through the backend; the fused atlases and a report come out.

use crate::eval::{self, Metrics, Patch, PatchRow};
use crate::image::RgbaImage;
use crate::ingest::capture::{Capture, EnvCache};
pub use crate::ingest::source::{FrameSource, Rejection};
use crate::lighting::Environment;
use crate::recon::{Atlases, Frame, FrameStats, Reconstruction, Settings, cpu::CpuReconstruction};
use crate::scene::{GeometryAtlas, Mesh};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Backend {
    /// The reference: exact ray-cast visibility, f64.
    Cpu,
    /// wgpu: id buffer, packed shadow maps, f32.
    Gpu,
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Mesh(#[from] crate::scene::MeshError),
    #[error(transparent)]
    Image(#[from] crate::image::ImageError),
    #[error("--atlas-size {0} is outside 1..=8192")]
    AtlasSize(u32),
    #[error(transparent)]
    Eval(#[from] eval::EvalError),
    #[error(transparent)]
    Gpu(#[from] crate::recon::gpu::GpuError),
}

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
    pub uncertainty_calibration: Option<eval::UncertaintyCalibration>,
    /// The same for the statistical part alone
    /// (`uncertainty_statistical.exr`).
    #[serde(default)]
    pub statistical_uncertainty_calibration: Option<eval::UncertaintyCalibration>,
    /// Present where the capture describes chart patches.
    pub patches: Option<Vec<PatchRow>>,
    /// Adaptive lighting: each choice made, when and why.
    #[serde(default)]
    pub lighting_choices: Vec<LightingChoice>,
    /// Present where the light camera did not see the whole sphere.
    #[serde(default)]
    pub environment_masked: Option<EnvironmentMasking>,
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

/// One choice of the adaptive lighting model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LightingChoice {
    /// The frame from which on it applies.
    pub frame: usize,
    pub backend: Backend,
    pub model: crate::recon::LightingModel,
    pub bounces: u32,
    pub predicted_error: f64,
    pub tolerance: f64,
    pub reason: String,
    pub features: crate::recon::adaptive::SceneFeatures,
    /// Every rung's predicted error, cheapest first.
    pub predictions: Vec<crate::recon::adaptive::Prediction>,
    /// Whether this decision changed the model (false: the light changed
    /// or the estimate matured, and the model in use still fits).
    pub switched: bool,
    /// Why the choice was made again (first frame, light, estimate).
    pub trigger: String,
}

/// What the adaptive choice keeps between frames.
struct Adaptive {
    probe: crate::recon::adaptive::SceneProbe,
    candidates: Vec<(bool, crate::recon::adaptive::Candidate)>,
    tolerance: f64,
    signature: crate::recon::adaptive::LightSignature,
    albedo: f64,
    matured: bool,
}

/// Frames after which the estimate's mean albedo replaces the prior in the
/// prediction (interreflection grows with albedo).
const ADAPTIVE_MATURE_FRAMES: usize = 8;

impl Adaptive {
    fn decide(
        &mut self,
        env: &Environment,
        settings: &Settings,
        frame: usize,
        only: Option<bool>,
    ) -> Option<LightingChoice> {
        use crate::recon::adaptive::{choose, unique_rungs};
        let cands: Vec<_> = self
            .candidates
            .iter()
            .filter(|(gpu, _)| only.is_none_or(|g| g == *gpu))
            .copied()
            .collect();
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
        self.signature = crate::recon::adaptive::LightSignature::of(env);
        Some(LightingChoice {
            frame,
            backend: if on_gpu { Backend::Gpu } else { Backend::Cpu },
            model: choice.rung.model,
            bounces: choice.rung.bounces,
            predicted_error: choice.predicted_error,
            tolerance: choice.tolerance,
            reason: choice.reason,
            features: analysis.features,
            predictions: analysis.predictions,
            switched: true,
            trigger: String::new(),
        })
    }
}

/// Mean luminance of the estimated texels (None before any).
fn mean_albedo(atlas: &RgbaImage) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for p in atlas.pixels.iter().filter(|p| p[3] > 0.0) {
        sum += crate::lighting::envmap::luminance([p[0] as f64, p[1] as f64, p[2] as f64]);
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

/// Observes a run (progress bar, log lines). Called once per frame.
pub trait Progress {
    fn start(&mut self, frames: usize);
    fn frame(&mut self, done: usize, index: usize, stats: Result<&FrameStats, &str>);
    fn finish(&mut self);
    /// Asked after each fused frame: hand the atlases over now? (`rhocap
    /// live` writes them at an interval.)
    fn snapshot_due(&mut self, _frames_read: usize) -> bool {
        false
    }
    /// The atlases so far, the frame just fused and its replica, when
    /// [`Self::snapshot_due`] said so.
    fn snapshot(&mut self, _snapshot: &Snapshot<'_>) {}
    /// The stage times of the frame about to be reported by [`Self::frame`].
    fn timing(&mut self, _ingest_millis: f64, _reconstruct_millis: f64) {}
}

/// What a snapshot hands out: the state after one fused frame.
#[derive(Debug)]
pub struct Snapshot<'a> {
    /// Frames fused so far (this one included).
    pub frames_read: usize,
    pub frame: &'a Frame<'a>,
    pub stats: &'a FrameStats,
    /// The lighting model this frame was estimated with.
    pub lighting: crate::recon::LightingModel,
    pub atlases: &'a Atlases,
    /// The replica of this frame, where the run renders one.
    pub replica: Option<&'a crate::image::RgbImage>,
}

/// Progress that reports nothing (tests, library use).
#[derive(Debug, Default)]
pub struct Quiet;
impl Progress for Quiet {
    fn start(&mut self, _: usize) {}
    fn frame(&mut self, _: usize, _: usize, _: Result<&FrameStats, &str>) {}
    fn finish(&mut self) {}
}

#[derive(Clone, Debug)]
pub struct RunOptions {
    /// None: the GPU where an adapter exists, else the CPU (with a warning).
    pub backend: Option<Backend>,
    /// None: the ground truth's size if the capture has one, else 512.
    pub atlas_size: Option<u32>,
    pub settings: Settings,
    /// Process at most this many frames (None: all).
    pub max_frames: Option<usize>,
    /// Render the virtual replica of the last frame.
    pub replica: bool,
}

#[derive(Debug)]
pub struct Outcome {
    pub atlases: Atlases,
    pub report: Report,
    /// The virtual replica of the last frame processed (HDR).
    pub replica: Option<crate::image::RgbImage>,
}

/// The chart patches a capture describes (under `rhocap_synth.patches`).
pub fn capture_patches(capture: &Capture) -> Option<Vec<Patch>> {
    let patches: Vec<Patch> = serde_json::from_value(capture.extra.get("patches")?.clone()).ok()?;
    (!patches.is_empty()).then_some(patches)
}

/// Reads the ground truth albedo of a capture, when it has one.
pub fn read_truth(capture: &Capture) -> Result<Option<RgbaImage>, PipelineError> {
    Ok(match &capture.ground_truth_albedo {
        Some(p) => Some(RgbaImage::read_exr(p)?),
        None => None,
    })
}

/// Error figures of an albedo atlas against the capture's truth (None when
/// the capture has no truth).
pub fn evaluate(
    capture: &Capture,
    mesh: &Mesh,
    albedo: &RgbaImage,
) -> Result<(Option<Metrics>, Option<Vec<PatchRow>>), PipelineError> {
    let Some(truth) = read_truth(capture)? else {
        return Ok((None, None));
    };
    evaluate_against(mesh, albedo, &truth, capture_patches(capture).as_deref())
}

/// Error figures of an albedo atlas against a truth atlas.
pub fn evaluate_against(
    mesh: &Mesh,
    albedo: &RgbaImage,
    truth: &RgbaImage,
    patches: Option<&[Patch]>,
) -> Result<(Option<Metrics>, Option<Vec<PatchRow>>), PipelineError> {
    let layout: Vec<bool> = GeometryAtlas::build(mesh, albedo.width, albedo.height)
        .texels
        .iter()
        .map(Option::is_some)
        .collect();
    let metrics = eval::compare(albedo, truth, &layout)?;
    Ok((Some(metrics), patches.map(|p| eval::patch_table(albedo, p))))
}

/// How well `uncertainty` (σ per channel, `uncertainty.exr`) covers the true
/// error of `albedo` against `truth`, over the estimated layout texels.
pub fn calibration_against(
    mesh: &Mesh,
    albedo: &RgbaImage,
    uncertainty: &RgbaImage,
    truth: &RgbaImage,
) -> Result<eval::UncertaintyCalibration, PipelineError> {
    // The sizes: the estimate against the truth as `compare` checks them,
    // the uncertainty against the estimate the same way.
    eval::compare(albedo, truth, &[])?;
    eval::compare(uncertainty, albedo, &[])?;
    let layout: Vec<bool> = GeometryAtlas::build(mesh, albedo.width, albedo.height)
        .texels
        .iter()
        .map(Option::is_some)
        .collect();
    Ok(eval::calibration::calibration(
        albedo,
        uncertainty,
        truth,
        &layout,
    ))
}

/// A backend, which one it is, and the GPU adapter's name.
pub type MadeBackend = (Box<dyn Reconstruction>, Backend, Option<String>);

/// The backend to run: the one asked for, or (None) the GPU where an
/// adapter exists and the CPU otherwise.
pub fn make_backend(
    requested: Option<Backend>,
    mesh: &Mesh,
    settings: &Settings,
    camera: &rhocap_shared::camera::Calibration,
) -> Result<MadeBackend, PipelineError> {
    use crate::recon::gpu::{GpuContext, GpuReconstruction};
    let cpu = || {
        Box::new(CpuReconstruction::new(mesh.clone(), settings.clone())) as Box<dyn Reconstruction>
    };
    match requested {
        Some(Backend::Cpu) => Ok((cpu(), Backend::Cpu, None)),
        Some(Backend::Gpu) => {
            let ctx = GpuContext::new()?;
            let name = ctx.adapter_name();
            Ok((
                Box::new(GpuReconstruction::new(ctx, mesh, settings.clone(), camera)?),
                Backend::Gpu,
                Some(name),
            ))
        }
        None => match GpuContext::new().and_then(|ctx| {
            let name = ctx.adapter_name();
            GpuReconstruction::new(ctx, mesh, settings.clone(), camera).map(|g| (g, name))
        }) {
            Ok((g, name)) => Ok((Box::new(g), Backend::Gpu, Some(name))),
            Err(e) => {
                tracing::warn!("{e}; using the CPU backend");
                Ok((cpu(), Backend::Cpu, None))
            }
        },
    }
}

/// A capture folder as a frame source (images are read frame by frame).
pub fn capture_source<'a>(
    capture: &'a Capture,
    max_frames: Option<usize>,
) -> Result<FrameSource<'a>, PipelineError> {
    let entries: Vec<_> = capture
        .frames
        .iter()
        .take(max_frames.unwrap_or(usize::MAX))
        .collect();
    let expected = entries.len();
    let mut cache = EnvCache::default();
    let frames = entries.into_iter().map(move |entry| {
        (
            entry.index,
            capture
                .load_frame(entry, &mut cache)
                .map_err(|e| e.to_string()),
        )
    });
    Ok(FrameSource {
        name: capture.dir.display().to_string(),
        camera: capture.observation_camera,
        world_from_environment: capture.world_from_environment,
        frames: Box::new(frames),
        expected,
        rejected: capture
            .rejected
            .iter()
            .map(|r| Rejection {
                frame: r.index,
                reason: r.reason.clone(),
            })
            .collect(),
        warnings: capture.warnings.clone(),
        truth: read_truth(capture)?,
        patches: capture_patches(capture),
    })
}

/// Runs a whole capture through the backend, in time order. Bad frames are
/// reported and skipped; `stop` (set by Ctrl-C) ends the loop early and
/// what was fused so far is still returned.
pub fn reconstruct_capture(
    capture: &Capture,
    options: &RunOptions,
    progress: &mut dyn Progress,
    stop: &AtomicBool,
) -> Result<Outcome, PipelineError> {
    let mesh = Mesh::load_obj(&capture.mesh_path)?;
    reconstruct(
        &mesh,
        capture_source(capture, options.max_frames)?,
        options,
        progress,
        stop,
    )
}

/// The frame loop: any source, any backend.
pub fn reconstruct(
    mesh: &Mesh,
    source: FrameSource<'_>,
    options: &RunOptions,
    progress: &mut dyn Progress,
    stop: &AtomicBool,
) -> Result<Outcome, PipelineError> {
    let t_setup = Instant::now();
    let FrameSource {
        name,
        camera,
        world_from_environment,
        frames,
        expected,
        mut rejected,
        mut warnings,
        truth,
        patches: patch_list,
    } = source;
    let mut settings = options.settings.clone();
    settings.atlas_size = match (options.atlas_size, &truth) {
        (Some(n), _) => n,
        (None, Some(t)) if t.width == t.height => t.width,
        (None, _) => 512,
    };
    if !(1..=8192).contains(&settings.atlas_size) {
        return Err(PipelineError::AtlasSize(settings.atlas_size));
    }
    let mut frames = frames;
    // Adaptive lighting: look at the first usable frame's light before the
    // backend exists, since the choice may need the CPU's rungs.
    let mut pending = Vec::new();
    let mut requested = options.backend;
    let mut adaptive = None;
    let mut lighting_choices = Vec::new();
    if let (Some(tolerance), None) = (settings.tolerance, settings.lighting) {
        let first = loop {
            match frames.next() {
                Some((i, Ok(f))) => break Some((i, f)),
                Some(bad) => pending.push(bad),
                None => break None,
            }
        };
        if let Some((i, f)) = first {
            let env = Environment::new(f.environment.clone(), world_from_environment);
            use crate::recon::adaptive::GpuKind;
            let gpu = match requested {
                Some(Backend::Cpu) => GpuKind::None,
                _ => match crate::recon::gpu::GpuContext::new() {
                    Ok(ctx) if ctx.is_cpu_rasterizer() => GpuKind::Software,
                    Ok(_) => GpuKind::Hardware,
                    Err(e) => {
                        // make_backend reports it where the GPU was asked for.
                        if requested.is_none() {
                            tracing::warn!("{e}; using the CPU backend");
                        }
                        GpuKind::None
                    }
                },
            };
            let cpu_allowed = requested != Some(Backend::Gpu);
            let mut a = Adaptive {
                probe: crate::recon::adaptive::SceneProbe::new(mesh),
                candidates: crate::recon::adaptive::candidates_for(gpu, cpu_allowed),
                tolerance,
                signature: crate::recon::adaptive::LightSignature::of(&env),
                albedo: 0.5,
                matured: false,
            };
            if let Some(mut choice) = a.decide(&env, &settings, f.index, None) {
                choice.trigger = "first frame".into();
                settings.lighting = Some(choice.model);
                settings.bounces = choice.bounces;
                requested = Some(choice.backend);
                tracing::info!("lighting: {} ({})", choice.model, choice.reason);
                lighting_choices.push(choice);
            }
            adaptive = Some(a);
            pending.push((i, Ok(f)));
        }
    }
    let mut frames = pending.into_iter().chain(frames);
    let (mut backend, chosen, adapter) = make_backend(requested, mesh, &settings, &camera)?;
    let setup_ms = t_setup.elapsed().as_secs_f64() * 1e3;
    let frames_in_source = expected + rejected.len();
    progress.start(expected);
    let mut totals = FrameStats::default();
    let mut millis = StageMillis {
        setup: setup_ms,
        ..Default::default()
    };
    let mut read = 0usize;
    let mut interrupted = false;
    let mut done = 0usize;
    let mut masking: Option<EnvironmentMasking> = None;
    loop {
        if stop.load(Ordering::Relaxed) {
            interrupted = done < expected;
            break;
        }
        let t0 = Instant::now();
        let Some((index, loaded)) = frames.next() else {
            break;
        };
        done += 1;
        let loaded = match loaded {
            Ok(f) => f,
            Err(reason) => {
                progress.frame(done, index, Err(&reason));
                rejected.push(Rejection {
                    frame: index,
                    reason,
                });
                continue;
            }
        };
        let t1 = Instant::now();
        if loaded.environment_masked_fraction > 0.0 {
            let f = loaded.environment_masked_fraction;
            let m = masking.get_or_insert(EnvironmentMasking {
                frames: 0,
                mean_fraction: 0.0,
                max_fraction: 0.0,
                max_frame: loaded.index,
                max_extrapolated_fraction: 0.0,
            });
            m.max_extrapolated_fraction = m
                .max_extrapolated_fraction
                .max(loaded.environment_extrapolated_fraction);
            m.mean_fraction += (f - m.mean_fraction) / (m.frames + 1) as f64;
            m.frames += 1;
            if f > m.max_fraction {
                (m.max_fraction, m.max_frame) = (f, loaded.index);
            }
        }
        let environment = Environment::new(loaded.environment.clone(), world_from_environment);
        let frame = Frame {
            index: loaded.index,
            time_secs: loaded.time_secs,
            observation: &loaded.observation,
            camera: &camera,
            environment: &environment,
            world_from_camera: loaded.world_from_camera,
            observed_region: loaded.observed_region,
        };
        if let Some(a) = adaptive.as_mut() {
            // Choose again when the light changes, and once the estimate's
            // own albedo can replace the prior. Only this backend's rungs:
            // the run does not move between backends.
            let mature = !a.matured && read == ADAPTIVE_MATURE_FRAMES;
            if mature {
                a.matured = true;
                if let Some(m) = mean_albedo(&backend.atlases().albedo) {
                    a.albedo = m;
                }
            }
            let changed =
                crate::recon::adaptive::LightSignature::of(&environment).changed_from(&a.signature);
            if (mature || changed)
                && let Some(mut choice) = a.decide(
                    &environment,
                    &settings,
                    frame.index,
                    Some(chosen == Backend::Gpu),
                )
            {
                choice.trigger = if changed {
                    "the light changed".into()
                } else {
                    format!(
                        "the estimate's mean albedo ({:.2}) replaces the prior",
                        a.albedo
                    )
                };
                let current = (backend.lighting(), settings.bounces);
                choice.switched = (choice.model, choice.bounces) != current;
                if choice.switched {
                    match backend.set_lighting(choice.model, choice.bounces) {
                        Ok(()) => {
                            settings.lighting = Some(choice.model);
                            settings.bounces = choice.bounces;
                            tracing::info!(
                                "frame {}: lighting now {} ({})",
                                frame.index,
                                choice.model,
                                choice.reason
                            );
                        }
                        Err(e) => {
                            tracing::warn!("{e}");
                            choice.switched = false;
                        }
                    }
                }
                lighting_choices.push(choice);
            }
        }
        let stats = backend.process(&frame);
        let t2 = Instant::now();
        millis.ingest += (t1 - t0).as_secs_f64() * 1e3;
        millis.reconstruct += (t2 - t1).as_secs_f64() * 1e3;
        read += 1;
        totals.observed += stats.observed;
        totals.fused += stats.fused;
        totals.withheld_low_irradiance += stats.withheld_low_irradiance;
        totals.withheld_implausible += stats.withheld_implausible;
        totals.clamped += stats.clamped;
        totals.lights = totals.lights.max(stats.lights);
        progress.timing((t1 - t0).as_secs_f64() * 1e3, (t2 - t1).as_secs_f64() * 1e3);
        progress.frame(done, index, Ok(&stats));
        if progress.snapshot_due(read) {
            let replica = if options.replica {
                backend.replica()
            } else {
                None
            };
            progress.snapshot(&Snapshot {
                frames_read: read,
                frame: &frame,
                stats: &stats,
                lighting: backend.lighting(),
                atlases: &backend.atlases(),
                replica: replica.as_ref(),
            });
        }
    }
    progress.finish();
    if let Some(t) = backend.totals() {
        totals = FrameStats {
            lights: totals.lights,
            ..t
        };
    }
    let atlases = backend.atlases();
    let replica = if options.replica {
        backend.replica()
    } else {
        None
    };
    let layout_texels = backend.layout_texels();
    let estimated_texels = atlases.albedo.pixels.iter().filter(|p| p[3] > 0.0).count();
    let (error, patches) = match &truth {
        Some(t) => evaluate_against(mesh, &atlases.albedo, t, patch_list.as_deref())?,
        None => (None, None),
    };
    let uncertainty_calibration = match &truth {
        Some(t) => Some(calibration_against(
            mesh,
            &atlases.albedo,
            &atlases.uncertainty,
            t,
        )?),
        None => None,
    };
    let statistical_uncertainty_calibration = match &truth {
        Some(t) => Some(calibration_against(
            mesh,
            &atlases.albedo,
            &atlases.statistical_uncertainty,
            t,
        )?),
        None => None,
    };
    if let Some(m) = &masking
        && m.max_fraction > MASKED_FRACTION_WARNING
    {
        warnings.push(format!(
            "frame {}: {:.0} % of the sphere was masked in its environment (filled from the nearest latitude bands); above {:.0} % the light is more guess than measurement",
            m.max_frame,
            m.max_fraction * 100.0,
            MASKED_FRACTION_WARNING * 100.0
        ));
    }
    let per = read.max(1) as f64;
    let report = Report {
        format: "rhocap-report/1".into(),
        capture: name,
        backend: chosen,
        adapter,
        settings,
        frames_in_capture: frames_in_source,
        frames_read: read,
        frames_rejected: rejected,
        interrupted,
        layout_texels,
        estimated_texels,
        coverage: if layout_texels > 0 {
            estimated_texels as f64 / layout_texels as f64
        } else {
            0.0
        },
        mean_frame_millis: StageMillis {
            ingest: millis.ingest / per,
            reconstruct: millis.reconstruct / per,
            setup: 0.0,
        },
        total_millis: millis,
        texel_totals: totals,
        warnings,
        error,
        uncertainty_calibration,
        statistical_uncertainty_calibration,
        patches,
        lighting_choices,
        environment_masked: masking,
    };
    Ok(Outcome {
        atlases,
        report,
        replica,
    })
}
