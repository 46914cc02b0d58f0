//! The rules the reader, the loader and the writer share: paths confined
//! to the folder, rotations, pixels, equirectangular sizes. One copy, so a
//! folder the writer accepts reads back without rejections.

use std::io;
use std::path::{Component, Path, PathBuf};

use glam::DMat3;
use rhocap_shared::pose::rotation_deviation;

use crate::image::RgbImage;

use super::ENVIRONMENT_ROTATION_TOLERANCE;

/// Why a path from capture.json (or given to the writer) is refused; `rel`
/// is the path as written. The messages complete "FILE: FIELD: ".
#[derive(Debug, thiserror::Error)]
pub enum PathRefusal {
    #[error("{rel:?} is an absolute path (paths are relative to the capture folder)")]
    Absolute { rel: String },
    #[error("{rel:?} leaves the capture folder")]
    LeavesFolder { rel: String },
    /// The part of the path that exists cannot be resolved (`existing`).
    #[error("{rel:?}: cannot resolve {}: {source}", existing.display())]
    Unresolvable {
        rel: String,
        existing: PathBuf,
        #[source]
        source: io::Error,
    },
    /// A symbolic link leads out of the folder, to `resolved`.
    #[error("{rel:?} resolves to {}, outside the capture folder", resolved.display())]
    Outside { rel: String, resolved: PathBuf },
}

/// `rel` (a path from capture.json) joined to the capture folder `dir`, or
/// why it is refused: it must be relative, must not climb out of the folder
/// with `..`, and the part of it that exists must resolve, symbolic links
/// followed, inside the folder (`resolved_dir` is `dir` resolved). So
/// `/dev/zero`, `/etc/shadow`, `../x` and `mesh.obj -> /dev/zero` are
/// refused; a file that does not exist yet is not (reading it fails later,
/// naming it).
pub(super) fn confined(dir: &Path, resolved_dir: &Path, rel: &str) -> Result<PathBuf, PathRefusal> {
    let relative = Path::new(rel);
    let mut depth = 0usize;
    for component in relative.components() {
        match component {
            Component::Prefix(_) | Component::RootDir => {
                return Err(PathRefusal::Absolute {
                    rel: rel.to_owned(),
                });
            }
            Component::ParentDir if depth == 0 => {
                return Err(PathRefusal::LeavesFolder {
                    rel: rel.to_owned(),
                });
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
        .map_err(|source| PathRefusal::Unresolvable {
            rel: rel.to_owned(),
            existing: existing.to_owned(),
            source,
        })?;
    if !resolved.starts_with(resolved_dir) {
        return Err(PathRefusal::Outside {
            rel: rel.to_owned(),
            resolved,
        });
    }
    Ok(joined)
}

pub(super) fn check_rotation(m: &DMat3) -> Result<DMat3, String> {
    let deviation = rotation_deviation(m);
    if deviation.is_nan() || deviation > ENVIRONMENT_ROTATION_TOLERANCE {
        return Err(format!(
            "not a rotation (orthonormal, det +1; deviation {deviation:.2e} > \
             {ENVIRONMENT_ROTATION_TOLERANCE:e})"
        ));
    }
    Ok(*m)
}

pub(super) fn check_pixels(image: &RgbImage) -> Result<(), String> {
    match image.first_invalid_pixel() {
        None => Ok(()),
        Some((col, row, value)) => Err(format!(
            "pixel (col {col}, row {row}) has value {value} (pixels must be finite and >= 0)"
        )),
    }
}

pub(super) fn check_equirectangular(width: u32, height: u32) -> Result<(), String> {
    if u64::from(width) != 2 * u64::from(height) {
        return Err(format!(
            "image is {width}x{height}, but an equirectangular environment must have W = 2H"
        ));
    }
    Ok(())
}
