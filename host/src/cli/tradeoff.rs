//! `rhocap tradeoff`: the speed/accuracy trade, measured. A benchmark, not
//! a test: it runs the lighting ladder and the other knobs (lights, shadow
//! tile, atlas size, fusion rule and λ, precision, environment grid) over
//! captures with ground truth, on both backends where they implement the
//! setting, and writes a table (Markdown and CSV) and the Pareto front of
//! milliseconds per frame against albedo error (SVG and PNG).
//!
//! Each run feeds the capture's frames through one backend. Time is the
//! frame's `process` plus a wait for the device (so GPU work is counted,
//! without overlap between frames); the error curve is read at checkpoints
//! outside the timed part. "Frames to converge" is the first checkpoint
//! whose MAE is within 10 % (+0.002) of the run's final MAE.

use crate::image::RgbaImage;
use crate::ingest::capture::{EnvCache, LoadedFrame, read_capture};
use crate::lighting::Environment;
use crate::pipeline::{Backend, evaluate_against, read_truth};
use crate::recon::cpu::CpuReconstruction;
use crate::recon::gpu::{GpuContext, GpuReconstruction};
use crate::recon::{Frame, FusionRule, LightingModel, Precision, Reconstruction, Settings};
use crate::scene::Mesh;
use anyhow::Context as _;
use glam::DMat3;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A capture loaded into memory once for all its runs.
#[derive(Debug)]
pub struct TradeCapture {
    pub name: String,
    pub mesh: Mesh,
    pub camera: rhocap_shared::camera::Calibration,
    pub world_from_environment: DMat3,
    pub frames: Vec<LoadedFrame>,
    pub truth: RgbaImage,
}

impl TradeCapture {
    pub fn load(dir: &Path, max_frames: Option<usize>) -> anyhow::Result<Self> {
        let capture = read_capture(dir)?;
        let truth = read_truth(&capture)?.with_context(|| {
            format!(
                "{}: the trade-off needs ground truth (ground_truth.albedo)",
                dir.display()
            )
        })?;
        let mesh = Mesh::load_obj(&capture.mesh_path)?;
        let mut cache = EnvCache::default();
        let mut frames = Vec::new();
        for entry in capture.frames.iter().take(max_frames.unwrap_or(usize::MAX)) {
            match capture.load_frame(entry, &mut cache) {
                Ok(f) => frames.push(f),
                Err(e) => tracing::warn!("{e}; frame left out"),
            }
        }
        anyhow::ensure!(!frames.is_empty(), "{}: no usable frames", dir.display());
        let name = dir.file_name().map_or_else(
            || dir.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        Ok(Self {
            name,
            mesh,
            camera: capture.observation_camera,
            world_from_environment: capture.world_from_environment,
            frames,
            truth,
        })
    }
}

/// One point of the trade: a backend and settings.
#[derive(Clone, Debug)]
pub struct Config {
    /// Which knob this point varies (the table groups by it).
    pub knob: &'static str,
    pub backend: Backend,
    pub settings: Settings,
}

impl Config {
    pub fn label(&self) -> String {
        let s = &self.settings;
        let model = s.lighting.unwrap_or(match self.backend {
            Backend::Cpu => LightingModel::RayTraced,
            Backend::Gpu => LightingModel::ShadowMaps,
        });
        let mut l = model.name().to_string();
        if s.bounces > 0 {
            let _ = write!(l, "+{}b", s.bounces);
        }
        match self.knob {
            "lights" => {
                let _ = write!(l, " N={}", s.lights);
            }
            "shadow tile" => {
                let _ = write!(l, " tile={}", s.shadow_tile);
            }
            "atlas" => {
                let _ = write!(l, " atlas={}", s.atlas_size);
            }
            "fusion" => {
                let _ = write!(l, " {}", fusion_name(s.fusion));
            }
            "precision" => {
                let _ = write!(l, " {}", s.precision.map_or("native", Precision::name));
            }
            "env grid" => {
                let _ = write!(l, " grid={}", s.env_grid);
            }
            _ => {}
        }
        l
    }
}

fn fusion_name(f: FusionRule) -> String {
    match f {
        FusionRule::Mean => "mean".into(),
        FusionRule::Exponential { lambda } => format!("λ={lambda}"),
    }
}

/// The grid of points for an atlas of `atlas` texels a side.
pub fn grid(atlas: u32, gpu: bool, cpu: bool) -> Vec<Config> {
    let mut g = Grid {
        base: Settings {
            atlas_size: atlas,
            ..Settings::default()
        },
        gpu,
        cpu,
        out: Vec::new(),
    };
    g.lighting_models();
    g.paper_knobs(atlas);
    g.shadow_tiles();
    g.precisions();
    g.env_grids();
    g.out
}

/// The grid's points as they are added, without the backends left out.
struct Grid {
    base: Settings,
    gpu: bool,
    cpu: bool,
    out: Vec<Config>,
}

impl Grid {
    fn push(&mut self, knob: &'static str, backend: Backend, settings: Settings) {
        let ok = match backend {
            Backend::Gpu => self.gpu,
            Backend::Cpu => self.cpu,
        };
        if ok {
            self.out.push(Config {
                knob,
                backend,
                settings,
            });
        }
    }

    /// The paper's model on each backend: shadow maps (GPU) and ray-traced
    /// lights (CPU).
    fn paper(&self, b: Backend) -> Settings {
        Settings {
            lighting: Some(match b {
                Backend::Gpu => LightingModel::ShadowMaps,
                Backend::Cpu => LightingModel::RayTraced,
            }),
            ..self.base.clone()
        }
    }

    /// The lighting ladder, then the environment with interreflection.
    fn lighting_models(&mut self) {
        for backend in [Backend::Gpu, Backend::Cpu] {
            for m in LightingModel::LADDER {
                let settings = Settings {
                    lighting: Some(m),
                    ..self.base.clone()
                };
                self.push("model", backend, settings);
            }
            for bounces in 1..=2 {
                let settings = Settings {
                    lighting: Some(LightingModel::Environment),
                    bounces,
                    ..self.base.clone()
                };
                self.push("model", backend, settings);
            }
        }
    }

    /// The paper's model with one knob varied at a time: lights, a coarser
    /// atlas, the fusion rule.
    fn paper_knobs(&mut self, atlas: u32) {
        for b in [Backend::Gpu, Backend::Cpu] {
            for n in [4, 16, 256] {
                let settings = Settings {
                    lights: n,
                    ..self.paper(b)
                };
                self.push("lights", b, settings);
            }
            for a in [atlas / 4, atlas / 2] {
                if a >= 16 {
                    let settings = Settings {
                        atlas_size: a,
                        ..self.paper(b)
                    };
                    self.push("atlas", b, settings);
                }
            }
            for lambda in [0.02, 0.1, 0.5] {
                let settings = Settings {
                    fusion: FusionRule::Exponential { lambda },
                    ..self.paper(b)
                };
                self.push("fusion", b, settings);
            }
        }
    }

    fn shadow_tiles(&mut self) {
        for (b, model) in [
            (Backend::Gpu, LightingModel::ShadowMaps),
            (Backend::Cpu, LightingModel::ShadowMaps),
        ] {
            for tile in [32, 64, 512] {
                let settings = Settings {
                    lighting: Some(model),
                    shadow_tile: tile,
                    ..self.base.clone()
                };
                self.push("shadow tile", b, settings);
            }
        }
    }

    /// Reduced precision where each backend has it.
    fn precisions(&mut self) {
        for p in [Precision::F16, Precision::F32] {
            let settings = Settings {
                precision: Some(p),
                ..self.paper(Backend::Cpu)
            };
            self.push("precision", Backend::Cpu, settings);
        }
        let settings = Settings {
            precision: Some(Precision::F16),
            ..self.paper(Backend::Gpu)
        };
        self.push("precision", Backend::Gpu, settings);
    }

    /// The environment's grid (CPU only).
    fn env_grids(&mut self) {
        for g in [16, 32, 128] {
            let settings = Settings {
                lighting: Some(LightingModel::Environment),
                bounces: 1,
                env_grid: g,
                ..self.base.clone()
            };
            self.push("env grid", Backend::Cpu, settings);
        }
    }
}

/// One measured point.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Row {
    pub capture: String,
    pub knob: String,
    pub label: String,
    pub backend: Backend,
    pub ms_per_frame: f64,
    pub mae: f64,
    pub psnr_db: f64,
    pub coverage: f64,
    /// None: not within reach of the final error by the last frame.
    pub frames_to_converge: Option<usize>,
    pub frames: usize,
}

/// Checkpoints at which the error curve is read: 1, 2, 3, 4, 6, 8, 12, …
fn checkpoints(n: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut k = 1usize;
    while k < n {
        out.push(k);
        let next = if k < 4 { k + 1 } else { k + k / 2 };
        k = next;
    }
    out.push(n);
    out
}

/// Nearest-texel resampling of an atlas to another size (for comparing a
/// coarser atlas with the truth): texel centres map by UV.
pub fn resample(atlas: &RgbaImage, width: u32, height: u32) -> RgbaImage {
    if (atlas.width, atlas.height) == (width, height) {
        return atlas.clone();
    }
    let mut out = RgbaImage::new(width, height);
    for row in 0..height {
        for col in 0..width {
            let u = (col as f64 + 0.5) / width as f64;
            let v = (row as f64 + 0.5) / height as f64;
            let c = ((u * atlas.width as f64) as u32).min(atlas.width - 1);
            let r = ((v * atlas.height as f64) as u32).min(atlas.height - 1);
            out.pixels[(row * width + col) as usize] = atlas.pixels[(r * atlas.width + c) as usize];
        }
    }
    out
}

fn backend_for(
    cfg: &Config,
    cap: &TradeCapture,
    ctx: Option<&GpuContext>,
) -> anyhow::Result<Box<dyn Reconstruction>> {
    Ok(match cfg.backend {
        Backend::Cpu => Box::new(CpuReconstruction::new(
            cap.mesh.clone(),
            cfg.settings.clone(),
        )),
        Backend::Gpu => Box::new(GpuReconstruction::new(
            ctx.context("no GPU adapter")?.clone(),
            &cap.mesh,
            cfg.settings.clone(),
            &cap.camera,
        )?),
    })
}

/// Runs one point of the grid on one capture.
pub fn run_point(
    cap: &TradeCapture,
    cfg: &Config,
    ctx: Option<&GpuContext>,
) -> anyhow::Result<Row> {
    let mut backend = backend_for(cfg, cap, ctx)?;
    let n = cap.frames.len();
    let marks = checkpoints(n);
    let mut curve = Vec::new();
    let mut seconds = 0.0;
    let score = |b: &dyn Reconstruction| -> anyhow::Result<crate::eval::Metrics> {
        let albedo = resample(&b.atlases().albedo, cap.truth.width, cap.truth.height);
        let (m, _) = evaluate_against(&cap.mesh, &albedo, &cap.truth, None)?;
        m.context("no metrics")
    };
    for (k, f) in cap.frames.iter().enumerate() {
        let env = Environment::new(f.environment.clone(), cap.world_from_environment);
        let frame = Frame {
            index: f.index,
            time_secs: f.time_secs,
            observation: &f.observation,
            camera: &cap.camera,
            environment: &env,
            world_from_camera: f.world_from_camera,
            observed_region: f.observed_region,
        };
        let t0 = Instant::now();
        backend.process(&frame);
        backend.sync();
        seconds += t0.elapsed().as_secs_f64();
        if marks.contains(&(k + 1)) {
            curve.push((k + 1, score(backend.as_ref())?.mae));
        }
    }
    let last = score(backend.as_ref())?;
    let target = last.mae * 1.1 + 0.002;
    let converged = curve
        .iter()
        .find(|(_, mae)| *mae <= target)
        .map(|(k, _)| *k);
    Ok(Row {
        capture: cap.name.clone(),
        knob: cfg.knob.to_string(),
        label: cfg.label(),
        backend: cfg.backend,
        ms_per_frame: seconds * 1e3 / n as f64,
        mae: last.mae,
        psnr_db: last.psnr_db,
        coverage: last.coverage,
        frames_to_converge: converged,
        frames: n,
    })
}

fn backend_name(b: Backend) -> &'static str {
    match b {
        Backend::Cpu => "cpu",
        Backend::Gpu => "gpu",
    }
}

/// Points of `rows` (one capture) that no other point beats on both time
/// and error.
pub fn pareto_front(rows: &[&Row]) -> Vec<usize> {
    (0..rows.len())
        .filter(|&i| {
            !rows.iter().enumerate().any(|(j, o)| {
                j != i
                    && o.ms_per_frame <= rows[i].ms_per_frame
                    && o.mae <= rows[i].mae
                    && (o.ms_per_frame < rows[i].ms_per_frame || o.mae < rows[i].mae)
            })
        })
        .collect()
}

/// The table, grouped by capture and knob, Pareto points marked.
pub fn markdown(rows: &[Row], adapter: Option<&str>) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "GPU adapter: {}; CPU: {} threads. ★ = on the Pareto front of its capture (ms/frame against MAE).\n",
        adapter.unwrap_or("none"),
        rayon::current_num_threads()
    );
    let mut captures: Vec<&str> = rows.iter().map(|r| r.capture.as_str()).collect();
    captures.dedup();
    for cap in captures {
        let mine: Vec<&Row> = rows.iter().filter(|r| r.capture == cap).collect();
        let front = pareto_front(&mine);
        let _ = writeln!(s, "### {cap} ({} frames)\n", mine[0].frames);
        let _ = writeln!(
            s,
            "| knob | setting | backend | ms/frame | MAE | PSNR dB | coverage | frames to converge | |"
        );
        let _ = writeln!(s, "|---|---|---|---:|---:|---:|---:|---:|---|");
        for (i, r) in mine.iter().enumerate() {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.1} | {:.4} | {:.1} | {:.1}% | {} | {} |",
                r.knob,
                r.label,
                backend_name(r.backend),
                r.ms_per_frame,
                r.mae,
                r.psnr_db,
                100.0 * r.coverage,
                r.frames_to_converge
                    .map_or("—".to_string(), |k| k.to_string()),
                if front.contains(&i) { "★" } else { "" }
            );
        }
        s.push('\n');
    }
    s
}

pub fn csv(rows: &[Row]) -> String {
    let mut s = String::from(
        "capture,knob,setting,backend,ms_per_frame,mae,psnr_db,coverage,frames_to_converge,frames\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},\"{}\",{},{:.3},{:.5},{:.2},{:.4},{},{}",
            r.capture,
            r.knob,
            r.label,
            backend_name(r.backend),
            r.ms_per_frame,
            r.mae,
            r.psnr_db,
            r.coverage,
            r.frames_to_converge
                .map_or(String::new(), |k| k.to_string()),
            r.frames
        );
    }
    s
}

const COLOURS: [&str; 6] = [
    "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b",
];

fn escape(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The plot: log ms/frame across, log MAE up; every point, and each
/// capture's Pareto front joined and labelled. CPU points are circles, GPU
/// points squares.
pub fn svg(rows: &[Row]) -> String {
    let axes = Axes::fit(rows);
    let (w, h) = (axes.w, axes.h);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="DejaVu Sans, sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    axes.draw_grid(&mut s);
    axes.draw_titles(&mut s);
    let mut captures: Vec<&str> = rows.iter().map(|r| r.capture.as_str()).collect();
    captures.dedup();
    for (ci, cap) in captures.iter().enumerate() {
        let mine: Vec<&Row> = rows.iter().filter(|r| r.capture == *cap).collect();
        axes.draw_capture(&mut s, ci, cap, &mine);
    }
    axes.draw_backend_legend(&mut s, captures.len());
    s.push_str("</svg>\n");
    s
}

/// The page, its margins and the log-log axes, in whole decades that take
/// in every finite point.
#[derive(Clone, Copy, Debug)]
struct Axes {
    w: f64,
    h: f64,
    left: f64,
    right: f64,
    top: f64,
    bottom: f64,
    /// log10 of ms/frame at the left and right ends.
    x0: f64,
    x1: f64,
    /// log10 of MAE at the bottom and top.
    y0: f64,
    y1: f64,
}

impl Axes {
    fn fit(rows: &[Row]) -> Self {
        let finite = |v: f64| v.is_finite() && v > 0.0;
        let xs: Vec<f64> = rows
            .iter()
            .map(|r| r.ms_per_frame)
            .filter(|v| finite(*v))
            .collect();
        let ys: Vec<f64> = rows.iter().map(|r| r.mae).filter(|v| finite(*v)).collect();
        let span = |v: &[f64]| {
            let lo = v.iter().copied().fold(f64::INFINITY, f64::min).max(1e-6);
            let hi = v.iter().copied().fold(0.0, f64::max).max(lo * 1.01);
            (lo.log10().floor(), hi.log10().ceil())
        };
        let (x0, x1) = if xs.is_empty() { (0.0, 1.0) } else { span(&xs) };
        let (y0, y1) = if ys.is_empty() {
            (-3.0, 0.0)
        } else {
            span(&ys)
        };
        Self {
            w: 960.0,
            h: 640.0,
            left: 80.0,
            right: 220.0,
            top: 40.0,
            bottom: 60.0,
            x0,
            x1,
            y0,
            y1,
        }
    }

    /// Where `ms` per frame lies across.
    fn px(&self, ms: f64) -> f64 {
        let Self { w, left, right, .. } = *self;
        left + (ms.max(1e-9).log10() - self.x0) / (self.x1 - self.x0) * (w - left - right)
    }

    /// Where an MAE of `mae` lies down the page.
    fn py(&self, mae: f64) -> f64 {
        let Self { h, top, bottom, .. } = *self;
        h - bottom - (mae.max(1e-9).log10() - self.y0) / (self.y1 - self.y0) * (h - top - bottom)
    }

    /// A line and a label at every decade of each axis.
    fn draw_grid(&self, s: &mut String) {
        let Self {
            w,
            h,
            left,
            right,
            top,
            bottom,
            ..
        } = *self;
        for e in (self.x0 as i32)..=(self.x1 as i32) {
            let x = self.px(10f64.powi(e));
            let _ = writeln!(
                s,
                r##"<line x1="{x:.1}" y1="{top}" x2="{x:.1}" y2="{:.1}" stroke="#ddd"/><text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
                h - bottom,
                h - bottom + 18.0,
                fmt_decade(e)
            );
        }
        for e in (self.y0 as i32)..=(self.y1 as i32) {
            let y = self.py(10f64.powi(e));
            let _ = writeln!(
                s,
                r##"<line x1="{left}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#ddd"/><text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
                w - right,
                left - 6.0,
                y + 4.0,
                fmt_decade(e)
            );
        }
    }

    /// The axes' names and the plot's title.
    fn draw_titles(&self, s: &mut String) {
        let Self {
            w,
            h,
            left,
            right,
            top,
            bottom,
            ..
        } = *self;
        let _ = writeln!(
            s,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="14">milliseconds per frame (log)</text>"#,
            (left + w - right) / 2.0,
            h - 15.0
        );
        let _ = writeln!(
            s,
            r#"<text x="20" y="{:.1}" text-anchor="middle" font-size="14" transform="rotate(-90 20 {:.1})">albedo MAE (log)</text>"#,
            (top + h - bottom) / 2.0,
            (top + h - bottom) / 2.0
        );
        let _ = writeln!(
            s,
            r#"<text x="{left}" y="24" font-size="16">Speed against accuracy: every setting, and each capture's Pareto front</text>"#
        );
    }

    /// The `ci`th capture's points (`mine`), its Pareto front joined and
    /// labelled, and its entry in the legend.
    fn draw_capture(&self, s: &mut String, ci: usize, cap: &str, mine: &[&Row]) {
        let colour = COLOURS[ci % COLOURS.len()];
        let mut front: Vec<&Row> = pareto_front(mine).into_iter().map(|i| mine[i]).collect();
        front.sort_by(|a, b| a.ms_per_frame.total_cmp(&b.ms_per_frame));
        let path: Vec<String> = front
            .iter()
            .map(|r| format!("{:.1},{:.1}", self.px(r.ms_per_frame), self.py(r.mae)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="2"/>"#,
            path.join(" ")
        );
        for r in mine {
            let (x, y) = (self.px(r.ms_per_frame), self.py(r.mae));
            match r.backend {
                Backend::Cpu => {
                    let _ = writeln!(
                        s,
                        r#"<circle cx="{x:.1}" cy="{y:.1}" r="4" fill="{colour}" fill-opacity="0.5"/>"#
                    );
                }
                Backend::Gpu => {
                    let _ = writeln!(
                        s,
                        r#"<rect x="{:.1}" y="{:.1}" width="8" height="8" fill="{colour}" fill-opacity="0.5"/>"#,
                        x - 4.0,
                        y - 4.0
                    );
                }
            }
        }
        for r in &front {
            let _ = writeln!(
                s,
                r#"<text x="{:.1}" y="{:.1}" font-size="10" fill="{colour}">{} {}</text>"#,
                self.px(r.ms_per_frame) + 6.0,
                self.py(r.mae) - 6.0,
                backend_name(r.backend),
                escape(&r.label)
            );
        }
        let (w, right) = (self.w, self.right);
        let ly = self.top + 20.0 + 20.0 * ci as f64;
        let _ = writeln!(
            s,
            r#"<rect x="{:.1}" y="{:.1}" width="12" height="12" fill="{colour}"/><text x="{:.1}" y="{:.1}">{}</text>"#,
            w - right + 15.0,
            ly - 10.0,
            w - right + 32.0,
            ly,
            escape(cap)
        );
    }

    /// The legend's key to the marks, below the `captures` entries.
    fn draw_backend_legend(&self, s: &mut String, captures: usize) {
        let (w, right) = (self.w, self.right);
        let ly = self.top + 30.0 + 20.0 * captures as f64;
        let _ = writeln!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="4" fill="#555"/><text x="{:.1}" y="{:.1}">cpu</text><rect x="{:.1}" y="{:.1}" width="8" height="8" fill="#555"/><text x="{:.1}" y="{:.1}">gpu</text>"##,
            w - right + 21.0,
            ly - 4.0,
            w - right + 32.0,
            ly,
            w - right + 17.0,
            ly + 12.0,
            w - right + 32.0,
            ly + 20.0
        );
    }
}

fn fmt_decade(e: i32) -> String {
    let v = 10f64.powi(e);
    if e >= 0 {
        format!("{v:.0}")
    } else {
        format!("{v}")
    }
}

/// The SVG rasterised (resvg, with the system's fonts for the text).
pub fn png(svg: &str) -> anyhow::Result<Vec<u8>> {
    let mut opt = resvg::usvg::Options::default();
    opt.fontdb_mut().load_system_fonts();
    let tree = resvg::usvg::Tree::from_str(svg, &opt).context("parsing the plot's SVG")?;
    let size = tree.size().to_int_size();
    let mut pixmap = resvg::tiny_skia::Pixmap::new(size.width(), size.height())
        .context("allocating the plot")?;
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::default(),
        &mut pixmap.as_mut(),
    );
    pixmap.encode_png().context("encoding the plot")
}

/// What `run` wrote.
#[derive(Debug)]
pub struct Written {
    pub markdown: PathBuf,
    pub csv: PathBuf,
    pub svg: PathBuf,
    pub png: PathBuf,
    pub rows: Vec<Row>,
}

/// Runs the grid over every capture and writes the table and plot into
/// `out`. `progress` is told each point as it finishes.
pub fn run(
    captures: &[PathBuf],
    out: &Path,
    max_frames: Option<usize>,
    backends: (bool, bool),
    mut progress: impl FnMut(&Row),
) -> anyhow::Result<Written> {
    let ctx = if backends.1 {
        match GpuContext::new() {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!("{e}; GPU points left out");
                None
            }
        }
    } else {
        None
    };
    let mut rows = Vec::new();
    for path in captures {
        let cap = TradeCapture::load(path, max_frames)?;
        for cfg in grid(cap.truth.width, ctx.is_some(), backends.0) {
            match run_point(&cap, &cfg, ctx.as_ref()) {
                Ok(r) => {
                    progress(&r);
                    rows.push(r);
                }
                Err(e) => tracing::warn!("{}: {}: {e:#}", cap.name, cfg.label()),
            }
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let w = Written {
        markdown: out.join("tradeoff.md"),
        csv: out.join("tradeoff.csv"),
        svg: out.join("pareto.svg"),
        png: out.join("pareto.png"),
        rows,
    };
    let adapter = ctx.as_ref().map(GpuContext::adapter_name);
    let write = |p: &Path, bytes: &[u8]| {
        std::fs::write(p, bytes).with_context(|| format!("writing {}", p.display()))
    };
    write(
        &w.markdown,
        markdown(&w.rows, adapter.as_deref()).as_bytes(),
    )?;
    write(&w.csv, csv(&w.rows).as_bytes())?;
    let plot = svg(&w.rows);
    write(&w.svg, plot.as_bytes())?;
    write(&w.png, &png(&plot)?)?;
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(capture: &str, ms: f64, mae: f64) -> Row {
        Row {
            capture: capture.into(),
            knob: "model".into(),
            label: format!("{ms}ms"),
            backend: Backend::Cpu,
            ms_per_frame: ms,
            mae,
            psnr_db: 30.0,
            coverage: 1.0,
            frames_to_converge: Some(4),
            frames: 8,
        }
    }

    #[test]
    fn the_pareto_front_keeps_exactly_the_undominated_points() {
        let rows = [
            row("a", 1.0, 0.1),
            row("a", 2.0, 0.05),
            row("a", 3.0, 0.06),
            row("a", 10.0, 0.01),
            row("a", 10.0, 0.02),
        ];
        let refs: Vec<&Row> = rows.iter().collect();
        assert_eq!(pareto_front(&refs), vec![0, 1, 3]);
    }

    #[test]
    fn checkpoints_end_at_the_last_frame() {
        assert_eq!(checkpoints(1), vec![1]);
        assert_eq!(checkpoints(24), vec![1, 2, 3, 4, 6, 9, 13, 19, 24]);
    }

    #[test]
    fn the_plot_is_valid_svg_and_rasterises() {
        let rows = [
            row("a", 1.0, 0.1),
            row("a", 20.0, 0.01),
            row("b", 5.0, 0.03),
        ];
        let plot = svg(&rows);
        let bytes = png(&plot).unwrap();
        let mut reader = png::Decoder::new(std::io::Cursor::new(&bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (960, 640));
        // Something other than the white background was drawn.
        let px = info.color_type.samples();
        assert!(buf.chunks(px).any(|p| p[..3] != [255, 255, 255]));
    }

    #[test]
    fn resampling_maps_texel_centres_by_uv() {
        let mut a = RgbaImage::new(2, 2);
        a.pixels[3] = [1.0, 0.0, 0.0, 1.0];
        let b = resample(&a, 4, 4);
        assert_eq!(b.pixels[15], [1.0, 0.0, 0.0, 1.0]);
        assert_eq!(b.pixels[10], [1.0, 0.0, 0.0, 1.0]);
        assert_eq!(b.pixels[0][3], 0.0);
    }
}
