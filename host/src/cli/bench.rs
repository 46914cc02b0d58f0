//! `rhocap bench`: per-stage milliseconds and frames per second of both
//! backends on the same frames, in one run. A benchmark, not a test.
//!
//! Scenes are generated: a UV sphere with the configuration's triangle
//! count, a procedural sky with a sun that turns from frame to frame, a
//! camera orbiting the sphere, and observations rendered as ρ = 0.5 under
//! the frame's lights (so the texel work is what a real capture causes).

use crate::image::RgbImage;
use crate::lighting::{Environment, Extractor, extract_lights};
use crate::recon::cpu::{CpuReconstruction, CpuStageTimings};
use crate::recon::gpu::{GpuContext, GpuReconstruction};
use crate::recon::{Frame, LightExtraction, Reconstruction, Settings};
use crate::scene::{Mesh, RayCaster, shapes};
use glam::{DMat3, DMat4, DVec2, DVec3};
use rhocap_shared::camera::Calibration;
use std::fmt::Write as _;
use std::sync::Arc;
use std::time::Instant;

/// What the benchmark films.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchShape {
    /// A UV sphere: convex, nothing shadows anything.
    Sphere,
    /// `shapes::shader_ball`: a bowl around a core, concave.
    ShaderBall,
}

#[derive(Clone, Debug)]
pub struct BenchConfig {
    pub name: &'static str,
    pub shape: BenchShape,
    pub atlas_size: u32,
    pub lights: usize,
    pub shadow_tile: u32,
    pub width: u32,
    pub height: u32,
    pub triangles: usize,
    pub frames: usize,
    pub cpu_frames: usize,
    /// The background row's `--interim-share`.
    pub interim_share: f64,
}

impl BenchConfig {
    /// The paper's: 512² atlas, 64 lights, 1024² shadow atlas of 128²
    /// tiles, 320×240 observation, about 100 facets.
    pub fn paper() -> Self {
        Self {
            name: "(i) paper",
            shape: BenchShape::Sphere,
            atlas_size: 512,
            lights: 64,
            shadow_tile: 128,
            width: 320,
            height: 240,
            triangles: 100,
            frames: 20,
            cpu_frames: 5,
            interim_share: crate::recon::prepare::INTERIM_SHARE,
        }
    }

    /// 2048² atlas, 256 lights, 100k triangles, 640×480.
    pub fn large() -> Self {
        Self {
            name: "(ii) large",
            shape: BenchShape::Sphere,
            atlas_size: 2048,
            lights: 256,
            shadow_tile: 128,
            width: 640,
            height: 480,
            triangles: 100_000,
            frames: 5,
            cpu_frames: 1,
            interim_share: crate::recon::prepare::INTERIM_SHARE,
        }
    }
}

impl BenchConfig {
    /// A real object's size: a concave shader ball of 55k triangles,
    /// 512² atlas, 64 lights, a 1280×1024 observation camera.
    pub fn object() -> Self {
        Self {
            name: "(iii) object",
            shape: BenchShape::ShaderBall,
            atlas_size: 512,
            lights: 64,
            shadow_tile: 128,
            width: 1280,
            height: 1024,
            triangles: 55_000,
            frames: 8,
            cpu_frames: 3,
            interim_share: crate::recon::prepare::INTERIM_SHARE,
        }
    }
}

/// One size of [`setup_growth`]'s table.
struct SetupRow {
    triangles: usize,
    layout_texels: usize,
    grid: u32,
    /// The atlas's geometry and the ray caster's BVH.
    scene_ms: f64,
    /// The environment rung's visibility transfer.
    transfer_ms: f64,
    /// The bounces' texel-to-texel links alone (a grid's quincunx at most
    /// 64 wide, gathered in blocks from 512²: `transfer::links_grid`,
    /// `links_block`).
    links_ms: f64,
    /// Both traced together where the links' grid is the transfer's
    /// (`Transfer::trace_with_links_until`, what a background setup of
    /// environment + bounces traces); NaN where it is not.
    together_ms: f64,
    /// One frame's environment irradiance over every traced texel:
    /// direction by direction over the masks' bits, and by runs.
    frame_bits_ms: f64,
    frame_runs_ms: f64,
    runs_per_texel: f64,
}

fn setup_row(triangles: usize, atlas: u32, grid: u32) -> SetupRow {
    use crate::lighting::transfer::{Interreflection, Transfer, links_block, links_grid};
    let mesh = shapes::shader_ball(triangles);
    let t0 = Instant::now();
    let geometry = crate::scene::GeometryAtlas::build(&mesh, atlas, atlas);
    let caster = RayCaster::new(&mesh);
    let scene_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let transfer = Transfer::trace(&geometry, &caster, grid);
    let transfer_ms = t1.elapsed().as_secs_f64() * 1e3;
    let (frame_bits_ms, frame_runs_ms) = frame_irradiance_ms(&transfer);
    let runs_per_texel = transfer.mean_runs();
    drop(transfer);
    // The grid and gathering blocks the backends give the bounces
    // (`CpuReconstruction::needs`, `Prepared::trace`).
    let t2 = Instant::now();
    let links = Interreflection::trace_in_blocks(
        &geometry,
        &caster,
        &mesh,
        links_grid(grid),
        links_block(atlas),
    );
    let links_ms = t2.elapsed().as_secs_f64() * 1e3;
    drop(links);
    let together_ms = if links_grid(grid).width == grid {
        let t3 = Instant::now();
        let never = std::sync::atomic::AtomicBool::new(false);
        let both = Transfer::trace_with_links_until(
            &geometry,
            &caster,
            &mesh,
            links_grid(grid),
            links_block(atlas),
            &never,
        );
        let ms = t3.elapsed().as_secs_f64() * 1e3;
        drop(both);
        ms
    } else {
        f64::NAN
    };
    SetupRow {
        triangles: mesh.triangles.len(),
        layout_texels: geometry.covered(),
        grid,
        scene_ms,
        transfer_ms,
        links_ms,
        together_ms,
        frame_bits_ms,
        frame_runs_ms,
        runs_per_texel,
    }
}

/// One frame's environment irradiance at every traced texel, both ways
/// (the sky with a sun), in ms; the sums are checked to agree.
fn frame_irradiance_ms(transfer: &crate::lighting::transfer::Transfer) -> (f64, f64) {
    use rayon::prelude::*;
    let env = procedural_sky(transfer.width, 0.3);
    let t0 = Instant::now();
    let light = transfer.grid_light(&transfer.grid_radiance(&env));
    let rows = 0..transfer.texels().len();
    let runs: Vec<[f64; 3]> = rows
        .clone()
        .into_par_iter()
        .map(|r| transfer.texel_irradiance(r, &light))
        .collect();
    let runs_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let light = transfer.grid_light(&transfer.grid_radiance(&env));
    let bits: Vec<[f64; 3]> = rows
        .into_par_iter()
        .map(|r| transfer.texel_irradiance_by_bits(r, &light.weights))
        .collect();
    let bits_ms = t1.elapsed().as_secs_f64() * 1e3;
    let agree = runs
        .iter()
        .zip(&bits)
        .all(|(a, b)| (0..3).all(|c| (a[c] - b[c]).abs() <= 1e-9 * b[c].abs().max(1.0)));
    assert!(agree, "the runs' irradiance differs from the bits'");
    (bits_ms, runs_ms)
}

/// How the accurate rungs' precomputation grows on the CPU, one dimension
/// varied at a time from 28k triangles, a 256² atlas and a 64-wide grid,
/// then the 55k-triangle, 512² object: the shader ball (concave), each
/// stage timed alone; with each dimension's growth exponent (t ∝ xᵏ
/// between its smallest and largest size).
pub fn setup_growth() -> String {
    setup_growth_over(&SETUP_SIZES)
}

/// What [`setup_growth`] varies: (what, triangles, atlas side, grid width);
/// the base first, then two sizes of each dimension, then the object.
type SetupSizes = [(&'static str, usize, u32, u32); 8];

const SETUP_SIZES: SetupSizes = [
    ("base", 28_000, 256, 64),
    ("triangles", 14_000, 256, 64),
    ("triangles", 55_000, 256, 64),
    ("texels", 28_000, 128, 64),
    ("texels", 28_000, 512, 64),
    ("grid", 28_000, 256, 32),
    ("grid", 28_000, 256, 128),
    ("object", 55_000, 512, 64),
];

fn setup_growth_over(sizes: &SetupSizes) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "setup growth, CPU ({} threads), shader ball: the environment rung's transfer and the bounces' links",
        rayon::current_num_threads()
    );
    let _ = writeln!(
        out,
        "{:<10} {:>9} {:>13} {:>5} {:>14} {:>12} {:>10} {:>12} {:>12} {:>12} {:>10}",
        "varied",
        "triangles",
        "layout texels",
        "grid",
        "atlas+BVH ms",
        "transfer ms",
        "links ms",
        "together ms",
        "E bits ms",
        "E runs ms",
        "runs/texel"
    );
    let mut rows = Vec::new();
    for &(what, triangles, atlas, grid) in sizes {
        eprintln!("setup growth: {triangles} triangles, {atlas}² atlas, grid {grid} …");
        let r = setup_row(triangles, atlas, grid);
        let _ = writeln!(
            out,
            "{what:<10} {:>9} {:>13} {:>5} {:>14.0} {:>12.0} {:>10.0} {:>12.0} {:>12.1} {:>12.1} {:>10.1}",
            r.triangles,
            r.layout_texels,
            r.grid,
            r.scene_ms,
            r.transfer_ms,
            r.links_ms,
            r.together_ms,
            r.frame_bits_ms,
            r.frame_runs_ms,
            r.runs_per_texel
        );
        rows.push(r);
    }
    let k = |a: &SetupRow,
             b: &SetupRow,
             x: &dyn Fn(&SetupRow) -> f64,
             t: &dyn Fn(&SetupRow) -> f64| { (t(b) / t(a)).ln() / (x(b) / x(a)).ln() };
    let transfer = |r: &SetupRow| r.transfer_ms;
    let links = |r: &SetupRow| r.links_ms;
    let together = |r: &SetupRow| r.together_ms;
    let directions = |r: &SetupRow| f64::from(r.grid * r.grid / 2);
    let tris = |r: &SetupRow| r.triangles as f64;
    let texels = |r: &SetupRow| r.layout_texels as f64;
    let _ = writeln!(
        out,
        "growth exponents (t ∝ xᵏ): triangles transfer {:.2}, links {:.2}, together {:.2}; layout texels transfer {:.2}, links {:.2}, together {:.2}; grid directions transfer {:.2} (the links take the grid's quincunx, at most 64 wide, and gather in 3×3 blocks from 512², which the texels exponent includes; together: on one grid, through the same bins, not at 128)",
        k(&rows[1], &rows[2], &tris, &transfer),
        k(&rows[1], &rows[2], &tris, &links),
        k(&rows[1], &rows[2], &tris, &together),
        k(&rows[3], &rows[4], &texels, &transfer),
        k(&rows[3], &rows[4], &texels, &links),
        k(&rows[3], &rows[4], &texels, &together),
        k(&rows[5], &rows[6], &directions, &transfer),
    );
    out
}

/// A clear sky with a sun 30° high, turned by `angle` about +y.
pub fn procedural_sky(width: u32, angle: f64) -> Environment {
    let h = width / 2;
    let sun = DVec3::new(0.0, 0.5, -(0.75f64).sqrt());
    let img = RgbImage::from_fn(width, h, |c, r| {
        let d = rhocap_shared::envmap::texel_direction(c, r, width, h);
        let sky = if d.y > 0.0 {
            [0.4 + 0.6 * d.y, 0.6 + 0.6 * d.y, 1.0 + 0.8 * d.y]
        } else {
            [0.25, 0.22, 0.2]
        };
        let s = if d.dot(sun) > 0.9995 { 30_000.0 } else { 0.0 };
        [
            (sky[0] + s) as f32,
            (sky[1] + s * 0.95) as f32,
            (sky[2] + s * 0.9) as f32,
        ]
    });
    Environment::new(Arc::new(img), DMat3::from_rotation_y(angle))
}

/// ρ = 0.5 under unshadowed lights, background = the sky.
fn render(
    mesh: &Mesh,
    caster: &RayCaster,
    camera: &Calibration,
    pose: &DMat4,
    env: &Environment,
    lights: &[crate::lighting::DirectionalLight],
) -> RgbImage {
    use rayon::prelude::*;
    let origin = pose.w_axis.truncate();
    let pixels = (0..camera.width * camera.height)
        .into_par_iter()
        .map(|i| {
            let px = DVec2::new(
                (i % camera.width) as f64 + 0.5,
                (i / camera.width) as f64 + 0.5,
            );
            let dir = pose
                .transform_vector3(camera.unproject(px).unwrap_or(-DVec3::Z))
                .normalize();
            match caster.closest_hit(origin, dir, 0.0, f64::INFINITY) {
                Some(hit) => {
                    let n = mesh.shading_normal(hit.triangle as usize, hit.bary);
                    let mut e = [0.0; 3];
                    for l in lights {
                        let f = l.cosine_factor(n.dot(l.direction_world));
                        for c in 0..3 {
                            e[c] += l.irradiance[c] * f;
                        }
                    }
                    e.map(|v| (0.5 * v / std::f64::consts::PI) as f32)
                }
                None => env.radiance(dir).map(|v| v as f32),
            }
        })
        .collect();
    RgbImage {
        width: camera.width,
        height: camera.height,
        pixels,
    }
}

struct Inputs {
    mesh: Mesh,
    camera: Calibration,
    frames: Vec<(Environment, DMat4, RgbImage)>,
}

fn inputs(cfg: &BenchConfig) -> Inputs {
    let mesh = match cfg.shape {
        BenchShape::Sphere => shapes::uv_sphere(shapes::sphere_segments_for(cfg.triangles)),
        BenchShape::ShaderBall => shapes::shader_ball(cfg.triangles),
    };
    let caster = RayCaster::new(&mesh);
    let f = cfg.width as f64 * 0.9;
    let camera = Calibration::pinhole(
        cfg.width,
        cfg.height,
        f,
        f,
        cfg.width as f64 / 2.0,
        cfg.height as f64 / 2.0,
    );
    let frames = (0..cfg.frames)
        .map(|i| {
            let t = i as f64 / cfg.frames as f64;
            let env = procedural_sky(256, std::f64::consts::TAU * t * 0.25);
            let az = std::f64::consts::TAU * t;
            let pose = rhocap_shared::pose::world_from_camera_looking_at(
                DVec3::new(az.cos(), 0.4, -az.sin()) * 3.2,
                DVec3::ZERO,
            );
            let lights = extract_lights(&env, 64, Extractor::Inversion);
            let img = render(&mesh, &caster, &camera, &pose, &env, &lights);
            (env, pose, img)
        })
        .collect();
    Inputs {
        mesh,
        camera,
        frames,
    }
}

fn settings(cfg: &BenchConfig) -> Settings {
    Settings {
        atlas_size: cfg.atlas_size,
        lights: cfg.lights,
        shadow_tile: cfg.shadow_tile,
        ..Settings::default()
    }
}

fn frame<'a>(inp: &'a Inputs, i: usize) -> Frame<'a> {
    let (env, pose, img) = &inp.frames[i % inp.frames.len()];
    Frame {
        index: i,
        time_secs: i as f64 / 30.0,
        observation: img,
        camera: &inp.camera,
        environment: env,
        world_from_camera: *pose,
        observed_region: None,
    }
}

fn placed(extraction: LightExtraction) -> &'static str {
    match extraction {
        LightExtraction::Host => "on the host",
        LightExtraction::Compute => "in compute passes",
    }
}

/// Milliseconds per frame with frames submitted back to back and one wait
/// at the end (after a warm-up the caller has done).
fn pipelined_millis(gpu: &mut GpuReconstruction, inp: &Inputs, frames: usize) -> f64 {
    let t0 = Instant::now();
    for i in 0..frames {
        gpu.process(&frame(inp, i));
    }
    gpu.context().wait();
    t0.elapsed().as_secs_f64() * 1e3 / frames as f64
}

/// Which rungs the ladder times.
#[derive(Clone, Debug, PartialEq)]
pub enum Ladder {
    /// Every rung, and on the CPU the background setup's hand-over.
    Whole,
    /// These rungs only.
    Only(Vec<crate::recon::LightingModel>),
}

impl Ladder {
    fn has(&self, model: crate::recon::LightingModel) -> bool {
        match self {
            Ladder::Whole => true,
            Ladder::Only(m) => m.contains(&model),
        }
    }
}

/// Runs the benchmark and returns the printed table.
/// `ladder`: also time the GPU's other lighting rungs (SH9, sun + SH9,
/// lights without shadows, ray-traced lights, the whole environment) on the
/// same frames.
pub fn run(
    configs: &[BenchConfig],
    with_cpu: bool,
    with_gpu: bool,
    ladder: Option<Ladder>,
) -> anyhow::Result<String> {
    let mut out = String::new();
    let gpu_ctx = if with_gpu {
        match GpuContext::new() {
            Ok(c) => Some(c),
            Err(e) => {
                let _ = writeln!(out, "GPU: {e}");
                None
            }
        }
    } else {
        None
    };
    let adapter = gpu_ctx
        .as_ref()
        .map(|c| c.adapter_name())
        .unwrap_or_else(|| "none".into());
    let _ = writeln!(
        out,
        "rhocap bench — GPU adapter: {adapter}; CPU: {} threads",
        rayon::current_num_threads()
    );
    drop(gpu_ctx);
    for cfg in configs {
        eprintln!("{}: preparing {} frames …", cfg.name, cfg.frames);
        let inp = inputs(cfg);
        let tiles = (cfg.lights as f64).sqrt().ceil() as u32;
        let _ = writeln!(
            out,
            "\n{}: {}² atlas, {} lights, {}² shadow atlas ({}×{} tiles of {}²), {}×{} observation, {} triangles",
            cfg.name,
            cfg.atlas_size,
            cfg.lights,
            tiles * cfg.shadow_tile,
            tiles,
            tiles,
            cfg.shadow_tile,
            cfg.width,
            cfg.height,
            inp.mesh.triangles.len()
        );
        let mut cpu_ms = None;
        if with_cpu {
            cpu_ms = Some(bench_cpu(cfg, &inp, &mut out));
            if let Some(l) = &ladder {
                bench_cpu_ladder(cfg, &inp, l, &mut out)?;
                if *l == Ladder::Whole {
                    bench_cpu_background(cfg, &inp, &mut out)?;
                }
            }
        }
        if with_gpu {
            let Ok(ctx) = GpuContext::new() else {
                continue;
            };
            eprintln!("{}: GPU, {} frames …", cfg.name, cfg.frames);
            let mut gpu = GpuReconstruction::new(ctx, &inp.mesh, settings(cfg), &inp.camera)?;
            let per = bench_gpu(cfg, &inp, &mut gpu, &mut out);
            if let Some(c) = cpu_ms {
                let _ = writeln!(
                    out,
                    "  gpu/cpu time per frame: {:.3} (gpu {:.1}× faster)",
                    per / c,
                    c / per
                );
            }
            if let Some(l) = &ladder {
                bench_gpu_ladder(cfg, &inp, &mut gpu, per, l, &mut out)?;
            }
        }
    }
    Ok(out)
}

/// The CPU backend's rung on `cfg`'s frames, per stage; returns ms per frame.
fn bench_cpu(cfg: &BenchConfig, inp: &Inputs, out: &mut String) -> f64 {
    eprintln!("{}: CPU, {} frames …", cfg.name, cfg.cpu_frames);
    let mut cpu = CpuReconstruction::new(inp.mesh.clone(), settings(cfg));
    let t0 = Instant::now();
    for i in 0..cfg.cpu_frames {
        cpu.process(&frame(inp, i));
    }
    let per = t0.elapsed().as_secs_f64() * 1e3 / cfg.cpu_frames as f64;
    let t = &cpu.timings;
    let n = t.frames.max(1) as f64;
    let _ = writeln!(
        out,
        "  cpu ({} frames)   lights {:8.2}  id buffer {:8.2}  texel pass (texturing+shadow rays+fusion) {:9.2}   total {:9.2} ms = {:7.2} fps",
        cfg.cpu_frames,
        t.lights / n,
        t.id_buffer / n,
        t.texels / n,
        per,
        1e3 / per
    );
    per
}

/// Frames 1 to `rest` through `cpu`: ms per frame, and its stages.
fn timed_frames<'a>(
    cpu: &mut CpuReconstruction,
    rest: usize,
    frame: impl Fn(usize) -> Frame<'a>,
) -> (f64, String) {
    let before = cpu.timings.clone();
    let t = Instant::now();
    for i in 1..=rest {
        cpu.process(&frame(i));
    }
    let ms = t.elapsed().as_secs_f64() * 1e3 / rest as f64;
    (ms, stage_split(&before, &cpu.timings))
}

/// The CPU's stages per frame between two readings of its timings.
fn stage_split(before: &CpuStageTimings, after: &CpuStageTimings) -> String {
    let n = (after.frames - before.frames).max(1) as f64;
    format!(
        "lights and maps {:.1}, view {:.1}, texels {:.1} ms",
        (after.lights - before.lights) / n,
        (after.id_buffer - before.id_buffer) / n,
        (after.texels - before.texels) / n
    )
}

/// Every CPU rung on its own reconstruction: the setup (the rung's
/// precomputation), the first frame, the rest. With the environment, also
/// the default accurate rung, environment + 2 bounces, set up in front of
/// the frames (its setup is what the background row waits for).
fn bench_cpu_ladder(
    cfg: &BenchConfig,
    inp: &Inputs,
    ladder: &Ladder,
    out: &mut String,
) -> anyhow::Result<()> {
    use crate::recon::{LightingModel, adaptive::Rung};
    let rungs = LightingModel::LADDER
        .into_iter()
        .filter(|m| ladder.has(*m))
        .map(|model| Rung { model, bounces: 0 })
        .chain(ladder.has(LightingModel::Environment).then_some(Rung {
            model: LightingModel::Environment,
            bounces: 2,
        }));
    for rung in rungs {
        let Rung { model, bounces } = rung;
        eprintln!("{}: CPU {rung} …", cfg.name);
        let t0 = Instant::now();
        let mut cpu = CpuReconstruction::new(inp.mesh.clone(), settings(cfg));
        cpu.set_lighting(model, bounces)?;
        let setup = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        cpu.process(&frame(inp, 0));
        let first = t1.elapsed().as_secs_f64() * 1e3;
        let rest = cfg.cpu_frames.max(2) - 1;
        let (m, stages) = timed_frames(&mut cpu, rest, |i| frame(inp, i));
        let _ = writeln!(
            out,
            "  cpu {:<12} setup {:9.1} ms  first frame {:8.1} ms  (first fused {:9.1} ms)  then {:8.1} ms = {:7.2} fps  ({stages})",
            rung.to_string(),
            setup,
            first,
            setup + first,
            m,
            1e3 / m
        );
        if model == LightingModel::ShadowMaps {
            // A light camera on a tripod under a still sky: every frame's
            // lights are the first's, and their maps are kept (after one
            // frame, untimed, that renders them).
            let still = |i| Frame {
                environment: &inp.frames[0].0,
                ..frame(inp, i)
            };
            cpu.process(&still(0));
            let before = cpu
                .shadow_maps_reused
                .load(std::sync::atomic::Ordering::Relaxed);
            let (m, stages) = timed_frames(&mut cpu, rest, still);
            // The same views again: every texel was seen under these
            // lights, and keeps its E (`kept::KeptIrradiance`).
            let (again, stages_again) = timed_frames(&mut cpu, rest, still);
            let kept = cpu
                .shadow_maps_reused
                .load(std::sync::atomic::Ordering::Relaxed)
                - before;
            let _ = writeln!(
                out,
                "  cpu shadow-maps, still light: {m:8.1} ms = {:7.2} fps ({stages}); views seen before: {again:8.1} ms = {:7.2} fps ({stages_again}); {kept} of {} maps kept; caster {} of {} triangles, {} for dim lights' maps",
                1e3 / m,
                1e3 / again,
                2 * rest * cfg.lights,
                cpu.shadow_caster_triangles().unwrap_or(0),
                inp.mesh.triangles.len(),
                cpu.dim_shadow_caster_triangles().unwrap_or(0)
            );
        }
    }
    Ok(())
}

/// The environment with two bounces under `--setup background`: frames
/// fused under sun + SH9 until the tracing arrives, then re-lit. Times the
/// first fused frame and the hand-over (frames go round `cfg`'s).
fn bench_cpu_background(cfg: &BenchConfig, inp: &Inputs, out: &mut String) -> anyhow::Result<()> {
    use crate::recon::LightingModel;
    use crate::recon::adaptive::Rung;
    use crate::recon::prepare::{Setup, SetupMode};
    eprintln!("{}: CPU background setup …", cfg.name);
    let t0 = Instant::now();
    let interim = Settings {
        lighting: Some(LightingModel::SunSh9),
        ..settings(cfg)
    };
    let mut cpu = CpuReconstruction::new(inp.mesh.clone(), interim);
    let interim_share = cfg.interim_share;
    let mut setup = Setup::new(SetupMode::Background, &inp.mesh, cfg.atlas_size)
        .with_interim_share(interim_share);
    let target = Rung {
        model: LightingModel::Environment,
        bounces: 2,
    };
    setup.set_lighting(&mut cpu, target, 0)?;
    let mut first = None;
    let mut fused = 0usize;
    loop {
        setup.pace();
        setup.poll(&mut cpu, fused);
        if setup.pending().is_none() {
            break;
        }
        let t = Instant::now();
        cpu.process(&frame(inp, fused));
        setup.fused_for(t.elapsed().as_secs_f64());
        fused += 1;
        first.get_or_insert_with(|| t0.elapsed().as_secs_f64() * 1e3);
    }
    let handed = t0.elapsed().as_secs_f64();
    // Then the accurate rung's frames, with the MAE against the frames'
    // albedo after each (its evaluation left out of the times).
    let mut series = vec![(handed, mae_against_half(&cpu))];
    let mut spent = handed;
    let mut after = f64::NAN;
    // The frames after the first (which carries the switch's re-lighting).
    let mut steady = Vec::new();
    for k in 0..cfg.frames.max(2) {
        let t = Instant::now();
        cpu.process(&frame(inp, fused + k));
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if k == 0 {
            after = ms;
        } else {
            steady.push(ms);
        }
        spent += ms / 1e3;
        series.push((spent, mae_against_half(&cpu)));
    }
    let steady_ms = steady.iter().sum::<f64>() / steady.len() as f64;
    let last = series.last().map_or(f64::NAN, |s| s.1);
    let settled = series
        .iter()
        .find(|(_, m)| (m - last).abs() <= 0.005)
        .map_or(f64::NAN, |s| s.0);
    let record = setup.records.first();
    let trace = record.and_then(|r| r.trace_secs).unwrap_or(f64::NAN);
    let paused = record.map_or(f64::NAN, |r| r.paused_secs);
    let staged = record
        .and_then(|r| r.staged.as_ref())
        .map_or(String::new(), |s| {
            format!(
                "{} took over after {} frames ({:.1} s of tracing), then ",
                s.rung, s.after_frames, s.trace_secs
            )
        });
    let _ = writeln!(
        out,
        "  cpu background   first fused {:9.1} ms (sun-sh9); {staged}{target} took over after {fused} frames, {handed:.1} s ({trace:.1} s of tracing; frames paced to {:.0} % of the time, {paused:.1} s waited); its first frame {after:.1} ms, then {steady_ms:.1} ms = {:.2} fps; MAE within 0.005 of its final {last:.4} after {settled:.1} s",
        first.unwrap_or(f64::NAN),
        interim_share * 100.0,
        1e3 / steady_ms,
    );
    Ok(())
}

/// Mean |ρ − 0.5| over the estimated texel channels (the bench renders
/// ρ = 0.5 everywhere).
fn mae_against_half(cpu: &CpuReconstruction) -> f64 {
    let albedo = cpu.atlases().albedo;
    let (mut sum, mut n) = (0.0, 0usize);
    for p in albedo.pixels.iter().filter(|p| p[3] > 0.0) {
        for v in &p[..3] {
            sum += (*v as f64 - 0.5).abs();
            n += 1;
        }
    }
    sum / n.max(1) as f64
}

/// The GPU's shadow-mapped rung, pipelined, with the lights extracted both
/// ways, then per stage; returns the pipelined ms per frame.
fn bench_gpu(
    cfg: &BenchConfig,
    inp: &Inputs,
    gpu: &mut GpuReconstruction,
    out: &mut String,
) -> f64 {
    // Warm-up (pipeline compilation, first allocations), not timed.
    gpu.process(&frame(inp, 0));
    gpu.context().wait();
    let per = pipelined_millis(gpu, inp, cfg.frames);
    // The same frames with the lights extracted the other way (on the host
    // instead of in compute passes, or back), timed right after, as this
    // machine's speed drifts.
    let extraction = gpu.light_extraction();
    let other = match extraction {
        LightExtraction::Host => LightExtraction::Compute,
        LightExtraction::Compute => LightExtraction::Host,
    };
    gpu.set_light_extraction(other);
    gpu.process(&frame(inp, 0));
    gpu.context().wait();
    let other_ms = pipelined_millis(gpu, inp, cfg.frames);
    gpu.set_light_extraction(extraction);
    // Per stage: each stage submitted and waited for on its own.
    gpu.set_profiling(true);
    gpu.timings = Default::default();
    for i in 0..cfg.frames {
        gpu.process(&frame(inp, i));
    }
    let t = gpu.timings.clone();
    let n = t.frames.max(1) as f64;
    let _ = writeln!(
        out,
        "  gpu ({} frames, lights {})  lights {:8.2}  shadows {:8.2}  upload {:7.2}  id buffer {:7.2}  texturing {:7.2}  irradiance {:8.2}  fusion {:7.2}   total {:9.2} ms = {:7.2} fps (pipelined)",
        cfg.frames,
        placed(extraction),
        t.lights / n,
        t.shadows / n,
        t.upload / n,
        t.id_buffer / n,
        t.texturing / n,
        t.irradiance / n,
        t.fusion / n,
        per,
        1e3 / per
    );
    let _ = writeln!(
        out,
        "  gpu, lights {}:  total {other_ms:9.2} ms = {:7.2} fps (pipelined; {:.2}× the time with lights {})",
        placed(other),
        1e3 / other_ms,
        other_ms / per,
        placed(extraction)
    );
    per
}

/// The GPU's other rungs on the same reconstruction, against the
/// shadow-mapped `shadow_mapped_ms`.
fn bench_gpu_ladder(
    cfg: &BenchConfig,
    inp: &Inputs,
    gpu: &mut GpuReconstruction,
    shadow_mapped_ms: f64,
    ladder: &Ladder,
    out: &mut String,
) -> anyhow::Result<()> {
    use crate::recon::LightingModel;
    // The shadow-mapped rung is the one measured against.
    let others = LightingModel::LADDER
        .into_iter()
        .filter(|m| *m != LightingModel::ShadowMaps && ladder.has(*m));
    // The environment also with the default two bounces (the automatic
    // choice on a concave object): its links traced as well.
    let rungs = others.map(|m| (m, 0)).chain(
        ladder
            .has(LightingModel::Environment)
            .then_some((LightingModel::Environment, 2)),
    );
    for (model, bounces) in rungs {
        gpu.set_profiling(false);
        let t0 = Instant::now();
        gpu.set_lighting(model, bounces)?;
        let setup = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        gpu.process(&frame(inp, 0));
        gpu.context().wait();
        let first = t1.elapsed().as_secs_f64() * 1e3;
        let m = pipelined_millis(gpu, inp, cfg.frames);
        let name = match bounces {
            0 => model.name().to_string(),
            b => format!("{} + {b} bounces", model.name()),
        };
        let _ = writeln!(
            out,
            "  gpu {name:<12} total {:9.2} ms = {:7.2} fps (pipelined; {:.2}× the shadow-mapped time; setup {:.1} ms, first frame {:.1} ms)",
            m,
            1e3 / m,
            m / shadow_mapped_ms,
            setup,
            first
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The table of a small configuration on both backends with the
    /// ladder: every row the command prints is there, with a finite,
    /// positive rate (a smoke test of the command, not a timing).
    #[test]
    fn bench_prints_every_row_with_finite_rates() {
        let tiny = BenchConfig {
            name: "tiny",
            shape: BenchShape::ShaderBall,
            atlas_size: 64,
            lights: 8,
            shadow_tile: 32,
            width: 96,
            height: 72,
            triangles: 100,
            frames: 3,
            cpu_frames: 1,
            interim_share: crate::recon::prepare::INTERIM_SHARE,
        };
        let table = run(&[tiny], true, true, Some(Ladder::Whole)).unwrap();
        eprintln!("{table}");
        assert!(table.starts_with("rhocap bench — GPU adapter: "), "{table}");
        assert!(table.contains(
            "tiny: 64² atlas, 8 lights, 96² shadow atlas (3×3 tiles of 32²), 96×72 observation"
        ));
        let row = |start: &str| -> f64 {
            let line = table
                .lines()
                .find(|l| l.trim_start().starts_with(start))
                .unwrap_or_else(|| panic!("no row {start:?} in\n{table}"));
            let fps = line
                .split(" fps")
                .next()
                .and_then(|s| s.rsplit(' ').next())
                .and_then(|s| s.parse::<f64>().ok())
                .unwrap_or_else(|| panic!("no rate in {line:?}"));
            assert!(fps.is_finite() && fps > 0.0, "{line}");
            fps
        };
        row("cpu (1 frames)");
        for model in [
            "sh9",
            "sun-sh9",
            "lights",
            "shadow-maps",
            "ray-traced",
            "environment",
            "environment + 2 bounces",
        ] {
            let line = table
                .lines()
                .find(|l| l.trim_start().starts_with(&format!("cpu {model} ")))
                .unwrap_or_else(|| panic!("no cpu {model} row in\n{table}"));
            assert!(
                line.contains("setup") && line.contains("first fused"),
                "{line}"
            );
            row(&format!("cpu {model} "));
        }
        let background = table
            .lines()
            .find(|l| l.trim_start().starts_with("cpu background"))
            .unwrap_or_else(|| panic!("no background row in\n{table}"));
        // Traced together on one grid: the whole rung takes over at once.
        assert!(
            !background.contains("environment took over after")
                && background.contains("); environment + 2 bounces took over after")
                && background.contains("MAE within 0.005 of its final")
                && background.contains(" fps; MAE"),
            "{background}"
        );
        let placed_default = if GpuContext::new().unwrap().is_cpu_rasterizer() {
            "on the host"
        } else {
            "in compute passes"
        };
        row(&format!("gpu (3 frames, lights {placed_default})"));
        row("gpu, lights ");
        for model in ["sh9", "sun-sh9", "lights", "ray-traced", "environment"] {
            row(&format!("gpu {model} "));
        }
        row("gpu environment  total");
        row("gpu environment + 2 bounces ");
        assert!(table.contains("gpu/cpu time per frame: "), "{table}");
    }

    /// `--rungs`: the ladder's rows for the rungs named and no others.
    #[test]
    fn a_ladder_of_named_rungs_times_only_those() {
        use crate::recon::LightingModel;
        let tiny = BenchConfig {
            name: "tiny",
            shape: BenchShape::ShaderBall,
            atlas_size: 32,
            lights: 4,
            shadow_tile: 16,
            width: 48,
            height: 36,
            triangles: 100,
            frames: 2,
            cpu_frames: 2,
            interim_share: crate::recon::prepare::INTERIM_SHARE,
        };
        let only = Ladder::Only(vec![LightingModel::Sh9, LightingModel::ShadowMaps]);
        let table = run(&[tiny], true, false, Some(only)).unwrap();
        let rows: Vec<&str> = table
            .lines()
            .map(str::trim_start)
            .filter(|l| l.starts_with("cpu "))
            .collect();
        assert_eq!(rows.len(), 4, "{table}");
        assert!(rows[0].starts_with("cpu (2 frames)"), "{table}");
        assert!(rows[1].starts_with("cpu sh9 "), "{table}");
        assert!(rows[2].starts_with("cpu shadow-maps "), "{table}");
        assert!(
            rows[3].starts_with("cpu shadow-maps, still light"),
            "{table}"
        );
        // Each rung's row splits its frame into the CPU's stages.
        for row in &rows[1..] {
            let stages = row
                .split("lights and maps ")
                .nth(1)
                .unwrap_or_else(|| panic!("no stages in {row:?}"));
            let ms: Vec<f64> = ["", "view ", "texels "]
                .iter()
                .map(|name| {
                    let at = stages.find(name).expect("a stage") + name.len();
                    let v = stages[at..].split([',', ' ']).next().unwrap_or("");
                    v.parse().unwrap_or_else(|_| panic!("{name:?} in {row:?}"))
                })
                .collect();
            assert!(ms.iter().all(|v: &f64| v.is_finite() && *v >= 0.0), "{row}");
        }
    }

    #[test]
    fn the_setup_growth_table_has_every_size_and_finite_exponents() {
        // The table's shape at small sizes (the real one takes minutes).
        let sizes: SetupSizes = [
            ("base", 600, 32, 8),
            ("triangles", 300, 32, 8),
            ("triangles", 1_200, 32, 8),
            ("texels", 600, 16, 8),
            ("texels", 600, 64, 8),
            ("grid", 600, 32, 4),
            ("grid", 600, 32, 16),
            ("object", 1_200, 64, 8),
        ];
        let table = setup_growth_over(&sizes);
        let rows: Vec<&str> = table.lines().skip(2).take(8).collect();
        assert_eq!(rows.len(), 8, "{table}");
        let texels =
            |i: usize| -> usize { rows[i].split_whitespace().nth(2).unwrap().parse().unwrap() };
        for (i, (what, ..)) in sizes.iter().enumerate() {
            assert_eq!(rows[i].split_whitespace().next(), Some(*what), "{table}");
            assert!(texels(i) > 0, "{table}");
        }
        // The layout's texels grow with the atlas: 16² < 32² < 64².
        assert!(texels(3) < texels(0) && texels(0) < texels(4), "{table}");
        let exponents = table.lines().last().unwrap();
        assert!(exponents.starts_with("growth exponents"), "{table}");
        assert!(
            !exponents.contains("NaN") && !exponents.contains("inf"),
            "{table}"
        );
    }
}
