//! Writing capture folders ([`CaptureWriter`]).

use std::io;
use std::path::{Path, PathBuf};

use glam::{DMat3, DMat4};
use rhocap_shared::camera::{Calibration, CameraModel};
use rhocap_shared::pose::{check_world_from_camera_rows, rows_from_mat4};
use serde::Serialize;
use serde_json::{Map, Value};

use crate::image::{RgbImage, RgbaImage};

use super::checks::{check_equirectangular, check_pixels, check_rotation, confined};
use super::{CAPTURE_FILE, CaptureError, EXTRA_KEY, FORMAT, VERSION};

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
            .map_err(|source| CaptureError::Camera {
                path: json.clone(),
                source,
            })?;
        check_rotation(&world_from_environment)
            .map_err(|r| field_err("environment.world_from_environment", r))?;
        for sub in ["obs", "env", "truth"] {
            let p = dir.join(sub);
            std::fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
        let resolved_dir = dir.canonicalize().map_err(io_err(dir))?;
        confined(dir, &resolved_dir, mesh_file_name).map_err(|source| CaptureError::Path {
            path: json.clone(),
            field: "mesh".to_owned(),
            source,
        })?;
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
        check_world_from_camera_rows(&rows).map_err(|source| CaptureError::Pose {
            path: self.dir.join(CAPTURE_FILE),
            field: field("transform_matrix"),
            source,
        })?;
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
    use super::super::{EnvCache, read_capture};
    use super::*;
    use glam::{DQuat, DVec3};
    use std::sync::Arc;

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
