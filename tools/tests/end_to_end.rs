//! End to end on the three synthetic scenes, sensor noise off: synthesize a
//! capture folder with ground truth, reconstruct it with the CPU reference
//! at its default settings (64 lights, importance inversion, mean fusion),
//! and hold the error to the foundation issue's thresholds.

use rhocap_host::ingest::capture::read_capture;
use rhocap_host::pipeline::{Backend, Outcome, Quiet, RunOptions, reconstruct_capture};
use rhocap_host::recon::Settings;
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::sync::atomic::AtomicBool;

/// Small enough for CI (2 cores), large enough to cover every surface.
fn options(scene: SceneKind) -> SynthOptions {
    SynthOptions {
        atlas_size: 128,
        frames: 24,
        ..SynthOptions::new(scene)
    }
}

fn run(opts: &SynthOptions, settings: Settings) -> Outcome {
    let dir = tempfile::tempdir().unwrap();
    let capture_dir = dir.path().join("capture");
    synthesize(opts, &capture_dir).unwrap();
    let capture = read_capture(&capture_dir).unwrap();
    assert!(capture.rejected.is_empty(), "{:?}", capture.rejected);
    let run = RunOptions {
        backend: Some(Backend::Cpu),
        atlas_size: None,
        settings,
        max_frames: None,
        replica: false,
        setup: Default::default(),
    };
    reconstruct_capture(&capture, &run, &mut Quiet, &AtomicBool::new(false)).unwrap()
}

/// One scene, one threshold on albedo MAE, one minimum coverage.
fn check(scene: SceneKind, max_mae: f64, min_coverage: f64) -> Outcome {
    let outcome = run(&options(scene), Settings::default());
    let r = &outcome.report;
    let m = r.error.expect("synthetic captures have ground truth");
    eprintln!("{scene:?}: {}", rhocap_host::eval::format_metrics("", &m));
    assert_eq!(r.frames_read, 24);
    assert!(r.frames_rejected.is_empty());
    assert!(m.mae <= max_mae, "{scene:?}: MAE {:.4} > {max_mae}", m.mae);
    assert!(
        m.coverage >= min_coverage,
        "{scene:?}: coverage {:.3} < {min_coverage}",
        m.coverage
    );
    outcome
}

#[test]
fn convex_sphere_albedo_within_0_01() {
    check(SceneKind::Convex, 0.01, 0.95);
}

#[test]
fn concave_pillars_albedo_within_0_03() {
    // Pillar faces that touch the plate are never seen, and some plate
    // texels are always hidden: coverage is lower by construction.
    check(SceneKind::Concave, 0.03, 0.85);
}

#[test]
fn every_colour_checker_patch_within_0_02() {
    let outcome = check(SceneKind::Checker, 0.02, 0.99);
    let rows = outcome
        .report
        .patches
        .expect("the checker capture lists its patches");
    assert_eq!(rows.len(), 24);
    for row in &rows {
        let est = row
            .estimate
            .unwrap_or_else(|| panic!("{}: no estimate", row.name));
        for c in 0..3 {
            assert!(
                (est[c] - row.truth[c]).abs() <= 0.02,
                "{}: channel {c}: estimate {:.4} truth {:.4}",
                row.name,
                est[c],
                row.truth[c]
            );
        }
    }
}

#[test]
fn the_paper_exponential_blend_converges_too() {
    // λ = 0.02 needs many frames to forget its first estimate; λ = 0.2 over
    // 24 frames exercises the same code path within CI time.
    let settings = Settings {
        fusion: rhocap_host::recon::FusionRule::Exponential { lambda: 0.2 },
        ..Settings::default()
    };
    let outcome = run(&options(SceneKind::Checker), settings);
    let m = outcome.report.error.unwrap();
    assert!(m.mae <= 0.03, "MAE {:.4}", m.mae);
}

#[test]
fn median_cut_is_a_working_second_extractor() {
    let settings = Settings {
        extractor: rhocap_host::lighting::Extractor::MedianCut,
        ..Settings::default()
    };
    let outcome = run(&options(SceneKind::Convex), settings);
    let m = outcome.report.error.unwrap();
    assert!(m.mae <= 0.02, "MAE {:.4}", m.mae);
}

#[test]
fn noise_and_pose_jitter_degrade_gracefully() {
    // With realistic sensor noise and tracker error the estimate is worse
    // but still useful; the statistical part of the uncertainty grows with
    // the noise (the total adds terms that do not: edges, the lighting
    // model).
    let clean = run(&options(SceneKind::Checker), Settings::default());
    let noisy_opts = SynthOptions {
        shot_noise_photons: Some(200.0),
        pose_jitter_deg: 0.2,
        pose_jitter_m: 0.002,
        ..options(SceneKind::Checker)
    };
    let noisy = run(&noisy_opts, Settings::default());
    let (mc, mn) = (clean.report.error.unwrap(), noisy.report.error.unwrap());
    assert!(
        mn.mae > mc.mae,
        "noise should cost accuracy: {} vs {}",
        mn.mae,
        mc.mae
    );
    assert!(mn.mae < 0.05, "MAE {:.4}", mn.mae);
    let mean_se = |o: &Outcome| {
        let px = &o.atlases.statistical_uncertainty.pixels;
        px.iter()
            .filter(|p| p[3] > 0.0)
            .map(|p| p[1] as f64)
            .sum::<f64>()
            / px.iter().filter(|p| p[3] > 0.0).count() as f64
    };
    assert!(
        mean_se(&noisy) > 2.0 * mean_se(&clean),
        "{} vs {}",
        mean_se(&noisy),
        mean_se(&clean)
    );
}

#[test]
fn interreflection_shows_up_as_a_direct_only_overestimate() {
    // Light bounced between plate and pillars is not in the direct-light
    // model, so the estimate comes out too bright: the floor that the
    // interreflection rung of the speed/accuracy ladder must remove.
    let mean = |o: &Outcome| {
        let px: Vec<_> = o
            .atlases
            .albedo
            .pixels
            .iter()
            .filter(|p| p[3] > 0.0)
            .collect();
        px.iter()
            .map(|p| (p[0] + p[1] + p[2]) as f64 / 3.0)
            .sum::<f64>()
            / px.len() as f64
    };
    let direct = run(&options(SceneKind::Concave), Settings::default());
    let opts = SynthOptions {
        interreflection: true,
        ..options(SceneKind::Concave)
    };
    let bounced = run(&opts, Settings::default());
    let m = bounced.report.error.unwrap();
    assert!(
        m.mae > 0.05,
        "interreflection should bias a direct-only estimate: MAE {:.4}",
        m.mae
    );
    assert!(
        mean(&bounced) > mean(&direct) + 0.03,
        "{} vs {}",
        mean(&bounced),
        mean(&direct)
    );
    // The interreflection rung removes that floor: the whole environment
    // with traced visibility, plus bounces from the current estimate. (The
    // truth's links are twice as fine as the reconstruction's and it
    // bounces three times: one bounce measured 0.0304.)
    for (bounces, max_mae) in [(0, 0.05), (1, 0.035), (2, 0.02)] {
        let rung = run(
            &opts,
            Settings {
                lighting: Some(rhocap_host::recon::LightingModel::Environment),
                bounces,
                ..Settings::default()
            },
        );
        let e = rung.report.error.unwrap().mae;
        eprintln!(
            "environment + {bounces} bounces: MAE {e:.4} (direct-only lights {:.4})",
            m.mae
        );
        if bounces == 0 {
            assert!(e > max_mae, "without bounces the floor stays: {e}");
        } else {
            assert!(e < max_mae, "{bounces} bounces: MAE {e}");
        }
    }
}

#[test]
fn a_1_mm_and_a_100_m_sphere_far_from_the_origin_give_the_same_estimate() {
    // Every length scales: mesh, camera path, ray offsets, depth ranges.
    // The light and the albedo do not, so neither may the estimate.
    let base = run(&options(SceneKind::Convex), Settings::default())
        .report
        .error
        .unwrap();
    for (scale, offset) in [(1e-3, [0.0, 0.0, 0.0]), (100.0, [1000.0, -50.0, 2000.0])] {
        let opts = SynthOptions {
            scale,
            offset_m: offset,
            ..options(SceneKind::Convex)
        };
        let m = run(&opts, Settings::default()).report.error.unwrap();
        eprintln!(
            "scale {scale}: MAE {:.4} (scale 1: {:.4}), coverage {:.3}",
            m.mae, base.mae, m.coverage
        );
        assert!(
            (m.mae - base.mae).abs() < 0.002,
            "scale {scale}: MAE {} vs {}",
            m.mae,
            base.mae
        );
        assert!(
            (m.coverage - base.coverage).abs() < 0.01,
            "scale {scale}: coverage {} vs {}",
            m.coverage,
            base.coverage
        );
    }
}

#[test]
fn a_recording_of_a_capture_reconstructs_like_the_capture() {
    use rhocap_host::ingest::recording::{recording_source, write_recording};
    use rhocap_host::pipeline::reconstruct;
    use rhocap_host::scene::Mesh;
    let dir = tempfile::tempdir().unwrap();
    let capture_dir = dir.path().join("capture");
    synthesize(
        &SynthOptions {
            frames: 12,
            ..options(SceneKind::Convex)
        },
        &capture_dir,
    )
    .unwrap();
    let capture = read_capture(&capture_dir).unwrap();
    let rec = dir.path().join("capture.rhorec");
    assert_eq!(write_recording(&capture, &rec).unwrap(), 12);
    let run = RunOptions {
        backend: Some(Backend::Cpu),
        atlas_size: Some(128),
        settings: Settings::default(),
        max_frames: None,
        replica: false,
        setup: Default::default(),
    };
    let mesh = Mesh::load_obj(&capture.mesh_path).unwrap();
    let direct = reconstruct_capture(&capture, &run, &mut Quiet, &AtomicBool::new(false)).unwrap();
    let replayed = reconstruct(
        &mesh,
        recording_source(&rec, None).unwrap(),
        &run,
        &mut Quiet,
        &AtomicBool::new(false),
    )
    .unwrap();
    assert_eq!(replayed.report.frames_read, 12);
    let (mut d, mut n) = (0.0, 0.0);
    for (a, b) in direct
        .atlases
        .albedo
        .pixels
        .iter()
        .zip(&replayed.atlases.albedo.pixels)
    {
        if a[3] > 0.0 && b[3] > 0.0 {
            d += (a[1] - b[1]).abs() as f64;
            n += 1.0;
        }
    }
    // The stream carries half floats: the estimate moves by their rounding only.
    assert!(n > 1000.0 && d / n < 2e-3, "mean |Δρ| {} over {n}", d / n);

    // Cut mid-frame: every complete frame before the cut is used, and the
    // cut is reported.
    let bytes = std::fs::read(&rec).unwrap();
    let cut = dir.path().join("cut.rhorec");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let source = recording_source(&cut, None).unwrap();
    assert!(
        source.warnings.iter().any(|w| w.contains("cut mid-frame")),
        "{:?}",
        source.warnings
    );
    let partial = reconstruct(&mesh, source, &run, &mut Quiet, &AtomicBool::new(false)).unwrap();
    assert!(
        (5..12).contains(&partial.report.frames_read),
        "{}",
        partial.report.frames_read
    );
}
