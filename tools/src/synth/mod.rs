//! Ground-truth captures: an object with known albedo, filmed along a
//! camera path under a rotating HDR environment, written as a capture
//! folder (see `../shared/spec/capture-format.md`) with `truth/albedo.exr`.
//!
//! Observations integrate the whole environment map with ray-traced
//! visibility ([`transfer`]), not the reconstruction's light model.

pub mod render;
pub mod scenes;
pub mod transfer;

use glam::{DMat3, DMat4, DVec3};
use rand::SeedableRng;
use rhocap_agent::pose::layout::{MarkerLayout, MarkerPlacement, PrintedMarkers};
use rhocap_host::image::{RgbImage, RgbaImage};
use rhocap_host::ingest::capture::CaptureWriter;
use rhocap_host::lighting::Environment;
use rhocap_host::scene::{GeometryAtlas, Mesh, RayCaster};
use rhocap_shared::camera::Calibration;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum SceneKind {
    /// (a) a sphere with a smooth coloured albedo.
    Convex,
    /// (b) a plate with pillars: self-shadowing and self-occlusion.
    Concave,
    /// (c) a flat 24-patch colour-checker board.
    Checker,
}

/// The data folder shipped with the project (environment maps, chart).
pub fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../data")
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SynthOptions {
    pub scene: SceneKind,
    /// Source HDR map (lat-long EXR); the scene's default when None.
    pub envmap: Option<PathBuf>,
    pub atlas_size: u32,
    pub frames: u32,
    /// Width of the environment frames written (and integrated): W × W/2.
    pub env_width: u32,
    pub image_width: u32,
    pub image_height: u32,
    pub focal_px: f64,
    /// Full turns of the environment about +y over the sequence.
    pub env_turns: f64,
    /// Shot noise: photons at the image mean (None = noise off).
    pub shot_noise_photons: Option<f64>,
    /// Pose jitter written into transform_matrix: degrees and metres (σ).
    pub pose_jitter_deg: f64,
    pub pose_jitter_m: f64,
    pub seconds_per_frame: f64,
    pub seed: u64,
    /// Add light reflected between parts of the object.
    #[serde(default)]
    pub interreflection: bool,
    /// How many bounces of it (light converges geometrically: 3 leaves
    /// ρ³ of the bounced light out).
    #[serde(default = "three")]
    pub bounces: u32,
    /// The whole scene (object and camera path) scaled by this factor and
    /// moved to `offset_m`: for 1 mm and 100 m objects far from the origin.
    #[serde(default = "one")]
    pub scale: f64,
    #[serde(default)]
    pub offset_m: [f64; 3],
    /// Print AprilTags (tag36h11) on the object's support around it, and
    /// write their layout as `markers.json` (scenes that stand on a plane).
    #[serde(default)]
    pub markers: bool,
    /// The observation camera's gain against the light camera's: every
    /// observation image's radiance is multiplied by it (the environment
    /// maps are not), as a rig whose cameras are not radiometrically
    /// matched films them. 1: matched.
    #[serde(default = "one")]
    pub observation_gain: f64,
    /// Both cameras see colour through this mixing of linear sRGB (rows R,
    /// G, B: camera RGB = M · sRGB), as two cameras of one model would:
    /// applied to the observation images (before the gain) and to the
    /// environment maps written. `None`: the cameras see linear sRGB.
    #[serde(default)]
    pub camera_colour_matrix: Option<[[f64; 3]; 3]>,
}

fn three() -> u32 {
    3
}

fn one() -> f64 {
    1.0
}

impl SynthOptions {
    /// As [`Self::new`], with light bouncing between the object's parts
    /// where it can (the concave scene): what the command line and the
    /// demo render, so that a model of the light that bounces is measured
    /// against light that did.
    pub fn physical(scene: SceneKind) -> Self {
        Self {
            interreflection: scene == SceneKind::Concave,
            ..Self::new(scene)
        }
    }

    /// Direct light only: the object reflects nothing onto itself (the
    /// fixtures of tests that measure direct-light models).
    pub fn new(scene: SceneKind) -> Self {
        Self {
            scene,
            envmap: None,
            atlas_size: 256,
            frames: 36,
            env_width: 128,
            image_width: 320,
            image_height: 240,
            focal_px: 300.0,
            env_turns: 0.5,
            shot_noise_photons: None,
            pose_jitter_deg: 0.0,
            pose_jitter_m: 0.0,
            seconds_per_frame: 0.2,
            seed: 1,
            interreflection: false,
            bounces: three(),
            scale: 1.0,
            offset_m: [0.0; 3],
            markers: false,
            observation_gain: 1.0,
            camera_colour_matrix: None,
        }
    }

    pub fn default_envmap(scene: SceneKind) -> PathBuf {
        data_dir().join("envmaps").join(match scene {
            SceneKind::Convex => "pmndrs_dawn.exr",
            SceneKind::Concave => "pmndrs_sky.exr",
            SceneKind::Checker => "pmndrs_lab.exr",
        })
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct SynthSummary {
    pub capture: PathBuf,
    pub frames: u32,
    pub covered_texels: usize,
    pub seconds: f64,
}

/// A camera's colour mixing `m` (rows R, G, B) applied to every pixel.
fn mix_colours(image: &mut RgbImage, m: &[[f64; 3]; 3]) {
    for p in &mut image.pixels {
        let v = p.map(f64::from);
        *p = m.map(|row| (row[0] * v[0] + row[1] * v[1] + row[2] * v[2]) as f32);
    }
}

/// Camera position at sequence time `t` ∈ [0, 1): an orbit whose elevation
/// swings so that tops and sides are both seen.
fn camera_eye(scene: SceneKind, t: f64) -> (DVec3, DVec3) {
    let tau = std::f64::consts::TAU;
    let (dist, el_lo, el_hi, target) = match scene {
        SceneKind::Convex => (3.2, -30.0f64, 45.0f64, DVec3::ZERO),
        SceneKind::Concave => (3.8, 25.0, 65.0, DVec3::new(0.0, 0.3, 0.0)),
        SceneKind::Checker => (1.8, 45.0, 80.0, DVec3::ZERO),
    };
    let swing = 0.5 - 0.5 * (tau * 1.5 * t).cos();
    let el = (el_lo + (el_hi - el_lo) * swing).to_radians();
    let az = tau * t + 0.3;
    let eye = target + DVec3::new(el.cos() * az.cos(), el.sin(), -el.cos() * az.sin()) * dist;
    (eye, target)
}

/// The object scaled about the origin and moved; its albedo pattern moves
/// with it (evaluated in the object's own coordinates).
fn place(object: scenes::SceneObject, scale: f64, offset: DVec3) -> scenes::SceneObject {
    if scale == 1.0 && offset == DVec3::ZERO {
        return object;
    }
    let scenes::SceneObject {
        mut mesh,
        albedo,
        patches,
    } = object;
    for p in &mut mesh.positions {
        *p = *p * scale + offset;
    }
    let albedo: scenes::AlbedoFn = Box::new(move |p, uv| albedo((p - offset) / scale, uv));
    scenes::SceneObject {
        mesh,
        albedo,
        patches,
    }
}

/// Why a capture could not be synthesized.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("--frames must be at least 1")]
    NoFrames,
    #[error("--env-width must be even and ≥ 8 (got {0})")]
    EnvWidth(u32),
    #[error("--scale must be positive (got {0})")]
    Scale(f64),
    #[error("--observation-gain must be a positive number (got {0})")]
    ObservationGain(f64),
    #[error(
        "{path}: a lat-long map with W = 2H and W a multiple of --env-width {env_width} is needed (got {width}×{height})"
    )]
    EnvironmentSize {
        path: std::path::PathBuf,
        env_width: u32,
        width: u32,
        height: u32,
    },
    #[error(
        "--markers: the convex sphere stands on no plane to print them on; use --scene concave or checker"
    )]
    NoMarkerPlane,
    #[error("the scene's marker layout: {0}")]
    MarkerLayout(String),
    #[error(transparent)]
    Chart(#[from] scenes::ChartError),
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Image(#[from] rhocap_host::image::ImageError),
    #[error(transparent)]
    Capture(#[from] rhocap_host::ingest::capture::CaptureError),
    #[error(transparent)]
    Mesh(#[from] rhocap_host::scene::MeshError),
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// Where the scene's markers lie: a ring of tags around the object on the
/// plane it stands on (the plate's, the chart's), facing up from it.
pub fn marker_layout(
    scene: SceneKind,
    scale: f64,
    offset: DVec3,
) -> Result<MarkerLayout, SynthError> {
    // Plane orientation, tag edge, and the tags' centres in plane coordinates (x, −z).
    let (plane, size_m, centres): (DMat3, f64, Vec<(f64, f64)>) = match scene {
        SceneKind::Concave => {
            let mut c = Vec::new();
            for v in [-1.35, -0.45, 0.45, 1.35] {
                c.push((-1.35, v));
                c.push((1.35, v));
            }
            for u in [-0.45, 0.45] {
                c.push((u, -1.35));
                c.push((u, 1.35));
            }
            (DMat3::IDENTITY, 0.3, c)
        }
        SceneKind::Checker => {
            let mut c = Vec::new();
            for u in [-0.72, -0.24, 0.24, 0.72] {
                c.push((u, -0.52));
                c.push((u, 0.52));
            }
            c.push((-0.72, 0.0));
            c.push((0.72, 0.0));
            (DMat3::from_rotation_x(30f64.to_radians()), 0.1, c)
        }
        SceneKind::Convex => return Err(SynthError::NoMarkerPlane),
    };
    // Marker frame: z out of the paper = the plane's normal (+y), y = −z.
    let marker_axes = plane * DMat3::from_rotation_x(-std::f64::consts::FRAC_PI_2);
    let markers = centres
        .iter()
        .enumerate()
        .map(|(i, &(u, v))| {
            let centre = plane * DVec3::new(u, 0.0, -v) * scale + offset;
            let m = glam::DMat4::from_mat3_translation(marker_axes, centre);
            MarkerPlacement {
                id: i as u32,
                size_m: size_m * scale,
                world_from_marker_rows: rhocap_shared::pose::rows_from_mat4(&m),
            }
        })
        .collect();
    let layout = MarkerLayout {
        family: "tag36h11".into(),
        markers,
    };
    layout.validate().map_err(SynthError::MarkerLayout)?;
    Ok(layout)
}

/// Rotates a lat-long map about +y by whole columns.
fn rotate_columns(img: &RgbImage, shift: u32) -> RgbImage {
    RgbImage::from_fn(img.width, img.height, |c, r| {
        img.get((c + shift) % img.width, r)
    })
}

pub fn synthesize(opts: &SynthOptions, out: &Path) -> Result<SynthSummary, SynthError> {
    let start = std::time::Instant::now();
    let scene = Scene::set_up(opts)?;
    let camera = Calibration::pinhole(
        opts.image_width,
        opts.image_height,
        opts.focal_px,
        opts.focal_px,
        opts.image_width as f64 / 2.0,
        opts.image_height as f64 / 2.0,
    );
    let mut writer = CaptureWriter::create(out, "mesh.obj", &camera, DMat3::IDENTITY)?;
    scene.object.mesh.write_obj(&out.join("mesh.obj"))?;
    let mut rng = rand::rngs::SmallRng::seed_from_u64(opts.seed);
    for i in 0..opts.frames {
        let frame = scene.render_frame(opts, &camera, i, &mut rng);
        let mut environment = frame.environment.image.as_ref().clone();
        if let Some(m) = &opts.camera_colour_matrix {
            mix_colours(&mut environment, m);
        }
        writer.add_frame(
            i as f64 * opts.seconds_per_frame,
            &frame.image,
            Some(&environment),
            &frame.written_pose,
        )?;
    }
    scene.write_extras(opts, out, &mut writer)?;
    let capture = writer.finish()?;
    Ok(SynthSummary {
        capture,
        frames: opts.frames,
        covered_texels: scene.light.atlas.covered(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The printed tags and what lights them.
struct SceneMarkers {
    layout: MarkerLayout,
    printed: PrintedMarkers,
    /// Every tag lies in one plane, lit by the whole sky above it (the
    /// object's shadow on the tags is not modelled).
    normal: DVec3,
}

impl SceneMarkers {
    fn new(layout: MarkerLayout) -> Self {
        let printed = PrintedMarkers::new(&layout);
        let normal = layout.markers[0]
            .world_from_marker()
            .transform_vector3(DVec3::Z)
            .normalize();
        Self {
            layout,
            printed,
            normal,
        }
    }
}

/// What each texel sees, traced once for the whole sequence: of the
/// environment and, with interreflection, of the object itself.
struct LightTransport {
    caster: RayCaster,
    atlas: GeometryAtlas,
    transfer: transfer::Transfer,
    covered: Vec<bool>,
    bounce: Option<transfer::Interreflection>,
}

/// The truth's bounces on every direction of a 96-wide grid, 4.5 times
/// the directions the reconstruction links on at most
/// (`transfer::links_grid`: a 64-wide grid's quincunx, 1024): on the same
/// directions the truth would share the links' sampling error, and a
/// reconstruction would be rewarded for it.
const TRUTH_LINKS_GRID: u32 = 96;

impl LightTransport {
    fn trace(mesh: &Mesh, opts: &SynthOptions) -> Self {
        let n = opts.atlas_size;
        let caster = RayCaster::new(mesh);
        let atlas = GeometryAtlas::build(mesh, n, n);
        let transfer = transfer::Transfer::trace(&atlas, &caster, opts.env_width);
        let covered = atlas.texels.iter().map(Option::is_some).collect();
        let bounce = opts
            .interreflection
            .then(|| transfer::Interreflection::trace(&atlas, &caster, mesh, TRUTH_LINKS_GRID));
        Self {
            caster,
            atlas,
            transfer,
            covered,
            bounce,
        }
    }
}

/// One frame as rendered, with the environment it was lit by.
struct Frame {
    image: RgbImage,
    environment: Environment,
    /// The pose as written (jittered where asked).
    written_pose: DMat4,
}

/// Everything set up once for the sequence, from which each frame renders.
struct Scene {
    object: scenes::SceneObject,
    offset: DVec3,
    markers: Option<SceneMarkers>,
    env_path: PathBuf,
    /// The environment at the sequence's start, `env_width` wide.
    base_env: RgbImage,
    light: LightTransport,
    truth: RgbaImage,
}

impl Scene {
    /// Checks the options and builds the scene, in the order the errors
    /// are reported.
    fn set_up(opts: &SynthOptions) -> Result<Self, SynthError> {
        if opts.frames == 0 {
            return Err(SynthError::NoFrames);
        }
        if !(opts.env_width >= 8 && opts.env_width.is_multiple_of(2)) {
            return Err(SynthError::EnvWidth(opts.env_width));
        }
        let object = scene_object(opts.scene)?;
        if !(opts.scale > 0.0 && opts.scale.is_finite()) {
            return Err(SynthError::Scale(opts.scale));
        }
        if !(opts.observation_gain > 0.0 && opts.observation_gain.is_finite()) {
            return Err(SynthError::ObservationGain(opts.observation_gain));
        }
        let offset = DVec3::from_array(opts.offset_m);
        let object = place(object, opts.scale, offset);
        let markers = opts
            .markers
            .then(|| marker_layout(opts.scene, opts.scale, offset))
            .transpose()?
            .map(SceneMarkers::new);
        let (env_path, base_env) = base_environment(opts)?;
        let light = LightTransport::trace(&object.mesh, opts);
        let truth = truth_albedo(&light.atlas, &object);
        Ok(Self {
            object,
            offset,
            markers,
            env_path,
            base_env,
            light,
            truth,
        })
    }

    /// Frame `i`: the environment turned, the object lit and filmed, noise
    /// and pose jitter drawn from `rng` (in that order).
    fn render_frame(
        &self,
        opts: &SynthOptions,
        camera: &Calibration,
        i: u32,
        rng: &mut rand::rngs::SmallRng,
    ) -> Frame {
        let t = i as f64 / opts.frames as f64;
        let shift = ((opts.env_turns * t * opts.env_width as f64).round() as i64)
            .rem_euclid(opts.env_width as i64) as u32;
        let env_img = rotate_columns(&self.base_env, shift);
        let (bright, irradiance) = self.irradiance(opts, &env_img);
        let environment = Environment::new(Arc::new(env_img), DMat3::IDENTITY);
        let markers = self.markers.as_ref().map(|m| {
            let e = rhocap_host::lighting::sh::unshadowed_irradiance(
                &environment,
                &[m.normal],
                opts.env_width,
            )[0];
            (&m.printed, e)
        });
        let (eye, target) = camera_eye(opts.scene, t);
        let (eye, target) = (
            eye * opts.scale + self.offset,
            target * opts.scale + self.offset,
        );
        let pose = rhocap_shared::pose::world_from_camera_looking_at(eye, target);
        let inputs = render::RenderInputs {
            mesh: &self.object.mesh,
            caster: &self.light.caster,
            albedo: &self.object.albedo,
            irradiance: &irradiance,
            bright: &bright,
            atlas_size: opts.atlas_size,
            environment: &environment,
            camera,
            markers,
        };
        let mut image = render::render(&inputs, &pose);
        if let Some(m) = &opts.camera_colour_matrix {
            mix_colours(&mut image, m);
        }
        if opts.observation_gain != 1.0 {
            let g = opts.observation_gain as f32;
            for p in &mut image.pixels {
                *p = p.map(|v| v * g);
            }
        }
        if let Some(photons) = opts.shot_noise_photons {
            render::add_shot_noise(&mut image, photons, rng);
        }
        let written_pose = if opts.pose_jitter_deg > 0.0 || opts.pose_jitter_m > 0.0 {
            render::jitter_pose(&pose, opts.pose_jitter_deg, opts.pose_jitter_m, rng)
        } else {
            pose
        };
        Frame {
            image,
            environment,
            written_pose,
        }
    }

    /// The brightest directions of `env_img` (traced per pixel) and the
    /// irradiance per texel from the rest, bounces included, dilated into
    /// the atlas gutters.
    fn irradiance(
        &self,
        opts: &SynthOptions,
        env_img: &RgbImage,
    ) -> (Vec<transfer::BrightDirection>, Vec<[f64; 3]>) {
        let n = opts.atlas_size;
        let transfer = &self.light.transfer;
        let bright = transfer.bright_directions(env_img, 0.5, 32);
        let mut e = transfer.irradiance(env_img, &bright, (n * n) as usize);
        if let Some(bounce) = &self.light.bounce {
            let direct = transfer.irradiance(env_img, &[], (n * n) as usize);
            let total = bounced_irradiance(bounce, &direct, &self.truth, opts.bounces);
            for ((e, t), d) in e.iter_mut().zip(&total).zip(&direct) {
                for c in 0..3 {
                    e[c] += t[c] - d[c];
                }
            }
        }
        transfer::dilate(&mut e, &self.light.covered, n, n, 4);
        (bright, e)
    }

    /// The capture's files and extras beside the frames: the markers'
    /// layout, the true albedo, the options, the map and the chart patches
    /// (also as a patch layout file).
    fn write_extras(
        &self,
        opts: &SynthOptions,
        out: &Path,
        writer: &mut CaptureWriter,
    ) -> Result<(), SynthError> {
        if let Some(markers) = &self.markers {
            let path = out.join("markers.json");
            std::fs::write(&path, serde_json::to_string_pretty(&markers.layout)?)
                .map_err(|source| SynthError::Io { path, source })?;
            writer.set_extra("markers", serde_json::json!("markers.json"));
        }
        writer.set_ground_truth_albedo(&self.truth)?;
        writer.set_extra("options", serde_json::to_value(opts)?);
        writer.set_extra("envmap", serde_json::json!(self.env_path));
        writer.set_extra("patches", serde_json::to_value(&self.object.patches)?);
        if !self.object.patches.is_empty() {
            // The chart filmed through a rig becomes a recording, which has
            // no capture.json: `calibrate-gain --patch-layout` reads this.
            let path = out.join("patches.json");
            rhocap_host::eval::radiometry::PatchLayout::new(&self.object.patches)
                .write(&path)
                .map_err(|source| SynthError::Io { path, source })?;
        }
        Ok(())
    }
}

/// The scene's object, at the origin and unit size.
fn scene_object(scene: SceneKind) -> Result<scenes::SceneObject, SynthError> {
    Ok(match scene {
        SceneKind::Convex => scenes::convex_sphere(64),
        SceneKind::Concave => scenes::concave_pillars(),
        SceneKind::Checker => {
            let path = data_dir().join("colorchecker.csv");
            let csv =
                std::fs::read_to_string(&path).map_err(|source| SynthError::Io { path, source })?;
            scenes::checker_board(&scenes::colorchecker(&csv)?)
        }
    })
}

/// The environment map read, checked and downsampled to `env_width`, with
/// the path it came from.
fn base_environment(opts: &SynthOptions) -> Result<(PathBuf, RgbImage), SynthError> {
    let env_path = opts
        .envmap
        .clone()
        .unwrap_or_else(|| SynthOptions::default_envmap(opts.scene));
    let source = RgbImage::read_exr(&env_path)?;
    if !(source.width == 2 * source.height && source.width.is_multiple_of(opts.env_width)) {
        return Err(SynthError::EnvironmentSize {
            path: env_path,
            env_width: opts.env_width,
            width: source.width,
            height: source.height,
        });
    }
    let base_env = Environment::new(Arc::new(source), DMat3::IDENTITY).downsampled(opts.env_width);
    let base = base_env.image.as_ref().clone();
    Ok((env_path, base))
}

/// The true albedo per atlas texel (opaque where covered).
fn truth_albedo(atlas: &GeometryAtlas, object: &scenes::SceneObject) -> RgbaImage {
    let mut truth = RgbaImage::new(atlas.width, atlas.height);
    for (i, t) in atlas.texels.iter().enumerate() {
        if let Some(t) = t {
            let uv = object.mesh.uv(t.triangle as usize, t.bary);
            let rho = (object.albedo)(t.position, uv);
            truth.pixels[i] = [rho[0] as f32, rho[1] as f32, rho[2] as f32, 1.0];
        }
    }
    truth
}

/// Direct plus bounced irradiance: what the texels see of the object
/// reflects what reaches it, B = ρ·E/π, starting from the direct light.
fn bounced_irradiance(
    bounce: &transfer::Interreflection,
    direct: &[[f64; 3]],
    truth: &RgbaImage,
    bounces: u32,
) -> Vec<[f64; 3]> {
    let rho: Vec<[f64; 3]> = truth
        .pixels
        .iter()
        .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
        .collect();
    bounce.bounced(direct, &rho, bounces)
}
