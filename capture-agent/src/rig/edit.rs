//! A measured placement or response written into a rig file
//! (`rhocap-agent calibrate placement --rig`, `calibrate response --rig`),
//! keeping the rest of the file as the user wrote it: comments, order and
//! spacing.
//!
//! A rig whose light camera has no placement yet does not load (a device
//! light camera needs one), so the light camera's entry is read here from
//! the text; the edited text must then load as [`Rig`] before it replaces
//! the file, so a placement never leaves a rig that `stream` refuses.

use super::{Rig, RigError};
use glam::DMat3;
use std::path::{Path, PathBuf};
use toml_edit::{Array, DocumentMut, Item, Value};

/// What the placement command takes from the rig's light camera entry.
#[derive(Clone, Debug, PartialEq)]
pub struct LightEntry {
    /// Its place in `cameras`.
    pub index: usize,
    /// Its `calibration`, resolved against the rig's folder.
    pub calibration: Option<PathBuf>,
    /// The rig's `markers`, resolved likewise.
    pub markers: Option<PathBuf>,
}

fn err(path: &Path, field: &str, reason: impl Into<String>) -> RigError {
    RigError {
        file: path.to_owned(),
        field: field.to_owned(),
        reason: reason.into(),
    }
}

fn read(path: &Path) -> Result<(String, DocumentMut), RigError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| err(path, "", format!("cannot read: {e}")))?;
    let doc: DocumentMut = text.parse().map_err(|e: toml_edit::TomlError| {
        err(path, "", format!("not TOML: {}", e.to_string().trim_end()))
    })?;
    Ok((text, doc))
}

/// The index of the `[[cameras]]` entry whose role is "light".
fn light_index(path: &Path, doc: &DocumentMut) -> Result<usize, RigError> {
    camera_index(path, doc, "light")
}

/// The index of the `[[cameras]]` entry `camera` names: a role
/// (`light`, `observation`) or its place in `cameras` (`0`, `1`, …).
fn camera_index(path: &Path, doc: &DocumentMut, camera: &str) -> Result<usize, RigError> {
    let cameras = doc
        .get("cameras")
        .and_then(Item::as_array_of_tables)
        .ok_or_else(|| {
            err(
                path,
                "cameras",
                "missing: give one [[cameras]] table per camera",
            )
        })?;
    if let Ok(i) = camera.parse::<usize>() {
        return (i < cameras.len()).then_some(i).ok_or_else(|| {
            err(
                path,
                "cameras",
                format!("no cameras[{i}]: the rig has {} camera(s)", cameras.len()),
            )
        });
    }
    cameras
        .iter()
        .position(|t| t.get("role").and_then(Item::as_str) == Some(camera))
        .ok_or_else(|| {
            err(
                path,
                "cameras",
                format!(
                    "no camera has role = \"{camera}\" (name a camera by its role, light or \
                     observation, or its index)"
                ),
            )
        })
}

/// Sets the `response` of the camera `camera` names (a role or an index)
/// to `response`, keeping the comment after the old value, and writes the
/// rig when it then loads; the rig as loaded, or `None` when it did not
/// load before either, for a reason other than this response (a light
/// camera not placed yet: the response is written all the same), with
/// that reason. A response the rig refuses leaves the file as it was.
pub fn set_camera_response(
    path: &Path,
    camera: &str,
    response: &str,
) -> Result<(usize, Option<Rig>, Option<RigError>), RigError> {
    let (before, mut doc) = read(path)?;
    let index = camera_index(path, &doc, camera)?;
    let entry = doc["cameras"]
        .as_array_of_tables_mut()
        .and_then(|c| c.get_mut(index))
        .expect("found above");
    let mut value = Value::from(response);
    if let Some(old) = entry.get("response").and_then(Item::as_value) {
        *value.decor_mut() = old.decor().clone();
    }
    entry.insert("response", Item::Value(value));
    let text = doc.to_string();
    let field = format!("cameras[{index}].response");
    let (rig, still) = match Rig::parse(&text, path) {
        Ok(rig) => (Some(rig), None),
        Err(e) if e.field == field => return Err(e),
        // Not loading before either, for the same reason: not ours.
        Err(e) => match Rig::parse(&before, path) {
            Err(old) if old.field == e.field && old.reason == e.reason => (None, Some(e)),
            _ => return Err(e),
        },
    };
    let tmp = path.with_extension("toml.partial");
    std::fs::write(&tmp, &text)
        .map_err(|e| err(path, "", format!("cannot write {}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| err(path, "", format!("cannot replace it: {e}")))?;
    Ok((index, rig, still))
}

/// The light camera's entry of the rig at `path`.
pub fn light_entry(path: &Path) -> Result<LightEntry, RigError> {
    let (_, doc) = read(path)?;
    let index = light_index(path, &doc)?;
    let folder = path.parent().unwrap_or(Path::new(""));
    let cameras = doc["cameras"].as_array_of_tables().expect("found above");
    let entry = cameras.get(index).expect("found above");
    let calibration = entry
        .get("calibration")
        .and_then(Item::as_str)
        .map(|p| folder.join(p));
    let markers = doc
        .get("markers")
        .and_then(Item::as_str)
        .map(|p| folder.join(p));
    Ok(LightEntry {
        index,
        calibration,
        markers,
    })
}

/// Sets the light camera's `world_from_camera` to `world_from_camera`
/// (and drops a `world_from_camera_axis_angle` it replaces), checks that
/// the rig then loads, and writes it; the rig as loaded.
pub fn set_light_placement(path: &Path, world_from_camera: DMat3) -> Result<Rig, RigError> {
    let (_, mut doc) = read(path)?;
    let index = light_index(path, &doc)?;
    let entry = doc["cameras"]
        .as_array_of_tables_mut()
        .and_then(|c| c.get_mut(index))
        .expect("found above");
    // Nine digits: far below the rig's 1e-4 orthonormality check, and a
    // line a person can read.
    let rows = world_from_camera.transpose().to_cols_array_2d();
    let mut matrix = Array::new();
    for row in rows {
        let r: Array = row.iter().map(|v| (v * 1e9).round() / 1e9).collect();
        matrix.push(Value::Array(r));
    }
    entry.remove("world_from_camera_axis_angle");
    entry.insert("world_from_camera", toml_edit::value(matrix));
    let text = doc.to_string();
    let rig = Rig::parse(&text, path)?;
    // Beside it, then renamed over it: a rig is never left half written.
    let tmp = path.with_extension("toml.partial");
    std::fs::write(&tmp, &text)
        .map_err(|e| err(path, "", format!("cannot write {}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| err(path, "", format!("cannot replace it: {e}")))?;
    Ok(rig)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhocap_shared::camera::Calibration;

    fn rig_dir(placement: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let cal = Calibration::pinhole(64, 64, 30.0, 30.0, 32.0, 32.0);
        std::fs::write(
            dir.path().join("light.json"),
            serde_json::to_string(&cal).unwrap(),
        )
        .unwrap();
        let rig = dir.path().join("rig.toml");
        std::fs::write(
            &rig,
            format!(
                r#"format = "rhocap-rig/1"

# The fisheye on the helmet.
[[cameras]]
source = "v4l2:/dev/video0"
role = "light"   # keep this comment
pixel_format = "Y12"
calibration = "light.json"
response = "log:12:0.001:1e9"
{placement}
fov_deg = 190
"#
            ),
        )
        .unwrap();
        (dir, rig)
    }

    #[test]
    fn a_placement_replaces_the_axis_angle_and_keeps_the_rest_of_the_file() {
        let (dir, rig) = rig_dir("world_from_camera_axis_angle = [1, 0, 0, 90]");
        let entry = light_entry(&rig).unwrap();
        assert_eq!(entry.index, 0);
        assert_eq!(entry.calibration, Some(dir.path().join("light.json")));
        let r = DMat3::from_rotation_y(0.3) * DMat3::from_rotation_x(-1.2);
        let loaded = set_light_placement(&rig, r).unwrap();
        let got = loaded.cameras[0].world_from_camera.unwrap();
        assert!(
            (got - r).to_cols_array().iter().all(|d| d.abs() < 1e-8),
            "{got:?}"
        );
        let text = std::fs::read_to_string(&rig).unwrap();
        assert!(
            text.contains("# The fisheye on the helmet.") && text.contains("# keep this comment"),
            "{text}"
        );
        assert!(!text.contains("axis_angle"), "{text}");
        assert!(!dir.path().join("rig.toml.partial").exists());
    }

    #[test]
    fn a_response_replaces_the_camera_s_own_and_keeps_its_comment() {
        let (_dir, rig) = rig_dir("world_from_camera = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]");
        let text = std::fs::read_to_string(&rig).unwrap().replace(
            "\"log:12:0.001:1e9\"",
            "\"log:12:0.001:1e9\"   # from the data sheet",
        );
        std::fs::write(&rig, &text).unwrap();
        let (index, loaded, still) = set_camera_response(&rig, "light", "linear:12:64:1").unwrap();
        assert_eq!((index, still.is_none()), (0, true));
        assert_eq!(
            loaded.unwrap().cameras[0].response,
            Some(crate::linearise::Response::Linear {
                bits: 12,
                black: 64,
                scale: 1.0
            })
        );
        let after = std::fs::read_to_string(&rig).unwrap();
        assert!(
            after.contains("response = \"linear:12:64:1\"   # from the data sheet")
                && after.contains("# The fisheye on the helmet."),
            "{after}"
        );
        // A response the rig refuses: the file stays as it was.
        let e = set_camera_response(&rig, "0", "linear:0:0:1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cameras[0].response: sensor response"), "{e}");
        assert_eq!(std::fs::read_to_string(&rig).unwrap(), after);
        let e = set_camera_response(&rig, "observation", "linear:12:64:1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no camera has role = \"observation\""), "{e}");
        let e = set_camera_response(&rig, "3", "linear:12:64:1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no cameras[3]: the rig has 1 camera(s)"), "{e}");
        // Not placed yet: written, with the reason the rig does not load.
        let (_dir, rig) = rig_dir("");
        let (_, loaded, still) = set_camera_response(&rig, "light", "linear:12:64:1").unwrap();
        assert!(loaded.is_none());
        assert!(
            still
                .unwrap()
                .to_string()
                .contains("world_from_camera: missing")
        );
        assert!(
            std::fs::read_to_string(&rig)
                .unwrap()
                .contains("linear:12:64:1")
        );
    }

    #[test]
    fn a_rig_without_a_light_camera_or_a_placement_that_does_not_load_is_refused() {
        let (_dir, rig) = rig_dir("");
        let text = std::fs::read_to_string(&rig)
            .unwrap()
            .replace("role = \"light\"", "role = \"observation\"");
        std::fs::write(&rig, &text).unwrap();
        let e = set_light_placement(&rig, DMat3::IDENTITY)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("rig.toml: cameras: no camera has role = \"light\""),
            "{e}"
        );
        assert_eq!(std::fs::read_to_string(&rig).unwrap(), text, "untouched");
        // Not a rotation: the rig would not load, so the file stays as it was.
        let (_dir, rig) = rig_dir("");
        let before = std::fs::read_to_string(&rig).unwrap();
        let e = set_light_placement(&rig, DMat3::from_diagonal(glam::DVec3::new(1.0, 1.0, -1.0)))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cameras[0].world_from_camera"), "{e}");
        assert_eq!(std::fs::read_to_string(&rig).unwrap(), before);
    }
}
