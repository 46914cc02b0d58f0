//! The observation camera's pose from fiducial markers.
//!
//! - [`layout`]: where the markers are (a JSON file), and the printed tags
//!   as geometry for synthetic frames.
//! - [`tag`]: the tag36h11 bitmaps from the AprilTag library's tables.
//! - [`detect`]: an 8-bit view of the radiance frame and AprilTag detection.
//! - [`pnp`]: every seen marker's corners in one perspective-n-point fit,
//!   refined on pixel error, outlying markers dropped.
//! - [`render`]: synthetic marker frames (bench, tests).
//!
//! A pose carries its frame's capture time, so the host can interpolate
//! poses to observation times (the tracking-lag problem the paper names).

pub mod detect;
pub mod layout;
pub mod pnp;
pub mod render;
pub mod tag;

use detect::{DetectError, DetectorOptions, Gray8, MarkerDetection, MarkerDetector};
use layout::MarkerLayout;
use pnp::PoseFit;
use rhocap_shared::camera::Calibration;
use rhocap_shared::wire::PoseV1;

#[derive(Clone, Debug, PartialEq)]
pub struct TrackerOptions {
    pub layout: MarkerLayout,
    pub detector: DetectorOptions,
    /// Poses whose corners' RMS reprojection error exceeds this are not sent.
    pub max_rms_px: f64,
}

impl TrackerOptions {
    pub fn new(layout: MarkerLayout) -> Self {
        Self {
            layout,
            detector: DetectorOptions::default(),
            max_rms_px: 2.0,
        }
    }
}

/// What one frame gave.
#[derive(Clone, Debug, PartialEq)]
pub enum TrackOutcome {
    Pose {
        pose: PoseV1,
        fit: Box<PoseFit>,
    },
    /// No marker of the layout was found (tags of other ids are ignored).
    NoMarkers {
        detected: usize,
    },
    /// Markers were found but the fit is not trustworthy.
    Rejected {
        reason: String,
    },
}

/// Counters over a stream.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TrackerStats {
    pub frames: u64,
    pub poses: u64,
    pub no_markers: u64,
    pub rejected: u64,
    /// Sum of the sent poses' RMS reprojection errors (for the mean).
    pub rms_px_sum: f64,
}

impl TrackerStats {
    pub fn line(&self) -> String {
        let mean = if self.poses > 0 {
            self.rms_px_sum / self.poses as f64
        } else {
            f64::NAN
        };
        format!(
            "marker poses: {} of {} frames (mean reprojection {mean:.2} px); {} without markers, {} rejected",
            self.poses, self.frames, self.no_markers, self.rejected
        )
    }
}

pub struct PoseTracker {
    camera: Calibration,
    options: TrackerOptions,
    detector: MarkerDetector,
    pub stats: TrackerStats,
}

impl std::fmt::Debug for PoseTracker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PoseTracker")
            .field("markers", &self.options.layout.markers.len())
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl PoseTracker {
    pub fn new(camera: Calibration, options: TrackerOptions) -> Result<Self, DetectError> {
        let detector = MarkerDetector::new(options.detector)?;
        Ok(Self {
            camera,
            options,
            detector,
            stats: TrackerStats::default(),
        })
    }

    /// The pose at `capture_time_micros` from a frame's linear RGB radiance.
    pub fn track_rgb(
        &mut self,
        rgb: &[f32],
        width: u32,
        height: u32,
        capture_time_micros: u64,
    ) -> Result<TrackOutcome, DetectError> {
        let gray = Gray8::from_rgb(rgb, width, height);
        self.track_gray(&gray, capture_time_micros)
    }

    pub fn track_gray(
        &mut self,
        gray: &Gray8,
        capture_time_micros: u64,
    ) -> Result<TrackOutcome, DetectError> {
        let detections = self.detector.detect(gray)?;
        let outcome = self.fit(&detections, gray, capture_time_micros);
        self.stats.frames += 1;
        match &outcome {
            TrackOutcome::Pose { fit, .. } => {
                self.stats.poses += 1;
                self.stats.rms_px_sum += fit.rms_reprojection_px;
            }
            TrackOutcome::NoMarkers { .. } => self.stats.no_markers += 1,
            TrackOutcome::Rejected { .. } => self.stats.rejected += 1,
        }
        Ok(outcome)
    }

    fn fit(
        &self,
        detections: &[MarkerDetection],
        gray: &Gray8,
        capture_time_micros: u64,
    ) -> TrackOutcome {
        if gray.width != self.camera.width || gray.height != self.camera.height {
            return TrackOutcome::Rejected {
                reason: format!(
                    "frame is {}×{}, the calibration {}×{}",
                    gray.width, gray.height, self.camera.width, self.camera.height
                ),
            };
        }
        let points = pnp::correspondences(detections, &self.options.layout);
        if points.is_empty() {
            return TrackOutcome::NoMarkers {
                detected: detections.len(),
            };
        }
        let Some(fit) = pnp::solve(&self.camera, &points) else {
            return TrackOutcome::Rejected {
                reason: format!("no pose fits the {} corners", points.len()),
            };
        };
        if !(fit.rms_reprojection_px <= self.options.max_rms_px) {
            return TrackOutcome::Rejected {
                reason: format!(
                    "reprojection error {:.2} px exceeds {:.2} px",
                    fit.rms_reprojection_px, self.options.max_rms_px
                ),
            };
        }
        let pose = PoseV1 {
            capture_time_micros,
            world_from_camera_rows: rhocap_shared::pose::rows_from_mat4(&fit.world_from_camera),
            reprojection_error_px: fit.rms_reprojection_px as f32,
            markers_used: fit.markers_used.len().min(u8::MAX as usize) as u8,
        };
        TrackOutcome::Pose {
            pose,
            fit: Box::new(fit),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DMat4, DQuat, DVec3};
    use layout::{MarkerPlacement, PrintedMarkers};

    /// Eight tags in a ring on a table (y up), facing up.
    fn ring(size_m: f64) -> MarkerLayout {
        let markers = (0..8)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / 8.0;
                // Marker z (out of the paper) = world +y; marker y = world −z turned by a.
                let m = DMat4::from_translation(DVec3::new(0.6 * a.cos(), 0.0, 0.6 * a.sin()))
                    * DMat4::from_rotation_y(-a)
                    * DMat4::from_rotation_x(-std::f64::consts::FRAC_PI_2);
                MarkerPlacement {
                    id: 10 + i,
                    size_m,
                    world_from_marker_rows: rhocap_shared::pose::rows_from_mat4(&m),
                }
            })
            .collect();
        MarkerLayout {
            family: "tag36h11".into(),
            markers,
        }
    }

    fn check(eye: DVec3, size_m: f64, max_deg: f64, max_m: f64, min_markers: usize) {
        let layout = ring(size_m);
        layout.validate().unwrap();
        let camera = Calibration::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0);
        let truth = rhocap_shared::pose::world_from_camera_looking_at(eye, DVec3::ZERO);
        let lum =
            render::render_luminance(&PrintedMarkers::new(&layout), &camera, &truth, 3.0, 0.3);
        let gray = Gray8::from_luminance(&lum, 640, 480);
        let mut options = TrackerOptions::new(layout);
        options.detector.decimate = 1.0;
        let mut tracker = PoseTracker::new(camera, options).unwrap();
        let outcome = tracker.track_gray(&gray, 1234).unwrap();
        let TrackOutcome::Pose { pose, fit } = outcome else {
            panic!("eye {eye}: {outcome:?}");
        };
        assert_eq!(pose.capture_time_micros, 1234);
        let got = pose.world_from_camera();
        let deg = DQuat::from_mat4(&got)
            .angle_between(DQuat::from_mat4(&truth))
            .to_degrees();
        let m = (got.w_axis - truth.w_axis).truncate().length();
        assert!(
            deg <= max_deg && m <= max_m && fit.markers_used.len() >= min_markers,
            "eye {eye}: {deg:.3}° {:.1} mm, {} markers, rms {:.3} px",
            m * 1e3,
            fit.markers_used.len(),
            fit.rms_reprojection_px
        );
        assert!(fit.rms_reprojection_px < 0.5, "{fit:?}");
    }

    #[test]
    fn rendered_tags_give_the_camera_pose() {
        check(DVec3::new(0.2, 1.6, 0.9), 0.12, 0.2, 0.005, 6);
        check(DVec3::new(-1.4, 0.9, 0.3), 0.12, 0.3, 0.01, 4);
    }

    /// The detector's corners against the true corners' projections: no
    /// systematic offset (both put pixel (i, j)'s centre at (i + ½, j + ½)).
    #[test]
    fn detected_corners_sit_on_the_projected_corners() {
        let layout = ring(0.12);
        let camera = Calibration::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0);
        let truth = rhocap_shared::pose::world_from_camera_looking_at(
            DVec3::new(0.1, 1.6, 0.3),
            DVec3::ZERO,
        );
        let lum =
            render::render_luminance(&PrintedMarkers::new(&layout), &camera, &truth, 3.0, 0.3);
        let gray = Gray8::from_luminance(&lum, 640, 480);
        let mut detector = MarkerDetector::new(DetectorOptions {
            decimate: 1.0,
            ..DetectorOptions::default()
        })
        .unwrap();
        let detections = detector.detect(&gray).unwrap();
        assert_eq!(detections.len(), 8, "{detections:?}");
        let camera_from_world = truth.inverse();
        let (mut sum, mut worst, mut n) = (glam::DVec2::ZERO, 0f64, 0.0);
        for d in &detections {
            let m = layout.find(d.id).expect("a layout id");
            for (px, world) in d.corners_px.iter().zip(m.corners_world()) {
                let expect = camera
                    .project(camera_from_world.transform_point3(world))
                    .unwrap();
                sum += *px - expect;
                worst = worst.max((*px - expect).length());
                n += 1.0;
            }
        }
        let mean = sum / n;
        assert!(
            mean.length() < 0.1 && worst < 1.0,
            "mean offset {mean}, worst {worst} px"
        );
    }

    #[test]
    fn a_frame_without_the_layouts_tags_gives_no_pose() {
        let camera = Calibration::pinhole(320, 240, 250.0, 250.0, 160.0, 120.0);
        let mut tracker = PoseTracker::new(camera, TrackerOptions::new(ring(0.1))).unwrap();
        let blank = Gray8 {
            width: 320,
            height: 240,
            pixels: vec![90; 320 * 240],
        };
        assert_eq!(
            tracker.track_gray(&blank, 0).unwrap(),
            TrackOutcome::NoMarkers { detected: 0 }
        );
        let wrong = Gray8 {
            width: 64,
            height: 48,
            pixels: vec![90; 64 * 48],
        };
        assert!(matches!(
            tracker.track_gray(&wrong, 0).unwrap(),
            TrackOutcome::Rejected { .. }
        ));
        assert_eq!((tracker.stats.no_markers, tracker.stats.rejected), (1, 1));
    }
}
