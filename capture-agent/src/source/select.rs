//! One camera of a source, as a rig file names it: the source's frames of
//! that role only (a replay holds both cameras and its poses), the rig's
//! calibration in place of the source's, and a stated exposure stamped on
//! every frame. The rig's cameras are then merged ([`super::merge`]).

use super::{CameraInfo, CameraSource, FrameExposure, SourceError, SourceItem};
use rhocap_shared::wire::CameraRole;

pub struct SelectedCamera {
    inner: Box<dyn CameraSource>,
    name: String,
    cameras: [CameraInfo; 1],
    poses: bool,
    fixed_exposure: Option<FrameExposure>,
}

impl std::fmt::Debug for SelectedCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SelectedCamera")
            .field("name", &self.name)
            .finish()
    }
}

impl SelectedCamera {
    /// `camera` replaces what `inner` has of its role, except that a
    /// calibration or response it lacks (`None`) is taken from `inner`.
    /// Poses pass only with the observation camera.
    pub fn new(
        inner: Box<dyn CameraSource>,
        mut camera: CameraInfo,
        fixed_exposure: Option<FrameExposure>,
    ) -> Result<Self, SourceError> {
        let own = inner
            .cameras()
            .iter()
            .find(|c| c.role == camera.role)
            .ok_or_else(|| SourceError::Format {
                name: inner.name().to_owned(),
                reason: format!("it has no {:?} camera", camera.role),
            })?;
        if camera.calibration.is_none() {
            camera.calibration = own.calibration;
        }
        if camera.response.is_none() {
            camera.response = own.response.clone();
        }
        Ok(Self {
            name: format!("{} ({:?} camera)", inner.name(), camera.role),
            poses: camera.role == CameraRole::Observation && inner.yields_poses(),
            inner,
            cameras: [camera],
            fixed_exposure,
        })
    }
}

impl CameraSource for SelectedCamera {
    fn name(&self) -> &str {
        &self.name
    }

    fn cameras(&self) -> &[CameraInfo] {
        &self.cameras
    }

    fn yields_poses(&self) -> bool {
        self.poses
    }

    fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError> {
        loop {
            match self.inner.next_item()? {
                None => return Ok(None),
                Some(SourceItem::Pose(p)) if self.poses => return Ok(Some(SourceItem::Pose(p))),
                Some(SourceItem::Frame(mut f)) if f.role == self.cameras[0].role => {
                    if let Some(e) = self.fixed_exposure {
                        f.exposure = Some(e);
                    }
                    return Ok(Some(SourceItem::Frame(f)));
                }
                Some(_) => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::RawFrame;
    use crate::source::pixel::PixelFormat;
    use rhocap_shared::camera::Calibration;
    use rhocap_shared::wire::{CalibrationV1, PoseV1};

    /// Both cameras' frames and a pose, like a replay.
    #[derive(Debug)]
    struct Both {
        cameras: Vec<CameraInfo>,
        items: Vec<SourceItem>,
    }

    impl CameraSource for Both {
        fn name(&self) -> &str {
            "both"
        }
        fn cameras(&self) -> &[CameraInfo] {
            &self.cameras
        }
        fn yields_poses(&self) -> bool {
            true
        }
        fn next_item(&mut self) -> Result<Option<SourceItem>, SourceError> {
            Ok((!self.items.is_empty()).then(|| self.items.remove(0)))
        }
    }

    fn camera(role: CameraRole, fx: f64) -> CameraInfo {
        CameraInfo {
            role,
            calibration: Some(CalibrationV1 {
                camera: role,
                calibration: Calibration::pinhole(2, 1, fx, fx, 1.0, 0.5),
                world_from_camera_rows: None,
            }),
            response: None,
        }
    }

    fn both() -> Box<dyn CameraSource> {
        let frame =
            |role| SourceItem::Frame(RawFrame::packed(role, PixelFormat::Grey, 2, 1, vec![1, 2]));
        let pose = SourceItem::Pose(PoseV1 {
            capture_time_micros: 0,
            world_from_camera_rows: rhocap_shared::pose::rows_from_mat4(&glam::DMat4::IDENTITY),
            reprojection_error_px: 0.0,
            markers_used: 0,
        });
        Box::new(Both {
            cameras: vec![
                camera(CameraRole::Observation, 2.0),
                camera(CameraRole::Light, 3.0),
            ],
            items: vec![
                pose,
                frame(CameraRole::Light),
                frame(CameraRole::Observation),
            ],
        })
    }

    fn drain(mut s: SelectedCamera) -> Vec<SourceItem> {
        std::iter::from_fn(|| s.next_item().unwrap()).collect()
    }

    #[test]
    fn one_role_passes_with_the_rigs_calibration_and_exposure() {
        let fixed = FrameExposure {
            exposure_micros: 500.0,
            gain: 4.0,
        };
        let s =
            SelectedCamera::new(both(), camera(CameraRole::Observation, 5.0), Some(fixed)).unwrap();
        assert_eq!(s.cameras(), &[camera(CameraRole::Observation, 5.0)]);
        assert!(s.yields_poses());
        let items = drain(s);
        assert!(matches!(items[0], SourceItem::Pose(_)), "{items:?}");
        let [_, SourceItem::Frame(f)] = &items[..] else {
            panic!("{items:?}")
        };
        assert_eq!((f.role, f.exposure), (CameraRole::Observation, Some(fixed)));
        // The light camera: its frames only, no poses; without a
        // calibration of its own, the source's.
        let mut light = camera(CameraRole::Light, 0.0);
        light.calibration = None;
        let s = SelectedCamera::new(both(), light, None).unwrap();
        assert_eq!(s.cameras(), &[camera(CameraRole::Light, 3.0)]);
        assert!(!s.yields_poses());
        let items = drain(s);
        let [SourceItem::Frame(f)] = &items[..] else {
            panic!("{items:?}")
        };
        assert_eq!((f.role, f.exposure), (CameraRole::Light, None));
    }
}
