//! The light camera's placement (`rhocap-agent calibrate placement`): its
//! rotation in the world (marker) frame, from images in which it sees the
//! markers of the world's layout, the one `stream --markers` tracks the
//! observation camera with.
//!
//! The light camera is fixed, so one pose explains every image: the
//! corners of all images are solved together (SQPnP, then
//! Levenberg–Marquardt on pixel error through the calibration's own lens
//! model, fisheye included; [`crate::pose::pnp`]). Each image is also
//! solved alone, and the largest angle between its rotation and the joint
//! one tells whether the camera moved between images or a tag was misread.

use crate::pose::detect::{DetectError, DetectorOptions, Gray8, MarkerDetector};
use crate::pose::layout::MarkerLayout;
use crate::pose::pnp::{Correspondence, correspondences, solve};
use glam::{DMat3, DQuat};
use rhocap_shared::camera::Calibration;
use serde::Serialize;

/// Images whose rotations differ from the joint one by more than this are
/// named in [`Placement::warnings`]: far above what corner noise gives
/// (0.01–0.05° on rendered images), far below a bumped mount.
pub const SPREAD_WARNING_DEG: f64 = 0.5;

/// One image's part in the placement.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlacementView {
    pub name: String,
    pub markers: usize,
    /// RMS reprojection error of this image's corners under the joint pose.
    pub rms_px: f64,
    /// Angle between this image's own rotation and the joint one (None
    /// where the image alone does not determine a pose).
    pub angle_from_joint_deg: Option<f64>,
}

/// The joint pose and how well it fits.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Placement {
    /// Camera to world rotation, row-major, OpenGL camera axes (the camera
    /// looks along −z): the rig file's `world_from_camera`.
    pub world_from_camera_rows: [[f64; 3]; 3],
    /// Where the camera is in the world, metres (the rig does not need it:
    /// the environment is at infinity; a check against the mount).
    pub position_m: [f64; 3],
    pub rms_px: f64,
    pub max_px: f64,
    pub markers_used: Vec<u32>,
    /// Markers the fit left out as outliers (misread or moved).
    pub markers_dropped: Vec<u32>,
    pub views: Vec<PlacementView>,
    pub warnings: Vec<String>,
}

impl Placement {
    pub fn world_from_camera(&self) -> DMat3 {
        DMat3::from_cols_array_2d(&self.world_from_camera_rows).transpose()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PlacementError {
    #[error("no images")]
    NoImages,
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error(
        "{name}: no marker of the layout seen (its ids are {ids}); the light camera must see at least one whole marker"
    )]
    NoMarkers { name: String, ids: String },
    #[error("{name} is {width}×{height}, the calibration {cal_width}×{cal_height}")]
    Size {
        name: String,
        width: u32,
        height: u32,
        cal_width: u32,
        cal_height: u32,
    },
    #[error(
        "the corners of {images} image(s) give no pose (behind the camera through this calibration, or a degenerate layout)"
    )]
    NoPose { images: usize },
}

/// The light camera's placement from `images` (name, 8-bit grey image of
/// the calibration's size) of the markers of `layout`.
pub fn place(
    camera: &Calibration,
    layout: &MarkerLayout,
    images: &[(String, Gray8)],
) -> Result<Placement, PlacementError> {
    if images.is_empty() {
        return Err(PlacementError::NoImages);
    }
    // Full resolution: a fisheye makes the tags small.
    let mut detector = MarkerDetector::new(DetectorOptions {
        decimate: 1.0,
        ..DetectorOptions::default()
    })?;
    let mut per_image: Vec<(&str, Vec<Correspondence>)> = Vec::new();
    for (name, gray) in images {
        if (gray.width, gray.height) != (camera.width, camera.height) {
            return Err(PlacementError::Size {
                name: name.clone(),
                width: gray.width,
                height: gray.height,
                cal_width: camera.width,
                cal_height: camera.height,
            });
        }
        let points = correspondences(&detector.detect(gray)?, layout);
        if points.is_empty() {
            let ids: Vec<String> = layout.markers.iter().map(|m| m.id.to_string()).collect();
            return Err(PlacementError::NoMarkers {
                name: name.clone(),
                ids: ids.join(", "),
            });
        }
        per_image.push((name, points));
    }
    let all: Vec<Correspondence> = per_image.iter().flat_map(|(_, p)| p.clone()).collect();
    let joint = solve(camera, &all).ok_or(PlacementError::NoPose {
        images: images.len(),
    })?;
    let rotation = DMat3::from_mat4(joint.world_from_camera);
    let joint_q = DQuat::from_mat3(&rotation);
    let mut warnings = Vec::new();
    let views = per_image
        .iter()
        .map(|(name, points)| {
            let angle = solve(camera, points).map(|own| {
                let q = DQuat::from_mat3(&DMat3::from_mat4(own.world_from_camera));
                q.angle_between(joint_q).to_degrees()
            });
            if let Some(a) = angle.filter(|a| *a > SPREAD_WARNING_DEG) {
                warnings.push(format!(
                    "{name}: its own rotation is {a:.2}° from the joint one (over {SPREAD_WARNING_DEG}°): did the camera move, or is a tag misread?"
                ));
            }
            let mut ids: Vec<u32> = points.iter().map(|p| p.marker_id).collect();
            ids.dedup();
            PlacementView {
                name: name.to_string(),
                markers: ids.len(),
                rms_px: rms_under(camera, &joint.world_from_camera, points),
                angle_from_joint_deg: angle,
            }
        })
        .collect();
    let position = joint.world_from_camera.w_axis.truncate();
    // Each image lists its markers again: once each.
    let once = |mut ids: Vec<u32>| {
        ids.sort_unstable();
        ids.dedup();
        ids
    };
    Ok(Placement {
        world_from_camera_rows: rotation.transpose().to_cols_array_2d(),
        position_m: position.to_array(),
        rms_px: joint.rms_reprojection_px,
        max_px: joint.max_reprojection_px,
        markers_used: once(joint.markers_used),
        markers_dropped: once(joint.markers_dropped),
        views,
        warnings,
    })
}

/// RMS pixel error of `points` seen from `world_from_camera` (infinite
/// where a corner does not project).
fn rms_under(
    camera: &Calibration,
    world_from_camera: &glam::DMat4,
    points: &[Correspondence],
) -> f64 {
    let camera_from_world = world_from_camera.inverse();
    let mut sum = 0.0;
    for c in points {
        match camera.project(camera_from_world.transform_point3(c.world)) {
            Some(px) => sum += (px - c.pixel).length_squared(),
            None => return f64::INFINITY,
        }
    }
    (sum / points.len().max(1) as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::board::grid_layout;
    use crate::calibrate::synthetic::render_markers;
    use crate::calibrate::{Intrinsics, LensModel};
    use glam::{DMat4, DVec3};

    /// A 190° fisheye, 800 × 800, as a light camera's.
    pub(crate) fn light_camera() -> Calibration {
        Intrinsics {
            model: LensModel::OpenCvFisheye,
            fx: 240.0,
            fy: 240.0,
            cx: 400.0,
            cy: 400.0,
            distortion: [0.02, -0.005, 1e-3, -1e-4],
        }
        .calibration(800, 800)
    }

    /// The table's markers: a 3 × 2 grid of 8 cm tags on the plane z = 0.
    pub(crate) fn table() -> MarkerLayout {
        grid_layout(3, 2, 0, 0.08, 0.11)
    }

    /// The camera 0.35 m above the table, its axis tilted `tilt_deg` from
    /// straight down and turned `turn_deg` about the vertical.
    pub(crate) fn pose(tilt_deg: f64, turn_deg: f64) -> DMat4 {
        // OpenGL axes: looking along −z is looking down at the table.
        let r = DMat3::from_rotation_z(turn_deg.to_radians())
            * DMat3::from_rotation_x(tilt_deg.to_radians());
        DMat4::from_cols(
            r.x_axis.extend(0.0),
            r.y_axis.extend(0.0),
            r.z_axis.extend(0.0),
            DVec3::new(0.03, -0.02, 0.35).extend(1.0),
        )
    }

    pub(crate) fn image(
        camera: &Calibration,
        layout: &MarkerLayout,
        world_from_camera: &DMat4,
    ) -> Gray8 {
        Gray8 {
            width: camera.width,
            height: camera.height,
            pixels: render_markers(camera, layout, world_from_camera)
                .iter()
                .map(|&c| c as u8)
                .collect(),
        }
    }

    fn angle_deg(a: DMat3, b: DMat3) -> f64 {
        DQuat::from_mat3(&a)
            .angle_between(DQuat::from_mat3(&b))
            .to_degrees()
    }

    #[test]
    fn a_fisheye_seeing_the_table_s_markers_finds_its_rotation() {
        let (camera, layout) = (light_camera(), table());
        let truth = pose(25.0, 40.0);
        let seen = image(&camera, &layout, &truth);
        let images: Vec<(String, Gray8)> = (0..2)
            .map(|i| (format!("light{i}.png"), seen.clone()))
            .collect();
        let p = place(&camera, &layout, &images).unwrap();
        // Measured: 0.104°, RMS 0.14 px. The detector fits straight edges
        // to tags the fisheye curves (docs: calibrate intrinsics), which
        // biases the corners by about a tenth of a pixel.
        let err = angle_deg(p.world_from_camera(), DMat3::from_mat4(truth));
        assert!(err < 0.2, "{err}° off: {p:?}");
        let moved = (DVec3::from_array(p.position_m) - truth.w_axis.truncate()).length();
        assert!(moved < 5e-3, "{moved} m off: {p:?}");
        assert!(p.rms_px < 0.5 && p.warnings.is_empty(), "{p:?}");
        assert_eq!(p.markers_used, vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(p.views.len(), 2);
        assert!(p.views.iter().all(|v| v.markers == 6), "{p:?}");
    }

    #[test]
    fn a_camera_that_moved_between_images_is_named() {
        let (camera, layout) = (light_camera(), table());
        let images = vec![
            (
                "still.png".to_string(),
                image(&camera, &layout, &pose(25.0, 40.0)),
            ),
            (
                "bumped.png".to_string(),
                image(&camera, &layout, &pose(27.0, 40.0)),
            ),
        ];
        let p = place(&camera, &layout, &images).unwrap();
        assert!(
            p.warnings.iter().any(|w| w.starts_with("bumped.png")),
            "{:?}",
            p.warnings
        );
    }

    #[test]
    fn images_without_the_markers_or_of_another_size_are_refused_by_name() {
        let (camera, layout) = (light_camera(), table());
        // Looking up, away from the table.
        let away = image(&camera, &layout, &pose(180.0, 0.0));
        let e = place(&camera, &layout, &[("sky.png".into(), away)]).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("sky.png: no marker of the layout seen (its ids are 0, 1"),
            "{e}"
        );
        let small = Gray8 {
            width: 10,
            height: 10,
            pixels: vec![0; 100],
        };
        let e = place(&camera, &layout, &[("small.png".into(), small)]).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("small.png is 10×10, the calibration 800×800"),
            "{e}"
        );
        assert!(matches!(
            place(&camera, &layout, &[]),
            Err(PlacementError::NoImages)
        ));
    }
}
