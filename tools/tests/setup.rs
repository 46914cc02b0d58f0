//! Nothing blocks the first frame: the environment rung's visibility is
//! traced in the background while frames are fused under a cheaper rung,
//! and the estimate fused so far is re-lit into the traced rung when it
//! arrives (`recon::prepare`, docs/lighting-models.md "Background setup").
//! `--setup by-frame:N` makes the hand-over frame the same on every
//! machine, so nothing here depends on timing.

use rhocap_host::image::RgbaImage;
use rhocap_host::ingest::capture::{Capture, read_capture};
use rhocap_host::pipeline::{
    Backend, Outcome, Progress, Quiet, RunOptions, SetupMode, reconstruct_capture,
};
use rhocap_host::recon::{FrameStats, LightingModel, Settings};
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::sync::atomic::{AtomicBool, Ordering};

fn capture(dir: &std::path::Path, interreflection: bool) -> Capture {
    let path = dir.join("capture");
    synthesize(
        &SynthOptions {
            atlas_size: 64,
            frames: 8,
            // The light is static: re-lighting is then exact.
            env_turns: 0.0,
            interreflection,
            ..SynthOptions::new(SceneKind::Concave)
        },
        &path,
    )
    .unwrap();
    read_capture(&path).unwrap()
}

fn run(capture: &Capture, lighting: LightingModel, bounces: u32, setup: SetupMode) -> Outcome {
    run_on(Backend::Cpu, capture, lighting, bounces, setup)
}

fn run_on(
    backend: Backend,
    capture: &Capture,
    lighting: LightingModel,
    bounces: u32,
    setup: SetupMode,
) -> Outcome {
    let options = RunOptions {
        backend: Some(backend),
        atlas_size: None,
        settings: Settings {
            lighting: Some(lighting),
            bounces,
            env_grid: 32,
            ..Settings::default()
        },
        max_frames: None,
        replica: false,
        setup,
    };
    reconstruct_capture(capture, &options, &mut Quiet, &AtomicBool::new(false)).unwrap()
}

/// Mean |Δρ| over the texel channels both atlases estimate, and how many
/// texels only one of them estimates.
fn difference(a: &RgbaImage, b: &RgbaImage) -> (f64, usize) {
    let (mut sum, mut n, mut only) = (0.0, 0usize, 0usize);
    for (p, q) in a.pixels.iter().zip(&b.pixels) {
        match (p[3] > 0.0, q[3] > 0.0) {
            (true, true) => {
                for c in 0..3 {
                    sum += (p[c] as f64 - q[c] as f64).abs();
                    n += 1;
                }
            }
            (false, false) => {}
            _ => only += 1,
        }
    }
    (sum / n.max(1) as f64, only)
}

#[test]
fn an_estimate_re_lit_from_the_interim_rung_matches_one_fused_under_the_traced_rung() {
    let dir = tempfile::tempdir().unwrap();
    let cap = capture(dir.path(), false);
    let env = LightingModel::Environment;
    let wait = run(&cap, env, 0, SetupMode::Wait);
    let staged = run(&cap, env, 0, SetupMode::ByFrame(4));
    let interim = run(&cap, LightingModel::SunSh9, 0, SetupMode::Wait);
    let record = &staged.report.background_setups[..];
    assert_eq!(record.len(), 1, "{record:?}");
    let r = &record[0];
    assert_eq!(r.interim.model, LightingModel::SunSh9);
    assert_eq!(r.target.model, env);
    assert_eq!(r.requested_after_frames, 0);
    assert_eq!(r.adopted_after_frames, Some(4), "{r:?}");
    assert!(r.trace_secs.is_some() && r.error.is_none(), "{r:?}");
    assert!(wait.report.background_setups.is_empty());
    let (relit, only) = difference(&staged.atlases.albedo, &wait.atlases.albedo);
    let (bias, _) = difference(&interim.atlases.albedo, &wait.atlases.albedo);
    let mae = |o: &Outcome| o.report.error.unwrap().mae;
    eprintln!(
        "mean |Δρ| to the waited run: re-lit {relit:.2e} ({only} texels in one only), interim rung alone {bias:.4}; MAE waited {:.4}, staged {:.4}, interim {:.4}",
        mae(&wait),
        mae(&staged),
        mae(&interim)
    );
    // The interim rung's own bias is what the re-lighting takes away.
    assert!(
        bias > 0.01,
        "the interim rung should be biased here: {bias}"
    );
    assert!(relit < 0.02 * bias, "re-lit {relit} against bias {bias}");
    assert!((mae(&staged) - mae(&wait)).abs() < 0.001);
}

/// The GPU backend re-lights its fused estimate through the CPU
/// reference (read back, scaled, written back).
#[test]
fn the_gpu_backend_re_lights_its_estimate_as_the_cpu_does() {
    let dir = tempfile::tempdir().unwrap();
    let cap = capture(dir.path(), false);
    let env = LightingModel::Environment;
    let gpu = |model, setup| run_on(Backend::Gpu, &cap, model, 0, setup);
    let wait = gpu(env, SetupMode::Wait);
    let staged = gpu(env, SetupMode::ByFrame(4));
    let interim = gpu(LightingModel::SunSh9, SetupMode::Wait);
    assert_eq!(staged.report.backend, Backend::Gpu);
    let r = &staged.report.background_setups[0];
    assert_eq!(r.adopted_after_frames, Some(4), "{r:?}");
    let (relit, only) = difference(&staged.atlases.albedo, &wait.atlases.albedo);
    let (bias, _) = difference(&interim.atlases.albedo, &wait.atlases.albedo);
    eprintln!(
        "gpu: mean |Δρ| to the waited run: re-lit {relit:.2e} ({only} in one only), interim alone {bias:.4}"
    );
    assert!(bias > 0.01, "{bias}");
    // The CPU's E stands in for the GPU's (f32, its own sun shadow): a
    // little more than the CPU's own agreement.
    assert!(relit < 0.05 * bias, "re-lit {relit} against bias {bias}");
}

#[test]
fn with_bounces_the_staged_estimate_comes_within_the_tolerance_of_the_waited_one() {
    let dir = tempfile::tempdir().unwrap();
    let cap = capture(dir.path(), true);
    let env = LightingModel::Environment;
    let wait = run(&cap, env, 2, SetupMode::Wait);
    let staged = run(&cap, env, 2, SetupMode::ByFrame(3));
    let r = &staged.report.background_setups[0];
    assert_eq!((r.target.bounces, r.adopted_after_frames), (2, Some(3)));
    assert!(r.traced.contains("links"), "{}", r.traced);
    let mae = |o: &Outcome| o.report.error.unwrap().mae;
    eprintln!(
        "bounces: MAE waited {:.4}, staged {:.4}",
        mae(&wait),
        mae(&staged)
    );
    assert!(
        mae(&staged) <= mae(&wait) + 0.005,
        "{} {}",
        mae(&staged),
        mae(&wait)
    );
}

/// Stops the run after `after` frames, as Ctrl-C does.
struct StopAfter<'a> {
    after: usize,
    stop: &'a AtomicBool,
}

impl Progress for StopAfter<'_> {
    fn start(&mut self, _: usize) {}
    fn frame(&mut self, done: usize, _: usize, _: Result<&FrameStats, &str>) {
        if done >= self.after {
            self.stop.store(true, Ordering::Relaxed);
        }
    }
    fn finish(&mut self) {}
}

#[test]
fn a_run_stopped_while_tracing_keeps_what_the_interim_rung_fused() {
    let dir = tempfile::tempdir().unwrap();
    let cap = capture(dir.path(), false);
    let stop = AtomicBool::new(false);
    let options = RunOptions {
        backend: Some(Backend::Cpu),
        atlas_size: None,
        settings: Settings {
            lighting: Some(LightingModel::Environment),
            bounces: 1,
            env_grid: 32,
            ..Settings::default()
        },
        max_frames: None,
        replica: false,
        // Frame 6 is never reached: the trace is not waited for.
        setup: SetupMode::ByFrame(6),
    };
    let out = reconstruct_capture(
        &cap,
        &options,
        &mut StopAfter {
            after: 2,
            stop: &stop,
        },
        &stop,
    )
    .unwrap();
    let report = &out.report;
    assert!(report.interrupted);
    assert_eq!(report.frames_read, 2);
    assert!(report.estimated_texels > 0);
    assert!(report.seconds_to_first_fused_frame.is_some());
    // Whether the trace finished in time does not matter; it was not
    // waited for, and a frame-2 stop comes before its frame.
    let r = &report.background_setups[0];
    assert_eq!(r.adopted_after_frames.filter(|&n| n > 2), None, "{r:?}");
}

#[test]
fn the_setup_modes_parse_and_a_bad_one_is_named() {
    assert_eq!("wait".parse::<SetupMode>(), Ok(SetupMode::Wait));
    assert_eq!("background".parse::<SetupMode>(), Ok(SetupMode::Background));
    assert_eq!(
        "by-frame:12".parse::<SetupMode>(),
        Ok(SetupMode::ByFrame(12))
    );
    let e = "by-frame:x".parse::<SetupMode>().unwrap_err();
    assert!(e.contains("by-frame:x") && e.contains("by-frame:N"), "{e}");
    for m in [
        SetupMode::Wait,
        SetupMode::Background,
        SetupMode::ByFrame(3),
    ] {
        assert_eq!(m.to_string().parse::<SetupMode>(), Ok(m));
    }
}
