//! The loop that drives the stages: the only place that knows their order.
//! A capture (or, later, a live stream) becomes frames; each frame goes
//! through the backend; the fused atlases and a report come out.

use crate::eval::{self, Metrics, Patch, PatchRow};
use crate::image::RgbaImage;
use crate::ingest::capture::{Capture, EnvCache, LoadedFrame};
use crate::ingest::source::{FrameError, SourceFrame};
pub use crate::ingest::source::{FrameSource, Rejection};
use crate::lighting::Environment;
pub use crate::output::report::{
    EnvironmentMasking, LightingChoice, MASKED_FRACTION_WARNING, Report, StageMillis,
};
use crate::output::report::{Evaluation, RunSummary, Tally};
use crate::recon::adaptive::{Controller, GpuKind, Rung, interim_rung};
use crate::recon::prepare::Setup;
pub use crate::recon::prepare::SetupMode;
use crate::recon::{Atlases, Frame, FrameStats, Reconstruction, Settings, cpu::CpuReconstruction};
use crate::scene::{GeometryAtlas, Mesh};
use rhocap_shared::camera::Calibration;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

pub use crate::output::Outcome;
pub use crate::recon::Backend;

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
    #[error(transparent)]
    Radiometry(#[from] eval::radiometry::RadiometryError),
    #[error(
        "{0}: no patches: the target's patches (name and uv_rect each) are needed to compare with the ColorChecker; a capture folder lists them in capture.json (`rhocap_synth.patches`), for a recording give --patch-layout FILE"
    )]
    NoPatches(String),
    #[error("{capture}: no patch named `{name}` (it has: {have})")]
    NoSuchPatch {
        capture: String,
        name: String,
        have: String,
    },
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
    /// The same fused estimate on the backend's device (GPU backend), for
    /// a window on that device to copy there.
    pub fused_on_gpu: Option<crate::recon::FusedOnGpu>,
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
    /// When the accurate rungs' visibility is traced (before the first
    /// frame, or in the background while a cheaper rung fuses).
    pub setup: SetupMode,
}

/// The chart patches a capture describes (under `rhocap_synth.patches`).
pub fn capture_patches(capture: &Capture) -> Option<Vec<Patch>> {
    let patches: Vec<Patch> = serde_json::from_value(capture.extra.get("patches")?.clone()).ok()?;
    (!patches.is_empty()).then_some(patches)
}

/// The patches of `target` to compare, each with the target's known
/// reflectance: `patches` (the source's own, or a patch layout file's;
/// those named in `only`, where given), or, for a grey card with none, the
/// whole atlas. `source` names where they came from in errors.
pub fn target_patches(
    patches: Option<Vec<Patch>>,
    source: &str,
    target: &eval::radiometry::Target,
    only: &[String],
) -> Result<Vec<Patch>, PipelineError> {
    use eval::radiometry::{Target, chart_reflectance};
    let mut patches = match (patches, target) {
        (Some(p), _) => p,
        (None, Target::Grey { .. }) if only.is_empty() => vec![Patch {
            name: "the whole atlas".into(),
            uv_rect: [0.0, 0.0, 1.0, 1.0],
            albedo: [0.0; 3],
        }],
        (None, _) => return Err(PipelineError::NoPatches(source.to_owned())),
    };
    if !only.is_empty() {
        let have = patches
            .iter()
            .map(|p| format!("`{}`", p.name))
            .collect::<Vec<_>>()
            .join(", ");
        let named =
            |p: &Patch, n: &str| p.name == n || p.name.split_once(' ').is_some_and(|(_, r)| r == n);
        if let Some(n) = only.iter().find(|n| !patches.iter().any(|p| named(p, n))) {
            return Err(PipelineError::NoSuchPatch {
                capture: source.to_owned(),
                name: n.clone(),
                have,
            });
        }
        patches.retain(|p| only.iter().any(|n| named(p, n)));
    }
    for p in &mut patches {
        p.albedo = match target {
            Target::Colorchecker => chart_reflectance(&p.name)?,
            Target::Grey { reflectance } => [*reflectance; 3],
        };
    }
    Ok(patches)
}

/// What `calibrate_gain` is asked for besides the frames.
#[derive(Debug)]
pub struct GainRequest<'a> {
    pub target: &'a eval::radiometry::Target,
    /// Only these patches, by name (empty: all).
    pub only: &'a [String],
    /// The target's patches from a layout file, in place of the source's.
    pub layout: Option<Vec<Patch>>,
    pub colour_matrix: bool,
}

/// Reconstructs a capture or recording of a target of known reflectance
/// (`source`, of the target's `mesh`) and fits the gain between the two
/// cameras from its patches (and, where asked, the colour matrix).
pub fn calibrate_gain(
    mesh: &Mesh,
    mut source: FrameSource<'_>,
    request: GainRequest<'_>,
    options: &RunOptions,
    progress: &mut dyn Progress,
    stop: &AtomicBool,
) -> Result<(eval::radiometry::GainFile, Outcome), PipelineError> {
    let name = source.name.clone();
    let patches = target_patches(
        request.layout.or(source.patches.take()),
        &name,
        request.target,
        request.only,
    )?;
    // The light's colour for the colour matrix: the irradiance on the
    // target's mean normal from each frame's environment as the frames go
    // by (SH9 of each; only the colour counts).
    let light = std::rc::Rc::new(std::cell::Cell::new([0.0f64; 3]));
    if request.colour_matrix {
        let normal = mean_normal(mesh);
        let world_from_environment = source.world_from_environment;
        let light = light.clone();
        source.frames = Box::new(source.frames.inspect(move |(_, f)| {
            if let Ok(f) = f {
                let env = Environment::new(f.environment.clone(), world_from_environment);
                let e = crate::lighting::sh::Sh9::project(&env).irradiance(normal);
                let mut sum = light.get();
                for c in 0..3 {
                    sum[c] += e[c];
                }
                light.set(sum);
            }
        }));
    }
    let outcome = reconstruct(mesh, source, options, progress, stop)?;
    let rows = eval::patch_table(&outcome.atlases.albedo, &patches);
    let fit = if request.colour_matrix {
        eval::radiometry::fit_with_colour_matrix(&rows, name, request.target.clone(), light.get())?
    } else {
        eval::radiometry::fit(&rows, name, request.target.clone())?
    };
    Ok((fit, outcome))
}

/// The mesh's mean normal, area weighted.
fn mean_normal(mesh: &Mesh) -> glam::DVec3 {
    let mut normal = glam::DVec3::ZERO;
    for t in mesh.triangles.iter() {
        let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
        normal += (b - a).cross(c - a); // twice the area, along the normal
    }
    normal.normalize_or(glam::DVec3::Y)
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
    make_backend_on(requested, mesh, settings, camera, None)
}

/// As [`make_backend`], the GPU backend on `gpu` where given (a device
/// made beforehand, which the window shares) instead of a new one.
fn make_backend_on(
    requested: Option<Backend>,
    mesh: &Mesh,
    settings: &Settings,
    camera: &rhocap_shared::camera::Calibration,
    gpu: Option<&crate::recon::gpu::GpuContext>,
) -> Result<MadeBackend, PipelineError> {
    use crate::recon::gpu::{GpuContext, GpuReconstruction};
    let context = || gpu.map_or_else(GpuContext::new, |c| Ok(c.clone()));
    let cpu = || {
        Box::new(CpuReconstruction::new(mesh.clone(), settings.clone())) as Box<dyn Reconstruction>
    };
    match requested {
        Some(Backend::Cpu) => Ok((cpu(), Backend::Cpu, None)),
        Some(Backend::Gpu) => {
            let ctx = context()?;
            let name = ctx.adapter_name();
            Ok((
                Box::new(GpuReconstruction::new(ctx, mesh, settings.clone(), camera)?),
                Backend::Gpu,
                Some(name),
            ))
        }
        None => match context().and_then(|ctx| {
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

/// As [`make_backend`], but where `setup` traces the chosen rung in the
/// background, the backend starts on `interim` (`setup.0`'s and `.1`)
/// and the chosen rung is asked of `setup`.
fn make_staged_backend(
    requested: Option<Backend>,
    mesh: &Mesh,
    settings: &Settings,
    camera: &Calibration,
    (setup, interim): (&mut Setup, Rung),
    gpu: Option<&crate::recon::gpu::GpuContext>,
) -> Result<MadeBackend, PipelineError> {
    let target = settings.lighting.map(|model| Rung {
        model,
        bounces: settings.bounces,
    });
    let Some(target) = target.filter(|t| setup.defers(*t)) else {
        return make_backend_on(requested, mesh, settings, camera, gpu);
    };
    let mut first = settings.clone();
    (first.lighting, first.bounces) = (Some(interim.model), interim.bounces);
    let mut made = make_backend_on(requested, mesh, &first, camera, gpu)?;
    if let Err(e) = setup.set_lighting(made.0.as_mut(), target, 0) {
        tracing::warn!("{e}; staying with {interim}");
    }
    Ok(made)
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
                .map_err(FrameError::from),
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

/// The frame loop: any source, any backend. Per frame: ingest (the next
/// frame, or its rejection), the adaptive choice made again where the light
/// or the estimate changed, the backend's estimate and fusion, progress and
/// the snapshot; then the report.
pub fn reconstruct(
    mesh: &Mesh,
    source: FrameSource<'_>,
    options: &RunOptions,
    progress: &mut dyn Progress,
    stop: &AtomicBool,
) -> Result<Outcome, PipelineError> {
    reconstruct_on(mesh, source, options, None, progress, stop)
}

/// As [`reconstruct`], the GPU backend (where the run uses it) on `gpu`, a
/// device made beforehand: the window of `--view` runs on it too.
pub fn reconstruct_on(
    mesh: &Mesh,
    source: FrameSource<'_>,
    options: &RunOptions,
    gpu: Option<&crate::recon::gpu::GpuContext>,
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
        rejected,
        warnings,
        truth,
        patches,
    } = source;
    let mut settings = options.settings.clone();
    settings.atlas_size = atlas_size(options.atlas_size, truth.as_ref())?;
    let start = start_adaptive(
        mesh,
        frames,
        world_from_environment,
        &mut settings,
        options,
        gpu,
    );
    let (mut frames, mut adaptive) = (start.frames, start.controller);
    let mut setup = Setup::new(options.setup, mesh, settings.atlas_size)
        .with_interim_share(settings.interim_share);
    let (mut backend, chosen, adapter) = make_staged_backend(
        start.requested,
        mesh,
        &settings,
        &camera,
        (&mut setup, start.interim),
        gpu,
    )?;
    // Frames on a hardware GPU leave the CPU's cores to the tracing.
    if !backend.computes_on_the_cpu() {
        setup.set_interim_share(1.0);
    }
    let frames_in_capture = expected + rejected.len();
    let mut tally = Tally {
        millis: StageMillis {
            setup: t_setup.elapsed().as_secs_f64() * 1e3,
            ..Default::default()
        },
        rejected,
        lighting_choices: start.choices,
        ..Default::default()
    };
    progress.start(expected);
    let mut done = 0usize;
    // The last processed frame's image, for the replica over it (moved
    // here, never copied).
    let mut last_observation = None;
    loop {
        if stop.load(Ordering::Relaxed) {
            tally.interrupted = done < expected;
            break;
        }
        // While tracing in the background, frames leave it its share.
        setup.pace();
        let t0 = Instant::now();
        let Some((index, loaded)) = frames.next() else {
            break;
        };
        done += 1;
        let mut loaded = match loaded {
            Ok(f) => f,
            Err(e) => {
                let reason = e.to_string();
                progress.frame(done, index, Err(&reason));
                tally.rejected.push(Rejection {
                    frame: index,
                    reason,
                });
                continue;
            }
        };
        // The radiometric match, here so that both backends (and live runs)
        // get the same matched observation.
        if let Some(gain) = &settings.observation_gain {
            gain.apply(&mut loaded.observation);
            gain.apply_to_environment(&mut loaded.environment);
        }
        let t1 = Instant::now();
        EnvironmentMasking::add(
            &mut tally.masking,
            loaded.index,
            loaded.environment_masked_fraction,
            loaded.environment_extrapolated_fraction,
        );
        let environment = Environment::new(loaded.environment.clone(), world_from_environment);
        let frame = as_frame(&loaded, &camera, &environment);
        setup.poll(backend.as_mut(), tally.frames_read);
        if let Some(a) = adaptive.as_mut()
            && let Some(d) = a.revisit(
                &environment,
                &mut settings,
                frame.index,
                tally.frames_read,
                chosen == Backend::Gpu,
                backend.as_mut(),
                &mut setup,
            )
        {
            tally.lighting_choices.push(d.into());
        }
        let rung = Rung {
            model: backend.lighting(),
            bounces: backend.bounces(),
        };
        let t_process = Instant::now();
        let stats = backend.process(&frame);
        let t2 = Instant::now();
        // The frame's work past loading it: masking, a switch, fusion.
        setup.fused_for((t2 - t1).as_secs_f64());
        let (ingest_ms, reconstruct_ms) = (millis(t1 - t0), millis(t2 - t1));
        if let Some(a) = adaptive.as_mut()
            && let Some(d) = a.timed(
                (rung, chosen == Backend::Gpu, millis(t2 - t_process)),
                &environment,
                &mut settings,
                frame.index,
                tally.frames_read + 1,
                backend.as_mut(),
                &mut setup,
            )
        {
            tally.lighting_choices.push(d.into());
        }
        tally.fused(&stats, ingest_ms, reconstruct_ms);
        if tally.first_fused_secs.is_none() && stats.fused > 0 {
            tally.first_fused_secs = Some(t_setup.elapsed().as_secs_f64());
        }
        progress.timing(ingest_ms, reconstruct_ms);
        progress.frame(done, index, Ok(&stats));
        if progress.snapshot_due(tally.frames_read) {
            hand_snapshot(progress, backend.as_mut(), options, &tally, &frame, &stats);
        }
        last_observation = Some(loaded.observation);
    }
    progress.finish();
    tally.setups = std::mem::take(&mut setup.records);
    tally.rung_costs = adaptive
        .as_ref()
        .map_or_else(Vec::new, |a| a.costs().to_vec());
    tally.adopt_backend_totals(backend.totals());
    let atlases = backend.atlases();
    let replica = last_observation
        .filter(|_| options.replica)
        .and_then(|o| backend.replica(&o));
    let evaluation = match &truth {
        Some(t) => evaluate_run(mesh, &atlases, t, patches.as_deref())?,
        None => Evaluation::default(),
    };
    let report = Report::assemble(RunSummary {
        capture: name,
        backend: chosen,
        adapter,
        settings,
        frames_in_capture,
        layout_texels: backend.layout_texels(),
        warnings,
        tally,
        evaluation,
        albedo: &atlases.albedo,
    });
    Ok(Outcome {
        atlases,
        report,
        replica,
    })
}

fn millis(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// The atlas side: the one asked for, else the truth's (when square),
/// else 512; within 1..=8192.
fn atlas_size(requested: Option<u32>, truth: Option<&RgbaImage>) -> Result<u32, PipelineError> {
    let size = match (requested, truth) {
        (Some(n), _) => n,
        (None, Some(t)) if t.width == t.height => t.width,
        (None, _) => 512,
    };
    if !(1..=8192).contains(&size) {
        return Err(PipelineError::AtlasSize(size));
    }
    Ok(size)
}

/// A loaded frame as the backends see it.
fn as_frame<'a>(
    loaded: &'a LoadedFrame,
    camera: &'a Calibration,
    environment: &'a Environment,
) -> Frame<'a> {
    Frame {
        index: loaded.index,
        time_secs: loaded.time_secs,
        observation: &loaded.observation,
        camera,
        environment,
        world_from_camera: loaded.world_from_camera,
        observed_region: loaded.observed_region,
    }
}

/// The frames of a source, in order.
type Frames<'a> = Box<dyn Iterator<Item = SourceFrame> + 'a>;

/// Where the adaptive choice leaves the run before the backend exists.
struct AdaptiveStart<'a> {
    /// The source's frames, those looked at first included.
    frames: Frames<'a>,
    /// The backend to make (the choice's, where it made one).
    requested: Option<Backend>,
    controller: Option<Controller>,
    choices: Vec<LightingChoice>,
    /// The rung to fuse under while the chosen one is traced.
    interim: Rung,
}

/// Adaptive lighting (a tolerance and no model asked for): looks at the
/// first usable frame's light before the backend exists, since the choice
/// may need the CPU's rungs. The frames read to find it are handed back.
fn start_adaptive<'a>(
    mesh: &Mesh,
    mut frames: Frames<'a>,
    world_from_environment: glam::DMat3,
    settings: &mut Settings,
    options: &RunOptions,
    gpu: Option<&crate::recon::gpu::GpuContext>,
) -> AdaptiveStart<'a> {
    let requested = options.backend;
    let (Some(tolerance), None) = (settings.tolerance, settings.lighting) else {
        return AdaptiveStart {
            frames,
            requested,
            controller: None,
            choices: Vec::new(),
            interim: interim_rung(None, 0.0),
        };
    };
    let mut looked_at = Vec::new();
    let first = loop {
        match frames.next() {
            Some((i, Ok(f))) => break Some((i, f)),
            Some(bad) => looked_at.push(bad),
            None => break None,
        }
    };
    let mut start = AdaptiveStart {
        frames: Box::new(std::iter::empty()),
        requested,
        controller: None,
        choices: Vec::new(),
        interim: interim_rung(None, 0.0),
    };
    if let Some((i, f)) = first {
        let env = Environment::new(f.environment.clone(), world_from_environment);
        let (controller, decision) = Controller::bootstrap(
            mesh,
            &env,
            settings,
            f.index,
            gpu_kind(requested, gpu),
            requested != Some(Backend::Gpu),
            tolerance,
        );
        if let Some(d) = decision {
            start.requested = Some(if d.on_gpu { Backend::Gpu } else { Backend::Cpu });
            start.interim = interim_rung(Some(&d.analysis), tolerance);
            start.choices.push(d.into());
        }
        start.controller = Some(controller);
        looked_at.push((i, Ok(f)));
    }
    start.frames = Box::new(looked_at.into_iter().chain(frames));
    start
}

/// Which GPU the adaptive choice may count on for `requested`.
fn gpu_kind(requested: Option<Backend>, gpu: Option<&crate::recon::gpu::GpuContext>) -> GpuKind {
    match requested {
        Some(Backend::Cpu) => GpuKind::None,
        _ => match gpu.map_or_else(crate::recon::gpu::GpuContext::new, |c| Ok(c.clone())) {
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
    }
}

/// Hands the state after a fused frame to `progress`.
fn hand_snapshot(
    progress: &mut dyn Progress,
    backend: &mut dyn Reconstruction,
    options: &RunOptions,
    tally: &Tally,
    frame: &Frame<'_>,
    stats: &FrameStats,
) {
    let replica = options
        .replica
        .then(|| backend.replica(frame.observation))
        .flatten();
    progress.snapshot(&Snapshot {
        frames_read: tally.frames_read,
        frame,
        stats,
        lighting: backend.lighting(),
        atlases: &backend.atlases(),
        replica: replica.as_ref(),
        fused_on_gpu: backend.fused_on_gpu(),
    });
}

/// The error figures and the uncertainty's calibration against the truth.
fn evaluate_run(
    mesh: &Mesh,
    atlases: &Atlases,
    truth: &RgbaImage,
    patches: Option<&[Patch]>,
) -> Result<Evaluation, PipelineError> {
    let (error, patches) = evaluate_against(mesh, &atlases.albedo, truth, patches)?;
    let calibration = |sigma| calibration_against(mesh, &atlases.albedo, sigma, truth);
    Ok(Evaluation {
        error,
        patches,
        uncertainty_calibration: Some(calibration(&atlases.uncertainty)?),
        statistical_uncertainty_calibration: Some(calibration(&atlases.statistical_uncertainty)?),
    })
}
