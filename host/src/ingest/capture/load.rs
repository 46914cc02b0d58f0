//! A frame's images, read and checked ([`Capture::load_frame`]).

use std::path::Path;
use std::sync::Arc;

use crate::image::{ImageError, RgbImage};

use super::checks::check_pixels;
use super::{Capture, EnvCache, FrameEntry, FrameError, LoadedFrame};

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
        let error = |path: &Path, context: String, refusal: Refusal| FrameError {
            index: entry.index,
            path: path.to_owned(),
            reason: format!("{context}: {}", refusal.reason),
            source: refusal.source,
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
                format!("frames[{}].observation", entry.index),
                r,
            )
        })?;
        let environment = cache
            .get_or_load(&entry.environment)
            .map_err(|r| error(&entry.environment, "environment".to_owned(), r))?;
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

/// Why an image was refused: the reason as [`FrameError`] prints it, and
/// the image error behind it when reading the file failed. Clone, so that
/// [`EnvCache`] can keep a failure and hand it to every frame that asks.
#[derive(Clone, Debug)]
pub(super) struct Refusal {
    reason: String,
    source: Option<Arc<ImageError>>,
}

impl From<String> for Refusal {
    fn from(reason: String) -> Self {
        Self {
            reason,
            source: None,
        }
    }
}

/// Reads an RGB EXR, runs `check` on the size its header declares (before
/// any pixel is allocated or read), then checks its pixels.
pub(super) fn read_checked(
    path: &Path,
    check: impl FnOnce(u32, u32) -> Result<(), String>,
) -> Result<RgbImage, Refusal> {
    if !path.is_file() {
        return Err("file not found".to_owned().into());
    }
    let image = RgbImage::read_exr_checked(path, check).map_err(|e| {
        // The path is the frame error's own; the reason says the rest.
        let reason = match &e {
            ImageError::Read { source, .. } => format!("cannot read EXR: {source}"),
            ImageError::Size { reason, .. } => reason.clone(),
            other => other.to_string(),
        };
        Refusal {
            reason,
            source: Some(Arc::new(e)),
        }
    })?;
    check_pixels(&image)?;
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::{CAM, HEAD, M, check, write_fixtures};
    use super::super::{CAPTURE_FILE, read_capture};
    use super::*;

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
}
