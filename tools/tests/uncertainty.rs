//! Uncertainty that tells the truth: on the three synthetic scenes, with
//! sensor noise, pose jitter and light reflected between parts of the
//! object, every rung of the lighting ladder's total σ (`uncertainty.exr`)
//! covers the true error of at least 90 % of texel channels within 2σ and
//! of at most 80 % within 1σ (not padded). The table of docs/uncertainty.md
//! is what these print (`--no-capture`).

use rhocap_host::eval::UncertaintyCalibration;
use rhocap_host::ingest::capture::read_capture;
use rhocap_host::pipeline::{Backend, Quiet, RunOptions, reconstruct_capture};
use rhocap_host::recon::{LightingModel, Settings};
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::sync::atomic::AtomicBool;

/// A noisy capture: 200 photons at the image mean, the tracker off by
/// 0.2° and 2 mm (σ), interreflection on (the scenes that have none are
/// unchanged by it). The default seed (1).
fn options(scene: SceneKind) -> SynthOptions {
    SynthOptions {
        atlas_size: 128,
        frames: 24,
        shot_noise_photons: Some(200.0),
        pose_jitter_deg: 0.2,
        pose_jitter_m: 0.002,
        interreflection: true,
        ..SynthOptions::new(scene)
    }
}

fn percent(c: &UncertaintyCalibration) -> String {
    format!(
        "{:>5.1} | {:>5.1} | {:>5.1}",
        100.0 * c.within_1_sigma,
        100.0 * c.within_2_sigma,
        100.0 * c.within_3_sigma
    )
}

fn every_rung(scene: SceneKind) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("capture");
    synthesize(&options(scene), &path).unwrap();
    let capture = read_capture(&path).unwrap();
    let mut failures = Vec::new();
    for model in LightingModel::LADDER {
        let run = RunOptions {
            backend: Some(Backend::Cpu),
            atlas_size: None,
            settings: Settings {
                lighting: Some(model),
                ..Settings::default()
            },
            max_frames: None,
            replica: false,
            setup: Default::default(),
        };
        let o = reconstruct_capture(&capture, &run, &mut Quiet, &AtomicBool::new(false)).unwrap();
        let r = &o.report;
        let total = r.uncertainty_calibration.as_ref().expect("ground truth");
        let stat = r
            .statistical_uncertainty_calibration
            .as_ref()
            .expect("ground truth");
        // The row of docs/uncertainty.md's table.
        eprintln!(
            "| {scene:?} | {model} | {:.4} | {} | {} | {:.4} | {:.4} |",
            r.error.unwrap().mae,
            percent(stat),
            percent(total),
            total.median_sigma,
            total.median_abs_error
        );
        assert!(total.samples > 10_000, "{scene:?} {model}: {total:?}");
        // The statistical part alone is kept, and is what under-covers.
        assert!(
            stat.within_2_sigma < total.within_2_sigma,
            "{scene:?} {model}: statistical {stat:?} total {total:?}"
        );
        if total.within_2_sigma < 0.90 {
            failures.push(format!(
                "{model}: within 2σ {:.1} % < 90 %",
                100.0 * total.within_2_sigma
            ));
        }
        if total.within_1_sigma > 0.80 {
            failures.push(format!(
                "{model}: within 1σ {:.1} % > 80 % (σ padded)",
                100.0 * total.within_1_sigma
            ));
        }
    }
    assert!(failures.is_empty(), "{scene:?}: {failures:?}");
}

#[test]
fn convex_sphere_sigma_covers_the_error_on_every_rung() {
    every_rung(SceneKind::Convex);
}

#[test]
fn concave_pillars_sigma_covers_the_error_on_every_rung() {
    every_rung(SceneKind::Concave);
}

#[test]
fn colour_checker_sigma_covers_the_error_on_every_rung() {
    every_rung(SceneKind::Checker);
}
