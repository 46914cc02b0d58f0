//! `capture.json`: parsing and validation into a [`Capture`].

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};

use glam::DMat3;
use rhocap_shared::camera::{Calibration, CameraModel};
use rhocap_shared::pose::{check_world_from_camera_rows, mat4_from_rows};
use serde_json::{Map, Value};

use super::checks::{check_rotation, confined};
use super::{
    CAPTURE_FILE, Capture, CaptureError, EXTRA_KEY, FORMAT, FrameEntry, FrameRejection, VERSION,
};

/// How far the last row of a 4×4 may be from `[0, 0, 0, 1]`.
const LAST_ROW_TOLERANCE: f64 = rhocap_shared::pose::LAST_ROW_TOLERANCE;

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
    /// stays inside it ([`confined`]). For a frame entry: the refusal
    /// becomes the rejection's reason, which is text.
    fn path(&self, value: &Value) -> Result<PathBuf, String> {
        confined(self.dir, self.resolved_dir, path_string(value)?).map_err(|e| e.to_string())
    }

    /// The same for a field of the capture as a whole, whose refusal is an
    /// error that keeps its cause.
    fn field_path(&self, field: &str, value: &Value) -> Result<PathBuf, CaptureError> {
        let rel = self.at(field, path_string(value))?;
        confined(self.dir, self.resolved_dir, rel).map_err(|source| CaptureError::Path {
            path: self.path.to_owned(),
            field: field.to_owned(),
            source,
        })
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

        let mesh = self.at("mesh", required(top, "mesh"))?;
        let mesh_path = self.field_path("mesh", mesh)?;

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
                    Some(v) => Some(self.field_path("ground_truth.albedo", v)?),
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
            .map_err(|source| CaptureError::Camera {
                path: self.path.to_owned(),
                source,
            })?;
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
            Some(v) => Some(self.field_path("environment.image", v)?),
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

#[cfg(test)]
mod tests {
    use super::super::fixtures::check;
    use super::*;
    use glam::{DMat4, DVec3};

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
}
