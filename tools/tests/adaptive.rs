//! Modelling only what the scene requires, end to end: the adaptive choice
//! on the synthetic scenes picks a cheaper rung for the convex sphere than
//! for the concave, bright, interreflecting pillars, stays within its
//! tolerance on both, and chooses again when the light changes.

use rhocap_host::ingest::capture::{EnvCache, read_capture};
use rhocap_host::pipeline::{
    Backend, FrameSource, Outcome, Quiet, RunOptions, read_truth, reconstruct, reconstruct_capture,
};
use rhocap_host::recon::Settings;
use rhocap_host::recon::adaptive::{Rung, candidates};
use rhocap_host::scene::Mesh;
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::sync::atomic::AtomicBool;

const TOLERANCE: f64 = 0.02;

fn adaptive() -> Settings {
    Settings {
        tolerance: Some(TOLERANCE),
        ..Settings::default()
    }
}

fn options(scene: SceneKind) -> SynthOptions {
    SynthOptions {
        atlas_size: 128,
        frames: 24,
        ..SynthOptions::new(scene)
    }
}

fn run(opts: &SynthOptions) -> Outcome {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("capture");
    synthesize(opts, &path).unwrap();
    let capture = read_capture(&path).unwrap();
    let run = RunOptions {
        backend: None,
        atlas_size: None,
        settings: adaptive(),
        max_frames: None,
        replica: false,
        setup: Default::default(),
    };
    reconstruct_capture(&capture, &run, &mut Quiet, &AtomicBool::new(false)).unwrap()
}

/// The rung's place in the cost order of every rung on every backend.
fn cost(backend: Backend, rung: Rung) -> f64 {
    candidates(true, true)
        .into_iter()
        .find(|(gpu, c)| *gpu == (backend == Backend::Gpu) && c.rung == rung)
        .map(|(_, c)| c.cost)
        .unwrap()
}

#[test]
fn convex_gets_a_cheaper_model_than_concave_and_both_stay_within_tolerance() {
    let convex = run(&options(SceneKind::Convex));
    let concave = run(&SynthOptions {
        interreflection: true,
        ..options(SceneKind::Concave)
    });
    let mut costs = Vec::new();
    for (name, o) in [("convex", &convex), ("concave", &concave)] {
        let r = &o.report;
        let first = r.lighting_choices.first().expect("a choice is reported");
        for c in &r.lighting_choices {
            eprintln!(
                "{name} frame {} [{}] {:?} {} +{} bounces: predicted {:.4} ({})",
                c.frame, c.trigger, c.backend, c.model, c.bounces, c.predicted_error, c.reason
            );
        }
        let mae = r.error.unwrap().mae;
        eprintln!("{name}: measured MAE {mae:.4}, tolerance {TOLERANCE}");
        assert!(mae <= TOLERANCE, "{name}: MAE {mae} over the tolerance");
        assert!(!first.reason.is_empty());
        assert_eq!(r.backend, first.backend, "{name}: runs where it chose");
        costs.push(cost(
            first.backend,
            Rung {
                model: first.model,
                bounces: first.bounces,
            },
        ));
    }
    assert!(
        costs[0] < costs[1],
        "convex {} should be cheaper than concave {}",
        costs[0],
        costs[1]
    );
    let f = &concave.report.lighting_choices[0].features;
    assert!(
        !f.convex && f.self_occlusion > 0.05 && f.interreflection_fraction > 0.02,
        "{f:?}"
    );
    assert!(convex.report.lighting_choices[0].features.convex);
}

/// Twelve frames of the sphere under each light in turn (shot noise at
/// `photons` where given), synthesized into `dir`.
fn under_two_lights(
    dir: &std::path::Path,
    lights: [&str; 2],
    photons: Option<f64>,
) -> Vec<rhocap_host::ingest::capture::Capture> {
    let data = rhocap_tools::synth::data_dir();
    let mut captures = Vec::new();
    for (k, env) in lights.iter().enumerate() {
        let path = dir.join(format!("half{k}"));
        synthesize(
            &SynthOptions {
                envmap: Some(data.join("envmaps").join(env)),
                frames: 12,
                env_turns: 0.0,
                shot_noise_photons: photons,
                ..options(SceneKind::Convex)
            },
            &path,
        )
        .unwrap();
        captures.push(read_capture(&path).unwrap());
    }
    captures
}

/// The captures' frames one after the other, as one source.
fn one_source(captures: &[rhocap_host::ingest::capture::Capture]) -> (Mesh, FrameSource<'static>) {
    let mesh = Mesh::load_obj(&captures[0].mesh_path).unwrap();
    let mut frames = Vec::new();
    for (half, c) in captures.iter().enumerate() {
        let mut cache = EnvCache::default();
        for e in &c.frames {
            let mut f = c.load_frame(e, &mut cache).unwrap();
            f.index += c.frames.len() * half;
            f.time_secs += c.frames.len() as f64 * half as f64;
            frames.push((f.index, Ok(f)));
        }
    }
    let source = FrameSource {
        name: "two lights in turn".into(),
        camera: captures[0].observation_camera,
        world_from_environment: captures[0].world_from_environment,
        expected: frames.len(),
        frames: Box::new(frames.into_iter()),
        rejected: Vec::new(),
        warnings: Vec::new(),
        truth: read_truth(&captures[0]).unwrap(),
        patches: None,
    };
    (mesh, source)
}

fn run_source(mesh: &Mesh, source: FrameSource, settings: Settings) -> Outcome {
    let opts = RunOptions {
        backend: None,
        atlas_size: None,
        settings,
        max_frames: None,
        replica: false,
        setup: Default::default(),
    };
    reconstruct(mesh, source, &opts, &mut Quiet, &AtomicBool::new(false)).unwrap()
}

fn print_choices(name: &str, out: &Outcome) {
    for c in &out.report.lighting_choices {
        eprintln!(
            "{name}: frame {} [{}] {} switched {}: predicted {:.4}, floor {:?}, sun {:.2}, SH9 residual {:.3} ({})",
            c.frame,
            c.trigger,
            c.model,
            c.switched,
            c.predicted_error,
            c.uncertainty_floor,
            c.features.sun_fraction,
            c.features.sh9_residual,
            c.reason
        );
    }
}

/// Half the frames under a studio's soft light, half under a sky with a
/// sun: the choice is made again where the light changes, and its record
/// says so.
#[test]
fn a_change_of_light_makes_it_choose_again() {
    let dir = tempfile::tempdir().unwrap();
    let captures = under_two_lights(dir.path(), ["pmndrs_studio.exr", "pmndrs_sky.exr"], None);
    let (mesh, source) = one_source(&captures);
    let out = run_source(&mesh, source, adaptive());
    print_choices("studio then sky", &out);
    let choices = &out.report.lighting_choices;
    let again = choices
        .iter()
        .find(|c| c.trigger == "the light changed")
        .expect("a new choice when the light changes");
    assert_eq!(again.frame, 12, "{choices:?}");
    assert!(
        (again.features.sh9_residual - choices[0].features.sh9_residual).abs() > 1e-3,
        "the new light has other features"
    );
    let mae = out.report.error.unwrap().mae;
    assert!(mae <= TOLERANCE, "MAE {mae}");
}

/// The other way round, sky then studio: the studio's light is one the rung
/// in use (sun + SH9) gets less right, and the prediction asks for lights.
/// With a noisy camera (5 photons at the image mean) the estimate's
/// uncertainty floor hides the difference, so the dearer rung is not paid
/// for, and the result is as good as with it; with a clean one it is paid.
#[test]
fn a_noisy_estimate_keeps_the_rung_a_better_one_would_not_show_over() {
    let dir = tempfile::tempdir().unwrap();
    let lights = ["pmndrs_sky.exr", "pmndrs_studio.exr"];
    let at_change = |name: &str, out: &Outcome| {
        print_choices(name, out);
        out.report
            .lighting_choices
            .iter()
            .find(|c| c.trigger == "the light changed")
            .cloned()
            .unwrap_or_else(|| panic!("{name}: a new choice when the light changes"))
    };
    let noisy = under_two_lights(&dir.path().join("noisy"), lights, Some(5.0));
    let (mesh, source) = one_source(&noisy);
    let held = run_source(&mesh, source, adaptive());
    let (_, source) = one_source(&noisy);
    let paid = run_source(
        &mesh,
        source,
        Settings {
            floor_share: 0.0,
            ..adaptive()
        },
    );
    let (kept, climbed) = (at_change("held", &held), at_change("paid", &paid));
    let floor = kept.uncertainty_floor.expect("the floor was weighed");
    assert!(
        !kept.switched && kept.reason.starts_with("kept "),
        "{kept:?}"
    );
    assert!(
        kept.predicted_error <= adaptive().floor_share * floor,
        "{kept:?}"
    );
    assert!(
        climbed.switched && kept.model != climbed.model,
        "{climbed:?}"
    );
    let mae = |o: &Outcome| o.report.error.unwrap().mae;
    let ms = |o: &Outcome| o.report.mean_frame_millis.reconstruct;
    eprintln!(
        "held: MAE {:.4}, {:.1} ms per frame; paid: MAE {:.4}, {:.1} ms per frame; floor {floor:.4}",
        mae(&held),
        ms(&held),
        mae(&paid),
        ms(&paid)
    );
    // The hold's own bound: in quadrature the kept rung's error adds at most
    // 12 % to the floor.
    assert!(
        mae(&held) <= 1.12 * mae(&paid),
        "held {} paid {}",
        mae(&held),
        mae(&paid)
    );

    let clean = under_two_lights(&dir.path().join("clean"), lights, None);
    let (mesh, source) = one_source(&clean);
    let sharp = run_source(&mesh, source, adaptive());
    let change = at_change("clean", &sharp);
    assert!(
        change.switched && change.model == climbed.model,
        "{change:?}"
    );
    assert!(
        change.uncertainty_floor.unwrap() < floor / 4.0,
        "{change:?}"
    );
}
