//! The rig file: every camera of a rig with its own source, role, pixel
//! format, calibration, response and exposure, the light camera's placement
//! and field of view, the marker layout and the link (docs/rig-file.md).
//!
//! TOML, read into a table and taken apart by hand rather than through
//! serde's derive, so that every error names the file and the field
//! (`rig.toml: cameras[1].calibration: …`), including a wrong type or an
//! unknown key. Everything that can be checked without a device is checked
//! by [`Rig::load`]: files exist and parse, rotations are rotations;
//! [`check`] then opens the devices.

pub mod check;
pub mod edit;

use crate::calibrate::file::read_calibration;
use crate::linearise::Response;
use crate::pose::layout::MarkerLayout;
use crate::source::replay::{Pace, ReplaySource};
use crate::source::select::SelectedCamera;
use crate::source::{
    CameraInfo, CameraSource, ExposureSetting, FrameExposure, GainUnit, SourceSpec,
};
use glam::{DMat3, DMat4, DVec3};
use rhocap_shared::camera::Calibration;
use rhocap_shared::pose::{check_world_from_camera_rows, rows_from_mat4};
use rhocap_shared::wire::{CalibrationV1, CameraRole};
use std::path::{Path, PathBuf};
use toml::{Table, Value};

/// The one format this agent reads.
pub const FORMAT: &str = "rhocap-rig/1";

/// The light camera's field of view when an earlier agent fixed it: 95°
/// from the axis.
pub const DEFAULT_FOV_DEG: f64 = 190.0;

/// A problem with a rig file, naming the file and the field.
#[derive(Debug, thiserror::Error)]
#[error("{}: {}{reason}", file.display(), if field.is_empty() { String::new() } else { format!("{field}: ") })]
pub struct RigError {
    pub file: PathBuf,
    /// `cameras[1].calibration`; empty for the file as a whole.
    pub field: String,
    pub reason: String,
}

/// A rig file, read and checked.
#[derive(Clone, Debug, PartialEq)]
pub struct Rig {
    /// The file, as given.
    pub path: PathBuf,
    pub cameras: Vec<RigCamera>,
    /// The marker layout (resolved against the rig's folder; it loads).
    pub markers: Option<PathBuf>,
    pub link: Option<RigLink>,
}

/// One `[[cameras]]` entry.
#[derive(Clone, Debug, PartialEq)]
pub struct RigCamera {
    /// Its place in `cameras` (for field names).
    pub index: usize,
    pub source: SourceSpec,
    pub role: CameraRole,
    /// A GenICam name (aravis) or a V4L2 fourcc (v4l2).
    pub pixel_format: Option<String>,
    /// The file (resolved) and what it holds.
    pub calibration: Option<(PathBuf, Calibration)>,
    pub response: Option<Response>,
    pub exposure: Option<ExposureSetting>,
    /// The light camera's rotation in the world (marker) frame.
    pub world_from_camera: Option<DMat3>,
    /// The light camera's whole field of view, degrees.
    pub fov_deg: Option<f64>,
}

/// The `[link]` table.
#[derive(Clone, Debug, PartialEq)]
pub struct RigLink {
    pub to: LinkTo,
    /// The link's key file (resolved; it reads as a key).
    pub key: Option<PathBuf>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum LinkTo {
    Tcp(String),
    Serial { path: String, baud: u32 },
}

impl RigCamera {
    /// `cameras[i].name`.
    pub fn field(&self, name: &str) -> String {
        format!("cameras[{}].{name}", self.index)
    }

    pub fn is_replay(&self) -> bool {
        matches!(self.source, SourceSpec::Replay(_))
    }

    /// The camera as the processor and the handshake see it: a light
    /// camera's calibration carries its placement.
    pub fn camera_info(&self) -> CameraInfo {
        let world_from_camera_rows = self
            .world_from_camera
            .map(|r| rows_from_mat4(&DMat4::from_mat3(r)));
        CameraInfo {
            role: self.role,
            calibration: self
                .calibration
                .as_ref()
                .map(|(_, calibration)| CalibrationV1 {
                    camera: self.role,
                    calibration: *calibration,
                    world_from_camera_rows,
                }),
            response: self.response.clone(),
        }
    }

    /// The exposure stamped on every frame (a fixed one).
    pub fn fixed_exposure(&self) -> Option<FrameExposure> {
        match self.exposure {
            Some(ExposureSetting::Fixed(e)) => Some(e),
            _ => None,
        }
    }

    /// Opens this camera alone: its source, its frames only, the rig's
    /// calibration and exposure on them. The error names `source` (or
    /// `exposure`, when the camera cannot report it).
    pub fn open(&self, rig_file: &Path, pace: Pace) -> Result<Box<dyn CameraSource>, RigError> {
        let err = |field: &str, e: &dyn std::fmt::Display| RigError {
            file: rig_file.to_owned(),
            field: self.field(field),
            reason: e.to_string(),
        };
        let info = self.camera_info();
        let inner: Box<dyn CameraSource> = match &self.source {
            SourceSpec::Replay(path) => {
                Box::new(ReplaySource::open(path, pace).map_err(|e| err("source", &e))?)
            }
            SourceSpec::V4l2(path) => crate::source::v4l2::open(path, info.clone(), self.exposure)
                .map_err(|e| err(self.device_error_field(&e), &e))?,
            SourceSpec::Aravis(id) => crate::source::genicam::open(
                id,
                info.clone(),
                self.pixel_format.as_deref(),
                self.exposure,
            )
            .map_err(|e| err(self.device_error_field(&e), &e))?,
        };
        let selected =
            SelectedCamera::new(inner, info, self.fixed_exposure()).map_err(|e| err("role", &e))?;
        Ok(Box::new(selected))
    }

    fn device_error_field(&self, e: &crate::source::SourceError) -> &'static str {
        match e {
            crate::source::SourceError::Exposure { .. } => "exposure",
            crate::source::SourceError::Format { .. } if self.pixel_format.is_some() => {
                "pixel_format"
            }
            _ => "source",
        }
    }
}

impl Rig {
    /// Reads and checks a rig file.
    pub fn load(path: &Path) -> Result<Self, RigError> {
        let text = std::fs::read_to_string(path).map_err(|e| RigError {
            file: path.to_owned(),
            field: String::new(),
            reason: format!("cannot read: {e}"),
        })?;
        Self::parse(&text, path)
    }

    /// A rig from its text; `path` names it and anchors relative paths.
    pub fn parse(text: &str, path: &Path) -> Result<Self, RigError> {
        let r = Reader {
            file: path,
            folder: path.parent().unwrap_or(Path::new("")),
        };
        let table: Table = text.parse().map_err(|e: toml::de::Error| {
            r.err("", format!("not TOML: {}", e.to_string().trim_end()))
        })?;
        r.known(&table, "", &["format", "cameras", "markers", "link"])?;
        match table.get("format") {
            None => return Err(r.err("format", format!("missing; expected \"{FORMAT}\""))),
            Some(Value::String(f)) if f == FORMAT => {}
            Some(Value::String(f)) => {
                return Err(r.err(
                    "format",
                    format!("\"{f}\" is not a format this agent reads (it reads \"{FORMAT}\")"),
                ));
            }
            Some(v) => {
                return Err(r.err(
                    "format",
                    format!("expected \"{FORMAT}\", found {}", kind(v)),
                ));
            }
        }
        let cameras = match table.get("cameras") {
            None => return Err(r.err("cameras", "missing: give one [[cameras]] table per camera")),
            Some(Value::Array(a)) if a.is_empty() => {
                return Err(r.err("cameras", "empty: give one [[cameras]] table per camera"));
            }
            Some(Value::Array(a)) => a
                .iter()
                .enumerate()
                .map(|(i, v)| match v {
                    Value::Table(t) => r.camera(i, t),
                    v => Err(r.err(
                        &format!("cameras[{i}]"),
                        format!("expected a table, found {}", kind(v)),
                    )),
                })
                .collect::<Result<Vec<_>, _>>()?,
            Some(v) => {
                return Err(r.err(
                    "cameras",
                    format!(
                        "expected an array of tables ([[cameras]]), found {}",
                        kind(v)
                    ),
                ));
            }
        };
        for (i, c) in cameras.iter().enumerate() {
            if let Some(first) = cameras[..i].iter().find(|k| k.role == c.role) {
                return Err(r.err(
                    &c.field("role"),
                    format!(
                        "{} again: cameras[{}] is the {} camera already (one camera per role)",
                        role_name(c.role),
                        first.index,
                        role_name(c.role)
                    ),
                ));
            }
        }
        let markers = r
            .opt_str(&table, "markers", "markers")?
            .map(|p| -> Result<PathBuf, RigError> {
                let p = r.resolve(p);
                MarkerLayout::load(&p).map_err(|e| r.err("markers", e.to_string()))?;
                Ok(p)
            })
            .transpose()?;
        let link = match table.get("link") {
            None => None,
            Some(Value::Table(t)) => Some(r.link(t)?),
            Some(v) => return Err(r.err("link", format!("expected a table, found {}", kind(v)))),
        };
        Ok(Self {
            path: path.to_owned(),
            cameras,
            markers,
            link,
        })
    }

    pub fn camera(&self, role: CameraRole) -> Option<&RigCamera> {
        self.cameras.iter().find(|c| c.role == role)
    }

    /// The light camera's lat-long options: its field of view, or the
    /// default where the rig has no device light camera.
    pub fn light_options(&self, width: u32) -> crate::process::LightMapOptions {
        let fov = self
            .camera(CameraRole::Light)
            .and_then(|c| c.fov_deg)
            .unwrap_or(DEFAULT_FOV_DEG);
        crate::process::LightMapOptions {
            width,
            half_fov_radians: (fov / 2.0).to_radians(),
        }
    }

    /// Every camera opened and merged into one source (in file order).
    pub fn open(&self, pace: Pace) -> Result<Box<dyn CameraSource>, RigError> {
        let mut sources = self
            .cameras
            .iter()
            .map(|c| c.open(&self.path, pace))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(match sources.len() {
            1 => sources.pop().expect("one"),
            _ => Box::new(
                crate::source::merge::MergedSource::new(sources).map_err(|e| RigError {
                    file: self.path.clone(),
                    field: "cameras".into(),
                    reason: e.to_string(),
                })?,
            ),
        })
    }
}

pub fn role_name(role: CameraRole) -> &'static str {
    match role {
        CameraRole::Light => "light",
        CameraRole::Observation => "observation",
    }
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::String(_) => "a string",
        Value::Integer(_) => "an integer",
        Value::Float(_) => "a number",
        Value::Boolean(_) => "a boolean",
        Value::Datetime(_) => "a date",
        Value::Array(_) => "an array",
        Value::Table(_) => "a table",
    }
}

struct Reader<'a> {
    file: &'a Path,
    folder: &'a Path,
}

const CAMERA_KEYS: &[&str] = &[
    "source",
    "role",
    "pixel_format",
    "calibration",
    "response",
    "exposure",
    "world_from_camera",
    "world_from_camera_axis_angle",
    "fov_deg",
];

impl Reader<'_> {
    fn err(&self, field: &str, reason: impl Into<String>) -> RigError {
        RigError {
            file: self.file.to_owned(),
            field: field.to_owned(),
            reason: reason.into(),
        }
    }

    fn resolve(&self, p: &str) -> PathBuf {
        let p = Path::new(p);
        if p.is_absolute() {
            p.to_owned()
        } else {
            self.folder.join(p)
        }
    }

    /// Refuses keys it does not know (a misspelt `exposure` would
    /// otherwise be a camera without one).
    fn known(&self, t: &Table, prefix: &str, keys: &[&str]) -> Result<(), RigError> {
        for k in t.keys() {
            if !keys.contains(&k.as_str()) {
                let field = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                return Err(self.err(
                    &field,
                    format!("unknown field (expected one of: {})", keys.join(", ")),
                ));
            }
        }
        Ok(())
    }

    fn opt_str<'t>(
        &self,
        t: &'t Table,
        key: &str,
        field: &str,
    ) -> Result<Option<&'t str>, RigError> {
        match t.get(key) {
            None => Ok(None),
            Some(Value::String(s)) => Ok(Some(s)),
            Some(v) => Err(self.err(field, format!("expected a string, found {}", kind(v)))),
        }
    }

    fn opt_f64(&self, t: &Table, key: &str, field: &str) -> Result<Option<f64>, RigError> {
        match t.get(key) {
            None => Ok(None),
            Some(Value::Float(x)) => Ok(Some(*x)),
            Some(Value::Integer(x)) => Ok(Some(*x as f64)),
            Some(v) => Err(self.err(field, format!("expected a number, found {}", kind(v)))),
        }
    }

    fn numbers(&self, v: &Value, n: usize, field: &str) -> Result<Vec<f64>, RigError> {
        let bad = || self.err(field, format!("expected an array of {n} numbers"));
        let Value::Array(a) = v else {
            return Err(bad());
        };
        if a.len() != n {
            return Err(bad());
        }
        a.iter()
            .map(|x| match x {
                Value::Float(x) => Ok(*x),
                Value::Integer(x) => Ok(*x as f64),
                _ => Err(bad()),
            })
            .collect()
    }

    fn camera(&self, index: usize, t: &Table) -> Result<RigCamera, RigError> {
        let prefix = format!("cameras[{index}]");
        let f = |name: &str| format!("{prefix}.{name}");
        self.known(t, &prefix, CAMERA_KEYS)?;
        // The checks keep one order: a file with several problems is told
        // the same one first every time.
        let source = self.camera_source(t, &f)?;
        let replay = matches!(source, SourceSpec::Replay(_));
        let role = self.camera_role(t, &f)?;
        self.refuse_misplaced_keys(t, &f, role, replay)?;
        let pixel_format = self.pixel_format(t, &f, &source)?;
        let calibration = self.camera_calibration(t, &f, replay)?;
        let response = self.camera_response(t, &f, replay)?;
        let exposure = match t.get("exposure") {
            None => None,
            Some(Value::Table(e)) => Some(self.exposure(e, &f("exposure"))?),
            Some(v) => {
                return Err(self.err(
                    &f("exposure"),
                    format!(
                        "expected a table ({{ mode = \"fixed\", … }}), found {}",
                        kind(v)
                    ),
                ));
            }
        };
        let world_from_camera = self.placement(t, &f)?;
        let fov_deg = self.fov_deg(t, &f)?;
        if role == CameraRole::Light && !replay {
            if world_from_camera.is_none() {
                return Err(self.err(
                    &f("world_from_camera"),
                    "missing: a light camera device needs its rotation in the world (or world_from_camera_axis_angle)",
                ));
            }
            if fov_deg.is_none() {
                return Err(self.err(
                    &f("fov_deg"),
                    "missing: a light camera device needs its lens's field of view (e.g. 190)",
                ));
            }
        }
        Ok(RigCamera {
            index,
            source,
            role,
            pixel_format,
            calibration,
            response,
            exposure,
            world_from_camera,
            fov_deg,
        })
    }

    /// `source`, a replay's file resolved against the rig's folder (it is
    /// the rig's too) and required to exist.
    fn camera_source(&self, t: &Table, f: &dyn Fn(&str) -> String) -> Result<SourceSpec, RigError> {
        let source: SourceSpec = self
            .opt_str(t, "source", &f("source"))?
            .ok_or_else(|| {
                self.err(
                    &f("source"),
                    "missing: v4l2:/dev/videoN, aravis:ID or replay:FILE",
                )
            })?
            .parse()
            .map_err(|e: crate::source::SourceError| self.err(&f("source"), e.to_string()))?;
        Ok(match source {
            SourceSpec::Replay(p) => {
                let p = self.resolve(&p.to_string_lossy());
                if !p.is_file() {
                    return Err(self.err(
                        &f("source"),
                        format!("replay:{}: no such file", p.display()),
                    ));
                }
                SourceSpec::Replay(p)
            }
            s => s,
        })
    }

    fn camera_role(&self, t: &Table, f: &dyn Fn(&str) -> String) -> Result<CameraRole, RigError> {
        match self.opt_str(t, "role", &f("role"))? {
            Some("light") => Ok(CameraRole::Light),
            Some("observation") => Ok(CameraRole::Observation),
            Some(other) => Err(self.err(
                &f("role"),
                format!("\"{other}\": expected \"light\" or \"observation\""),
            )),
            None => Err(self.err(&f("role"), "missing: \"light\" or \"observation\"")),
        }
    }

    /// Keys that have nothing to act on for this camera are refused rather
    /// than ignored: a replay's frames are radiance already (and a replayed
    /// light camera's are lat-long maps), and only the light camera has a
    /// placement and a field of view.
    fn refuse_misplaced_keys(
        &self,
        t: &Table,
        f: &dyn Fn(&str) -> String,
        role: CameraRole,
        replay: bool,
    ) -> Result<(), RigError> {
        let replay_refuses = |key: &str, why: &str| -> Result<(), RigError> {
            if replay && t.contains_key(key) {
                return Err(self.err(
                    &f(key),
                    format!("a replayed camera's frames are {why} already; leave it out"),
                ));
            }
            Ok(())
        };
        replay_refuses("pixel_format", "radiance")?;
        replay_refuses("response", "radiance")?;
        replay_refuses("exposure", "radiance")?;
        if role == CameraRole::Light {
            for key in [
                "calibration",
                "world_from_camera",
                "world_from_camera_axis_angle",
                "fov_deg",
            ] {
                replay_refuses(key, "lat-long maps")?;
            }
        } else {
            for key in [
                "world_from_camera",
                "world_from_camera_axis_angle",
                "fov_deg",
            ] {
                if t.contains_key(key) {
                    return Err(self.err(
                        &f(key),
                        "only the light camera has a placement and a field of view",
                    ));
                }
            }
        }
        Ok(())
    }

    /// `pixel_format`; for a V4L2 device, a fourcc the agent reads.
    fn pixel_format(
        &self,
        t: &Table,
        f: &dyn Fn(&str) -> String,
        source: &SourceSpec,
    ) -> Result<Option<String>, RigError> {
        let pixel_format = self
            .opt_str(t, "pixel_format", &f("pixel_format"))?
            .map(str::to_owned);
        if let (Some(pf), SourceSpec::V4l2(_)) = (&pixel_format, source) {
            fourcc_format(pf).ok_or_else(|| {
                self.err(
                    &f("pixel_format"),
                    format!("\"{pf}\": expected a V4L2 fourcc the agent reads (GREY, Y16, Y12, Y12P, YUYV, RGB3)"),
                )
            })?;
        }
        Ok(pixel_format)
    }

    /// `calibration`: the file, read and valid; a device camera needs one.
    fn camera_calibration(
        &self,
        t: &Table,
        f: &dyn Fn(&str) -> String,
        replay: bool,
    ) -> Result<Option<(PathBuf, Calibration)>, RigError> {
        let calibration = self
            .opt_str(t, "calibration", &f("calibration"))?
            .map(|p| -> Result<_, RigError> {
                let path = self.resolve(p);
                if !path.is_file() {
                    return Err(self.err(
                        &f("calibration"),
                        format!("{}: no such file", path.display()),
                    ));
                }
                let c = read_calibration(&path)
                    .map_err(|e| self.err(&f("calibration"), e.to_string()))?;
                c.validate()
                    .map_err(|e| self.err(&f("calibration"), format!("{}: {e}", path.display())))?;
                Ok((path, c))
            })
            .transpose()?;
        if !replay && calibration.is_none() {
            return Err(self.err(
                &f("calibration"),
                "missing: a device camera needs its calibration (rhocap-agent calibrate intrinsics writes one)",
            ));
        }
        Ok(calibration)
    }

    /// `response`; a device camera needs one.
    fn camera_response(
        &self,
        t: &Table,
        f: &dyn Fn(&str) -> String,
        replay: bool,
    ) -> Result<Option<Response>, RigError> {
        let response = self
            .opt_str(t, "response", &f("response"))?
            .map(|s| {
                // A table's file is resolved against the rig's folder.
                match s.strip_prefix("table:") {
                    Some(file) => Response::from_table_file(&self.resolve(file)),
                    None => s.parse::<Response>(),
                }
                .map_err(|e| self.err(&f("response"), e.to_string()))
            })
            .transpose()?;
        if !replay && response.is_none() {
            return Err(self.err(
                &f("response"),
                "missing: a device camera needs its sensor response (log:BITS:MIN:MAX, linear:BITS:BLACK:SCALE or table:FILE; rhocap-agent calibrate response measures it)",
            ));
        }
        Ok(response)
    }

    /// `fov_deg`: the lens's whole field of view, when given.
    fn fov_deg(&self, t: &Table, f: &dyn Fn(&str) -> String) -> Result<Option<f64>, RigError> {
        let fov_deg = self.opt_f64(t, "fov_deg", &f("fov_deg"))?;
        if let Some(fov) = fov_deg
            && !(fov > 0.0 && fov <= 360.0)
        {
            return Err(self.err(
                &f("fov_deg"),
                format!(
                    "{fov}: the lens's whole field of view, in degrees, above 0 and at most 360"
                ),
            ));
        }
        Ok(fov_deg)
    }

    fn exposure(&self, t: &Table, field: &str) -> Result<ExposureSetting, RigError> {
        let sub = |k: &str| format!("{field}.{k}");
        self.known(t, field, &["mode", "exposure_micros", "gain", "gain_unit"])?;
        let positive = |k: &str| -> Result<Option<f64>, RigError> {
            let v = self.opt_f64(t, k, &sub(k))?;
            if let Some(x) = v
                && !(x.is_finite() && x > 0.0)
            {
                return Err(self.err(&sub(k), format!("{x}: must be positive")));
            }
            Ok(v)
        };
        let gain_unit = match self.opt_str(t, "gain_unit", &sub("gain_unit"))? {
            None => None,
            Some("db") => Some(GainUnit::Decibel),
            Some("factor") => Some(GainUnit::Factor),
            Some(u) => {
                return Err(self.err(
                    &sub("gain_unit"),
                    format!("\"{u}\": expected \"db\" or \"factor\""),
                ));
            }
        };
        match self.opt_str(t, "mode", &sub("mode"))? {
            Some("fixed") => {
                if gain_unit.is_some() {
                    return Err(self.err(
                        &sub("gain_unit"),
                        "only for mode = \"per-frame\" (a fixed gain is a factor)",
                    ));
                }
                let exposure_micros = positive("exposure_micros")?.ok_or_else(|| {
                    self.err(
                        &sub("exposure_micros"),
                        "missing: a fixed exposure states its time in microseconds",
                    )
                })?;
                Ok(ExposureSetting::Fixed(FrameExposure {
                    exposure_micros,
                    gain: positive("gain")?.unwrap_or(1.0),
                }))
            }
            Some("per-frame") => {
                if t.contains_key("exposure_micros") {
                    return Err(self.err(
                        &sub("exposure_micros"),
                        "only for mode = \"fixed\" (per frame, the camera reports it)",
                    ));
                }
                Ok(ExposureSetting::PerFrame {
                    gain_unit: gain_unit.unwrap_or(GainUnit::Decibel),
                    gain: positive("gain")?.unwrap_or(1.0),
                })
            }
            Some(m) => Err(self.err(
                &sub("mode"),
                format!("\"{m}\": expected \"fixed\" or \"per-frame\""),
            )),
            None => Err(self.err(&sub("mode"), "missing: \"fixed\" or \"per-frame\"")),
        }
    }

    /// `world_from_camera` (3×3, row-major) or `world_from_camera_axis_angle`
    /// (`[x, y, z, degrees]`), checked with the shared pose rule.
    fn placement(&self, t: &Table, f: &dyn Fn(&str) -> String) -> Result<Option<DMat3>, RigError> {
        let matrix = t.get("world_from_camera");
        let axis_angle = t.get("world_from_camera_axis_angle");
        let (m, field) = match (matrix, axis_angle) {
            (None, None) => return Ok(None),
            (Some(_), Some(_)) => {
                return Err(self.err(
                    &f("world_from_camera_axis_angle"),
                    "give world_from_camera or world_from_camera_axis_angle, not both",
                ));
            }
            (Some(v), None) => {
                let field = f("world_from_camera");
                let bad = || self.err(&field, "expected 3 rows of 3 numbers (row-major)");
                let Value::Array(rows) = v else {
                    return Err(bad());
                };
                if rows.len() != 3 {
                    return Err(bad());
                }
                let mut m = [[0.0; 3]; 3];
                for (i, row) in rows.iter().enumerate() {
                    let r = self.numbers(row, 3, &field).map_err(|_| bad())?;
                    m[i].copy_from_slice(&r);
                }
                (DMat3::from_cols_array_2d(&m).transpose(), field)
            }
            (None, Some(v)) => {
                let field = f("world_from_camera_axis_angle");
                let a = self.numbers(v, 4, &field)?;
                let axis = DVec3::new(a[0], a[1], a[2]);
                let axis = axis.try_normalize().ok_or_else(|| {
                    self.err(&field, "[x, y, z, degrees]: the axis must not be zero")
                })?;
                (DMat3::from_axis_angle(axis, a[3].to_radians()), field)
            }
        };
        check_world_from_camera_rows(&rows_from_mat4(&DMat4::from_mat3(m)))
            .map_err(|e| self.err(&field, e.to_string()))?;
        Ok(Some(m))
    }

    fn link(&self, t: &Table) -> Result<RigLink, RigError> {
        self.known(t, "link", &["tcp", "serial", "baud", "key"])?;
        let tcp = self.opt_str(t, "tcp", "link.tcp")?;
        let serial = self.opt_str(t, "serial", "link.serial")?;
        let baud = match t.get("baud") {
            None => None,
            Some(Value::Integer(b)) if (1..=u32::MAX as i64).contains(b) => Some(*b as u32),
            Some(v) => {
                return Err(self.err(
                    "link.baud",
                    format!("expected a positive integer, found {}", kind(v)),
                ));
            }
        };
        let to = match (tcp, serial) {
            (Some(a), None) => {
                if baud.is_some() {
                    return Err(self.err("link.baud", "only with link.serial"));
                }
                LinkTo::Tcp(a.to_owned())
            }
            (None, Some(p)) => LinkTo::Serial {
                path: p.to_owned(),
                baud: baud.unwrap_or(115_200),
            },
            (Some(_), Some(_)) => {
                return Err(self.err("link.serial", "give link.tcp or link.serial, not both"));
            }
            (None, None) => {
                return Err(self.err(
                    "link",
                    "name the host: tcp = \"HOST:PORT\" or serial = \"DEV\"",
                ));
            }
        };
        let key = self
            .opt_str(t, "key", "link.key")?
            .map(|p| -> Result<PathBuf, RigError> {
                let p = self.resolve(p);
                crate::link::secure::read_key_file(&p)
                    .map_err(|e| self.err("link.key", e.to_string()))?;
                Ok(p)
            })
            .transpose()?;
        Ok(RigLink { to, key })
    }
}

/// A V4L2 fourcc as written in a rig (`Y16` for `Y16 `).
pub fn fourcc_format(name: &str) -> Option<crate::source::pixel::PixelFormat> {
    let b = name.as_bytes();
    if b.is_empty() || b.len() > 4 {
        return None;
    }
    let mut code = [b' '; 4];
    code[..b.len()].copy_from_slice(b);
    crate::source::pixel::PixelFormat::from_fourcc(&code)
}
