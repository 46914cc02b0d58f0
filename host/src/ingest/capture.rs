//! Capture folders, format version 1 (`shared/spec/capture-format.md`).
//!
//! [`read_capture`] parses `DIR/capture.json` into a [`Capture`]: problems
//! with the capture as a whole (no `capture.json`, wrong `format`, a newer
//! `version`, a bad `observation_camera`, ...) are a [`CaptureError`]; a bad
//! *frame entry* (malformed matrix, time going backwards, no environment...)
//! is recorded in [`Capture::rejected`] and skipped. Images are read lazily,
//! one frame at a time, by [`Capture::load_frame`], whose [`FrameError`]s are
//! again per frame. [`CaptureWriter`] writes a folder that this reader reads
//! back to the same values.
//!
//! Every message names the file and the field or frame, e.g.
//! `capture.json: frames[3].transform_matrix: expected 4 rows of 4 finite numbers`.
//!
//! Conventions (from the spec): `transform_matrix` is row-major
//! camera-to-world with OpenGL camera axes, converted with
//! [`mat4_from_rows`]; `environment.world_from_environment` is a 4×4 rotation
//! (read into a [`DMat3`]); paths are relative to the capture folder.
//!
//! Paths are confined to the capture folder: an absolute path, a `..` that
//! climbs out of it, or a path that resolves outside it through a symbolic
//! link is refused, naming the field (for a frame's images, the frame is
//! rejected). Images are checked from their EXR header (size within the caps
//! of [`crate::image`], the observation camera's size, 2:1 for environments)
//! before their pixels are read. The rules for the camera and the poses are
//! shared with recordings and the live link: [`Calibration::validate`] and
//! [`rhocap_shared::pose::check_world_from_camera_rows`].

use std::collections::BTreeMap;
use std::fmt;
use std::io;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use glam::{DMat3, DMat4};
use rhocap_shared::camera::{Calibration, CameraModel};
use rhocap_shared::pose::{
    check_world_from_camera_rows, mat4_from_rows, rotation_deviation, rows_from_mat4,
};
use serde::Serialize;
use serde_json::{Map, Value};

use crate::image::{ImageError, RgbImage, RgbaImage};

/// Value of the top-level `"format"` key.
pub const FORMAT: &str = "rhocap-capture";
/// The format version this module reads and writes.
pub const VERSION: u64 = 1;
/// Name of the description file inside a capture folder.
pub const CAPTURE_FILE: &str = "capture.json";
/// Top-level key under which [`CaptureWriter::set_extra`] stores its object.
pub const EXTRA_KEY: &str = "rhocap_synth";
/// How far `world_from_environment` may be from a rotation (max deviation of
/// an entry of `RᵀR − I`, and of `det R − 1`).
pub const ENVIRONMENT_ROTATION_TOLERANCE: f64 = 1e-6;
/// The same for the rotation part of a frame's `transform_matrix`; looser
/// because poses from other tools are often printed with 6–7 digits. The
/// pose rule is shared with recordings and the live link
/// ([`rhocap_shared::pose`]).
pub const POSE_ROTATION_TOLERANCE: f64 = rhocap_shared::pose::ROTATION_TOLERANCE;
/// How far the last row of a 4×4 may be from `[0, 0, 0, 1]`.
const LAST_ROW_TOLERANCE: f64 = rhocap_shared::pose::LAST_ROW_TOLERANCE;
/// Environment images an [`EnvCache`] keeps by default.
const ENV_CACHE_DEFAULT_LEN: usize = 4;

/// A parsed capture folder. Images are not loaded; see [`Capture::load_frame`].
#[derive(Clone, Debug, PartialEq)]
pub struct Capture {
    pub dir: PathBuf,
    /// `dir` joined with `mesh`, confined to `dir`. Not checked for existence
    /// here ([`crate::scene::Mesh::load_obj`] checks it is a regular file).
    pub mesh_path: PathBuf,
    pub observation_camera: Calibration,
    /// Maps environment directions to world; identity when absent.
    pub world_from_environment: DMat3,
    /// The valid frame entries, in file order (`time_secs` non-decreasing).
    pub frames: Vec<FrameEntry>,
    /// Entries of `frames` that were bad; skipped.
    pub rejected: Vec<FrameRejection>,
    /// `dir` joined with `ground_truth.albedo`, when given, confined to `dir`.
    /// Not checked for existence here.
    pub ground_truth_albedo: Option<PathBuf>,
    /// Unknown keys and other oddities that were ignored.
    pub warnings: Vec<String>,
    /// The object under [`EXTRA_KEY`] (`"rhocap_synth"`), empty when absent.
    pub extra: Map<String, Value>,
}

/// One valid entry of `capture.json`'s `frames`.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameEntry {
    /// Position in `capture.json`'s `frames` array.
    pub index: usize,
    pub time_secs: f64,
    /// Absolute (dir-joined) paths.
    pub observation: PathBuf,
    /// The frame's own environment, else the capture's `environment.image`.
    pub environment: PathBuf,
    /// Camera-to-world, OpenGL camera axes (x right, y up, looking along −z).
    pub world_from_camera: DMat4,
}

/// A frame entry that was skipped, and why (the reason names file and field).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRejection {
    pub index: usize,
    pub reason: String,
}

/// A frame with its images read and checked.
pub struct LoadedFrame {
    pub index: usize,
    pub time_secs: f64,
    pub observation: RgbImage,
    pub environment: Arc<RgbImage>,
    /// Share of the sphere (solid angle over 4π) the light camera did not
    /// see and the environment was filled in ([`crate::lighting::mask`]);
    /// 0 for capture folders, whose maps are whole.
    pub environment_masked_fraction: f64,
    /// The part of it in latitude bands with no valid texel at all, filled
    /// by extrapolation from the nearest band that has some.
    pub environment_extrapolated_fraction: f64,
    pub world_from_camera: DMat4,
    /// As [`crate::recon::Frame::observed_region`]: `None` for capture
    /// folders, whose images are whole.
    pub observed_region: Option<rhocap_shared::codes::PixelRegion>,
}

impl fmt::Debug for LoadedFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LoadedFrame")
            .field("index", &self.index)
            .field("time_secs", &self.time_secs)
            .field(
                "observation",
                &format_args!("{}x{}", self.observation.width, self.observation.height),
            )
            .field(
                "environment",
                &format_args!("{}x{}", self.environment.width, self.environment.height),
            )
            .field(
                "environment_masked_fraction",
                &self.environment_masked_fraction,
            )
            .field(
                "environment_extrapolated_fraction",
                &self.environment_extrapolated_fraction,
            )
            .field("world_from_camera", &self.world_from_camera)
            .finish()
    }
}

/// Errors about a capture as a whole (or a misuse of [`CaptureWriter`]).
/// The message always names the file, and the field where there is one.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("{path}: not found (a capture folder must contain {CAPTURE_FILE})")]
    Missing { path: PathBuf },
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{path}: not valid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error(
        "{path}: version: {found} is newer than this reader supports (version {VERSION}); \
         update rhocap to read this capture"
    )]
    NewerVersion { path: PathBuf, found: String },
    /// A missing or invalid field; `field` is its JSON path, e.g. `observation_camera.fl_x`.
    #[error("{path}: {field}: {reason}")]
    Field {
        path: PathBuf,
        field: String,
        reason: String,
    },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error(transparent)]
    Image(#[from] ImageError),
}

/// A frame whose images could not be used. `path` is the offending file.
#[derive(Debug, thiserror::Error)]
#[error("frame {index} ({path}): {reason}")]
pub struct FrameError {
    pub index: usize,
    pub path: PathBuf,
    pub reason: String,
}

// ---------------------------------------------------------------------------
// Reading

/// Reads and checks `dir/capture.json`. Bad frame entries go to
/// [`Capture::rejected`]; only problems with the whole capture are errors.
pub fn read_capture(dir: &Path) -> Result<Capture, CaptureError> {
    let path = dir.join(CAPTURE_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            return Err(CaptureError::Missing { path });
        }
        Err(source) => return Err(CaptureError::Read { path, source }),
    };
    let root: Value = serde_json::from_str(&text).map_err(|source| CaptureError::Json {
        path: path.clone(),
        source,
    })?;
    let resolved_dir = dir.canonicalize().map_err(|source| CaptureError::Read {
        path: dir.to_owned(),
        source,
    })?;
    Parser {
        dir,
        resolved_dir: &resolved_dir,
        path: &path,
        warnings: Vec::new(),
    }
    .capture(&root)
}

struct Parser<'a> {
    dir: &'a Path,
    /// `dir` with every symbolic link resolved.
    resolved_dir: &'a Path,
    path: &'a Path,
    warnings: Vec<String>,
}

const TOP_KEYS: &[&str] = &[
    "format",
    "version",
    "mesh",
    "observation_camera",
    "environment",
    "frames",
    "ground_truth",
    EXTRA_KEY,
];
const CAMERA_KEYS: &[&str] = &[
    "camera_model",
    "w",
    "h",
    "fl_x",
    "fl_y",
    "cx",
    "cy",
    "k1",
    "k2",
    "k3",
    "k4",
    "p1",
    "p2",
];
const DISTORTION_KEYS: &[&str] = &["k1", "k2", "k3", "k4", "p1", "p2"];
const ENVIRONMENT_KEYS: &[&str] = &["image", "world_from_environment"];
const FRAME_KEYS: &[&str] = &[
    "time_secs",
    "observation",
    "environment",
    "transform_matrix",
];
const GROUND_TRUTH_KEYS: &[&str] = &["albedo"];

impl Parser<'_> {
    fn err(&self, field: impl Into<String>, reason: impl Into<String>) -> CaptureError {
        CaptureError::Field {
            path: self.path.to_owned(),
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// A path from capture.json joined to the folder, refused unless it
    /// stays inside it ([`confined`]).
    fn path(&self, value: &Value) -> Result<PathBuf, String> {
        confined(self.dir, self.resolved_dir, path_string(value)?)
    }

    /// Attaches `field` to a helper's bare reason.
    fn at<T>(&self, field: &str, r: Result<T, String>) -> Result<T, CaptureError> {
        r.map_err(|reason| self.err(field, reason))
    }

    fn warn_unknown(&mut self, obj: &Map<String, Value>, prefix: &str, known: &[&str]) {
        for key in obj.keys().filter(|k| !known.contains(&k.as_str())) {
            self.warnings.push(format!(
                "{CAPTURE_FILE}: {prefix}{key}: unknown key, ignored"
            ));
        }
    }

    fn capture(mut self, root: &Value) -> Result<Capture, CaptureError> {
        let top = root
            .as_object()
            .ok_or_else(|| self.err("(top level)", "expected a JSON object"))?;

        match top.get("format") {
            Some(Value::String(s)) if s == FORMAT => {}
            None => return Err(self.err("format", format!("missing (expected \"{FORMAT}\")"))),
            Some(other) => {
                return Err(self.err(
                    "format",
                    format!("expected \"{FORMAT}\", found {}", short(other)),
                ));
            }
        }
        match top.get("version") {
            None => return Err(self.err("version", format!("missing (expected {VERSION})"))),
            Some(v) if v.as_u64() == Some(VERSION) => {}
            Some(v) if v.as_f64().is_some_and(|x| x > VERSION as f64) => {
                return Err(CaptureError::NewerVersion {
                    path: self.path.to_owned(),
                    found: short(v),
                });
            }
            Some(v) => {
                return Err(self.err(
                    "version",
                    format!("expected the integer {VERSION}, found {}", short(v)),
                ));
            }
        }
        self.warn_unknown(top, "", TOP_KEYS);

        let mesh = required(top, "mesh").and_then(|v| self.path(v));
        let mesh_path = self.at("mesh", mesh)?;

        let observation_camera = self.camera(top.get("observation_camera"))?;

        let (default_environment, world_from_environment) =
            self.environment(top.get("environment"))?;

        let frames_value = self.at("frames", required(top, "frames"))?;
        let frames_array = frames_value
            .as_array()
            .ok_or_else(|| self.err("frames", "expected an array of frame objects"))?;
        let mut frames: Vec<FrameEntry> = Vec::with_capacity(frames_array.len());
        let mut rejected = Vec::new();
        // Unknown frame keys, aggregated: key → (first frame, count).
        let mut unknown: BTreeMap<String, (usize, usize)> = BTreeMap::new();
        for (index, value) in frames_array.iter().enumerate() {
            let entry = self
                .frame(index, value, default_environment.as_deref(), &mut unknown)
                .and_then(|entry| match frames.last() {
                    Some(prev) if entry.time_secs < prev.time_secs => Err(format!(
                        "{CAPTURE_FILE}: frames[{index}].time_secs: {} is earlier than {} \
                         of frames[{}] (time must not go backwards)",
                        entry.time_secs, prev.time_secs, prev.index
                    )),
                    _ => Ok(entry),
                });
            match entry {
                Ok(entry) => frames.push(entry),
                Err(reason) => rejected.push(FrameRejection { index, reason }),
            }
        }
        for (key, (first, count)) in unknown {
            self.warnings.push(format!(
                "{CAPTURE_FILE}: frames[{first}].{key}: unknown key, ignored ({count} frame{})",
                if count == 1 { "" } else { "s" }
            ));
        }

        let ground_truth_albedo = match top.get("ground_truth") {
            None => None,
            Some(v) => {
                let obj = v
                    .as_object()
                    .ok_or_else(|| self.err("ground_truth", "expected an object"))?;
                self.warn_unknown(obj, "ground_truth.", GROUND_TRUTH_KEYS);
                match obj.get("albedo") {
                    None => None,
                    Some(v) => Some(self.at("ground_truth.albedo", self.path(v))?),
                }
            }
        };

        let extra = match top.get(EXTRA_KEY) {
            None => Map::new(),
            Some(Value::Object(m)) => m.clone(),
            Some(_) => {
                self.warnings.push(format!(
                    "{CAPTURE_FILE}: {EXTRA_KEY}: not an object, ignored"
                ));
                Map::new()
            }
        };

        Ok(Capture {
            dir: self.dir.to_owned(),
            mesh_path,
            observation_camera,
            world_from_environment,
            frames,
            rejected,
            ground_truth_albedo,
            warnings: self.warnings,
            extra,
        })
    }

    fn camera(&mut self, value: Option<&Value>) -> Result<Calibration, CaptureError> {
        const F: &str = "observation_camera";
        let value = value.ok_or_else(|| self.err(F, "missing"))?;
        let obj = value
            .as_object()
            .ok_or_else(|| self.err(F, "expected an object"))?;
        let model_name = match obj.get("camera_model") {
            Some(Value::String(s)) => s.as_str(),
            None => {
                return Err(self.err(
                    "observation_camera.camera_model",
                    "missing (expected \"PINHOLE\", \"OPENCV\" or \"OPENCV_FISHEYE\")",
                ));
            }
            Some(other) => {
                return Err(self.err(
                    "observation_camera.camera_model",
                    format!("expected a string, found {}", short(other)),
                ));
            }
        };
        let req = |p: &Self, key: &str| -> Result<f64, CaptureError> {
            p.at(
                &format!("{F}.{key}"),
                required(obj, key).and_then(finite_number),
            )
        };
        let opt = |p: &Self, key: &str| -> Result<f64, CaptureError> {
            match obj.get(key) {
                None => Ok(0.0),
                Some(v) => p.at(&format!("{F}.{key}"), finite_number(v)),
            }
        };
        let (model, used): (CameraModel, &[&str]) = match model_name {
            "PINHOLE" => (CameraModel::Pinhole, &[]),
            "OPENCV" => (
                CameraModel::OpenCv {
                    k1: opt(self, "k1")?,
                    k2: opt(self, "k2")?,
                    p1: opt(self, "p1")?,
                    p2: opt(self, "p2")?,
                },
                &["k1", "k2", "p1", "p2"],
            ),
            "OPENCV_FISHEYE" => (
                CameraModel::OpenCvFisheye {
                    k1: opt(self, "k1")?,
                    k2: opt(self, "k2")?,
                    k3: opt(self, "k3")?,
                    k4: opt(self, "k4")?,
                },
                &["k1", "k2", "k3", "k4"],
            ),
            other => {
                return Err(self.err(
                    "observation_camera.camera_model",
                    format!(
                        "unsupported model {other:?} (expected \"PINHOLE\", \"OPENCV\" or \
                         \"OPENCV_FISHEYE\")"
                    ),
                ));
            }
        };
        let width = self.at(
            "observation_camera.w",
            required(obj, "w").and_then(dimension),
        )?;
        let height = self.at(
            "observation_camera.h",
            required(obj, "h").and_then(dimension),
        )?;
        let fl_x = req(self, "fl_x")?;
        let fl_y = req(self, "fl_y")?;
        let cx = req(self, "cx")?;
        let cy = req(self, "cy")?;
        for &key in DISTORTION_KEYS.iter().filter(|k| !used.contains(k)) {
            if let Some(v) = obj.get(key) {
                let x = opt(self, key)?;
                if x != 0.0 {
                    self.warnings.push(format!(
                        "{CAPTURE_FILE}: {F}.{key}: {} is not a coefficient of {model_name}, ignored",
                        short(v)
                    ));
                }
            }
        }
        self.warn_unknown(obj, "observation_camera.", CAMERA_KEYS);
        let calibration = Calibration {
            model,
            width,
            height,
            fl_x,
            fl_y,
            cx,
            cy,
        };
        calibration
            .validate()
            .map_err(|e| self.err(F, e.to_string()))?;
        Ok(calibration)
    }

    fn environment(
        &mut self,
        value: Option<&Value>,
    ) -> Result<(Option<PathBuf>, DMat3), CaptureError> {
        let Some(value) = value else {
            return Ok((None, DMat3::IDENTITY));
        };
        let obj = value
            .as_object()
            .ok_or_else(|| self.err("environment", "expected an object"))?;
        self.warn_unknown(obj, "environment.", ENVIRONMENT_KEYS);
        let image = match obj.get("image") {
            None => None,
            Some(v) => Some(self.at("environment.image", self.path(v))?),
        };
        let rotation = match obj.get("world_from_environment") {
            None => DMat3::IDENTITY,
            Some(v) => self.at(
                "environment.world_from_environment",
                matrix_rows(v).and_then(|rows| rotation_from_rows(&rows)),
            )?,
        };
        Ok((image, rotation))
    }

    /// One frame entry; the error is the complete rejection reason.
    fn frame(
        &self,
        index: usize,
        value: &Value,
        default_environment: Option<&Path>,
        unknown: &mut BTreeMap<String, (usize, usize)>,
    ) -> Result<FrameEntry, String> {
        let at =
            |key: &str, reason: String| format!("{CAPTURE_FILE}: frames[{index}].{key}: {reason}");
        let obj = value.as_object().ok_or_else(|| {
            format!(
                "{CAPTURE_FILE}: frames[{index}]: expected an object, found {}",
                short(value)
            )
        })?;
        for key in obj.keys().filter(|k| !FRAME_KEYS.contains(&k.as_str())) {
            unknown.entry(key.clone()).or_insert((index, 0)).1 += 1;
        }
        let time_secs = required(obj, "time_secs")
            .and_then(finite_number)
            .map_err(|r| at("time_secs", r))?;
        let observation = match obj.get("observation") {
            None if obj.contains_key("file_path") => Err(
                "missing (found nerfstudio's file_path; a capture names its image in observation)"
                    .to_owned(),
            ),
            v => v
                .ok_or_else(|| "missing".to_owned())
                .and_then(|v| self.path(v)),
        }
        .map_err(|r| at("observation", r))?;
        let environment = match obj.get("environment") {
            Some(v) => self.path(v).map_err(|r| at("environment", r))?,
            None => default_environment.map(Path::to_owned).ok_or_else(|| {
                at(
                    "environment",
                    "missing, and the capture has no environment.image default".to_owned(),
                )
            })?,
        };
        let rows = required(obj, "transform_matrix")
            .and_then(matrix_rows)
            .map_err(|r| at("transform_matrix", r))?;
        check_world_from_camera_rows(&rows).map_err(|e| at("transform_matrix", e.to_string()))?;
        Ok(FrameEntry {
            index,
            time_secs,
            observation,
            environment,
            world_from_camera: mat4_from_rows(rows),
        })
    }
}

/// A JSON value, shortened for messages.
fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 40 {
        format!("{}...", s.chars().take(37).collect::<String>())
    } else {
        s
    }
}

fn required<'v>(obj: &'v Map<String, Value>, key: &str) -> Result<&'v Value, String> {
    obj.get(key).ok_or_else(|| "missing".to_owned())
}

fn finite_number(v: &Value) -> Result<f64, String> {
    v.as_f64()
        .filter(|x| x.is_finite())
        .ok_or_else(|| format!("expected a finite number, found {}", short(v)))
}

fn dimension(v: &Value) -> Result<u32, String> {
    let x = v.as_u64().or_else(|| {
        v.as_f64()
            .filter(|x| x.fract() == 0.0 && *x >= 0.0 && *x <= u32::MAX as f64)
            .map(|x| x as u64)
    });
    match x {
        Some(n) if n > 0 && n <= u64::from(u32::MAX) => Ok(n as u32),
        _ => Err(format!("expected a positive integer, found {}", short(v))),
    }
}

/// `rel` (a path from capture.json) joined to the capture folder `dir`, or
/// why it is refused: it must be relative, must not climb out of the folder
/// with `..`, and the part of it that exists must resolve, symbolic links
/// followed, inside the folder (`resolved_dir` is `dir` resolved). So
/// `/dev/zero`, `/etc/shadow`, `../x` and `mesh.obj -> /dev/zero` are
/// refused; a file that does not exist yet is not (reading it fails later,
/// naming it).
fn confined(dir: &Path, resolved_dir: &Path, rel: &str) -> Result<PathBuf, String> {
    let relative = Path::new(rel);
    let mut depth = 0usize;
    for component in relative.components() {
        match component {
            Component::Prefix(_) | Component::RootDir => {
                return Err(format!(
                    "{rel:?} is an absolute path (paths are relative to the capture folder)"
                ));
            }
            Component::ParentDir if depth == 0 => {
                return Err(format!("{rel:?} leaves the capture folder"));
            }
            Component::ParentDir => depth -= 1,
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
        }
    }
    let joined = dir.join(relative);
    // The deepest part of the path that exists (a dangling link counts).
    let mut existing = joined.as_path();
    while existing.symlink_metadata().is_err() {
        match existing.parent() {
            Some(parent) => existing = parent,
            None => break,
        }
    }
    let resolved = existing
        .canonicalize()
        .map_err(|e| format!("{rel:?}: cannot resolve {}: {e}", existing.display()))?;
    if !resolved.starts_with(resolved_dir) {
        return Err(format!(
            "{rel:?} resolves to {}, outside the capture folder",
            resolved.display()
        ));
    }
    Ok(joined)
}

/// A non-empty relative-path string.
fn path_string(v: &Value) -> Result<&str, String> {
    match v.as_str() {
        Some(s) if !s.is_empty() => Ok(s),
        Some(_) => Err("empty path".to_owned()),
        None => Err(format!("expected a path string, found {}", short(v))),
    }
}

fn matrix_rows(v: &Value) -> Result<[[f64; 4]; 4], String> {
    let bad = || format!("expected 4 rows of 4 finite numbers, found {}", short(v));
    let rows = v.as_array().filter(|r| r.len() == 4).ok_or_else(bad)?;
    let mut out = [[0.0; 4]; 4];
    for (r, row) in rows.iter().enumerate() {
        let row = row.as_array().filter(|c| c.len() == 4).ok_or_else(bad)?;
        for (c, x) in row.iter().enumerate() {
            out[r][c] = x.as_f64().filter(|x| x.is_finite()).ok_or_else(bad)?;
        }
    }
    Ok(out)
}

fn check_last_row(rows: &[[f64; 4]; 4]) -> Result<(), String> {
    let expected = [0.0, 0.0, 0.0, 1.0];
    if rows[3]
        .iter()
        .zip(expected)
        .any(|(x, e)| (x - e).abs() > LAST_ROW_TOLERANCE)
    {
        return Err(format!(
            "last row must be [0, 0, 0, 1], found {:?}",
            rows[3]
        ));
    }
    Ok(())
}

fn upper_left(rows: &[[f64; 4]; 4]) -> DMat3 {
    DMat3::from_mat4(mat4_from_rows(*rows))
}

/// `world_from_environment`: a pure rotation as a 4×4.
fn rotation_from_rows(rows: &[[f64; 4]; 4]) -> Result<DMat3, String> {
    check_last_row(rows)?;
    if (0..3).any(|r| rows[r][3].abs() > LAST_ROW_TOLERANCE) {
        return Err(format!(
            "must be a rotation, but has translation [{}, {}, {}]",
            rows[0][3], rows[1][3], rows[2][3]
        ));
    }
    check_rotation(&upper_left(rows))
}

fn check_rotation(m: &DMat3) -> Result<DMat3, String> {
    let deviation = rotation_deviation(m);
    if deviation.is_nan() || deviation > ENVIRONMENT_ROTATION_TOLERANCE {
        return Err(format!(
            "not a rotation (orthonormal, det +1; deviation {deviation:.2e} > \
             {ENVIRONMENT_ROTATION_TOLERANCE:e})"
        ));
    }
    Ok(*m)
}

// ---------------------------------------------------------------------------
// Loading frames

impl Capture {
    /// Loads one frame's images and checks them: the files exist and are
    /// EXRs, the observation is the camera's `w`×`h`, the environment is
    /// equirectangular (W = 2H), no pixel is NaN, infinite or negative.
    /// Environment images are shared through `cache` (keyed by path).
    pub fn load_frame(
        &self,
        entry: &FrameEntry,
        cache: &mut EnvCache,
    ) -> Result<LoadedFrame, FrameError> {
        let error = |path: &Path, reason: String| FrameError {
            index: entry.index,
            path: path.to_owned(),
            reason,
        };
        let observation = read_checked(&entry.observation, |width, height| {
            let (w, h) = (
                self.observation_camera.width,
                self.observation_camera.height,
            );
            if (width, height) != (w, h) {
                return Err(format!(
                    "image is {width}x{height}, but observation_camera is {w}x{h}"
                ));
            }
            Ok(())
        })
        .map_err(|r| {
            error(
                &entry.observation,
                format!("frames[{}].observation: {r}", entry.index),
            )
        })?;
        let environment = cache
            .get_or_load(&entry.environment)
            .map_err(|r| error(&entry.environment, format!("environment: {r}")))?;
        Ok(LoadedFrame {
            index: entry.index,
            time_secs: entry.time_secs,
            observation,
            environment,
            environment_masked_fraction: 0.0,
            environment_extrapolated_fraction: 0.0,
            world_from_camera: entry.world_from_camera,
            observed_region: None,
        })
    }
}

/// Reads an RGB EXR, runs `check` on the size its header declares (before
/// any pixel is allocated or read), then checks its pixels.
fn read_checked(
    path: &Path,
    check: impl FnOnce(u32, u32) -> Result<(), String>,
) -> Result<RgbImage, String> {
    if !path.is_file() {
        return Err("file not found".to_owned());
    }
    let image = RgbImage::read_exr_checked(path, check).map_err(|e| match e {
        ImageError::Read { source, .. } => format!("cannot read EXR: {source}"),
        ImageError::Size { reason, .. } => reason,
        other => other.to_string(),
    })?;
    check_pixels(&image)?;
    Ok(image)
}

fn check_pixels(image: &RgbImage) -> Result<(), String> {
    match image.first_invalid_pixel() {
        None => Ok(()),
        Some((col, row, value)) => Err(format!(
            "pixel (col {col}, row {row}) has value {value} (pixels must be finite and >= 0)"
        )),
    }
}

fn check_equirectangular(width: u32, height: u32) -> Result<(), String> {
    if u64::from(width) != 2 * u64::from(height) {
        return Err(format!(
            "image is {width}x{height}, but an equirectangular environment must have W = 2H"
        ));
    }
    Ok(())
}

/// Recently loaded environment images by path (including failures, so a bad
/// capture-wide environment is read once, not once per frame).
pub struct EnvCache {
    capacity: usize,
    /// Least recently used first.
    entries: Vec<(PathBuf, Result<Arc<RgbImage>, String>)>,
}

impl Default for EnvCache {
    fn default() -> Self {
        Self::with_capacity(ENV_CACHE_DEFAULT_LEN)
    }
}

impl fmt::Debug for EnvCache {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EnvCache")
            .field("capacity", &self.capacity)
            .field(
                "paths",
                &self.entries.iter().map(|(p, _)| p).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl EnvCache {
    /// A cache keeping at most `capacity` (at least 1) images.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            entries: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn clear(&mut self) {
        self.entries.clear();
    }

    fn get_or_load(&mut self, path: &Path) -> Result<Arc<RgbImage>, String> {
        if let Some(pos) = self.entries.iter().position(|(p, _)| p == path) {
            let entry = self.entries.remove(pos);
            let result = entry.1.clone();
            self.entries.push(entry);
            return result;
        }
        let result = read_checked(path, check_equirectangular).map(Arc::new);
        if self.entries.len() >= self.capacity {
            drop(self.entries.remove(0));
        }
        self.entries.push((path.to_owned(), result.clone()));
        result
    }
}

// ---------------------------------------------------------------------------
// Writing

/// Writes a capture folder frame by frame; [`CaptureWriter::finish`] writes
/// `capture.json`. Inputs are checked as the reader would check them, so a
/// finished folder reads back without rejections.
#[derive(Debug)]
pub struct CaptureWriter {
    dir: PathBuf,
    mesh: String,
    camera: Calibration,
    world_from_environment: DMat3,
    frames: Vec<WrittenFrame>,
    default_environment: Option<String>,
    ground_truth_albedo: Option<String>,
    extra: Map<String, Value>,
}

#[derive(Debug)]
struct WrittenFrame {
    time_secs: f64,
    observation: String,
    environment: Option<String>,
    transform_matrix: [[f64; 4]; 4],
}

#[derive(Serialize)]
struct CameraJson {
    camera_model: &'static str,
    w: u32,
    h: u32,
    fl_x: f64,
    fl_y: f64,
    cx: f64,
    cy: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    k1: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    k2: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    k3: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    k4: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    p1: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    p2: Option<f64>,
}

impl CameraJson {
    fn new(c: &Calibration) -> Self {
        let mut out = Self {
            camera_model: "PINHOLE",
            w: c.width,
            h: c.height,
            fl_x: c.fl_x,
            fl_y: c.fl_y,
            cx: c.cx,
            cy: c.cy,
            k1: None,
            k2: None,
            k3: None,
            k4: None,
            p1: None,
            p2: None,
        };
        match c.model {
            CameraModel::Pinhole => {}
            CameraModel::OpenCv { k1, k2, p1, p2 } => {
                out.camera_model = "OPENCV";
                (out.k1, out.k2, out.p1, out.p2) = (Some(k1), Some(k2), Some(p1), Some(p2));
            }
            CameraModel::OpenCvFisheye { k1, k2, k3, k4 } => {
                out.camera_model = "OPENCV_FISHEYE";
                (out.k1, out.k2, out.k3, out.k4) = (Some(k1), Some(k2), Some(k3), Some(k4));
            }
        }
        out
    }
}

#[derive(Serialize)]
struct EnvironmentJson<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    image: Option<&'a str>,
    world_from_environment: [[f64; 4]; 4],
}

#[derive(Serialize)]
struct FrameJson<'a> {
    time_secs: f64,
    observation: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    environment: Option<&'a str>,
    transform_matrix: [[f64; 4]; 4],
}

#[derive(Serialize)]
struct GroundTruthJson<'a> {
    albedo: &'a str,
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> CaptureError + '_ {
    move |source| CaptureError::Write {
        path: path.to_owned(),
        source,
    }
}

fn to_json<T: Serialize>(value: &T) -> String {
    // Serialising plain structs of finite numbers and strings cannot fail.
    serde_json::to_string(value).expect("capture.json serialisation")
}

impl CaptureWriter {
    /// Creates `dir` and its `obs/`, `env/` and `truth/` folders. The mesh
    /// is recorded as `mesh_file_name` (relative to `dir`); the caller writes
    /// the mesh file itself.
    pub fn create(
        dir: &Path,
        mesh_file_name: &str,
        observation_camera: &Calibration,
        world_from_environment: DMat3,
    ) -> Result<Self, CaptureError> {
        let json = dir.join(CAPTURE_FILE);
        let field_err = |field: &str, reason: String| CaptureError::Field {
            path: json.clone(),
            field: field.to_owned(),
            reason,
        };
        if mesh_file_name.is_empty() {
            return Err(field_err("mesh", "empty path".to_owned()));
        }
        observation_camera
            .validate()
            .map_err(|e| field_err("observation_camera", e.to_string()))?;
        check_rotation(&world_from_environment)
            .map_err(|r| field_err("environment.world_from_environment", r))?;
        for sub in ["obs", "env", "truth"] {
            let p = dir.join(sub);
            std::fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
        let resolved_dir = dir.canonicalize().map_err(io_err(dir))?;
        confined(dir, &resolved_dir, mesh_file_name).map_err(|r| field_err("mesh", r))?;
        Ok(Self {
            dir: dir.to_owned(),
            mesh: mesh_file_name.to_owned(),
            camera: *observation_camera,
            world_from_environment,
            frames: Vec::new(),
            default_environment: None,
            ground_truth_albedo: None,
            extra: Map::new(),
        })
    }

    fn field_err(&self, field: String, reason: String) -> CaptureError {
        CaptureError::Field {
            path: self.dir.join(CAPTURE_FILE),
            field,
            reason,
        }
    }

    /// Writes `obs/NNNN.exr` and, when given, `env/NNNN.exr` (else the frame
    /// uses the default environment, see [`Self::set_default_environment`]),
    /// and records the frame. Checks what the reader checks: time not going
    /// backwards, a rigid finite pose, image sizes, finite non-negative pixels.
    pub fn add_frame(
        &mut self,
        time_secs: f64,
        observation: &RgbImage,
        environment: Option<&RgbImage>,
        world_from_camera: &DMat4,
    ) -> Result<(), CaptureError> {
        let index = self.frames.len();
        let field = |key: &str| format!("frames[{index}].{key}");
        if !time_secs.is_finite() {
            return Err(self.field_err(field("time_secs"), format!("{time_secs} is not finite")));
        }
        if let Some(prev) = self.frames.last()
            && time_secs < prev.time_secs
        {
            return Err(self.field_err(
                field("time_secs"),
                format!(
                    "{time_secs} is earlier than {} of frames[{}] (time must not go backwards)",
                    prev.time_secs,
                    index - 1
                ),
            ));
        }
        let rows = rows_from_mat4(world_from_camera);
        if rows.iter().flatten().any(|x| !x.is_finite()) {
            return Err(self.field_err(
                field("transform_matrix"),
                "contains a non-finite number".to_owned(),
            ));
        }
        check_world_from_camera_rows(&rows)
            .map_err(|e| self.field_err(field("transform_matrix"), e.to_string()))?;
        let (w, h) = (self.camera.width, self.camera.height);
        if (observation.width, observation.height) != (w, h) {
            return Err(self.field_err(
                field("observation"),
                format!(
                    "image is {}x{}, but observation_camera is {w}x{h}",
                    observation.width, observation.height
                ),
            ));
        }
        check_pixels(observation).map_err(|r| self.field_err(field("observation"), r))?;
        if let Some(env) = environment {
            check_equirectangular(env.width, env.height)
                .and_then(|()| check_pixels(env))
                .map_err(|r| self.field_err(field("environment"), r))?;
        }

        let obs_rel = format!("obs/{index:04}.exr");
        observation.write_exr(&self.dir.join(&obs_rel))?;
        let env_rel = match environment {
            Some(env) => {
                let rel = format!("env/{index:04}.exr");
                env.write_exr(&self.dir.join(&rel))?;
                Some(rel)
            }
            None => None,
        };
        self.frames.push(WrittenFrame {
            time_secs,
            observation: obs_rel,
            environment: env_rel,
            transform_matrix: rows,
        });
        Ok(())
    }

    /// Writes `env/default.exr` and records it as `environment.image`.
    pub fn set_default_environment(&mut self, environment: &RgbImage) -> Result<(), CaptureError> {
        check_equirectangular(environment.width, environment.height)
            .and_then(|()| check_pixels(environment))
            .map_err(|r| self.field_err("environment.image".to_owned(), r))?;
        let rel = "env/default.exr";
        environment.write_exr(&self.dir.join(rel))?;
        self.default_environment = Some(rel.to_owned());
        Ok(())
    }

    /// Writes `truth/albedo.exr` and records it as `ground_truth.albedo`.
    pub fn set_ground_truth_albedo(&mut self, albedo: &RgbaImage) -> Result<(), CaptureError> {
        let rel = "truth/albedo.exr";
        albedo.write_exr(&self.dir.join(rel))?;
        self.ground_truth_albedo = Some(rel.to_owned());
        Ok(())
    }

    /// Stores `value` under `key` in the top-level `"rhocap_synth"` object
    /// (read back as [`Capture::extra`]).
    pub fn set_extra(&mut self, key: &str, value: Value) {
        self.extra.insert(key.to_owned(), value);
    }

    /// Writes `capture.json` (via a temporary file and a rename) and returns
    /// its path. Fails if a frame has no environment and no default was set.
    pub fn finish(self) -> Result<PathBuf, CaptureError> {
        if self.default_environment.is_none()
            && let Some(i) = self.frames.iter().position(|f| f.environment.is_none())
        {
            return Err(self.field_err(
                format!("frames[{i}].environment"),
                "no per-frame environment and no default (call set_default_environment)".to_owned(),
            ));
        }
        let mut s = String::new();
        s.push_str("{\n");
        s.push_str(&format!("  \"format\": {},\n", to_json(&FORMAT)));
        s.push_str(&format!("  \"version\": {VERSION},\n"));
        s.push_str(&format!("  \"mesh\": {},\n", to_json(&self.mesh)));
        s.push_str(&format!(
            "  \"observation_camera\": {},\n",
            to_json(&CameraJson::new(&self.camera))
        ));
        s.push_str(&format!(
            "  \"environment\": {},\n",
            to_json(&EnvironmentJson {
                image: self.default_environment.as_deref(),
                world_from_environment: rows_from_mat4(&DMat4::from_mat3(
                    self.world_from_environment
                )),
            })
        ));
        if self.frames.is_empty() {
            s.push_str("  \"frames\": []");
        } else {
            s.push_str("  \"frames\": [\n");
            for (i, f) in self.frames.iter().enumerate() {
                let sep = if i + 1 == self.frames.len() { "" } else { "," };
                s.push_str(&format!(
                    "    {}{sep}\n",
                    to_json(&FrameJson {
                        time_secs: f.time_secs,
                        observation: &f.observation,
                        environment: f.environment.as_deref(),
                        transform_matrix: f.transform_matrix,
                    })
                ));
            }
            s.push_str("  ]");
        }
        if let Some(albedo) = &self.ground_truth_albedo {
            s.push_str(&format!(
                ",\n  \"ground_truth\": {}",
                to_json(&GroundTruthJson { albedo })
            ));
        }
        if !self.extra.is_empty() {
            s.push_str(&format!(
                ",\n  \"{EXTRA_KEY}\": {}",
                to_json(&Value::Object(self.extra.clone()))
            ));
        }
        s.push_str("\n}\n");

        let path = self.dir.join(CAPTURE_FILE);
        let tmp = self.dir.join(format!("{CAPTURE_FILE}.tmp"));
        std::fs::write(&tmp, s).map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
        Ok(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DQuat, DVec3};

    /// A 4×3 pinhole camera, as JSON.
    const CAM: &str =
        r#"{"camera_model":"PINHOLE","w":4,"h":3,"fl_x":4.0,"fl_y":4.0,"cx":2.0,"cy":1.5}"#;
    /// The usual top-level keys.
    const HEAD: &str =
        r#""format":"rhocap-capture","version":1,"mesh":"mesh.obj","observation_camera":$CAM"#;
    /// A camera at z = 2.
    const M: &str = "[[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]]";

    /// Writes the fixture images every case may name:
    /// `obs/0000..0002.exr` (4×3, valid), `obs/small.exr` (2×2), `obs/nan.exr`
    /// (NaN at col 2, row 1), `obs/neg.exr` (−0.25 at col 1, row 2),
    /// `obs/garbage.exr` (not an EXR), `env/0000.exr` (8×4), `env/wide.exr` (6×4).
    fn write_fixtures(dir: &Path) {
        std::fs::create_dir_all(dir.join("obs")).unwrap();
        std::fs::create_dir_all(dir.join("env")).unwrap();
        let obs = |c: u32, r: u32| [c as f32 * 0.25, r as f32 * 0.5, 1.0];
        for i in 0..3 {
            RgbImage::from_fn(4, 3, obs)
                .write_exr(&dir.join(format!("obs/{i:04}.exr")))
                .unwrap();
        }
        RgbImage::new(2, 2)
            .write_exr(&dir.join("obs/small.exr"))
            .unwrap();
        let mut nan = RgbImage::from_fn(4, 3, obs);
        nan.pixels[4 + 2][1] = f32::NAN;
        nan.write_exr(&dir.join("obs/nan.exr")).unwrap();
        let mut neg = RgbImage::from_fn(4, 3, obs);
        neg.pixels[2 * 4 + 1][0] = -0.25;
        neg.write_exr(&dir.join("obs/neg.exr")).unwrap();
        std::fs::write(dir.join("obs/garbage.exr"), "not an exr").unwrap();
        RgbImage::from_fn(8, 4, |c, r| [c as f32, r as f32, 2.0])
            .write_exr(&dir.join("env/0000.exr"))
            .unwrap();
        RgbImage::new(6, 4)
            .write_exr(&dir.join("env/wide.exr"))
            .unwrap();
    }

    /// Writes `json` (with `$HEAD`, `$CAM` and `$M` expanded; nothing at all
    /// when empty) as capture.json next to the fixtures, reads it, loads every
    /// accepted frame, and compares a text rendering of the outcome (the
    /// folder shown as `$DIR`) with `expect`.
    fn check(json: &str, expect: &str) {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        write_fixtures(dir);
        if !json.is_empty() {
            let json = json
                .replace("$HEAD", HEAD)
                .replace("$CAM", CAM)
                .replace("$M", M);
            std::fs::write(dir.join(CAPTURE_FILE), json).unwrap();
        }
        let mut out = String::new();
        match read_capture(dir) {
            Err(e) => out.push_str(&format!("error: {e}\n")),
            Ok(capture) => {
                let mut cache = EnvCache::default();
                for entry in &capture.frames {
                    match capture.load_frame(entry, &mut cache) {
                        Ok(f) => out.push_str(&format!(
                            "frame {} t={} at {}: ok\n",
                            f.index,
                            f.time_secs,
                            f.world_from_camera.transform_point3(DVec3::ZERO)
                        )),
                        Err(e) => out.push_str(&format!("load error: {e}\n")),
                    }
                }
                for r in &capture.rejected {
                    out.push_str(&format!("rejected {}: {}\n", r.index, r.reason));
                }
                for w in &capture.warnings {
                    out.push_str(&format!("warning: {w}\n"));
                }
            }
        }
        let out = out.replace(&dir.display().to_string(), "$DIR");
        let expect = expect
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect::<Vec<_>>()
            .join("\n");
        assert_eq!(out.trim(), expect, "\nactual:\n{out}");
    }

    #[test]
    fn good_capture_with_default_environment() {
        check(
            r#"{$HEAD, "environment": {"image": "env/0000.exr"},
                "frames": [
                  {"time_secs": 0.0, "observation": "obs/0000.exr", "transform_matrix": $M},
                  {"time_secs": 0.5, "observation": "obs/0001.exr", "transform_matrix": $M},
                  {"time_secs": 0.5, "observation": "obs/0002.exr", "environment": "env/0000.exr",
                   "transform_matrix": [[0,0,1,3],[0,1,0,0],[-1,0,0,0],[0,0,0,1]]}
                ]}"#,
            "
            frame 0 t=0 at [0, 0, 2]: ok
            frame 1 t=0.5 at [0, 0, 2]: ok
            frame 2 t=0.5 at [3, 0, 0]: ok
            ",
        );
    }

    #[test]
    fn whole_capture_errors_name_file_and_field() {
        check(
            "",
            "error: $DIR/capture.json: not found (a capture folder must contain capture.json)",
        );
        check(
            "{",
            "error: $DIR/capture.json: not valid JSON: EOF while parsing an object at line 1 column 1",
        );
        check(
            r#"[1, 2]"#,
            "error: $DIR/capture.json: (top level): expected a JSON object",
        );
        check(
            r#"{"format":"nerfstudio","version":1}"#,
            r#"error: $DIR/capture.json: format: expected "rhocap-capture", found "nerfstudio""#,
        );
        check(
            r#"{"version":1}"#,
            r#"error: $DIR/capture.json: format: missing (expected "rhocap-capture")"#,
        );
        check(
            r#"{"format":"rhocap-capture","version":2,"mesh":"m.obj"}"#,
            "error: $DIR/capture.json: version: 2 is newer than this reader supports (version 1); \
             update rhocap to read this capture",
        );
        check(
            r#"{"format":"rhocap-capture","version":"1"}"#,
            r#"error: $DIR/capture.json: version: expected the integer 1, found "1""#,
        );
        check(
            r#"{"format":"rhocap-capture","version":1,"observation_camera":$CAM,"frames":[]}"#,
            "error: $DIR/capture.json: mesh: missing",
        );
        check(
            r#"{"format":"rhocap-capture","version":1,"mesh":"mesh.obj","frames":[]}"#,
            "error: $DIR/capture.json: observation_camera: missing",
        );
        check(
            r#"{"format":"rhocap-capture","version":1,"mesh":"mesh.obj","frames":[],
                "observation_camera":{"camera_model":"PINHOLE","w":4,"h":3,"fl_y":4,"cx":2,"cy":1.5}}"#,
            "error: $DIR/capture.json: observation_camera.fl_x: missing",
        );
        check(
            r#"{"format":"rhocap-capture","version":1,"mesh":"mesh.obj","frames":[],
                "observation_camera":{"camera_model":"PINHOLE","w":4.5,"h":3,"fl_x":4,"fl_y":4,"cx":2,"cy":1.5}}"#,
            "error: $DIR/capture.json: observation_camera.w: expected a positive integer, found 4.5",
        );
        check(
            r#"{"format":"rhocap-capture","version":1,"mesh":"mesh.obj","frames":[],
                "observation_camera":{"camera_model":"PINHOLE","w":4,"h":3,"fl_x":-4,"fl_y":4,"cx":2,"cy":1.5}}"#,
            "error: $DIR/capture.json: observation_camera: focal lengths must be positive and \
             finite (fl_x = -4, fl_y = 4)",
        );
        check(
            r#"{"format":"rhocap-capture","version":1,"mesh":"mesh.obj","frames":[],
                "observation_camera":{"camera_model":"EQUIRECTANGULAR","w":4,"h":3,"fl_x":4,"fl_y":4,"cx":2,"cy":1.5}}"#,
            r#"error: $DIR/capture.json: observation_camera.camera_model: unsupported model "EQUIRECTANGULAR" (expected "PINHOLE", "OPENCV" or "OPENCV_FISHEYE")"#,
        );
        check(r#"{$HEAD}"#, "error: $DIR/capture.json: frames: missing");
        check(
            r#"{$HEAD, "frames": [], "environment": {"image": "env/0000.exr",
                "world_from_environment": [[2,0,0,0],[0,2,0,0],[0,0,2,0],[0,0,0,1]]}}"#,
            "error: $DIR/capture.json: environment.world_from_environment: not a rotation \
             (orthonormal, det +1; deviation 7.00e0 > 1e-6)",
        );
        check(
            r#"{$HEAD, "frames": [], "environment": {"image": "env/0000.exr",
                "world_from_environment": [[-1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}"#,
            "error: $DIR/capture.json: environment.world_from_environment: not a rotation \
             (orthonormal, det +1; deviation 2.00e0 > 1e-6)",
        );
        check(
            r#"{$HEAD, "frames": [], "environment": {"image": "env/0000.exr",
                "world_from_environment": [[1,0,0,5],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}"#,
            "error: $DIR/capture.json: environment.world_from_environment: must be a rotation, \
             but has translation [5, 0, 0]",
        );
    }

    #[test]
    fn bad_frame_entries_are_rejected_and_the_rest_kept() {
        check(
            r#"{$HEAD, "environment": {"image": "env/0000.exr"},
                "frames": [
                  {"time_secs": 0.0, "observation": "obs/0000.exr", "transform_matrix": $M},
                  {"time_secs": 0.1, "observation": "obs/0001.exr",
                   "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,2]]},
                  {"time_secs": 0.2, "observation": "obs/0002.exr", "transform_matrix": $M},
                  {"time_secs": 0.1, "observation": "obs/0000.exr", "transform_matrix": $M},
                  {"time_secs": 0.3, "transform_matrix": $M},
                  {"time_secs": 0.3, "file_path": "images/0.png", "transform_matrix": $M},
                  {"observation": "obs/0000.exr", "transform_matrix": $M},
                  {"time_secs": "soon", "observation": "obs/0000.exr", "transform_matrix": $M},
                  {"time_secs": 0.4, "observation": "obs/0000.exr",
                   "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,1,1]]},
                  {"time_secs": 0.4, "observation": "obs/0000.exr",
                   "transform_matrix": [[2,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]]},
                  {"time_secs": 0.4, "observation": "obs/0000.exr",
                   "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,"x"],[0,0,0,1]]},
                  {"time_secs": 0.4, "observation": 7, "transform_matrix": $M},
                  [1, 2, 3]
                ]}"#,
            r#"
            frame 0 t=0 at [0, 0, 2]: ok
            frame 2 t=0.2 at [0, 0, 2]: ok
            rejected 1: capture.json: frames[1].transform_matrix: expected 4 rows of 4 finite numbers, found [[1,0,0,0],[0,1,0,0],[0,0,1,2]]
            rejected 3: capture.json: frames[3].time_secs: 0.1 is earlier than 0.2 of frames[2] (time must not go backwards)
            rejected 4: capture.json: frames[4].observation: missing
            rejected 5: capture.json: frames[5].observation: missing (found nerfstudio's file_path; a capture names its image in observation)
            rejected 6: capture.json: frames[6].time_secs: missing
            rejected 7: capture.json: frames[7].time_secs: expected a finite number, found "soon"
            rejected 8: capture.json: frames[8].transform_matrix: last row must be [0, 0, 0, 1], found [0.0, 0.0, 1.0, 1.0]
            rejected 9: capture.json: frames[9].transform_matrix: upper-left 3x3 is not a rotation (orthonormal, det +1; deviation 3.00e0 > 1e-4)
            rejected 10: capture.json: frames[10].transform_matrix: expected 4 rows of 4 finite numbers, found [[1,0,0,0],[0,1,0,0],[0,0,1,"x"],[0,0...
            rejected 11: capture.json: frames[11].observation: expected a path string, found 7
            rejected 12: capture.json: frames[12]: expected an object, found [1,2,3]
            warning: capture.json: frames[5].file_path: unknown key, ignored (1 frame)
            "#,
        );
    }

    #[test]
    fn frame_without_any_environment_is_rejected() {
        check(
            r#"{$HEAD, "frames": [
                  {"time_secs": 0, "observation": "obs/0000.exr", "transform_matrix": $M},
                  {"time_secs": 1, "observation": "obs/0001.exr", "environment": "env/0000.exr",
                   "transform_matrix": $M}
                ]}"#,
            "
            frame 1 t=1 at [0, 0, 2]: ok
            rejected 0: capture.json: frames[0].environment: missing, and the capture has no environment.image default
            ",
        );
    }

    #[test]
    fn bad_images_fail_their_frame_only() {
        check(
            r#"{$HEAD, "environment": {"image": "env/0000.exr"},
                "frames": [
                  {"time_secs": 0, "observation": "obs/small.exr", "transform_matrix": $M},
                  {"time_secs": 1, "observation": "obs/nan.exr", "transform_matrix": $M},
                  {"time_secs": 2, "observation": "obs/neg.exr", "transform_matrix": $M},
                  {"time_secs": 3, "observation": "obs/9999.exr", "transform_matrix": $M},
                  {"time_secs": 4, "observation": "obs/0000.exr", "environment": "env/wide.exr",
                   "transform_matrix": $M},
                  {"time_secs": 5, "observation": "obs/0001.exr", "environment": "env/9999.exr",
                   "transform_matrix": $M},
                  {"time_secs": 6, "observation": "obs/0002.exr", "transform_matrix": $M}
                ]}"#,
            "
            load error: frame 0 ($DIR/obs/small.exr): frames[0].observation: image is 2x2, but observation_camera is 4x3
            load error: frame 1 ($DIR/obs/nan.exr): frames[1].observation: pixel (col 2, row 1) has value NaN (pixels must be finite and >= 0)
            load error: frame 2 ($DIR/obs/neg.exr): frames[2].observation: pixel (col 1, row 2) has value -0.25 (pixels must be finite and >= 0)
            load error: frame 3 ($DIR/obs/9999.exr): frames[3].observation: file not found
            load error: frame 4 ($DIR/env/wide.exr): environment: image is 6x4, but an equirectangular environment must have W = 2H
            load error: frame 5 ($DIR/env/9999.exr): environment: file not found
            frame 6 t=6 at [0, 0, 2]: ok
            ",
        );
    }

    #[test]
    fn unreadable_exr_names_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        write_fixtures(tmp.path());
        let json = format!(
            r#"{{{}, "environment": {{"image": "env/0000.exr"}}, "frames": [
                {{"time_secs": 0, "observation": "obs/garbage.exr", "transform_matrix": {M}}}]}}"#,
            HEAD.replace("$CAM", CAM)
        );
        std::fs::write(tmp.path().join(CAPTURE_FILE), json).unwrap();
        let capture = read_capture(tmp.path()).unwrap();
        let err = capture
            .load_frame(&capture.frames[0], &mut EnvCache::default())
            .unwrap_err();
        assert_eq!(err.index, 0);
        assert_eq!(err.path, tmp.path().join("obs/garbage.exr"));
        let msg = err.to_string();
        assert!(
            msg.starts_with(&format!(
                "frame 0 ({}): frames[0].observation: cannot read EXR: ",
                err.path.display()
            )),
            "{msg}"
        );
    }

    #[test]
    fn unknown_keys_are_warnings() {
        check(
            r#"{$HEAD, "colour": "blue", "rhocap_synth": {"seed": 1},
                "observation_camera": {"camera_model":"OPENCV","w":4,"h":3,"fl_x":4.0,"fl_y":4.0,
                  "cx":2.0,"cy":1.5,"k3":0.5,"k4":0,"aabb_scale":16},
                "environment": {"image": "env/0000.exr", "strength": 2},
                "ground_truth": {"albedo": "truth/albedo.exr", "normals": "truth/n.exr"},
                "frames": [
                  {"time_secs": 0, "observation": "obs/0000.exr", "transform_matrix": $M,
                   "sharpness": 3, "colmap_im_id": 1},
                  {"time_secs": 1, "observation": "obs/0001.exr", "transform_matrix": $M,
                   "colmap_im_id": 2}
                ]}"#,
            "
            frame 0 t=0 at [0, 0, 2]: ok
            frame 1 t=1 at [0, 0, 2]: ok
            warning: capture.json: colour: unknown key, ignored
            warning: capture.json: observation_camera.k3: 0.5 is not a coefficient of OPENCV, ignored
            warning: capture.json: observation_camera.aabb_scale: unknown key, ignored
            warning: capture.json: environment.strength: unknown key, ignored
            warning: capture.json: frames[0].colmap_im_id: unknown key, ignored (2 frames)
            warning: capture.json: frames[0].sharpness: unknown key, ignored (1 frame)
            warning: capture.json: ground_truth.normals: unknown key, ignored
            ",
        );
    }

    #[test]
    fn spec_example_parses_to_the_right_values() {
        let tmp = tempfile::tempdir().unwrap();
        std::fs::write(
            tmp.path().join(CAPTURE_FILE),
            r#"{
  "format": "rhocap-capture",
  "version": 1,
  "mesh": "mesh.obj",
  "observation_camera": {
    "camera_model": "PINHOLE",
    "w": 320, "h": 240,
    "fl_x": 300.0, "fl_y": 300.0, "cx": 160.0, "cy": 120.0
  },
  "environment": { "image": "env/0000.exr" },
  "frames": [
    {
      "time_secs": 0.0,
      "observation": "obs/0000.exr",
      "environment": "env/0000.exr",
      "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]]
    }
  ],
  "ground_truth": { "albedo": "truth/albedo.exr" }
}"#,
        )
        .unwrap();
        let dir = tmp.path();
        let c = read_capture(dir).unwrap();
        assert_eq!(
            c,
            Capture {
                dir: dir.to_owned(),
                mesh_path: dir.join("mesh.obj"),
                observation_camera: Calibration::pinhole(320, 240, 300.0, 300.0, 160.0, 120.0),
                world_from_environment: DMat3::IDENTITY,
                frames: vec![FrameEntry {
                    index: 0,
                    time_secs: 0.0,
                    observation: dir.join("obs/0000.exr"),
                    environment: dir.join("env/0000.exr"),
                    world_from_camera: DMat4::from_translation(DVec3::new(0.0, 0.0, 2.0)),
                }],
                rejected: vec![],
                ground_truth_albedo: Some(dir.join("truth/albedo.exr")),
                warnings: vec![],
                extra: Map::new(),
            }
        );
        // The camera sits at z = 2 and looks along −z, at the origin.
        let m = c.frames[0].world_from_camera;
        assert_eq!(m.transform_point3(DVec3::ZERO), DVec3::new(0.0, 0.0, 2.0));
        assert_eq!(m.transform_vector3(DVec3::NEG_Z), DVec3::NEG_Z);
    }

    #[test]
    fn missing_distortion_coefficients_are_zero() {
        let cases = [
            (
                r#""camera_model":"OPENCV","k1":0.25"#,
                CameraModel::OpenCv {
                    k1: 0.25,
                    k2: 0.0,
                    p1: 0.0,
                    p2: 0.0,
                },
            ),
            (
                r#""camera_model":"OPENCV_FISHEYE","k4":-0.125"#,
                CameraModel::OpenCvFisheye {
                    k1: 0.0,
                    k2: 0.0,
                    k3: 0.0,
                    k4: -0.125,
                },
            ),
        ];
        for (keys, model) in cases {
            let tmp = tempfile::tempdir().unwrap();
            let json = format!(
                r#"{{"format":"rhocap-capture","version":1,"mesh":"m.obj","frames":[],
                    "observation_camera":{{{keys},"w":4,"h":3,"fl_x":4,"fl_y":5,"cx":2,"cy":1.5}}}}"#
            );
            std::fs::write(tmp.path().join(CAPTURE_FILE), json).unwrap();
            let c = read_capture(tmp.path()).unwrap();
            assert_eq!(
                c.observation_camera,
                Calibration {
                    model,
                    ..Calibration::pinhole(4, 3, 4.0, 5.0, 2.0, 1.5)
                }
            );
            assert!(c.warnings.is_empty(), "{:?}", c.warnings);
        }
    }

    fn pose(angle: f64, t: [f64; 3]) -> DMat4 {
        DMat4::from_rotation_translation(
            DQuat::from_axis_angle(DVec3::new(1.0, 2.0, -0.5).normalize(), angle),
            DVec3::from(t),
        )
    }

    fn assert_mat_close(a: &[f64], b: &[f64], what: &str) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-12, "{what}: {a:?} vs {b:?}");
        }
    }

    #[test]
    fn writer_round_trip() {
        struct Case {
            camera: Calibration,
            world_from_environment: DMat3,
            /// (time, own environment?, pose)
            frames: Vec<(f64, bool, DMat4)>,
            default_environment: bool,
            ground_truth: bool,
        }
        let cases = [
            Case {
                camera: Calibration::pinhole(6, 4, 5.5, 5.25, 3.0, 2.0),
                world_from_environment: DMat3::IDENTITY,
                frames: vec![
                    (0.0, false, pose(0.0, [0.0, 0.0, 2.0])),
                    (0.5, false, pose(0.3, [1.0, -2.0, 0.5])),
                    (0.5, true, pose(-1.2, [0.1, 0.2, 0.3])),
                ],
                default_environment: true,
                ground_truth: true,
            },
            Case {
                camera: Calibration {
                    model: CameraModel::OpenCv {
                        k1: -0.125,
                        k2: 0.03125,
                        p1: 0.001,
                        p2: -0.002,
                    },
                    ..Calibration::pinhole(5, 3, 4.0, 4.5, 2.5, 1.5)
                },
                world_from_environment: DMat3::from_rotation_y(0.7),
                frames: vec![
                    (1.0, true, pose(2.0, [0.0, 1.0, 0.0])),
                    (2.25, true, pose(3.0, [5.0, 1.0, 0.0])),
                ],
                default_environment: false,
                ground_truth: false,
            },
            Case {
                camera: Calibration {
                    model: CameraModel::OpenCvFisheye {
                        k1: 0.1,
                        k2: -0.01,
                        k3: 0.001,
                        k4: -0.0001,
                    },
                    ..Calibration::pinhole(4, 4, 2.0, 2.0, 2.0, 2.0)
                },
                world_from_environment: DMat3::from_euler(glam::EulerRot::XYZ, 0.1, -2.0, 3.0),
                frames: vec![],
                default_environment: true,
                ground_truth: true,
            },
        ];
        for (n, case) in cases.iter().enumerate() {
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path().join("capture");
            let (w, h) = (case.camera.width, case.camera.height);
            let default_env = RgbImage::from_fn(8, 4, |c, r| [c as f32, r as f32, 0.5]);
            let truth = RgbaImage {
                width: 3,
                height: 2,
                pixels: vec![[0.5, 0.25, 0.125, 1.0]; 6],
            };
            let mut writer =
                CaptureWriter::create(&dir, "bunny.obj", &case.camera, case.world_from_environment)
                    .unwrap();
            if case.default_environment {
                writer.set_default_environment(&default_env).unwrap();
            }
            if case.ground_truth {
                writer.set_ground_truth_albedo(&truth).unwrap();
            }
            writer.set_extra("case", serde_json::json!({ "n": n, "spp": 64 }));
            let mut images = Vec::new();
            for (i, &(t, own_env, m)) in case.frames.iter().enumerate() {
                let obs = RgbImage::from_fn(w, h, |c, r| [c as f32, r as f32, i as f32 + 0.5]);
                let env = own_env
                    .then(|| RgbImage::from_fn(4, 2, |c, r| [(c * r) as f32, t as f32, 1.0]));
                writer.add_frame(t, &obs, env.as_ref(), &m).unwrap();
                images.push((obs, env));
            }
            let json_path = writer.finish().unwrap();
            assert_eq!(json_path, dir.join(CAPTURE_FILE));

            let c = read_capture(&dir).unwrap();
            assert!(c.rejected.is_empty(), "case {n}: {:?}", c.rejected);
            assert!(c.warnings.is_empty(), "case {n}: {:?}", c.warnings);
            assert_eq!(c.mesh_path, dir.join("bunny.obj"));
            assert_eq!(c.observation_camera, case.camera, "case {n}");
            assert_mat_close(
                &c.world_from_environment.to_cols_array(),
                &case.world_from_environment.to_cols_array(),
                "world_from_environment",
            );
            assert_eq!(
                c.ground_truth_albedo,
                case.ground_truth.then(|| dir.join("truth/albedo.exr"))
            );
            if case.ground_truth {
                assert_eq!(
                    RgbaImage::read_exr(&dir.join("truth/albedo.exr")).unwrap(),
                    truth
                );
            }
            assert_eq!(
                c.extra.get("case"),
                Some(&serde_json::json!({ "n": n, "spp": 64 }))
            );
            assert_eq!(c.frames.len(), case.frames.len());

            let mut cache = EnvCache::default();
            let mut default_arc: Option<Arc<RgbImage>> = None;
            for (i, (entry, &(t, own_env, m))) in c.frames.iter().zip(&case.frames).enumerate() {
                assert_eq!(entry.index, i);
                assert_eq!(entry.time_secs, t);
                assert_eq!(entry.observation, dir.join(format!("obs/{i:04}.exr")));
                let env_path = if own_env {
                    dir.join(format!("env/{i:04}.exr"))
                } else {
                    dir.join("env/default.exr")
                };
                assert_eq!(entry.environment, env_path);
                assert_mat_close(
                    &entry.world_from_camera.to_cols_array(),
                    &m.to_cols_array(),
                    "world_from_camera",
                );
                let loaded = c.load_frame(entry, &mut cache).unwrap();
                assert_eq!(loaded.observation, images[i].0);
                match &images[i].1 {
                    Some(env) => assert_eq!(*loaded.environment, *env),
                    None => {
                        assert_eq!(*loaded.environment, default_env);
                        // One image for all frames that use the default.
                        if let Some(prev) = &default_arc {
                            assert!(Arc::ptr_eq(prev, &loaded.environment));
                        }
                        default_arc = Some(loaded.environment.clone());
                    }
                }
            }
        }
    }

    #[test]
    fn writer_refuses_what_the_reader_would_reject() {
        let camera = Calibration::pinhole(4, 3, 4.0, 4.0, 2.0, 1.5);
        let obs = RgbImage::new(4, 3);
        let env = RgbImage::new(8, 4);
        let at_z2 = DMat4::from_translation(DVec3::new(0.0, 0.0, 2.0));
        type Step =
            fn(&mut CaptureWriter, &RgbImage, &RgbImage, &DMat4) -> Result<(), CaptureError>;
        let cases: [(&str, Step); 6] = [
            (
                "frames[1].time_secs: 0.5 is earlier than 1 of frames[0] (time must not go backwards)",
                |w, o, e, m| {
                    w.add_frame(1.0, o, Some(e), m)?;
                    w.add_frame(0.5, o, Some(e), m)
                },
            ),
            (
                "frames[0].observation: image is 3x3, but observation_camera is 4x3",
                |w, _, e, m| w.add_frame(0.0, &RgbImage::new(3, 3), Some(e), m),
            ),
            (
                "frames[0].observation: pixel (col 0, row 0) has value inf (pixels must be finite and >= 0)",
                |w, o, e, m| {
                    let mut bad = o.clone();
                    bad.pixels[0][2] = f32::INFINITY;
                    w.add_frame(0.0, &bad, Some(e), m)
                },
            ),
            (
                "frames[0].environment: image is 4x4, but an equirectangular environment must have W = 2H",
                |w, o, _, m| w.add_frame(0.0, o, Some(&RgbImage::new(4, 4)), m),
            ),
            (
                "frames[0].transform_matrix: upper-left 3x3 is not a rotation (orthonormal, det +1; deviation 7.00e0 > 1e-4)",
                |w, o, e, m| {
                    w.add_frame(
                        0.0,
                        o,
                        Some(e),
                        &(*m * DMat4::from_scale(DVec3::splat(2.0))),
                    )
                },
            ),
            (
                "frames[0].environment: no per-frame environment and no default (call set_default_environment)",
                |w, o, _, m| {
                    w.add_frame(0.0, o, None, m)?;
                    let w = std::mem::replace(
                        w,
                        CaptureWriter::create(
                            &w.dir.join("other"),
                            "m.obj",
                            &w.camera,
                            DMat3::IDENTITY,
                        )?,
                    );
                    w.finish().map(drop)
                },
            ),
        ];
        for (expect, step) in cases {
            let tmp = tempfile::tempdir().unwrap();
            let mut w =
                CaptureWriter::create(tmp.path(), "m.obj", &camera, DMat3::IDENTITY).unwrap();
            let err = step(&mut w, &obs, &env, &at_z2).unwrap_err().to_string();
            let expect = format!("{}: {expect}", tmp.path().join(CAPTURE_FILE).display());
            assert_eq!(err, expect);
        }
        let tmp = tempfile::tempdir().unwrap();
        let err = CaptureWriter::create(
            tmp.path(),
            "m.obj",
            &camera,
            DMat3::from_diagonal(DVec3::new(1.0, 1.0, -1.0)),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("capture.json: environment.world_from_environment: not a rotation"),
            "{err}"
        );
    }
}
