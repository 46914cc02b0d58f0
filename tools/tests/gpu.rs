//! The GPU backend against the CPU reference, pass by pass, on the
//! synthetic scenes; and the foundation thresholds on the GPU backend.
//!
//! These run on a real Vulkan device: Mesa's lavapipe in CI, with
//! `WGPU_BACKEND=vulkan` (scripts/test.sh sets it) so that a run can never
//! silently test a GL fallback instead.

use rhocap_host::eval::mean_abs_difference;
use rhocap_host::ingest::capture::{Capture, EnvCache, LoadedFrame, read_capture};
use rhocap_host::lighting::{DirectionalLight, Environment, Extractor, extract_lights};
use rhocap_host::pipeline::{Backend, Quiet, RunOptions, reconstruct_capture};
use rhocap_host::recon::cpu::CpuReconstruction;
use rhocap_host::recon::gpu::{GpuContext, GpuReconstruction};
use rhocap_host::recon::{Frame, Reconstruction, Settings};
use rhocap_host::scene::{GeometryAtlas, Mesh};
use rhocap_tools::synth::{SceneKind, SynthOptions, synthesize};
use std::sync::atomic::AtomicBool;

fn gpu() -> GpuContext {
    GpuContext::new()
        .unwrap_or_else(|e| panic!("these tests need a GPU adapter (lavapipe in CI): {e}"))
}

struct Scene {
    _dir: tempfile::TempDir,
    capture: Capture,
    mesh: Mesh,
}

fn scene(kind: SceneKind, frames: u32) -> Scene {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("capture");
    synthesize(
        &SynthOptions {
            atlas_size: 128,
            frames,
            ..SynthOptions::new(kind)
        },
        &path,
    )
    .unwrap();
    let capture = read_capture(&path).unwrap();
    let mesh = Mesh::load_obj(&capture.mesh_path).unwrap();
    Scene {
        _dir: dir,
        capture,
        mesh,
    }
}

fn settings() -> Settings {
    Settings {
        atlas_size: 128,
        ..Settings::default()
    }
}

fn load(s: &Scene, i: usize) -> (LoadedFrame, Environment, Vec<DirectionalLight>) {
    let f = s
        .capture
        .load_frame(&s.capture.frames[i], &mut EnvCache::default())
        .unwrap();
    let env = Environment::new(f.environment.clone(), s.capture.world_from_environment);
    let lights = extract_lights(&env, 64, Extractor::Inversion);
    (f, env, lights)
}

/// The largest difference of any channel between two RGBA atlases.
fn max_abs_difference(a: &[[f32; 4]], b: &[[f32; 4]]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| (0..4).map(move |c| (x[c] - y[c]).abs()))
        .fold(0.0f32, f32::max)
}

/// The GPU backend for the scene's mesh and camera.
fn reconstruction(ctx: GpuContext, s: &Scene, settings: Settings) -> GpuReconstruction {
    GpuReconstruction::new(ctx, &s.mesh, settings, &s.capture.observation_camera).unwrap()
}

/// Frame `index` of the scene's capture, as `load` gave it.
fn frame_of<'a>(s: &'a Scene, index: usize, f: &'a LoadedFrame, env: &'a Environment) -> Frame<'a> {
    Frame {
        index,
        time_secs: f.time_secs,
        observation: &f.observation,
        camera: &s.capture.observation_camera,
        environment: env,
        world_from_camera: f.world_from_camera,
        observed_region: f.observed_region,
    }
}

#[test]
fn geometry_atlas_matches_the_cpu_rasterization() {
    for kind in [SceneKind::Convex, SceneKind::Concave] {
        let s = scene(kind, 1);
        let cpu = GeometryAtlas::build(&s.mesh, 128, 128);
        let g = reconstruction(gpu(), &s, settings());
        let pos = g.geometry.read_positions(g.context()).unwrap();
        let (centre, _) = s.mesh.bounding_sphere();
        let (mut both, mut differ, mut max_err) = (0usize, 0usize, 0.0f64);
        for (c, p) in cpu.texels.iter().zip(&pos) {
            match (c, p[3] > 0.0) {
                (Some(t), true) => {
                    both += 1;
                    let q = glam::DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64) + centre;
                    max_err = max_err.max(q.distance(t.position));
                }
                (None, false) => {}
                _ => differ += 1,
            }
        }
        // Only texels whose centre lies exactly on a chart edge may differ
        // (the rasterizer's top-left rule against the CPU's inclusive test).
        assert!(
            differ as f64 <= 0.005 * both as f64,
            "{kind:?}: {differ} of {both} texels differ"
        );
        assert!(max_err < 1e-4, "{kind:?}: position error {max_err} m");
    }
}

/// On a CPU rasterizer (lavapipe) the GPU backend extracts each frame's
/// lights on the host by default, elsewhere in compute passes; the two
/// give the same atlas over a sequence of frames, so the compute
/// extraction is still exercised end to end here when asked for.
#[test]
fn lights_extracted_on_the_host_or_in_compute_give_the_same_atlas() {
    use rhocap_host::recon::LightExtraction::{Compute, Host};
    let ctx = gpu();
    let s = scene(SceneKind::Convex, 4);
    let run = |on| {
        let settings = Settings {
            light_extraction: on,
            ..settings()
        };
        let mut g = reconstruction(ctx.clone(), &s, settings);
        for i in 0..4 {
            let (f, env, _) = load(&s, i);
            g.process(&frame_of(&s, i, &f, &env));
        }
        (g.light_extraction(), g.atlases().albedo)
    };
    let (auto, auto_albedo) = run(None);
    let expected = if ctx.is_cpu_rasterizer() {
        Host
    } else {
        Compute
    };
    assert_eq!(auto, expected, "adapter {}", ctx.adapter_name());
    let (host_on, host) = run(Some(Host));
    let (compute_on, compute) = run(Some(Compute));
    assert_eq!((host_on, compute_on), (Host, Compute));
    // The default is one of the two, up to the order of the irradiance
    // sum (the texel list's order, hence its subgroups, varies by run).
    let same = mean_abs_difference(&auto_albedo, if auto == Host { &host } else { &compute });
    let estimated = host.pixels.iter().filter(|p| p[3] > 0.0).count();
    let d = mean_abs_difference(&host, &compute);
    eprintln!(
        "{estimated} texels estimated; mean |Δρ| host − compute {d:.2e}, default − {auto:?} {same:.2e}"
    );
    assert!(estimated > 1000);
    assert!(same < 1e-5, "default against {auto:?}: mean |Δρ| {same}");
    assert!(d < 1e-3, "mean |Δρ| {d}");
}

/// Visibility, observed radiance and confidence of one frame, GPU against
/// CPU: the id buffer against ray-cast visibility, the fragment projection
/// against the CPU's, both sampling bilinearly (mip-mapping off).
#[test]
fn id_buffer_and_inverse_texturing_match_the_cpu() {
    for kind in [SceneKind::Convex, SceneKind::Concave] {
        let s = scene(kind, 4);
        let (f, env, lights) = load(&s, 2);
        let frame = frame_of(&s, 2, &f, &env);
        let cpu = CpuReconstruction::new(s.mesh.clone(), settings());
        let terms = cpu.frame_terms(&frame, &lights);
        let mut g = reconstruction(gpu(), &s, settings());
        g.fixed_lights = Some(lights.clone());
        g.process(&frame);
        let obs = g.read_observation_atlas().unwrap();
        let (mut both, mut differ, mut dl, mut dc) = (0usize, 0usize, 0.0f64, 0.0f64);
        for (t, o) in terms.iter().zip(&obs) {
            match (t, o[3] > 0.0) {
                (Some((c, _)), true) => {
                    both += 1;
                    dl += (o[1] as f64 - c.radiance[1]).abs() / c.radiance[1].max(1e-9);
                    dc += (o[3] as f64 - c.confidence).abs();
                }
                (None, false) => {}
                _ => differ += 1,
            }
        }
        let n = both as f64;
        eprintln!(
            "{kind:?}: {both} observed by both, {differ} by one; mean |ΔL|/L {:.2e}, mean |Δc| {:.2e}",
            dl / n,
            dc / n
        );
        assert!(both > 1000);
        assert!(
            differ as f64 <= 0.01 * n,
            "{kind:?}: visibility differs on {differ} of {both}"
        );
        assert!(dl / n < 2e-3, "{kind:?}: radiance differs by {}", dl / n);
        assert!(dc / n < 1e-3, "{kind:?}: confidence differs by {}", dc / n);
    }
}

/// Irradiance from the same lights: shadow maps against shadow rays. On
/// the convex sphere there are no shadows to miss; on the pillars the
/// difference is the shadow maps' resolution, and it shrinks as the tiles
/// grow.
#[test]
fn irradiance_atlas_matches_the_cpu_up_to_shadow_map_resolution() {
    let rel_err = |kind: SceneKind, tile: u32, pcf: bool| -> f64 {
        let s = scene(kind, 3);
        let (f, env, lights) = load(&s, 1);
        let frame = frame_of(&s, 1, &f, &env);
        let terms = CpuReconstruction::new(s.mesh.clone(), settings()).frame_terms(&frame, &lights);
        let mut g = reconstruction(
            gpu(),
            &s,
            Settings {
                shadow_tile: tile,
                pcf,
                ..settings()
            },
        );
        g.fixed_lights = Some(lights.clone());
        g.process(&frame);
        let e = g.read_irradiance().unwrap();
        let (mut sum, mut n) = (0.0, 0.0);
        for (t, ge) in terms.iter().zip(&e) {
            if let Some((_, ce)) = t {
                sum += (ge[1] as f64 - ce[1]).abs() / ce[1].max(1e-9);
                n += 1.0;
            }
        }
        sum / n
    };
    let convex = rel_err(SceneKind::Convex, 128, false);
    let concave_128 = rel_err(SceneKind::Concave, 128, false);
    let concave_128_pcf = rel_err(SceneKind::Concave, 128, true);
    let concave_512 = rel_err(SceneKind::Concave, 512, false);
    eprintln!(
        "mean |ΔE|/E: convex {convex:.4}; concave {concave_128:.4} (128² tiles), {concave_512:.4} (512² tiles)"
    );
    assert!(convex < 0.005, "convex: {convex}");
    assert!(concave_128 < 0.06, "concave 128: {concave_128}");
    eprintln!("with 3×3 PCF at 128²: {concave_128_pcf:.4}");
    // PCF blurs each shadow edge over 3×3 map texels: it differs from the
    // hard lookup and, against hard point-light shadow rays, moves a little
    // further away (a trade for smoother replica shadows).
    assert!(concave_128_pcf != concave_128);
    assert!(concave_128_pcf < 0.1, "pcf {concave_128_pcf}");
    assert!(
        concave_512 < concave_128,
        "finer shadow maps must get closer to ray tracing: {concave_512} vs {concave_128}"
    );
}

/// The irradiance pass with subgroups (lights culled and loaded per
/// subgroup) gives the portable pass's E up to the order of the sum, for
/// every model it computes; both leave exactly the texels not observed
/// this frame at zero; fusion over the listed texels counts the same.
#[test]
fn irradiance_with_and_without_subgroups_agrees_on_the_observed_texels() {
    use rhocap_host::recon::LightingModel::*;
    let with = gpu();
    let without = GpuContext::without_subgroups().unwrap();
    eprintln!(
        "subgroups: {} (adapter {})",
        with.subgroups,
        with.adapter_name()
    );
    assert!(!without.subgroups);
    for kind in [SceneKind::Convex, SceneKind::Concave] {
        let s = scene(kind, 2);
        let (f, env, lights) = load(&s, 1);
        let frame = frame_of(&s, 1, &f, &env);
        for (model, pcf) in [
            (Lights, false),
            (ShadowMaps, false),
            (ShadowMaps, true),
            (SunSh9, false),
            (RayTraced, false),
        ] {
            let irradiance = |ctx: &GpuContext| {
                let settings = Settings {
                    lighting: Some(model),
                    pcf,
                    ..settings()
                };
                let mut g = reconstruction(ctx.clone(), &s, settings);
                g.fixed_lights = Some(lights.clone());
                g.process(&frame);
                (
                    g.read_irradiance().unwrap(),
                    g.read_observation_atlas().unwrap(),
                    g.totals().unwrap(),
                )
            };
            let (a, obs, totals_a) = irradiance(&with);
            let (b, _, totals_b) = irradiance(&without);
            // The lists differ in order only.
            assert_eq!(totals_a, totals_b, "{model} {kind:?}");
            assert!(totals_a.fused > 1000, "{model} {kind:?}: {totals_a:?}");
            let peak = b.iter().map(|e| e[1]).fold(0.0f32, f32::max);
            let mut worst = 0.0f32;
            let mut observed = 0;
            for ((ea, eb), o) in a.iter().zip(&b).zip(&obs) {
                if o[3] > 0.0 {
                    observed += 1;
                    for c in 0..3 {
                        worst = worst.max((ea[c] - eb[c]).abs() / peak);
                    }
                    assert_eq!(ea[3], eb[3], "{model} {kind:?}");
                } else {
                    assert_eq!(*ea, [0.0; 4], "{model} {kind:?}: unobserved texel");
                    assert_eq!(*eb, [0.0; 4], "{model} {kind:?}: unobserved texel");
                }
            }
            eprintln!(
                "{model} {kind:?} pcf {pcf}: {observed} observed texels, max |ΔE| {worst:.1e} of the peak"
            );
            assert!(observed > 1000, "{model} {kind:?}: {observed} observed");
            assert!(worst <= 1e-5, "{model} {kind:?} pcf {pcf}: {worst}");
        }
    }
}

fn run(s: &Scene, backend: Backend, settings: Settings) -> rhocap_host::pipeline::Outcome {
    let opts = RunOptions {
        backend: Some(backend),
        atlas_size: None,
        settings,
        max_frames: None,
        replica: true,
        setup: Default::default(),
    };
    reconstruct_capture(&s.capture, &opts, &mut Quiet, &AtomicBool::new(false)).unwrap()
}

/// Whole runs on both backends (each extracting its own lights): the albedo
/// atlases agree, and the GPU meets the foundation thresholds too.
#[test]
fn gpu_albedo_agrees_with_cpu_and_meets_the_thresholds() {
    for (kind, max_mae, max_delta) in [
        (SceneKind::Convex, 0.01, 0.005),
        (SceneKind::Checker, 0.02, 0.005),
        (SceneKind::Concave, 0.03, 0.02),
    ] {
        let s = scene(kind, 24);
        let c = run(&s, Backend::Cpu, Settings::default());
        let g = run(&s, Backend::Gpu, Settings::default());
        assert_eq!(g.report.backend, Backend::Gpu);
        assert!(g.report.adapter.is_some());
        let (mut d, mut n) = (0.0, 0.0);
        for (a, b) in c.atlases.albedo.pixels.iter().zip(&g.atlases.albedo.pixels) {
            if a[3] > 0.0 && b[3] > 0.0 {
                d += (0..3).map(|k| (a[k] - b[k]).abs() as f64).sum::<f64>() / 3.0;
                n += 1.0;
            }
        }
        let m = g.report.error.unwrap();
        eprintln!(
            "{kind:?}: mean |Δρ| gpu−cpu {:.4}; gpu MAE {:.4}, cpu MAE {:.4}",
            d / n,
            m.mae,
            c.report.error.unwrap().mae
        );
        assert!(d / n <= max_delta, "{kind:?}: mean |Δρ| {}", d / n);
        assert!(m.mae <= max_mae, "{kind:?}: GPU MAE {}", m.mae);
        if let Some(rows) = &g.report.patches {
            for r in rows {
                let e = r.estimate.unwrap();
                for k in 0..3 {
                    assert!(
                        (e[k] - r.truth[k]).abs() <= 0.02,
                        "{}: {e:?} vs {:?}",
                        r.name,
                        r.truth
                    );
                }
            }
        }
        assert!(
            g.report.texel_totals.fused > 0,
            "the GPU's texel counts are read back"
        );
    }
}

/// Mean |Δ| (8-bit) and the fraction of pixels differing by more than 24.
fn image_difference(a: &[u8], b: &[u8]) -> (f64, f64) {
    assert_eq!(a.len(), b.len());
    let mut sum = 0.0;
    let mut big = 0usize;
    for (pa, pb) in a.chunks_exact(3).zip(b.chunks_exact(3)) {
        let d = (0..3)
            .map(|k| (pa[k] as i32 - pb[k] as i32).unsigned_abs())
            .max()
            .unwrap();
        sum += d as f64;
        big += (d > 24) as usize;
    }
    let n = (a.len() / 3) as f64;
    (sum / n, big as f64 / n)
}

/// The GPU replica (shadow maps) against the CPU replica (shadow rays) of
/// the same estimate and lights, and against the golden image committed in
/// tests/golden (regenerate with RHOCAP_BLESS=1 after an intended change).
#[test]
fn replica_matches_the_cpu_rendering_and_the_golden_image() {
    use rhocap_host::render::{read_png, tone_map, write_png};
    let s = scene(SceneKind::Concave, 6);
    let mut cpu = CpuReconstruction::new(s.mesh.clone(), settings());
    let mut g = reconstruction(gpu(), &s, settings());
    for i in 0..6 {
        let (f, env, lights) = load(&s, i);
        let frame = frame_of(&s, i, &f, &env);
        cpu.fixed_lights = Some(lights.clone());
        g.fixed_lights = Some(lights);
        cpu.process(&frame);
        g.process(&frame);
    }
    let last = &load(&s, 5).0.observation;
    let (gi, ci) = (g.replica(last).unwrap(), cpu.replica(last).unwrap());
    let smaller = rhocap_host::image::RgbImage::from_fn(8, 8, |_, _| [0.1; 3]);
    assert!(g.replica(&smaller).is_none(), "an image of another size");
    assert!(
        gi.pixels
            .iter()
            .flatten()
            .all(|v| v.is_finite() && *v >= 0.0)
    );
    let (gt, ct) = (tone_map(&gi), tone_map(&ci));
    let (mean, frac) = image_difference(&gt, &ct);
    eprintln!(
        "replica gpu vs cpu: mean |Δ| {mean:.2}/255, {:.2}% of pixels off by > 24",
        frac * 100.0
    );
    // Differences are shadow-map aliasing along shadow edges.
    assert!(mean < 3.0 && frac < 0.03, "mean {mean}, fraction {frac}");

    let golden =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/replica_concave.png");
    if std::env::var_os("RHOCAP_BLESS").is_some() {
        write_png(&golden, gi.width, gi.height, &gt).unwrap();
    }
    let (w, h, expected) = read_png(&golden).expect("golden image (RHOCAP_BLESS=1 writes it)");
    assert_eq!((w, h), (gi.width, gi.height));
    let (mean, frac) = image_difference(&gt, &expected);
    eprintln!(
        "replica vs golden: mean |Δ| {mean:.2}/255, {:.2}% off by > 24",
        frac * 100.0
    );
    assert!(
        mean < 1.5 && frac < 0.01,
        "replica drifted from the golden image: mean {mean}, fraction {frac}"
    );
}

/// Inside the object's outline, Σ|replica − observation| / Σ observation
/// (all channels): the replica re-renders the estimate under the frame's
/// light, so it reproduces the frame it was estimated from.
fn replica_error_inside_the_object(
    s: &Scene,
    frame: &LoadedFrame,
    replica: &rhocap_host::image::RgbImage,
    reference: &rhocap_host::image::RgbImage,
) -> (f64, usize) {
    let caster = rhocap_host::scene::RayCaster::new(&s.mesh);
    let cam = &s.capture.observation_camera;
    let origin = frame.world_from_camera.w_axis.truncate();
    let (mut diff, mut total, mut n) = (0.0, 0.0, 0usize);
    for row in 0..cam.height {
        for col in 0..cam.width {
            let px = glam::DVec2::new(col as f64 + 0.5, row as f64 + 0.5);
            let Some(d) = cam.unproject(px) else { continue };
            let dir = frame.world_from_camera.transform_vector3(d).normalize();
            if caster
                .closest_hit(origin, dir, 0.0, f64::INFINITY)
                .is_none()
            {
                continue;
            }
            n += 1;
            let (a, b) = (replica.get(col, row), reference.get(col, row));
            for c in 0..3 {
                diff += (a[c] as f64 - b[c] as f64).abs();
                total += b[c] as f64;
            }
        }
    }
    (diff / total.max(1e-30), n)
}

/// Every lighting rung's replica, on both backends, shows the object as it
/// was filmed (no rung renders it black), and each backend lights it with
/// the rung's own E: the two backends' replicas of a rung agree more
/// closely than either does with the observation where the rungs differ.
#[test]
fn every_rung_renders_a_replica_close_to_the_observation() {
    use rhocap_host::recon::LightingModel;
    let rungs: Vec<(LightingModel, u32)> = LightingModel::LADDER
        .iter()
        .map(|&m| (m, 0))
        .chain([(LightingModel::Environment, 1)])
        .collect();
    let mut rows = Vec::new();
    for kind in [SceneKind::Convex, SceneKind::Concave] {
        let s = scene(kind, 4);
        let frames: Vec<_> = (0..4).map(|i| load(&s, i)).collect();
        let observation = &frames[3].0;
        for &(model, bounces) in &rungs {
            let mut images = Vec::new();
            for backend in ["cpu", "gpu"] {
                let mut r: Box<dyn Reconstruction> = match backend {
                    "cpu" => Box::new(CpuReconstruction::new(s.mesh.clone(), settings())),
                    _ => Box::new(reconstruction(gpu(), &s, settings())),
                };
                r.set_lighting(model, bounces).unwrap();
                for (i, (f, env, _)) in frames.iter().enumerate() {
                    r.process(&frame_of(&s, i, f, env));
                }
                images.push(
                    r.replica(&observation.observation)
                        .expect("a replica after a frame"),
                );
            }
            let [cpu, gpu] = [&images[0], &images[1]];
            let (cpu_err, pixels) =
                replica_error_inside_the_object(&s, observation, cpu, &observation.observation);
            let (gpu_err, _) =
                replica_error_inside_the_object(&s, observation, gpu, &observation.observation);
            let (between, _) = replica_error_inside_the_object(&s, observation, gpu, cpu);
            rows.push((kind, model, bounces, cpu_err, gpu_err, between, pixels));
        }
    }
    for (kind, model, bounces, cpu, gpu, between, pixels) in &rows {
        eprintln!(
            "{kind:?} {model} +{bounces}: replica vs observation cpu {cpu:.4} gpu {gpu:.4}; gpu vs cpu {between:.4} over {pixels} pixels"
        );
    }
    for (kind, model, bounces, cpu, gpu, between, pixels) in rows {
        assert!(pixels > 1000, "{pixels}");
        // A black object is 1. On the sphere every rung's E is close, so its
        // replica is too; in the concave object the rungs without
        // visibility misjudge E by frame, and the fused ρ under this frame's
        // E shows it (measured up to 0.26 there, 0.03–0.05 with visibility).
        let bound = match (kind, model) {
            (SceneKind::Convex, _) => 0.1,
            (_, LightingModel::Sh9 | LightingModel::SunSh9 | LightingModel::Lights) => 0.4,
            _ => 0.1,
        };
        for (backend, err) in [("cpu", cpu), ("gpu", gpu)] {
            assert!(
                err < bound,
                "{kind:?}, {model} +{bounces} on the {backend}: {err} ≥ {bound}"
            );
        }
        // The same E model on both: their replicas differ by what the
        // backends' estimates differ by (measured ≤ 0.034, on the concave
        // object). Lit by shadow-mapped lights whatever the rung, as the
        // GPU replica was before, the concave sh9 replica is ~0.05 off the
        // observation while the CPU's is 0.26: they would differ by > 0.2.
        const BETWEEN: f64 = 0.06;
        assert!(
            between < BETWEEN,
            "{kind:?}, {model} +{bounces}: the backends' replicas differ by {between}"
        );
    }
}

#[test]
fn gpu_estimate_is_the_same_for_a_1_mm_and_a_100_m_object() {
    let mae = |scale: f64, offset: [f64; 3]| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("capture");
        let opts = SynthOptions {
            atlas_size: 128,
            frames: 12,
            scale,
            offset_m: offset,
            ..SynthOptions::new(SceneKind::Convex)
        };
        synthesize(&opts, &path).unwrap();
        let capture = read_capture(&path).unwrap();
        let mesh = Mesh::load_obj(&capture.mesh_path).unwrap();
        let s = Scene {
            _dir: dir,
            capture,
            mesh,
        };
        run(&s, Backend::Gpu, Settings::default())
            .report
            .error
            .unwrap()
            .mae
    };
    let base = mae(1.0, [0.0; 3]);
    for (scale, offset) in [(1e-3, [0.0; 3]), (100.0, [1000.0, -50.0, 2000.0])] {
        let m = mae(scale, offset);
        eprintln!("gpu scale {scale}: MAE {m:.4} (scale 1: {base:.4})");
        assert!((m - base).abs() < 0.002, "scale {scale}: {m} vs {base}");
    }
}

/// The GPU's rungs of the lighting ladder against the CPU's, whole runs on
/// both backends. Sun + SH9 shadows the sun with a shadow map on the GPU and
/// a ray on the CPU: on the concave scene that is the shadow-map
/// resolution difference of the paper's model, so its bound is wider.
#[test]
fn every_gpu_lighting_model_matches_the_cpu() {
    use rhocap_host::recon::LightingModel::*;
    let scenes = [
        (SceneKind::Convex, scene(SceneKind::Convex, 6)),
        (SceneKind::Concave, scene(SceneKind::Concave, 6)),
    ];
    for model in [Sh9, SunSh9, Lights, ShadowMaps, RayTraced, Environment] {
        for (kind, s) in &scenes {
            let settings = Settings {
                lighting: Some(model),
                ..Settings::default()
            };
            let c = run(s, Backend::Cpu, settings.clone());
            let g = run(s, Backend::Gpu, settings);
            assert_eq!(g.report.backend, Backend::Gpu, "{model}: fell back");
            let d = mean_abs_difference(&c.atlases.albedo, &g.atlases.albedo);
            let bound = match (model, kind) {
                (SunSh9, SceneKind::Concave) => 0.02,
                _ => 0.005,
            };
            eprintln!(
                "{model} {kind:?}: mean |Δρ| gpu−cpu {d:.4}; MAE cpu {:.4} gpu {:.4}",
                c.report.error.unwrap().mae,
                g.report.error.unwrap().mae
            );
            assert!(d <= bound, "{model} {kind:?}: mean |Δρ| {d}");
            assert!(
                g.report.coverage > 0.3,
                "{model} {kind:?}: coverage {}",
                g.report.coverage
            );
        }
    }
}

/// Models the GPU does not implement are refused with a reason, and the
/// automatic backend choice then runs them on the CPU.
#[test]
fn models_the_gpu_lacks_fall_back_to_the_cpu_with_a_reason() {
    use rhocap_host::recon::LightingModel::*;
    let s = scene(SceneKind::Convex, 1);
    for (model, bounces) in [(RayTraced, 1), (ShadowMaps, 1)] {
        let settings = Settings {
            lighting: Some(model),
            bounces,
            ..settings()
        };
        let err = GpuReconstruction::new(
            gpu(),
            &s.mesh,
            settings.clone(),
            &s.capture.observation_camera,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("--backend cpu"), "{model}: {err}");
        let opts = RunOptions {
            backend: None,
            atlas_size: None,
            settings,
            max_frames: Some(1),
            replica: false,
            setup: Default::default(),
        };
        let out =
            reconstruct_capture(&s.capture, &opts, &mut Quiet, &AtomicBool::new(false)).unwrap();
        assert_eq!(out.report.backend, Backend::Cpu, "{model}");
    }
}

/// Bounces on the GPU (the environment rung, radiosity and gather passes)
/// against the CPU's, on pillars that reflect light onto each other. The
/// GPU does one radiosity-and-gather step per bounce and takes 0.5 for
/// texels never estimated; the CPU also refines a frame's new estimates
/// once and takes the mean of the estimate: hence a wider bound than the
/// direct rungs'.
#[test]
fn gpu_bounces_match_the_cpu_and_remove_the_floor() {
    use rhocap_host::recon::LightingModel::Environment;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("capture");
    synthesize(
        &SynthOptions {
            atlas_size: 128,
            frames: 12,
            interreflection: true,
            ..SynthOptions::new(SceneKind::Concave)
        },
        &path,
    )
    .unwrap();
    let capture = read_capture(&path).unwrap();
    let mesh = Mesh::load_obj(&capture.mesh_path).unwrap();
    let s = Scene {
        _dir: dir,
        capture,
        mesh,
    };
    let mut direct_only = 0.0;
    for bounces in [0, 2] {
        let settings = Settings {
            lighting: Some(Environment),
            bounces,
            ..Settings::default()
        };
        let c = run(&s, Backend::Cpu, settings.clone());
        let g = run(&s, Backend::Gpu, settings);
        assert_eq!(g.report.backend, Backend::Gpu);
        let d = mean_abs_difference(&c.atlases.albedo, &g.atlases.albedo);
        let (mc, mg) = (c.report.error.unwrap().mae, g.report.error.unwrap().mae);
        eprintln!("environment + {bounces}: mean |Δρ| gpu−cpu {d:.4}; MAE cpu {mc:.4} gpu {mg:.4}");
        assert!(d <= 0.01, "{bounces} bounces: mean |Δρ| {d}");
        // The total σ (its systematic terms computed on the host for the
        // GPU at readback) agrees too: within a tenth of its mean.
        let ds = mean_abs_difference(&c.atlases.uncertainty, &g.atlases.uncertainty);
        let mean_sigma = mean_abs_difference(
            &c.atlases.uncertainty,
            &rhocap_host::image::RgbaImage {
                pixels: c
                    .atlases
                    .uncertainty
                    .pixels
                    .iter()
                    .map(|p| [0.0, 0.0, 0.0, p[3]])
                    .collect(),
                ..c.atlases.uncertainty.clone()
            },
        );
        eprintln!("environment + {bounces}: mean |Δσ| gpu−cpu {ds:.4} of mean σ {mean_sigma:.4}");
        assert!(
            ds <= 0.1 * mean_sigma,
            "{bounces} bounces: mean |Δσ| {ds} of {mean_sigma}"
        );
        if bounces == 0 {
            direct_only = mg;
        } else {
            assert!(
                mg < 0.5 * direct_only,
                "GPU bounces: MAE {mg} against {direct_only} without"
            );
        }
    }
}

/// Bounces gathered in blocks (as both backends trace them from a 512²
/// atlas), on the GPU, where many texels take one gathering row's sums: E
/// after every frame and the albedo are those of the same links with every
/// texel its own row, and the albedo is the CPU's with the same links
/// within the bound of `gpu_bounces_match_the_cpu_and_remove_the_floor`.
#[test]
fn gpu_bounces_gathered_in_blocks_take_their_rows_sums() {
    use rhocap_host::lighting::transfer::{Interreflection, Transfer, links_grid};
    use rhocap_host::recon::LightingModel::{Environment, Sh9};
    use rhocap_host::recon::prepare::Prepared;
    use rhocap_host::scene::RayCaster;
    use std::sync::Arc;
    let s = scene(SceneKind::Concave, 3);
    let settings = Settings {
        lighting: Some(Sh9),
        ..settings()
    };
    let n = settings.atlas_size;
    let atlas = GeometryAtlas::build(&s.mesh, n, n);
    let caster = RayCaster::new(&s.mesh);
    let transfer = Arc::new(Transfer::trace(&atlas, &caster, settings.env_grid));
    let grid = links_grid(settings.env_grid);
    let blocks = Interreflection::trace_in_blocks(&atlas, &caster, &s.mesh, grid, 2);
    let (gathering, covered) = (blocks.gathering_texels(), atlas.covered());
    eprintln!("{gathering} of {covered} texels gather");
    assert!(gathering * 2 < covered, "{gathering} of {covered}");
    let expanded = blocks.expanded();
    assert_eq!(expanded.gathering_texels(), covered);
    let with = |ir: Interreflection| Prepared {
        transfer: Some(transfer.clone()),
        interreflection: Some(Arc::new(ir)),
    };
    let (in_blocks, every) = (with(blocks), with(expanded));
    let mut a = reconstruction(gpu(), &s, settings.clone());
    let mut b = reconstruction(gpu(), &s, settings.clone());
    let mut c = CpuReconstruction::new(s.mesh.clone(), settings);
    a.adopt(&in_blocks);
    b.adopt(&every);
    c.adopt(&in_blocks);
    a.set_lighting(Environment, 2).unwrap();
    b.set_lighting(Environment, 2).unwrap();
    c.set_lighting(Environment, 2).unwrap();
    for i in 0..s.capture.frames.len() {
        let (f, env, _) = load(&s, i);
        let frame = frame_of(&s, i, &f, &env);
        a.process(&frame);
        b.process(&frame);
        c.process(&frame);
        let (ea, eb) = (a.read_irradiance().unwrap(), b.read_irradiance().unwrap());
        let peak = ea.iter().map(|e| e[1]).fold(0.0f32, f32::max);
        assert!(peak > 0.0, "frame {i}");
        let worst = max_abs_difference(&ea, &eb);
        eprintln!("frame {i}: max |ΔE| {worst:.1e} of peak {peak:.3}");
        assert!(
            worst <= 1e-6 * peak,
            "frame {i}: max |ΔE| {worst} of peak {peak}"
        );
    }
    let (ra, rb, rc) = (a.atlases().albedo, b.atlases().albedo, c.atlases().albedo);
    let worst = max_abs_difference(&ra.pixels, &rb.pixels);
    let d = mean_abs_difference(&ra, &rc);
    eprintln!("blocks against every texel's rows: max |Δρ| {worst:.1e}; gpu−cpu mean |Δρ| {d:.4}");
    assert!(worst <= 1e-6, "max |Δρ| {worst}");
    assert!(d <= 0.01, "gpu−cpu mean |Δρ| {d}");
}

/// Storage arrays over one binding are split into buffers (issue 11). A
/// context that declares a binding limit a fifth of the smaller array
/// splits the environment rung's runs of visible directions and the
/// bounces' links into at least 3 chunks each; E after every frame and the
/// albedo atlas are those of the one-buffer run.
#[test]
fn environment_and_bounces_split_over_bindings_give_the_same_irradiance() {
    use rhocap_host::lighting::transfer::{Interreflection, Transfer};
    use rhocap_host::recon::LightingModel::Environment;
    use rhocap_host::scene::RayCaster;
    let whole = gpu();
    eprintln!(
        "{}: max_storage_buffer_binding_size {} B, max_buffer_size {} B, max_storage_buffers_per_shader_stage {}",
        whole.adapter_name(),
        whole.limits.max_storage_buffer_binding_size,
        whole.limits.max_buffer_size,
        whole.limits.max_storage_buffers_per_shader_stage,
    );
    let s = scene(SceneKind::Concave, 3);
    let grid = Settings::default().env_grid;
    // What the passes upload: per traced texel its runs, 4 bytes each; the
    // links 8 bytes each.
    let atlas = GeometryAtlas::build(&s.mesh, 128, 128);
    let caster = RayCaster::new(&s.mesh);
    let run_bytes = Transfer::trace(&atlas, &caster, grid).runs().len() as u64 * 4;
    let links = Interreflection::trace_in_blocks(
        &atlas,
        &caster,
        &s.mesh,
        rhocap_host::lighting::transfer::links_grid(grid),
        rhocap_host::lighting::transfer::links_block(128),
    )
    .entry_count() as u64;
    let limit = (run_bytes.min(links * 8) / 5).max(4096);
    let chunks = |bytes: u64, record: u64| bytes.div_ceil(limit / record * record);
    eprintln!(
        "binding limit {limit} B: runs {run_bytes} B in about {} chunks, {links} links in {}",
        chunks(run_bytes, 4),
        chunks(links * 8, 8)
    );
    assert!(chunks(run_bytes, 4) >= 3 && chunks(links * 8, 8) >= 3);
    let mut split = whole.clone();
    split.limits.max_storage_buffer_binding_size = limit;
    for bounces in [0, 2] {
        let settings = Settings {
            lighting: Some(Environment),
            bounces,
            ..settings()
        };
        let mut a = reconstruction(whole.clone(), &s, settings.clone());
        let mut b = reconstruction(split.clone(), &s, settings);
        for i in 0..s.capture.frames.len() {
            let (f, env, _) = load(&s, i);
            let frame = frame_of(&s, i, &f, &env);
            a.process(&frame);
            b.process(&frame);
            let (ea, eb) = (a.read_irradiance().unwrap(), b.read_irradiance().unwrap());
            let peak = ea.iter().map(|e| e[1]).fold(0.0f32, f32::max);
            assert!(peak > 0.0, "{bounces} bounces, frame {i}");
            let lit = ea.iter().filter(|e| e[3] > 0.0).count();
            assert!(
                lit > 1000,
                "{bounces} bounces, frame {i}: {lit} texels with E"
            );
            let worst = max_abs_difference(&ea, &eb);
            eprintln!("{bounces} bounces, frame {i}: max |ΔE| {worst:.1e} of peak {peak:.3}");
            assert!(
                worst <= 1e-6 * peak,
                "{bounces} bounces, frame {i}: max |ΔE| {worst} of peak {peak}"
            );
        }
        let (ra, rb) = (a.atlases().albedo, b.atlases().albedo);
        let estimated = ra.pixels.iter().filter(|p| p[3] > 0.0).count();
        assert!(estimated > 1000, "{bounces} bounces: {estimated} estimated");
        let worst = max_abs_difference(&ra.pixels, &rb.pixels);
        eprintln!("{bounces} bounces: max |Δρ| {worst:.1e}");
        assert!(worst <= 1e-6, "{bounces} bounces: max |Δρ| {worst}");
    }
}

/// A frame whose camera sent only part of the image (protocol 4's region):
/// both backends observe nothing outside it, and a region of the whole
/// image is no region at all.
#[test]
fn both_backends_observe_only_inside_the_region_sent() {
    use rhocap_shared::codes::PixelRegion;
    let s = scene(SceneKind::Convex, 1);
    let (f, env, _) = load(&s, 0);
    let cam = s.capture.observation_camera;
    let left = PixelRegion {
        x: 0,
        y: 0,
        width: cam.width / 2,
        height: cam.height,
    };
    let mut counts = Vec::new();
    for backend in ["cpu", "gpu"] {
        let estimated = |region: Option<PixelRegion>| {
            let mut r: Box<dyn Reconstruction> = match backend {
                "cpu" => Box::new(CpuReconstruction::new(s.mesh.clone(), settings())),
                _ => Box::new(reconstruction(gpu(), &s, settings())),
            };
            r.set_lighting(rhocap_host::recon::LightingModel::ShadowMaps, 0)
                .unwrap();
            r.process(&Frame {
                observed_region: region,
                ..frame_of(&s, 0, &f, &env)
            });
            r.atlases().albedo
        };
        let all = estimated(None);
        let whole = estimated(Some(PixelRegion::whole(cam.width, cam.height)));
        let half = estimated(Some(left));
        let n = |a: &rhocap_host::image::RgbaImage| a.pixels.iter().filter(|p| p[3] > 0.0).count();
        // Texels that differ: estimated in one and not the other, or by more
        // than f32 rounding. On the GPU the order of the observed-texel list
        // varies from run to run, and with it which texels share a subgroup
        // (and its light culling): E moves in its last bits, and a texel
        // right at the irradiance threshold may flip. At most 0.1 %.
        let differ = |a: &rhocap_host::image::RgbaImage,
                      b: &rhocap_host::image::RgbaImage,
                      subset: bool| {
            a.pixels
                .iter()
                .zip(&b.pixels)
                .filter(|(x, y)| {
                    let presence = if subset {
                        x[3] > 0.0 && !(y[3] > 0.0)
                    } else {
                        (x[3] > 0.0) != (y[3] > 0.0)
                    };
                    presence
                        || (x[3] > 0.0 && y[3] > 0.0 && (0..3).any(|c| (x[c] - y[c]).abs() > 1e-5))
                })
                .count()
        };
        let allowed = n(&all) / 1000;
        let d = differ(&all, &whole, false);
        assert!(
            d <= allowed,
            "{backend}: the whole image as a region: {d} texels differ"
        );
        // Every texel estimated from the left half was estimated from the
        // whole image, to the same value (the same samples).
        let d = differ(&half, &all, true);
        assert!(
            d <= allowed,
            "{backend}: {d} texels of the half are not the whole's"
        );
        eprintln!(
            "{backend}: {} texels from the whole image, {} from its left half",
            n(&all),
            n(&half)
        );
        assert!(
            n(&half) > n(&all) / 4 && n(&half) < n(&all) * 3 / 4,
            "{backend}: {} of {}",
            n(&half),
            n(&all)
        );
        counts.push(n(&half));
    }
    let (cpu, gpu) = (counts[0] as f64, counts[1] as f64);
    assert!(
        (cpu - gpu).abs() / cpu < 0.05,
        "cpu {cpu} vs gpu {gpu} texels"
    );
}
