//! The `rhocap` command line: argument parsing, progress, Ctrl-C, and
//! turning library errors into messages (once, here).

pub mod bench;
pub mod live;
pub mod progress;
pub mod stdout;
pub mod tradeoff;

use crate::lighting::Extractor;
use crate::pipeline::{self, Backend, RunOptions};
use crate::recon::{FusionRule, Settings};
use anyhow::Context as _;
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Debug, Parser)]
#[command(
    name = "rhocap",
    version,
    about = "Measure diffuse reflectance (albedo) from HDR video under the light that is there"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Reconstruct the albedo atlas of a capture folder.
    Reconstruct(ReconstructArgs),
    /// Compare a reconstruction with the capture's ground truth.
    Eval(EvalArgs),
    /// Benchmark both backends: per-stage ms and frames per second.
    Bench(BenchArgs),
    /// Write a capture folder as a recording (the agent's stream format).
    Record(RecordArgs),
    /// Measure speed against accuracy over the lighting ladder and the
    /// other knobs, on captures with ground truth: a table and a plot.
    Tradeoff(TradeoffArgs),
    /// Reconstruct live from the agent's stream (TCP or serial).
    Live(live::LiveArgs),
    /// Export a reconstruction as an AR asset: glTF 2.0 binary (mesh + albedo
    /// texture) and albedo.png.
    Export(ExportArgs),
    /// Reconstruct a capture with the operator's window open (as
    /// `reconstruct --view`).
    View(ReconstructArgs),
    /// The radiometric match: the gain between the two cameras, from a
    /// capture of a target of known reflectance (the ColorChecker or a grey
    /// card), written as a gain file for `--gain`. Its lighting model is
    /// `environment` unless --lighting or --fps says otherwise: on a flat
    /// target every texel has the same normal, so a cheaper model's error
    /// is the same on every patch and would pass for a gain.
    CalibrateGain(CalibrateGainArgs),
}

#[derive(Debug, clap::Args)]
pub struct CalibrateGainArgs {
    /// The target filmed: a capture folder (its capture.json lists the
    /// patches), or a recording of the rig's stream (`rhocap live
    /// --record`; give --mesh and --patch-layout).
    pub capture: PathBuf,
    /// The target's mesh (OBJ), for a recording (a capture folder names its own).
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Where the target's patches lie in its mesh's UV layout
    /// (`rhocap-patches/1` JSON; `rhocap-tools synth` writes patches.json
    /// for its chart) [default: the capture folder's own].
    #[arg(long, value_name = "FILE")]
    pub patch_layout: Option<PathBuf>,
    /// The target filmed: `colorchecker` (the reflectances of
    /// data/colorchecker.csv, by patch name) or `grey:RHO` (a grey card of
    /// reflectance RHO: every patch, or the whole atlas where the capture
    /// lists none).
    #[arg(long)]
    pub target: String,
    /// Only these patches, by name as the capture lists them (repeat, or
    /// separate with commas) [default: all].
    #[arg(long = "patches", value_delimiter = ',')]
    pub patches: Vec<String>,
    /// The gain file to write (`rhocap-gain/1`; with --colour-matrix,
    /// `rhocap-gain/2`).
    #[arg(long, default_value = "gain.json")]
    pub out: PathBuf,
    /// Also fit a 3×3 colour matrix to linear sRGB shared by both cameras
    /// (the ColorChecker only), applied with the gain by --gain.
    #[arg(long)]
    pub colour_matrix: bool,
    /// Atlas width and height in texels [default: the ground truth's size, else 512].
    #[arg(long)]
    pub atlas_size: Option<u32>,
    /// Process at most this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    #[command(flatten)]
    pub recon: ReconArgs,
}

/// The operator's window (`--view` on `reconstruct` and `live`, and
/// `rhocap view`).
#[derive(Clone, Debug, clap::Args)]
pub struct ViewArgs {
    /// Open the operator's window: the AR composite, the object in 3-D,
    /// the atlas, its uncertainty and coverage, where to film next, plots.
    #[arg(long)]
    pub view: bool,
    /// In the window, estimated texels whose σ (worst channel) is above this
    /// are shown as uncertain.
    #[arg(long, default_value_t = 0.02)]
    pub uncertain_above: f64,
    /// Write screenshots of the window after the first and the last frame
    /// (first.png, last.png, layout.json) into DIR, then close it. The run
    /// waits for the window at every frame.
    #[arg(long, value_name = "DIR")]
    pub screenshots: Option<PathBuf>,
    /// Display updates per second (the window's snapshots of the atlases
    /// and its repaints): each snapshot costs the frame loop a copy of the
    /// atlases (on the GPU backend a readback too) and the window's drawing
    /// shares the machine, so a faster display slows the reconstruction.
    /// With --screenshots the window takes every frame.
    #[arg(long, default_value_t = 4.0)]
    pub view_fps: f64,
    /// The window's wgpu device with the GPU backend.
    #[arg(long, value_enum, default_value_t = ViewDevice::Auto)]
    pub view_device: ViewDevice,
}

/// A window open over a run, after its frame loop.
#[derive(Debug)]
pub struct ViewSession {
    viewer: crate::view::Viewer,
    finisher: crate::view::feed::Finisher,
    closes_itself: bool,
    stop: Arc<AtomicBool>,
}

impl ViewSession {
    /// Tells the window the run is over (with the final atlases) and waits
    /// for it to be closed.
    pub fn finish(self, summary: String, outcome: &pipeline::Outcome) -> anyhow::Result<()> {
        // The run is over: a Ctrl-C from here on closes the window (and is
        // no longer a request to stop the frame loop). Cleared before the
        // window hears of the end, so only a new one closes it.
        RUN_OVER.store(true, Ordering::SeqCst);
        self.stop.store(false, Ordering::SeqCst);
        self.finisher.finished(
            summary,
            outcome.report.frames_read,
            Some(outcome.atlases.clone()),
        );
        if !self.closes_itself {
            eprintln!("rhocap: the outputs are written; close the window or press Ctrl-C to exit");
        }
        Ok(self.viewer.wait()?)
    }
}

/// Which wgpu device the window draws on (`--view-device`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ViewDevice {
    /// The reconstruction's on a GPU; its own on a CPU rasterizer
    /// (lavapipe), where one queue for both made the frame loop slower
    /// (README, "Watching a run").
    Auto,
    /// The GPU backend's device: the atlas reaches the window by a
    /// GPU-side copy.
    Shared,
    /// A device of its own; the atlas through the CPU snapshot.
    Own,
}

/// The GPU backend's device, made before the window opens so that both run
/// on it, where `choice` says so (never with the CPU backend). No adapter:
/// `None`, and the backend's own attempt reports it.
fn view_device(options: &RunOptions, choice: ViewDevice) -> Option<crate::recon::gpu::GpuContext> {
    if options.backend == Some(Backend::Cpu) || choice == ViewDevice::Own {
        return None;
    }
    let ctx = crate::recon::gpu::GpuContext::new().ok()?;
    (choice == ViewDevice::Shared || !ctx.is_cpu_rasterizer()).then_some(ctx)
}

/// The frame loop, with the window when `view` asks for it.
pub fn reconstruct_with_view(
    view: &ViewArgs,
    title: String,
    mesh: &crate::scene::Mesh,
    source: pipeline::FrameSource<'_>,
    options: &RunOptions,
    progress: &mut dyn pipeline::Progress,
    stop: &Arc<AtomicBool>,
    link_status: Option<crate::view::LinkStatus>,
) -> anyhow::Result<(pipeline::Outcome, Option<ViewSession>)> {
    if !view.view {
        return Ok((
            pipeline::reconstruct(mesh, source, options, progress, stop)?,
            None,
        ));
    }
    anyhow::ensure!(
        view.uncertain_above > 0.0 && view.uncertain_above.is_finite(),
        "--uncertain-above must be a positive σ in reflectance units"
    );
    // With the GPU backend the window runs on the reconstruction's device,
    // made here before the window opens and handed to both.
    let gpu = view_device(options, view.view_device);
    let shared = gpu.as_ref().map(|c| crate::view::SharedGpu {
        instance: c.instance.clone(),
        adapter: c.adapter.clone(),
        device: c.device.clone(),
        queue: c.queue.clone(),
    });
    anyhow::ensure!(
        view.view_fps > 0.0 && view.view_fps.is_finite(),
        "--view-fps must be a positive number of display updates per second"
    );
    let (mut feed, rx) = crate::view::feed::channel(
        progress,
        view.screenshots.is_some(),
        shared.as_ref().map(crate::view::SharedGpu::feed_device),
    );
    let finisher = feed.finisher();
    let viewer = crate::view::Viewer::open(
        crate::view::ViewerOptions {
            title,
            uncertain_above: view.uncertain_above,
            screenshots: view.screenshots.clone(),
            lights: options.settings.lights,
            extractor: options.settings.extractor,
            link_status,
            repaint_interval: std::time::Duration::from_secs_f64(1.0 / view.view_fps),
            ..Default::default()
        },
        Arc::new(mesh.clone()),
        source.truth.clone(),
        rx,
        stop.clone(),
        shared,
    )?;
    let mut outcome =
        pipeline::reconstruct_on(mesh, source, options, gpu.as_ref(), &mut feed, stop)?;
    outcome.report.window_device = Some(viewer.device(outcome.report.backend == Backend::Gpu));
    Ok((
        outcome,
        Some(ViewSession {
            viewer,
            finisher,
            closes_itself: view.screenshots.is_some(),
            stop: stop.clone(),
        }),
    ))
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// A reconstruction's output folder (albedo.exr, uncertainty.exr,
    /// confidence.exr, report.json).
    pub out: PathBuf,
    /// The glTF binary to write [default: OUT/model.glb].
    #[arg(long, value_name = "FILE")]
    pub glb: Option<PathBuf>,
    /// The object's mesh (OBJ) [default: the mesh of the capture folder
    /// that report.json names].
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    #[command(flatten)]
    pub texture: TextureArgs,
}

/// How the albedo becomes a texture (`export`, and `--export` on
/// `reconstruct` and `live`).
#[derive(Clone, Debug, clap::Args)]
pub struct TextureArgs {
    /// Bits per sample of the base colour texture.
    #[arg(long, value_enum, default_value_t = TextureBits::Eight)]
    pub texture_bits: TextureBits,
    /// Texels the estimate is grown across UV seams (so bilinear and
    /// mipmapped sampling do not pull in the background).
    #[arg(long, default_value_t = crate::output::texture::DEFAULT_DILATION_TEXELS)]
    pub dilate_texels: u32,
    /// What the atlas's colours are: the observation camera's own channels
    /// (no colour calibration), or linear sRGB primaries (synthetic captures).
    #[arg(long, value_enum, default_value_t = ColourSpaceArg::CameraRgb)]
    pub colour_space: ColourSpaceArg,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TextureBits {
    #[value(name = "8")]
    Eight,
    #[value(name = "16")]
    Sixteen,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ColourSpaceArg {
    CameraRgb,
    Srgb,
}

impl TextureArgs {
    pub fn options(&self) -> crate::output::gltf::ExportOptions {
        use crate::output::{gltf::ColourSpace, texture::Depth};
        crate::output::gltf::ExportOptions {
            depth: match self.texture_bits {
                TextureBits::Eight => Depth::Eight,
                TextureBits::Sixteen => Depth::Sixteen,
            },
            dilation_texels: self.dilate_texels,
            colour_space: match self.colour_space {
                ColourSpaceArg::CameraRgb => ColourSpace::CameraRgb,
                ColourSpaceArg::Srgb => ColourSpace::LinearSrgb,
            },
        }
    }
}

/// Writes `glb` and `out/albedo.png` from a reconstruction in memory, and
/// says so.
pub fn export_outcome(
    glb: &std::path::Path,
    out: &std::path::Path,
    mesh: &crate::scene::Mesh,
    atlases: &crate::recon::Atlases,
    texture: &TextureArgs,
) -> anyhow::Result<()> {
    let e = crate::output::gltf::write_export(
        glb,
        &out.join("albedo.png"),
        mesh,
        atlases,
        &texture.options(),
    )?;
    crate::say!(
        "exported {} ({} bytes) and {}",
        e.glb.display(),
        e.glb_bytes,
        e.albedo_png.display()
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct TradeoffArgs {
    /// Capture folders with ground truth.
    #[arg(required = true)]
    pub captures: Vec<PathBuf>,
    /// Folder for tradeoff.md, tradeoff.csv, pareto.svg and pareto.png.
    #[arg(long, default_value = "docs/tradeoff")]
    pub out: PathBuf,
    /// Use at most this many frames of each capture.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Leave the CPU backend out.
    #[arg(long)]
    pub no_cpu: bool,
    /// Leave the GPU backend out.
    #[arg(long)]
    pub no_gpu: bool,
}

#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// Capture folder (with capture.json).
    pub capture: PathBuf,
    /// Recording file to write.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BenchConfigArg {
    /// (i) the paper's: 512² atlas, 64 lights, 128² shadow tiles, 320×240, ~100 facets.
    Paper,
    /// (ii) 2048² atlas, 256 lights, 100k triangles, 640×480.
    Large,
    /// (i) and (ii).
    Both,
    /// (iii) a concave 55k-triangle shader ball, 512² atlas, 64 lights, 1280×1024.
    Object,
    /// (i), (ii) and (iii).
    All,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[arg(long, value_enum, default_value_t = BenchConfigArg::Both)]
    pub config: BenchConfigArg,
    /// GPU frames per configuration [default: 20 paper, 5 large].
    #[arg(long)]
    pub frames: Option<usize>,
    /// CPU frames per configuration [default: 5 paper, 1 large].
    #[arg(long)]
    pub cpu_frames: Option<usize>,
    /// Leave the CPU backend out.
    #[arg(long)]
    pub no_cpu: bool,
    /// Leave the GPU backend out.
    #[arg(long)]
    pub no_gpu: bool,
    /// Also time every lighting model: on the CPU each rung's setup, first
    /// frame and steady rate; on the GPU the other rungs (sh9, sun-sh9,
    /// lights, ray-traced, environment) with their setup.
    #[arg(long)]
    pub ladder: bool,
    /// The ladder over these rungs only (comma-separated; implies
    /// `--ladder`, leaves out the background-setup row on the CPU).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub rungs: Vec<crate::recon::LightingModel>,
    /// Instead: how the environment rung's and the bounces' precomputation
    /// grow with triangles, texels and direction grid (CPU, 8 sizes).
    #[arg(long)]
    pub setup_growth: bool,
    /// The background row's pacing: frames take at most this share of the
    /// time while the tracing runs (1: unpaced).
    #[arg(long, default_value_t = crate::recon::prepare::INTERIM_SHARE)]
    pub interim_share: f64,
    /// The configurations' object at about this many triangles instead
    /// (your mesh's size: `--config object --triangles 1000000`).
    #[arg(long)]
    pub triangles: Option<usize>,
    /// The configurations' atlas at this side instead (64 to 8192).
    #[arg(long)]
    pub atlas_size: Option<u32>,
    /// The observation camera's frames at WIDTHxHEIGHT pixels instead, the
    /// same field of view (your camera's size: `--frame-size 256x256`).
    #[arg(long, value_name = "WIDTHxHEIGHT")]
    pub frame_size: Option<String>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FusionArg {
    /// Confidence-weighted running mean (default).
    Mean,
    /// The paper's exponential blend R ← (1−λc)R + λc·R_t.
    Exponential,
}

#[derive(Debug, clap::Args)]
pub struct ReconstructArgs {
    /// Capture folder (with capture.json), or a recording file.
    pub capture: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// The object's mesh (OBJ), for a recording (a capture folder names its own).
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Atlas width and height in texels [default: the ground truth's size, else 512].
    #[arg(long)]
    pub atlas_size: Option<u32>,
    /// Process at most this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Also export the result as a glTF binary to this file (and OUT/albedo.png).
    #[arg(long, value_name = "GLB")]
    pub export: Option<PathBuf>,
    #[command(flatten)]
    pub texture: TextureArgs,
    #[command(flatten)]
    pub recon: ReconArgs,
    #[command(flatten)]
    pub view: ViewArgs,
}

/// How frames are reconstructed: what `rhocap reconstruct` and `rhocap
/// live` share.
#[derive(Debug, clap::Args)]
pub struct ReconArgs {
    /// Reconstruction backend [default: gpu where an adapter exists, else cpu].
    #[arg(long, value_enum)]
    pub backend: Option<Backend>,
    /// The radiometric match (`rhocap calibrate-gain`'s file): the
    /// observations are divided by its gain, so ρ is absolute [default:
    /// none, ρ relative].
    #[arg(long, value_name = "FILE")]
    pub gain: Option<PathBuf>,
    /// GPU: texels per side of each light's shadow map.
    #[arg(long, default_value_t = 128)]
    pub shadow_tile: u32,
    /// GPU: 3×3 percentage-closer filtering of shadow lookups.
    #[arg(long)]
    pub pcf: bool,
    /// GPU: sample the observation through a mip chain.
    #[arg(long)]
    pub mipmaps: bool,
    /// Number of directional lights extracted per frame.
    #[arg(long, default_value_t = 64)]
    pub lights: usize,
    #[arg(long, value_enum, default_value_t = Extractor::Inversion)]
    pub extractor: Extractor,
    /// GPU: where each frame's lights are extracted [default: host on a
    /// CPU rasterizer such as lavapipe, compute on a GPU].
    #[arg(long, value_enum)]
    pub light_extraction: Option<crate::recon::LightExtraction>,
    #[arg(long, value_enum, default_value_t = FusionArg::Mean)]
    pub fusion: FusionArg,
    /// λ of the exponential blend.
    #[arg(long, default_value_t = 0.02)]
    pub lambda: f64,
    /// Withhold ρ where E is below this fraction of the frame's largest possible E.
    #[arg(long, default_value_t = 1e-3)]
    pub min_irradiance_fraction: f64,
    /// Do not render the virtual replica.
    #[arg(long)]
    pub no_replica: bool,
    /// When the environment model's and the bounces' visibility is traced:
    /// `wait` (before the first frame), `background` (while frames are
    /// fused under SH9 or the sun + SH9, re-lit when it arrives) or
    /// `by-frame:N` (background, handed over before frame N exactly: the
    /// same result on every machine) [default: wait for reconstruct,
    /// background for live].
    #[arg(long)]
    pub setup: Option<crate::recon::prepare::SetupMode>,
    #[command(flatten)]
    pub lighting: LightingArgs,
}

/// The lighting model: chosen per scene by default, or fixed.
#[derive(Debug, Clone, clap::Args)]
pub struct LightingArgs {
    /// Irradiance model [default: chosen from the scene, the cheapest
    /// predicted within --tolerance].
    #[arg(long, value_enum)]
    pub lighting: Option<crate::recon::LightingModel>,
    /// Largest acceptable albedo error of the lighting model, in reflectance
    /// units, for the automatic choice (observation noise and texturing
    /// error come on top, the same for every model).
    #[arg(long, default_value_t = 0.01)]
    pub tolerance: f64,
    /// Automatic choice: keep the model in use rather than switch to a
    /// dearer one while its predicted error is under this share of the
    /// estimate's uncertainty floor (noise and resolution, which no model
    /// takes off); 0 switches whenever the prediction says so.
    #[arg(long, default_value_t = crate::recon::adaptive::FLOOR_SHARE)]
    pub floor_share: f64,
    /// Automatic choice: milliseconds of reconstruction per frame a rung
    /// may take; one measured over it on this machine (over its frames
    /// after the first) is left for the most accurate one that is not.
    #[arg(long, conflicts_with_all = ["lighting", "fps"])]
    pub budget_ms: Option<f64>,
    /// Automatic choice: frames per second to hold (a budget of 1000/N ms
    /// of reconstruction per frame).
    #[arg(long, conflicts_with = "lighting")]
    pub fps: Option<f64>,
    /// Bounces of light within the object (with --lighting; CPU backend).
    #[arg(long, requires = "lighting")]
    pub bounces: Option<u32>,
    /// Direction grid width of the environment model and the bounces.
    #[arg(long, default_value_t = 64)]
    pub env_grid: u32,
    /// Background setup: frames may take at most this share of the time
    /// while the accurate model's visibility is traced (the rest is the
    /// tracing's; frames wait, none is dropped here); 1 fuses every frame
    /// at once.
    #[arg(long, default_value_t = crate::recon::prepare::INTERIM_SHARE)]
    pub interim_share: f64,
    /// Arithmetic and storage precision [default: f64 on the CPU, f32 on the GPU].
    #[arg(long, value_enum)]
    pub precision: Option<crate::recon::Precision>,
}

impl LightingArgs {
    /// Writes these choices into `settings`.
    pub fn apply(&self, settings: &mut Settings) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.tolerance > 0.0 && self.tolerance.is_finite(),
            "--tolerance must be a positive number of reflectance units"
        );
        anyhow::ensure!(
            (0.0..=10.0).contains(&self.floor_share),
            "--floor-share must be a number within 0..=10"
        );
        anyhow::ensure!(
            self.interim_share > 0.0 && self.interim_share <= 1.0,
            "--interim-share must be a share within (0, 1]"
        );
        anyhow::ensure!(
            (4..=512).contains(&self.env_grid) && self.env_grid.is_multiple_of(2),
            "--env-grid must be an even number within 4..=512"
        );
        anyhow::ensure!(
            self.bounces.unwrap_or(0) <= 8,
            "--bounces must be at most 8"
        );
        settings.lighting = self.lighting;
        settings.bounces = self.bounces.unwrap_or(0);
        settings.tolerance = self.lighting.is_none().then_some(self.tolerance);
        settings.floor_share = self.floor_share;
        settings.interim_share = self.interim_share;
        settings.budget_millis = match (self.budget_ms, self.fps) {
            (Some(ms), _) => {
                anyhow::ensure!(
                    ms > 0.0 && ms.is_finite(),
                    "--budget-ms must be a positive number of milliseconds"
                );
                Some(ms)
            }
            (None, Some(fps)) => {
                anyhow::ensure!(
                    fps > 0.0 && fps.is_finite(),
                    "--fps must be a positive number of frames per second"
                );
                Some(1e3 / fps)
            }
            (None, None) => None,
        };
        settings.env_grid = self.env_grid;
        settings.precision = self.precision;
        Ok(())
    }
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Output folder of `rhocap reconstruct` (with albedo.exr).
    pub out: PathBuf,
    /// The capture folder it was made from (with ground truth).
    pub capture: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

impl ReconArgs {
    /// The run's options; `setup` where `--setup` is not given.
    pub fn run_options(
        &self,
        atlas_size: Option<u32>,
        max_frames: Option<usize>,
        setup: crate::recon::prepare::SetupMode,
    ) -> anyhow::Result<RunOptions> {
        anyhow::ensure!(self.lights >= 1, "--lights must be at least 1");
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.lambda),
            "--lambda must be within [0, 1]"
        );
        let mut settings = Settings {
            lights: self.lights,
            extractor: self.extractor,
            ..Settings::default()
        };
        settings.fusion = match self.fusion {
            FusionArg::Mean => FusionRule::Mean,
            FusionArg::Exponential => FusionRule::Exponential {
                lambda: self.lambda,
            },
        };
        settings.reflectance.min_irradiance_fraction = self.min_irradiance_fraction;
        anyhow::ensure!(
            (8..=1024).contains(&self.shadow_tile),
            "--shadow-tile must be within 8..=1024"
        );
        settings.shadow_tile = self.shadow_tile;
        settings.pcf = self.pcf;
        settings.mipmaps = self.mipmaps;
        settings.light_extraction = self.light_extraction;
        self.lighting.apply(&mut settings)?;
        if let Some(path) = &self.gain {
            let file = crate::eval::radiometry::GainFile::read(path)?;
            settings.observation_gain = Some(crate::recon::ObservationGain {
                gain: file.gain,
                camera_to_srgb: file.colour_matrix.map(|m| m.camera_to_srgb),
                file: path.display().to_string(),
            });
        }
        Ok(RunOptions {
            backend: self.backend,
            atlas_size,
            settings,
            max_frames,
            replica: !self.no_replica,
            setup: self.setup.unwrap_or(setup),
        })
    }
}

impl ReconstructArgs {
    pub fn run_options(&self) -> anyhow::Result<RunOptions> {
        // A recording replays the same every time: nothing is live.
        self.recon.run_options(
            self.atlas_size,
            self.max_frames,
            crate::recon::prepare::SetupMode::Wait,
        )
    }
}

/// The flag the frame loop checks: the first Ctrl-C sets it (finish the
/// current frame and write what has been fused), a second leaves at once.
/// Set once the run's outputs are written and only a window is left open.
static RUN_OVER: AtomicBool = AtomicBool::new(false);

pub fn stop_on_ctrl_c() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    // A handler already installed (a second run in one process, as tests
    // do) keeps the first flag; the run still ends at its own end.
    let _ = ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        if RUN_OVER.load(Ordering::SeqCst) {
            return;
        }
        eprintln!(
            "\nstopping after this frame; writing what has been fused (Ctrl-C again to abort)"
        );
    });
    stop
}

/// Runs the parsed command line; errors go to `main`, which prints them.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Reconstruct(args) => reconstruct(&args),
        Command::View(mut args) => {
            args.view.view = true;
            reconstruct(&args)
        }
        Command::Eval(args) => eval(&args),
        Command::CalibrateGain(args) => calibrate_gain(&args),
        Command::Live(args) => live::run(&args),
        Command::Export(args) => export(&args),
        Command::Record(args) => {
            let capture = crate::ingest::capture::read_capture(&args.capture)?;
            let n = crate::ingest::recording::write_recording(&capture, &args.out)?;
            crate::say!("wrote {} ({n} frames)", args.out.display());
            Ok(())
        }
        Command::Tradeoff(args) => {
            let written = tradeoff::run(
                &args.captures,
                &args.out,
                args.max_frames,
                (!args.no_cpu, !args.no_gpu),
                |r| {
                    eprintln!(
                        "{:<16} {:<3} {:<28} {:>9.1} ms/frame  MAE {:.4}",
                        r.capture,
                        match r.backend {
                            Backend::Cpu => "cpu",
                            Backend::Gpu => "gpu",
                        },
                        r.label,
                        r.ms_per_frame,
                        r.mae
                    )
                },
            )?;
            crate::say!(
                "{} points; wrote {}, {}, {}, {}",
                written.rows.len(),
                written.markdown.display(),
                written.csv.display(),
                written.svg.display(),
                written.png.display()
            );
            Ok(())
        }
        Command::Bench(args) if args.setup_growth => {
            crate::say!("{}", bench::setup_growth().trim_end());
            Ok(())
        }
        Command::Bench(args) => {
            let configs = bench_configs(&args)?;
            let ladder = (args.ladder || !args.rungs.is_empty()).then(|| {
                if args.rungs.is_empty() {
                    bench::Ladder::Whole
                } else {
                    bench::Ladder::Only(args.rungs.clone())
                }
            });
            let table = bench::run(&configs, !args.no_cpu, !args.no_gpu, ladder)?;
            crate::say!("{}", table.trim_end());
            Ok(())
        }
    }
}

/// The configurations `rhocap bench` times: `--config`'s, with the flags'
/// sizes and frame counts in place of their own.
fn bench_configs(args: &BenchArgs) -> anyhow::Result<Vec<bench::BenchConfig>> {
    let mut configs = match args.config {
        BenchConfigArg::Paper => vec![bench::BenchConfig::paper()],
        BenchConfigArg::Large => vec![bench::BenchConfig::large()],
        BenchConfigArg::Both => {
            vec![bench::BenchConfig::paper(), bench::BenchConfig::large()]
        }
        BenchConfigArg::Object => vec![bench::BenchConfig::object()],
        BenchConfigArg::All => vec![
            bench::BenchConfig::paper(),
            bench::BenchConfig::large(),
            bench::BenchConfig::object(),
        ],
    };
    anyhow::ensure!(
        args.interim_share > 0.0 && args.interim_share <= 1.0,
        "--interim-share must be a share within (0, 1]"
    );
    if let Some(n) = args.triangles {
        anyhow::ensure!(
            (12..=20_000_000).contains(&n),
            "--triangles must be within 12 to 20 000 000, not {n}"
        );
    }
    if let Some(a) = args.atlas_size {
        anyhow::ensure!(
            (64..=8192).contains(&a),
            "--atlas-size must be within 64 to 8192, not {a}"
        );
    }
    let frame_size = args
        .frame_size
        .as_deref()
        .map(|f| {
            let size = f
                .split_once(['x', 'X'])
                .and_then(|(w, h)| {
                    Some((w.trim().parse::<u32>().ok()?, h.trim().parse::<u32>().ok()?))
                })
                .filter(|&(w, h)| (16..=8192).contains(&w) && (16..=8192).contains(&h));
            size.ok_or_else(|| {
                anyhow::anyhow!(
                    "--frame-size must be WIDTHxHEIGHT, each within 16 to 8192 pixels, not {f:?}"
                )
            })
        })
        .transpose()?;
    for c in &mut configs {
        c.triangles = args.triangles.unwrap_or(c.triangles);
        c.atlas_size = args.atlas_size.unwrap_or(c.atlas_size);
        (c.width, c.height) = frame_size.unwrap_or((c.width, c.height));
        c.frames = args.frames.unwrap_or(c.frames).max(1);
        c.cpu_frames = args.cpu_frames.unwrap_or(c.cpu_frames).max(1);
        c.interim_share = args.interim_share;
    }
    Ok(configs)
}

/// The frames of `input`: a folder is a capture (`mesh` in place of its
/// own, where given; kept in `capture`, which the frames borrow), a file a
/// recording of the agent's stream (`mesh` required). Warns of what the
/// input's reader found wrong.
fn open_input<'a>(
    input: &std::path::Path,
    mesh: Option<&std::path::Path>,
    max_frames: Option<usize>,
    capture: &'a mut Option<crate::ingest::capture::Capture>,
) -> anyhow::Result<(crate::scene::Mesh, pipeline::FrameSource<'a>)> {
    let (mesh, source) = if input.is_file() {
        let mesh_path =
            mesh.with_context(|| format!("{}: a recording needs --mesh OBJ", input.display()))?;
        (
            crate::scene::Mesh::load_obj(mesh_path)?,
            crate::ingest::recording::recording_source(input, max_frames)?,
        )
    } else {
        let capture = capture.insert(crate::ingest::capture::read_capture(input)?);
        for r in &capture.rejected {
            tracing::warn!("skipping frame {}: {}", r.index, r.reason);
        }
        let mesh = crate::scene::Mesh::load_obj(mesh.unwrap_or(&capture.mesh_path))?;
        (mesh, pipeline::capture_source(capture, max_frames)?)
    };
    for w in &source.warnings {
        tracing::warn!("{w}");
    }
    Ok((mesh, source))
}

fn reconstruct(args: &ReconstructArgs) -> anyhow::Result<()> {
    let options = args.run_options()?;
    let mut capture = None;
    let (mesh, source) = open_input(
        &args.capture,
        args.mesh.as_deref(),
        options.max_frames,
        &mut capture,
    )?;
    let stop = stop_on_ctrl_c();
    let mut progress = progress::for_terminal();
    let (outcome, view) = reconstruct_with_view(
        &args.view,
        format!("rhocap: {}", args.capture.display()),
        &mesh,
        source,
        &options,
        progress.as_mut(),
        &stop,
        None,
    )?;
    let written = crate::output::write_outcome(&args.out, &outcome)?;
    let r = &outcome.report;
    crate::say!(
        "{} backend{}: {} frames read, {} rejected{}; coverage {:.1}% ({} texels); {:.1} ms/frame",
        match r.backend {
            Backend::Cpu => "cpu",
            Backend::Gpu => "gpu",
        },
        r.adapter
            .as_deref()
            .map(|a| format!(" on {a}"))
            .unwrap_or_default(),
        r.frames_read,
        r.frames_rejected.len(),
        if r.interrupted { ", interrupted" } else { "" },
        r.coverage * 100.0,
        r.estimated_texels,
        r.mean_frame_millis.reconstruct + r.mean_frame_millis.ingest
    );
    if let Some(m) = &r.error {
        crate::say!("{}", crate::eval::format_metrics("albedo vs truth", m));
    }
    crate::say!(
        "wrote {}, {}, {}, {}",
        written.albedo.display(),
        written.uncertainty.display(),
        written.confidence.display(),
        written.report.display()
    );
    if let Some((exr, png)) = &written.replica {
        crate::say!(
            "replica of the last frame: {}, {}",
            exr.display(),
            png.display()
        );
    }
    if let Some(glb) = &args.export {
        export_outcome(glb, &args.out, &mesh, &outcome.atlases, &args.texture)?;
    }
    if let Some(view) = view {
        view.finish(
            format!(
                "{} frames, coverage {:.1} %; wrote {}",
                r.frames_read,
                r.coverage * 100.0,
                args.out.display()
            ),
            &outcome,
        )?;
    }
    Ok(())
}

fn calibrate_gain(args: &CalibrateGainArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.recon.gain.is_none(),
        "--gain: calibrate-gain measures the gain; leave --gain out"
    );
    let target: crate::eval::radiometry::Target = args.target.parse()?;
    let layout = args
        .patch_layout
        .as_deref()
        .map(crate::eval::radiometry::PatchLayout::read)
        .transpose()?;
    let mut options = args.recon.run_options(
        args.atlas_size,
        args.max_frames,
        crate::recon::prepare::SetupMode::Wait,
    )?;
    if args.recon.lighting.lighting.is_none() && args.recon.lighting.fps.is_none() {
        // The automatic choice takes SH9 for a flat chart (within 0.01 at
        // albedo 0.5), and SH9's error, the same on every patch, came out
        // as a gain 1.7 % low (12 frames under a static map; `environment`
        // 0.01 %).
        options.settings.lighting = Some(crate::recon::LightingModel::Environment);
    }
    let mut capture = None;
    let (mesh, source) = open_input(
        &args.capture,
        args.mesh.as_deref(),
        options.max_frames,
        &mut capture,
    )?;
    let stop = stop_on_ctrl_c();
    let mut progress = progress::for_terminal();
    let (fit, outcome) = pipeline::calibrate_gain(
        &mesh,
        source,
        pipeline::GainRequest {
            target: &target,
            only: &args.patches,
            layout: layout.map(|l| l.patches()),
            colour_matrix: args.colour_matrix,
        },
        &options,
        progress.as_mut(),
        &stop,
    )?;
    anyhow::ensure!(
        !outcome.report.interrupted,
        "interrupted after {} frames: no gain written",
        outcome.report.frames_read
    );
    fit.write(&args.out)?;
    for (c, name) in ["R", "G", "B"].iter().enumerate() {
        crate::say!(
            "{name}: gain {:.4} ± {:.4} ({} patches)",
            fit.gain[c],
            fit.spread[c],
            fit.patches_used[c]
        );
    }
    let worst = fit
        .patches
        .iter()
        .filter_map(|p| {
            Some((
                p,
                p.residual
                    .iter()
                    .flatten()
                    .map(|r| r.abs())
                    .reduce(f64::max)?,
            ))
        })
        .max_by(|a, b| a.1.total_cmp(&b.1));
    if let Some((p, r)) = worst {
        crate::say!("largest residual after the gain: {r:.4} ({})", p.name);
    }
    if let Some(m) = &fit.colour_matrix {
        crate::say!(
            "colour matrix (linear sRGB = C · camera RGB, both cameras), {} patches:",
            m.patches_used
        );
        for row in &m.camera_to_srgb {
            crate::say!("  {:8.4} {:8.4} {:8.4}", row[0], row[1], row[2]);
        }
        crate::say!(
            "RMS against the chart: {:.4} with the gain alone, {:.4} with the matrix",
            m.rms_before,
            m.rms_after
        );
    }
    if fit.spread.iter().zip(&fit.gain).any(|(s, g)| *s > 0.02 * g) {
        tracing::warn!(
            "the patches disagree by more than 2 % on the gain: check the patches' rectangles, highlights on the target and the lighting model (--lighting)"
        );
    }
    crate::say!("wrote {}", args.out.display());
    Ok(())
}

fn export(args: &ExportArgs) -> anyhow::Result<()> {
    let read = |name: &str| crate::image::RgbaImage::read_exr(&args.out.join(name));
    // albedo.exr first: it is what an export is of, and what a folder
    // without atlases is told it lacks.
    let albedo = read("albedo.exr")?;
    let uncertainty = read("uncertainty.exr")?;
    let atlases = crate::recon::Atlases {
        albedo,
        // Not exported; folders written before it existed lack the file.
        statistical_uncertainty: read("uncertainty_statistical.exr")
            .unwrap_or_else(|_| uncertainty.clone()),
        uncertainty,
        confidence: read("confidence.exr")?,
    };
    let mesh_path = match &args.mesh {
        Some(m) => m.clone(),
        None => {
            let report = args.out.join("report.json");
            let text = std::fs::read_to_string(&report)
                .with_context(|| format!("{}: cannot read (or pass --mesh)", report.display()))?;
            let value: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{}: not JSON", report.display()))?;
            let capture = value["capture"]
                .as_str()
                .map(PathBuf::from)
                .filter(|c| c.is_dir());
            let capture = capture.with_context(|| {
                format!(
                    "{}: its `capture` is not a capture folder here (a live run or a recording): pass --mesh OBJ",
                    report.display()
                )
            })?;
            crate::ingest::capture::read_capture(&capture)?.mesh_path
        }
    };
    let mesh = crate::scene::Mesh::load_obj(&mesh_path)?;
    let glb = args
        .glb
        .clone()
        .unwrap_or_else(|| args.out.join("model.glb"));
    export_outcome(&glb, &args.out, &mesh, &atlases, &args.texture)
}

fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let capture = crate::ingest::capture::read_capture(&args.capture)?;
    let albedo_path = args.out.join("albedo.exr");
    let albedo = crate::image::RgbaImage::read_exr(&albedo_path)?;
    let mesh = crate::scene::Mesh::load_obj(&capture.mesh_path)?;
    let (metrics, patches) = pipeline::evaluate(&capture, &mesh, &albedo)?;
    let metrics = metrics.with_context(|| {
        format!(
            "{}: the capture has no ground_truth.albedo to compare with",
            args.capture.display()
        )
    })?;
    // The uncertainty's calibration and its reliability diagram, where the
    // folder has uncertainty.exr (every reconstruction writes one).
    let uncertainty_path = args.out.join("uncertainty.exr");
    let calibration = if uncertainty_path.exists() {
        let uncertainty = crate::image::RgbaImage::read_exr(&uncertainty_path)?;
        if (uncertainty.width, uncertainty.height) != (albedo.width, albedo.height) {
            anyhow::bail!(
                "{}: {}x{}, but {} is {}x{}",
                uncertainty_path.display(),
                uncertainty.width,
                uncertainty.height,
                albedo_path.display(),
                albedo.width,
                albedo.height
            );
        }
        let truth = pipeline::read_truth(&capture)?.expect("evaluate found the truth");
        let c = pipeline::calibration_against(&mesh, &albedo, &uncertainty, &truth)?;
        let svg =
            crate::eval::reliability_svg(&c, &format!("uncertainty.exr of {}", args.out.display()));
        let (svg_path, png_path) = (
            args.out.join("reliability.svg"),
            args.out.join("reliability.png"),
        );
        std::fs::write(&svg_path, &svg)
            .with_context(|| format!("{}: cannot write", svg_path.display()))?;
        std::fs::write(&png_path, tradeoff::png(&svg)?)
            .with_context(|| format!("{}: cannot write", png_path.display()))?;
        Some((c, png_path))
    } else {
        None
    };
    if args.json {
        crate::say!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "error": metrics,
                "patches": patches,
                "uncertainty_calibration": calibration.as_ref().map(|c| &c.0),
            }))?
        );
        return Ok(());
    }
    crate::say!(
        "{}",
        crate::eval::format_metrics(&capture.dir.display().to_string(), &metrics)
    );
    if let Some((c, png)) = &calibration {
        crate::say!("{}", crate::eval::format_calibration(c));
        crate::say!("reliability diagram: {}", png.display());
    }
    if let Some(rows) = patches {
        crate::say!(
            "{}",
            crate::eval::format_patch_table(&[("estimate".to_string(), rows)])
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lighting flags as `reconstruct` takes them, applied to defaults.
    fn lighting(flags: &[&str]) -> anyhow::Result<Settings> {
        #[derive(Parser)]
        struct Args {
            #[command(flatten)]
            lighting: LightingArgs,
        }
        let args = Args::try_parse_from(std::iter::once("rhocap").chain(flags.iter().copied()))?;
        let mut settings = Settings::default();
        args.lighting.apply(&mut settings)?;
        Ok(settings)
    }

    /// `--view-device auto` shares a hardware GPU and keeps a window of its
    /// own on a CPU rasterizer; `shared` and `own` are obeyed; the CPU
    /// backend never hands its window a device.
    #[test]
    fn the_window_s_device_follows_the_flag_and_the_adapter() {
        let Ok(ctx) = crate::recon::gpu::GpuContext::new() else {
            eprintln!("no GPU adapter: nothing to share");
            return;
        };
        let options = |backend| RunOptions {
            backend,
            atlas_size: None,
            settings: Settings::default(),
            max_frames: None,
            replica: false,
            setup: crate::recon::prepare::SetupMode::Wait,
        };
        let gpu = options(Some(Backend::Gpu));
        assert!(view_device(&gpu, ViewDevice::Shared).is_some());
        assert!(view_device(&gpu, ViewDevice::Own).is_none());
        assert_eq!(
            view_device(&gpu, ViewDevice::Auto).is_some(),
            !ctx.is_cpu_rasterizer(),
            "{}",
            ctx.adapter_name()
        );
        assert!(view_device(&options(Some(Backend::Cpu)), ViewDevice::Shared).is_none());
    }

    #[test]
    fn the_floor_share_reaches_the_settings_and_out_of_range_is_refused() {
        assert_eq!(
            lighting(&[]).unwrap().floor_share,
            crate::recon::adaptive::FLOOR_SHARE
        );
        assert_eq!(lighting(&["--floor-share", "0"]).unwrap().floor_share, 0.0);
        for bad in ["-1", "NaN", "11"] {
            let flag = format!("--floor-share={bad}");
            let e = lighting(&[&flag]).unwrap_err().to_string();
            assert!(e.contains("--floor-share"), "{bad}: {e}");
        }
    }

    /// `rhocap bench --triangles N --atlas-size A --frame-size WxH` sizes
    /// every configuration it times; out of range is refused with the
    /// flag's name.
    #[test]
    fn bench_sizes_come_from_the_flags_and_out_of_range_is_refused() {
        let configs = |flags: &[&str]| {
            let cli = Cli::try_parse_from(["rhocap", "bench"].iter().chain(flags).copied())?;
            match cli.command {
                Command::Bench(args) => bench_configs(&args),
                other => anyhow::bail!("not bench: {other:?}"),
            }
        };
        let object = configs(&["--config", "object"]).unwrap();
        assert_eq!((object[0].triangles, object[0].atlas_size), (55_000, 512));
        let big = configs(&[
            "--config",
            "all",
            "--triangles",
            "1000000",
            "--atlas-size",
            "2048",
        ])
        .unwrap();
        assert_eq!(big.len(), 3);
        assert!(
            big.iter()
                .all(|c| c.triangles == 1_000_000 && c.atlas_size == 2048)
        );
        let object = &configs(&["--config", "object"]).unwrap()[0];
        assert_eq!((object.width, object.height), (1280, 1024));
        let small = configs(&["--config", "all", "--frame-size", "256x240"]).unwrap();
        assert!(small.iter().all(|c| (c.width, c.height) == (256, 240)));
        for (flag, bad) in [
            ("--triangles", "3"),
            ("--atlas-size", "16"),
            ("--atlas-size", "9000"),
            ("--frame-size", "256"),
            ("--frame-size", "256x"),
            ("--frame-size", "8x256"),
            ("--frame-size", "256x9000"),
            ("--frame-size", "-1x256"),
        ] {
            let arg = format!("{flag}={bad}");
            let e = configs(&[&arg]).unwrap_err().to_string();
            assert!(e.contains(flag), "{arg}: {e}");
        }
    }

    #[test]
    fn the_interim_share_reaches_the_settings_and_out_of_range_is_refused() {
        assert_eq!(
            lighting(&[]).unwrap().interim_share,
            crate::recon::prepare::INTERIM_SHARE
        );
        assert_eq!(
            lighting(&["--interim-share", "1"]).unwrap().interim_share,
            1.0
        );
        for bad in ["0", "-0.5", "NaN", "1.5"] {
            let flag = format!("--interim-share={bad}");
            let e = lighting(&[&flag]).unwrap_err().to_string();
            assert!(e.contains("--interim-share"), "{bad}: {e}");
        }
    }

    #[test]
    fn the_frame_budget_comes_from_budget_ms_or_fps_and_needs_the_automatic_choice() {
        assert_eq!(lighting(&[]).unwrap().budget_millis, None);
        let ms = |flags: &[&str]| lighting(flags).unwrap().budget_millis.unwrap();
        assert_eq!(ms(&["--budget-ms", "40"]), 40.0);
        assert_eq!(ms(&["--fps", "10"]), 100.0);
        for (flag, bad) in [("--fps", "0"), ("--budget-ms", "-3"), ("--fps", "inf")] {
            let arg = format!("{flag}={bad}");
            let e = lighting(&[&arg]).unwrap_err().to_string();
            assert!(e.contains(flag), "{arg}: {e}");
        }
        for clash in [
            &["--budget-ms", "40", "--lighting", "sh9"][..],
            &["--fps", "10", "--lighting", "sh9"],
            &["--fps", "10", "--budget-ms", "40"],
        ] {
            let e = lighting(clash).unwrap_err().to_string();
            assert!(e.contains("cannot be used with"), "{clash:?}: {e}");
        }
    }
}
