//! The demo: synthesize the three ground-truth scenes (the colour checker
//! under three lightings, like the paper's Table 1), reconstruct each with
//! the CPU reference, and print the error tables.

use crate::synth::{SceneKind, SynthOptions, data_dir, synthesize};
use rhocap_host::eval::{PatchRow, format_metrics, format_patch_table};
use rhocap_host::ingest::capture::{Capture, read_capture};
use rhocap_host::output::report::Report;
use rhocap_host::pipeline::{Backend, Quiet, RunOptions, reconstruct_capture};
use rhocap_host::recon::Settings;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Folder for the captures and reconstructions.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Atlas size of truth and reconstruction.
    #[arg(long, default_value_t = 256)]
    pub atlas_size: u32,
    #[arg(long, default_value_t = 36)]
    pub frames: u32,
}

/// The command line's default tolerance for the automatic model choice.
const AUTO_TOLERANCE: f64 = 0.01;

pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    let scenes = demo_scenes();
    // The GPU backend joins where an adapter exists.
    let (backends, adapter) = match rhocap_host::recon::gpu::GpuContext::new() {
        Ok(ctx) => (vec![Backend::Cpu, Backend::Gpu], ctx.adapter_name()),
        Err(e) => {
            eprintln!("{e}");
            (vec![Backend::Cpu], "no adapter".to_string())
        }
    };
    let mut tables = Tables::default();
    for (name, scene, envmap) in scenes {
        run_scene(args, &name, scene, envmap, &backends, &mut tables)?;
    }
    print_tables(args, &adapter, &tables);
    Ok(())
}

/// The scenes and their names: the convex and concave objects under their
/// default maps, the checker under three lightings.
fn demo_scenes() -> Vec<(String, SceneKind, Option<PathBuf>)> {
    let envmaps = data_dir().join("envmaps");
    vec![
        ("convex".into(), SceneKind::Convex, None),
        ("concave".into(), SceneKind::Concave, None),
        (
            "checker-indoor".into(),
            SceneKind::Checker,
            Some(envmaps.join("pmndrs_studio.exr")),
        ),
        (
            "checker-outdoor".into(),
            SceneKind::Checker,
            Some(envmaps.join("pmndrs_sky.exr")),
        ),
        (
            "checker-fluorescent".into(),
            SceneKind::Checker,
            Some(envmaps.join("pmndrs_lab.exr")),
        ),
    ]
}

/// What the demo prints at the end, gathered over the scenes.
#[derive(Default)]
struct Tables {
    /// An error line per reconstruction against ground truth.
    lines: Vec<String>,
    /// The CPU reference's patch rows per checker lighting.
    patches: Vec<(String, Vec<PatchRow>)>,
}

/// Synthesizes one scene and reconstructs it with each backend and with
/// the automatic model choice.
fn run_scene(
    args: &DemoArgs,
    name: &str,
    scene: SceneKind,
    envmap: Option<PathBuf>,
    backends: &[Backend],
    tables: &mut Tables,
) -> anyhow::Result<()> {
    let capture_dir = args.out.join(name).join("capture");
    eprintln!("{name}: synthesizing {} frames …", args.frames);
    let opts = SynthOptions {
        envmap,
        atlas_size: args.atlas_size,
        frames: args.frames,
        ..SynthOptions::physical(scene)
    };
    let s = synthesize(&opts, &capture_dir)?;
    eprintln!(
        "{name}: synthesized in {:.1} s; reconstructing …",
        s.seconds
    );
    let capture = read_capture(&capture_dir)?;
    // Each backend with the paper's model, then the automatic choice
    // of lighting model (the command line's default).
    let mut configs: Vec<(Option<Backend>, Settings)> = backends
        .iter()
        .map(|&b| (Some(b), Settings::default()))
        .collect();
    configs.push((
        None,
        Settings {
            tolerance: Some(AUTO_TOLERANCE),
            ..Settings::default()
        },
    ));
    for (requested, settings) in configs {
        reconstruct(args, name, &capture, requested, settings, tables)?;
    }
    Ok(())
}

/// One reconstruction of a scene's capture: written beside it, timed on
/// stderr, its errors added to the tables.
fn reconstruct(
    args: &DemoArgs,
    name: &str,
    capture: &Capture,
    requested: Option<Backend>,
    settings: Settings,
    tables: &mut Tables,
) -> anyhow::Result<()> {
    let run = RunOptions {
        backend: requested,
        atlas_size: None,
        settings,
        max_frames: None,
        replica: true,
        setup: Default::default(),
    };
    let outcome = reconstruct_capture(capture, &run, &mut Quiet, &AtomicBool::new(false))?;
    let tag = match (requested, outcome.report.backend) {
        (None, _) => "auto",
        (_, Backend::Cpu) => "cpu",
        (_, Backend::Gpu) => "gpu",
    };
    rhocap_host::output::write_outcome(
        &args.out.join(name).join(format!("reconstruction-{tag}")),
        &outcome,
    )?;
    let r = &outcome.report;
    eprintln!(
        "{name} ({tag}): {:.0} ms/frame",
        r.mean_frame_millis.reconstruct
    );
    let label = label(name, tag, r);
    if let Some(m) = &r.error {
        tables.lines.push(format!(
            "{}  {:6.1} ms/frame",
            format_metrics(&label, m),
            r.mean_frame_millis.reconstruct
        ));
    }
    if let (Some(rows), "cpu") = (&r.patches, tag) {
        tables.patches.push((
            name.trim_start_matches("checker-").to_string(),
            rows.clone(),
        ));
    }
    Ok(())
}

/// A row's name: the scene and backend, and for the automatic choice the
/// model it settled on last.
fn label(name: &str, tag: &str, r: &Report) -> String {
    match r.lighting_choices.last() {
        Some(c) if tag == "auto" => format!(
            "{name} (auto: {} {}{})",
            match c.backend {
                Backend::Cpu => "cpu",
                Backend::Gpu => "gpu",
            },
            c.model,
            if c.bounces > 0 {
                format!(" + {} bounces", c.bounces)
            } else {
                String::new()
            }
        ),
        _ => format!("{name} ({tag})"),
    }
}

fn print_tables(args: &DemoArgs, adapter: &str, tables: &Tables) {
    println!(
        "\nAlbedo error against ground truth ({} lights, {}² atlas; cpu = the reference, gpu = wgpu on {adapter}; auto = the lighting model chosen for the scene within {AUTO_TOLERANCE}):",
        Settings::default().lights,
        args.atlas_size
    );
    for l in &tables.lines {
        println!("  {l}");
    }
    if !tables.patches.is_empty() {
        println!("\nColour checker, truth and estimate per lighting (R G B, %):");
        print!("{}", format_patch_table(&tables.patches));
    }
    println!(
        "\nOutputs: {}/<scene>/{{capture,reconstruction-cpu,reconstruction-gpu,reconstruction-auto}}/ (albedo.exr, uncertainty.exr, confidence.exr, replica.png, replica.exr, report.json)",
        args.out.display()
    );
}
