//! Numerical stability at the extremes, on both backends (the GPU on
//! lavapipe in CI). Each case is a transformation of a small synthetic
//! capture's frames or mesh and what must hold afterwards; every case runs
//! through one `check` helper that also asserts that no atlas value is NaN
//! or infinite on any backend (the GPU's with its lights extracted both
//! ways: on the host, its default on lavapipe, and in compute passes).
//!
//! Cases that are unit tests elsewhere: E → 0 in the ratio rules
//! (recon::reflectance), 12-bit codes 0 and 4095 (capture-agent
//! linearise), grazing views (recon::confidence), zero-area and sliver UV
//! triangles in the atlas (scene::atlas), 10⁵ frames of fusion on the CPU
//! (recon::fusion) and the GPU (recon::gpu::fusion), 1 mm and 100 m objects
//! (end_to_end.rs, gpu.rs).

use glam::{DVec2, DVec3};
use rhocap_host::eval::mean_abs_difference;
use rhocap_host::image::{RgbImage, RgbaImage};
use rhocap_host::ingest::capture::{Capture, EnvCache, LoadedFrame, read_capture};
use rhocap_host::lighting::Environment;
use rhocap_host::pipeline::evaluate_against;
use rhocap_host::recon::cpu::CpuReconstruction;
use rhocap_host::recon::fusion::{FusionRule, TexelAccumulator};
use rhocap_host::recon::gpu::{GpuContext, GpuReconstruction};
use rhocap_host::recon::{Frame, FrameStats, LightExtraction, Precision, Reconstruction, Settings};
use rhocap_host::scene::Mesh;
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::sync::Arc;

struct Scene {
    _dir: tempfile::TempDir,
    capture: Capture,
    mesh: Mesh,
    frames: Vec<LoadedFrame>,
    truth: RgbaImage,
}

fn scene(kind: SceneKind) -> Scene {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("capture");
    synthesize(
        &SynthOptions {
            atlas_size: 64,
            frames: 8,
            ..SynthOptions::new(kind)
        },
        &path,
    )
    .unwrap();
    let capture = read_capture(&path).unwrap();
    let mesh = Mesh::load_obj(&capture.mesh_path).unwrap();
    let mut cache = EnvCache::default();
    let frames = capture
        .frames
        .iter()
        .map(|e| capture.load_frame(e, &mut cache).unwrap())
        .collect();
    let truth = RgbaImage::read_exr(capture.ground_truth_albedo.as_ref().unwrap()).unwrap();
    Scene {
        _dir: dir,
        capture,
        mesh,
        frames,
        truth,
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Which {
    Cpu,
    /// The GPU backend as it defaults on this adapter (on lavapipe its
    /// lights are extracted on the host).
    Gpu,
    /// The GPU backend with its lights extracted in compute passes.
    GpuCompute,
}

/// Every backend `check` runs, in this order.
const EVERY: [Which; 3] = [Which::Cpu, Which::Gpu, Which::GpuCompute];

struct Run {
    which: Which,
    atlases: rhocap_host::recon::Atlases,
    totals: FrameStats,
}

fn settings() -> Settings {
    Settings {
        atlas_size: 64,
        ..Settings::default()
    }
}

/// Runs `frames` (already transformed) of `scene` with `mesh` on `which`.
fn run(
    which: Which,
    scene: &Scene,
    mesh: &Mesh,
    frames: &[LoadedFrame],
    settings: &Settings,
) -> Run {
    let mut backend: Box<dyn Reconstruction> = match which {
        Which::Cpu => Box::new(CpuReconstruction::new(mesh.clone(), settings.clone())),
        Which::Gpu | Which::GpuCompute => Box::new(
            GpuReconstruction::new(
                GpuContext::new().expect("these tests need a GPU adapter (lavapipe in CI)"),
                mesh,
                Settings {
                    light_extraction: if which == Which::GpuCompute {
                        Some(LightExtraction::Compute)
                    } else {
                        settings.light_extraction
                    },
                    ..settings.clone()
                },
                &scene.capture.observation_camera,
            )
            .unwrap(),
        ),
    };
    let mut totals = FrameStats::default();
    for f in frames {
        let env = Environment::new(f.environment.clone(), scene.capture.world_from_environment);
        let st = backend.process(&Frame {
            index: f.index,
            time_secs: f.time_secs,
            observation: &f.observation,
            camera: &scene.capture.observation_camera,
            environment: &env,
            world_from_camera: f.world_from_camera,
            observed_region: f.observed_region,
        });
        totals.observed += st.observed;
        totals.fused += st.fused;
        totals.withheld_low_irradiance += st.withheld_low_irradiance;
    }
    if let Some(t) = backend.totals() {
        totals = t;
    }
    Run {
        which,
        atlases: backend.atlases(),
        totals,
    }
}

fn assert_finite(r: &Run, case: &str) {
    for (name, img) in [
        ("albedo", &r.atlases.albedo),
        ("uncertainty", &r.atlases.uncertainty),
        ("confidence", &r.atlases.confidence),
    ] {
        if let Some(i) = img
            .pixels
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            panic!(
                "{case} {:?}: {name} texel {i} is {:?}",
                r.which, img.pixels[i]
            );
        }
    }
}

fn mae(scene: &Scene, mesh: &Mesh, r: &Run) -> f64 {
    evaluate_against(mesh, &r.atlases.albedo, &scene.truth, None)
        .unwrap()
        .0
        .unwrap()
        .mae
}

/// Runs one case on both backends and hands each run to `expect`.
fn check(
    case: &str,
    scene: &Scene,
    mesh: &Mesh,
    frames: &[LoadedFrame],
    settings: &Settings,
    expect: impl Fn(&Run),
) -> Vec<Run> {
    EVERY
        .into_iter()
        .map(|w| {
            let r = run(w, scene, mesh, frames, settings);
            assert_finite(&r, case);
            expect(&r);
            r
        })
        .collect()
}

fn scaled(frames: &[LoadedFrame], k: f32) -> Vec<LoadedFrame> {
    let scale = |img: &RgbImage| {
        RgbImage::from_fn(img.width, img.height, |c, r| img.get(c, r).map(|v| v * k))
    };
    frames
        .iter()
        .map(|f| LoadedFrame {
            index: f.index,
            time_secs: f.time_secs,
            observation: scale(&f.observation),
            environment: Arc::new(scale(&f.environment)),
            environment_masked_fraction: f.environment_masked_fraction,
            environment_extrapolated_fraction: f.environment_extrapolated_fraction,
            world_from_camera: f.world_from_camera,
            observed_region: f.observed_region,
        })
        .collect()
}

/// Night (10⁻³ of the synthetic scene's radiance) to direct sun (10⁹):
/// no f16 overflow, no NaN, and the same albedo, since ρ = πL/E does not
/// depend on the light's level. The CPU also runs in f16 and f32, the GPU
/// with f16 storage.
#[test]
fn radiance_from_night_to_sun_gives_the_same_albedo() {
    let s = scene(SceneKind::Convex);
    let base = check("×1", &s, &s.mesh, &s.frames, &settings(), |_| {});
    for k in [1e-3f32, 1e4, 1e9] {
        let frames = scaled(&s.frames, k);
        let case = format!("×{k:e}");
        let runs = check(&case, &s, &s.mesh, &frames, &settings(), |r| {
            assert!(r.totals.fused > 0, "{case} {:?}: nothing fused", r.which);
        });
        for (r, b) in runs.iter().zip(&base) {
            let d = mean_abs_difference(&r.atlases.albedo, &b.atlases.albedo);
            eprintln!("{case} {:?}: mean |Δρ| against ×1 {d:.2e}", r.which);
            assert!(d < 2e-3, "{case} {:?}: {d}", r.which);
        }
        for p in [Precision::F16, Precision::F32] {
            let st = Settings {
                precision: Some(p),
                ..settings()
            };
            let r = run(Which::Cpu, &s, &s.mesh, &frames, &st);
            assert_finite(&r, &case);
            let d = mean_abs_difference(&r.atlases.albedo, &base[0].atlases.albedo);
            assert!(d < 2e-3, "{case} cpu {}: {d}", p.name());
            if p == Precision::F16 {
                let r = run(Which::Gpu, &s, &s.mesh, &frames, &st);
                assert_finite(&r, &case);
                let d = mean_abs_difference(&r.atlases.albedo, &base[1].atlases.albedo);
                assert!(d < 2e-3, "{case} gpu f16: {d}");
            }
        }
    }
}

/// No light at all (E = 0 everywhere): every observed texel is withheld,
/// none is estimated, and nothing is huge or NaN.
#[test]
fn no_light_withholds_every_estimate() {
    let s = scene(SceneKind::Convex);
    let dark: Vec<LoadedFrame> = scaled(&s.frames, 0.0);
    check("black", &s, &s.mesh, &dark, &settings(), |r| {
        assert_eq!(r.totals.fused, 0, "{:?}", r.which);
        assert!(
            r.atlases.albedo.pixels.iter().all(|p| p[3] == 0.0),
            "{:?}: an estimate under no light",
            r.which
        );
    });
}

/// NaN, +∞, −∞ and negative pixels in the observation and the environment:
/// skipped, not fused; the rest of the frame still counts.
#[test]
fn nan_and_inf_pixels_are_skipped_not_fused() {
    let s = scene(SceneKind::Convex);
    let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0];
    let frames: Vec<LoadedFrame> = s
        .frames
        .iter()
        .map(|f| {
            let mut obs = f.observation.clone();
            for (i, p) in obs.pixels.iter_mut().enumerate() {
                if i % 17 == 0 {
                    *p = [bad[(i / 17) % 4]; 3];
                }
            }
            let mut env = f.environment.as_ref().clone();
            for (i, p) in env.pixels.iter_mut().enumerate() {
                if i % 97 == 0 {
                    p[i % 3] = bad[(i / 97) % 4];
                }
            }
            LoadedFrame {
                index: f.index,
                time_secs: f.time_secs,
                observation: obs,
                environment: Arc::new(env),
                environment_masked_fraction: f.environment_masked_fraction,
                environment_extrapolated_fraction: f.environment_extrapolated_fraction,
                world_from_camera: f.world_from_camera,
                observed_region: f.observed_region,
            }
        })
        .collect();
    let clean = check("clean", &s, &s.mesh, &s.frames, &settings(), |_| {});
    check("nan/inf", &s, &s.mesh, &frames, &settings(), |r| {
        let e = mae(&s, &s.mesh, r);
        let c = mae(
            &s,
            &s.mesh,
            &clean[EVERY.iter().position(|&w| w == r.which).unwrap()],
        );
        eprintln!("{:?}: MAE {e:.4} with bad pixels, {c:.4} without", r.which);
        assert!(e < c + 0.01, "{:?}: {e} vs {c}", r.which);
        assert!(r.totals.fused > 0);
    });
}

/// Degenerate triangles (repeated vertices), slivers and zero-area UV
/// triangles added to the mesh change nothing about the rest.
#[test]
fn degenerate_and_sliver_triangles_change_nothing() {
    let s = scene(SceneKind::Convex);
    let mut mesh = s.mesh.clone();
    let p = mesh.positions[0];
    let base = mesh.positions.len() as u32;
    // Inside the sphere, so that they hide nothing.
    let q = p * 0.5;
    mesh.positions
        .extend([q, q, q, q, q + DVec3::X * 1e-9, q + DVec3::Y * 1e-3]);
    mesh.normals.extend([DVec3::Y; 6]);
    mesh.uvs.extend([
        DVec2::new(0.999, 0.999),
        DVec2::new(0.999, 0.999),
        DVec2::new(0.999, 0.999),
        DVec2::new(0.001, 0.999),
        DVec2::new(0.002, 0.999),
        DVec2::new(0.5, 0.999),
    ]);
    mesh.triangles.push([base, base + 1, base + 2]); // a point
    mesh.triangles.push([base + 3, base + 4, base + 5]); // a sliver, zero-area UV
    let plain = check("plain", &s, &s.mesh, &s.frames, &settings(), |_| {});
    let runs = check("degenerate", &s, &mesh, &s.frames, &settings(), |_| {});
    for (r, p) in runs.iter().zip(&plain) {
        let d = mean_abs_difference(&r.atlases.albedo, &p.atlases.albedo);
        assert!(d < 1e-3, "{:?}: {d}", r.which);
    }
}

/// λ = 0 keeps the first estimate and λ = 1 takes the latest, the same on
/// both backends.
#[test]
fn lambda_zero_and_one_on_both_backends() {
    let s = scene(SceneKind::Checker);
    for lambda in [0.0, 1.0] {
        let st = Settings {
            fusion: FusionRule::Exponential { lambda },
            ..settings()
        };
        let runs = check(&format!("λ={lambda}"), &s, &s.mesh, &s.frames, &st, |r| {
            assert!(r.totals.fused > 0);
        });
        let d = mean_abs_difference(&runs[0].atlases.albedo, &runs[1].atlases.albedo);
        eprintln!("λ={lambda}: mean |Δρ| gpu−cpu {d:.4}");
        assert!(d < 0.01, "λ={lambda}: {d}");
    }
}

/// 10⁵ frames into one accumulator in f32 and in f16 storage. f32 stays
/// within 10⁻⁴ of the mean. f16 storage stalls once the increments fall
/// below its spacing: the running mean freezes within 2·10⁻³, but the
/// λ-blend settles where its rounded up and down steps cancel, 0.015 off
/// (measured 0.3855 for 0.4). That bias is why the GPU keeps f32
/// accumulators, and it is the f16 row of the trade table.
#[test]
fn hundred_thousand_frames_in_reduced_precision() {
    for (p, tol) in [(Precision::F32, 1e-4f64), (Precision::F16, 2e-3)] {
        for rule in [FusionRule::Mean, FusionRule::Exponential { lambda: 0.02 }] {
            let mut acc = TexelAccumulator::default();
            for i in 0..100_000u32 {
                let x = if i % 2 == 0 { 0.3 } else { 0.5 };
                acc.add(rule, [x, 0.1234, 1.0], 0.37);
                acc.round_to(p);
            }
            // The exponential blend ends on the latest pair's weighted mix.
            let want = match rule {
                FusionRule::Mean => 0.4,
                FusionRule::Exponential { .. } => 0.4,
            };
            let slack = match rule {
                FusionRule::Mean => tol,
                FusionRule::Exponential { .. } => tol.max(0.02),
            };
            assert!(
                (acc.mean[0] - want).abs() < slack,
                "{} {rule:?}: {:?}",
                p.name(),
                acc.mean
            );
            assert!(acc.mean.iter().all(|v| v.is_finite()) && acc.weight.is_finite());
        }
    }
}
