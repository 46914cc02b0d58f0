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
    let mut lines = Vec::new();
    let mut tables = Vec::new();
    for (name, scene, envmap) in runs {
        let capture_dir = args.out.join(&name).join("capture");
        let recon_dir = args.out.join(&name).join("reconstruction");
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
        let run = RunOptions {
            backend: Some(Backend::Cpu),
            atlas_size: None,
            settings: Settings::default(),
            max_frames: None,
            replica: true,
        };
        let outcome = reconstruct_capture(&capture, &run, &mut Quiet, &AtomicBool::new(false))?;
        rhocap_host::output::write_outcome(&recon_dir, &outcome)?;
        let r = &outcome.report;
        eprintln!("{name}: {:.0} ms/frame", r.mean_frame_millis.reconstruct);
        if let Some(m) = &r.error {
            lines.push(format_metrics(&name, m));
        }
        if let Some(rows) = &r.patches {
            tables.push((
                name.trim_start_matches("checker-").to_string(),
                rows.clone(),
            ));
        }
    }
    println!(
        "\nAlbedo error against ground truth (CPU reference, {} lights, {}² atlas):",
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
        "\nOutputs: {}/<scene>/{{capture,reconstruction}}/ (albedo.exr, uncertainty.exr, confidence.exr, report.json)",
        args.out.display()
    );
    Ok(())
}
