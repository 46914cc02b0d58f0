//! `rhocap-tools`: ground-truth synthesis, the demo and the fuzz driver.

mod fuzz;

use clap::{Parser, Subcommand};
use rhocap_tools::demo::DemoArgs;
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "rhocap-tools",
    version,
    about = "rhocap's ground truth, demo and benchmarks"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Write a synthetic capture folder with ground truth.
    Synth(SynthArgs),
    /// Synthesize the three scenes, reconstruct them, print the error tables.
    Demo(DemoArgs),
    /// Fuzz the decoders and loaders in process (wire, recording, capture, calibration).
    Fuzz(fuzz::FuzzArgs),
}

#[derive(Debug, clap::Args)]
struct SynthArgs {
    #[arg(long, value_enum)]
    scene: SceneKind,
    /// Output capture folder.
    #[arg(long)]
    out: PathBuf,
    /// Lat-long HDR map to light the scene [default: one per scene, from data/envmaps].
    #[arg(long)]
    envmap: Option<PathBuf>,
    #[arg(long, default_value_t = 256)]
    atlas_size: u32,
    #[arg(long, default_value_t = 36)]
    frames: u32,
    /// Environment frame width (and integration resolution), W × W/2.
    #[arg(long, default_value_t = 128)]
    env_width: u32,
    /// Turns of the environment about +y over the sequence.
    #[arg(long, default_value_t = 0.5)]
    env_turns: f64,
    /// Add shot noise with this many photons at the image mean.
    #[arg(long)]
    shot_noise_photons: Option<f64>,
    /// Pose jitter (σ) of the written camera poses, degrees.
    #[arg(long, default_value_t = 0.0)]
    pose_jitter_deg: f64,
    /// Pose jitter (σ) of the written camera positions, metres.
    #[arg(long, default_value_t = 0.0)]
    pose_jitter_m: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Light bounces between parts of the object: on by default for the
    /// concave scene (the only one whose object sees itself), as light
    /// does; this turns it on for any scene.
    #[arg(long)]
    interreflection: bool,
    /// Direct light only: render the object as if it reflected nothing
    /// onto itself (for comparing direct-light models with their own truth).
    #[arg(long, conflicts_with = "interreflection")]
    no_interreflection: bool,
    /// Bounces of interreflection.
    #[arg(long, default_value_t = 3, conflicts_with = "no_interreflection")]
    bounces: u32,
    /// Scale the whole scene (object and camera path) by this factor.
    #[arg(long, default_value_t = 1.0)]
    scale: f64,
    /// Move the whole scene by this offset, metres: X,Y,Z.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "0,0,0"
    )]
    offset_m: Vec<f64>,
    /// Observation image width, pixels.
    #[arg(long, default_value_t = 320)]
    image_width: u32,
    #[arg(long, default_value_t = 240)]
    image_height: u32,
    /// Focal length, pixels.
    #[arg(long, default_value_t = 300.0)]
    focal_px: f64,
    /// Print AprilTags (tag36h11) around the object and write their layout
    /// to markers.json (concave and checker scenes), for `rhocap-agent stream --markers`.
    #[arg(long)]
    markers: bool,
    /// The observation camera's gain against the light camera's: its images'
    /// radiance is multiplied by this (a rig whose cameras are not
    /// radiometrically matched; `rhocap calibrate-gain` measures it).
    #[arg(long, default_value_t = 1.0)]
    observation_gain: f64,
    /// Frames per second of the camera path (the frames' capture times;
    /// the path itself is the same at any rate).
    #[arg(long, default_value_t = 5.0)]
    fps: f64,
    /// Both cameras see linear sRGB through this 3×3 mixing, nine numbers
    /// row by row (R, G, B): what `rhocap calibrate-gain --colour-matrix`
    /// measures.
    #[arg(long, value_delimiter = ',', value_name = "M00,M01,…,M22")]
    camera_colour_matrix: Option<Vec<f64>>,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Synth(a) if a.offset_m.len() != 3 => {
            Err(anyhow::anyhow!("--offset-m takes three numbers: X,Y,Z"))
        }
        Command::Synth(a)
            if a.camera_colour_matrix
                .as_ref()
                .is_some_and(|m| m.len() != 9) =>
        {
            Err(anyhow::anyhow!(
                "--camera-colour-matrix takes nine numbers, row by row (got {})",
                a.camera_colour_matrix.map_or(0, |m| m.len())
            ))
        }
        Command::Synth(a) if !(a.fps.is_finite() && a.fps > 0.0) => Err(anyhow::anyhow!(
            "--fps must be a positive number of frames per second (got {})",
            a.fps
        )),
        Command::Synth(a) => {
            let opts = SynthOptions {
                envmap: a.envmap,
                atlas_size: a.atlas_size,
                frames: a.frames,
                env_width: a.env_width,
                env_turns: a.env_turns,
                shot_noise_photons: a.shot_noise_photons,
                pose_jitter_deg: a.pose_jitter_deg,
                pose_jitter_m: a.pose_jitter_m,
                seed: a.seed,
                interreflection: !a.no_interreflection
                    && (a.interreflection || SynthOptions::physical(a.scene).interreflection),
                bounces: a.bounces,
                scale: a.scale,
                offset_m: [a.offset_m[0], a.offset_m[1], a.offset_m[2]],
                image_width: a.image_width,
                image_height: a.image_height,
                focal_px: a.focal_px,
                markers: a.markers,
                observation_gain: a.observation_gain,
                seconds_per_frame: 1.0 / a.fps,
                camera_colour_matrix: a
                    .camera_colour_matrix
                    .map(|m| [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]]),
                ..SynthOptions::new(a.scene)
            };
            synthesize(&opts, &a.out)
                .map(|s| {
                    println!(
                        "wrote {} ({} frames, {} atlas texels with truth) in {:.1} s",
                        s.capture.display(),
                        s.frames,
                        s.covered_texels,
                        s.seconds
                    );
                })
                .map_err(anyhow::Error::from)
        }
        Command::Demo(a) => rhocap_tools::demo::run(&a),
        Command::Fuzz(a) => fuzz::run(&a)
            .map_err(anyhow::Error::from)
            .and_then(|report| {
                anyhow::ensure!(
                    report.ok(),
                    "fuzzing failed: {} panics, memory high-water mark {} MiB (bound {} MiB)",
                    report.panics,
                    report
                        .vm_hwm_mib
                        .map_or("n/a".to_owned(), |m| format!("{m:.1}")),
                    report.max_rss_mib
                );
                Ok(())
            }),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
