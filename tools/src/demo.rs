//! The demo: synthesize the three ground-truth scenes (the colour checker
//! under three lightings, like the paper's Table 1), reconstruct each with
//! the CPU reference, and print the error tables.

use crate::synth::{SceneKind, SynthOptions, data_dir, synthesize};
use rhocap_host::eval::{format_metrics, format_patch_table};
use rhocap_host::ingest::capture::read_capture;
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

pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    let envmaps = data_dir().join("envmaps");
    let runs: Vec<(String, SceneKind, Option<PathBuf>)> = vec![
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
    ];
    // The GPU backend joins where an adapter exists.
    let (backends, adapter) = match rhocap_host::recon::gpu::GpuContext::new() {
        Ok(ctx) => (vec![Backend::Cpu, Backend::Gpu], ctx.adapter_name()),
        Err(e) => {
            eprintln!("{e}");
            (vec![Backend::Cpu], "no adapter".to_string())
        }
    };
    let mut lines = Vec::new();
    let mut tables = Vec::new();
    for (name, scene, envmap) in runs {
        let capture_dir = args.out.join(&name).join("capture");
        eprintln!("{name}: synthesizing {} frames …", args.frames);
        let opts = SynthOptions {
            envmap,
            atlas_size: args.atlas_size,
            frames: args.frames,
            ..SynthOptions::new(scene)
        };
        let s = synthesize(&opts, &capture_dir)?;
        eprintln!(
            "{name}: synthesized in {:.1} s; reconstructing …",
            s.seconds
        );
        let capture = read_capture(&capture_dir)?;
        for &backend in &backends {
            let run = RunOptions {
                backend: Some(backend),
                atlas_size: None,
                settings: Settings::default(),
                max_frames: None,
                replica: true,
            };
            let outcome = reconstruct_capture(&capture, &run, &mut Quiet, &AtomicBool::new(false))?;
            let tag = match backend {
                Backend::Cpu => "cpu",
                Backend::Gpu => "gpu",
            };
            rhocap_host::output::write_outcome(
                &args.out.join(&name).join(format!("reconstruction-{tag}")),
                &outcome,
            )?;
            let r = &outcome.report;
            eprintln!(
                "{name} ({tag}): {:.0} ms/frame",
                r.mean_frame_millis.reconstruct
            );
            if let Some(m) = &r.error {
                lines.push(format_metrics(&format!("{name} ({tag})"), m));
            }
            if let (Some(rows), Backend::Cpu) = (&r.patches, backend) {
                tables.push((
                    name.trim_start_matches("checker-").to_string(),
                    rows.clone(),
                ));
            }
        }
    }
    println!(
        "\nAlbedo error against ground truth ({} lights, {}² atlas; cpu = the reference, gpu = wgpu on {adapter}):",
        Settings::default().lights,
        args.atlas_size
    );
    for l in &lines {
        println!("  {l}");
    }
    if !tables.is_empty() {
        println!("\nColour checker, truth and estimate per lighting (R G B, %):");
        print!("{}", format_patch_table(&tables));
    }
    println!(
        "\nOutputs: {}/<scene>/{{capture,reconstruction-cpu,reconstruction-gpu}}/ (albedo.exr, uncertainty.exr, confidence.exr, replica.png, replica.exr, report.json)",
        args.out.display()
    );
    Ok(())
}
