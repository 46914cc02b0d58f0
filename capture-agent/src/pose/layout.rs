//! Where the markers are: a JSON file naming each tag's id, size and
//! placement in the object frame.
//!
//! ```json
//! { "family": "tag36h11",
//!   "markers": [ { "id": 3, "size_m": 0.12,
//!                  "world_from_marker_rows": [[1,0,0,0.8],[0,0,1,0],[0,-1,0,0.5],[0,0,0,1]] } ] }
//! ```
//!
//! The marker frame has its origin at the tag's centre, x to the right and
//! y up as the tag is printed, z out of the paper towards a viewer;
//! `size_m` is the edge of the black square (AprilTag's tag size).
//! `world_from_marker_rows` is row-major, like the capture format's poses.

use super::tag::{Tag36h11, TagBitmap};
use glam::{DMat4, DVec3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarkerLayout {
    pub family: String,
    pub markers: Vec<MarkerPlacement>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarkerPlacement {
    pub id: u32,
    pub size_m: f64,
    pub world_from_marker_rows: [[f64; 4]; 4],
}

#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a marker layout: {source}")]
    Parse {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

impl MarkerPlacement {
    pub fn world_from_marker(&self) -> DMat4 {
        rhocap_shared::pose::mat4_from_rows(self.world_from_marker_rows)
    }

    /// The black square's corners in the object frame, in the detector's
    /// order: bottom-left, bottom-right, top-right, top-left as printed.
    pub fn corners_world(&self) -> [DVec3; 4] {
        let h = self.size_m / 2.0;
        let m = self.world_from_marker();
        [(-h, -h), (h, -h), (h, h), (-h, h)].map(|(x, y)| m.transform_point3(DVec3::new(x, y, 0.0)))
    }
}

impl MarkerLayout {
    pub fn load(path: &Path) -> Result<Self, LayoutError> {
        let text = std::fs::read_to_string(path).map_err(|source| LayoutError::Read {
            path: path.to_owned(),
            source,
        })?;
        let layout: Self = serde_json::from_str(&text).map_err(|source| LayoutError::Parse {
            path: path.to_owned(),
            source,
        })?;
        layout.validate().map_err(|reason| LayoutError::Invalid {
            path: path.to_owned(),
            reason,
        })?;
        Ok(layout)
    }

    /// A layout the tracker can use: a known family, unique ids in it,
    /// positive sizes and rigid placements.
    pub fn validate(&self) -> Result<(), String> {
        if self.family != Tag36h11::NAME {
            return Err(format!(
                "family `{}`: only `{}` is supported",
                self.family,
                Tag36h11::NAME
            ));
        }
        if self.markers.is_empty() {
            return Err("`markers` is empty".into());
        }
        let count = Tag36h11::default().count();
        let mut seen = std::collections::BTreeSet::new();
        for (i, m) in self.markers.iter().enumerate() {
            let at = format!("markers[{i}] (id {})", m.id);
            if m.id >= count {
                return Err(format!("{at}: {} has ids 0..{count}", self.family));
            }
            if !seen.insert(m.id) {
                return Err(format!("{at}: the id appears twice"));
            }
            if !(m.size_m.is_finite() && m.size_m > 0.0) {
                return Err(format!("{at}: size_m must be positive, got {}", m.size_m));
            }
            let t = m.world_from_marker();
            if !t.is_finite() || t.row(3) != glam::DVec4::W {
                return Err(format!(
                    "{at}: world_from_marker_rows must be finite with last row 0 0 0 1"
                ));
            }
            let r = glam::DMat3::from_mat4(t);
            let off = (r.transpose() * r - glam::DMat3::IDENTITY)
                .to_cols_array()
                .iter()
                .fold(0f64, |a, v| a.max(v.abs()));
            if off > 1e-6 || r.determinant() < 0.0 {
                return Err(format!(
                    "{at}: world_from_marker_rows is not a rotation and translation (|RᵀR − I| = {off:.1e})"
                ));
            }
        }
        Ok(())
    }

    pub fn find(&self, id: u32) -> Option<&MarkerPlacement> {
        self.markers.iter().find(|m| m.id == id)
    }
}

/// The layout's tags as paper squares in the world, for rendering
/// synthetic frames (the bench, the synthesis, tests).
#[derive(Clone, Debug)]
pub struct PrintedMarkers {
    markers: Vec<(MarkerPlacement, DMat4, TagBitmap)>,
    /// Each tag's centre and the radius of a sphere holding its paper: a
    /// ray that misses the sphere is not transformed into the marker frame.
    bounds: Vec<(DVec3, f64)>,
}

/// Where a ray meets a printed tag.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PaperHit {
    pub distance: f64,
    pub white: bool,
}

impl PrintedMarkers {
    pub fn new(layout: &MarkerLayout) -> Self {
        let family = Tag36h11::default();
        let markers = layout
            .markers
            .iter()
            .filter_map(|m| {
                let bitmap = family.bitmap(m.id)?;
                Some((m.clone(), m.world_from_marker().inverse(), bitmap))
            })
            .collect::<Vec<_>>();
        let bounds = markers
            .iter()
            .map(|(m, _, b)| {
                let half = 0.5 * b.total_width as f64 / b.width_at_border as f64 * m.size_m;
                // The paper's half-diagonal, a little more for rounding.
                (m.world_from_marker().w_axis.truncate(), half * 1.5)
            })
            .collect();
        Self { markers, bounds }
    }

    /// The nearest tag (its paper, quiet zone included) along a ray; tags
    /// are seen from their front only.
    pub fn trace(&self, origin: DVec3, dir: DVec3) -> Option<PaperHit> {
        let mut best: Option<PaperHit> = None;
        let unit = dir.normalize();
        for ((m, marker_from_world, bitmap), (centre, radius)) in
            self.markers.iter().zip(&self.bounds)
        {
            let to = *centre - origin;
            if (to - unit * to.dot(unit)).length_squared() > radius * radius {
                continue;
            }
            let o = marker_from_world.transform_point3(origin);
            let d = marker_from_world.transform_vector3(dir);
            if !(o.z > 0.0 && d.z < 0.0) {
                continue;
            }
            let t = -o.z / d.z;
            if best.is_some_and(|b| b.distance <= t) {
                continue;
            }
            let p = (o + d * t) / m.size_m;
            if let Some(white) = bitmap.white_at(p.x, p.y) {
                best = Some(PaperHit { distance: t, white });
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(json: &str) -> Result<MarkerLayout, String> {
        let l: MarkerLayout = serde_json::from_str(json).map_err(|e| e.to_string())?;
        l.validate().map(|()| l)
    }

    const EYE: &str = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";

    #[test]
    fn layouts_are_checked_field_by_field() {
        let ok = format!(
            r#"{{"family":"tag36h11","markers":[{{"id":5,"size_m":0.1,"world_from_marker_rows":{EYE}}}]}}"#
        );
        let l = layout(&ok).unwrap();
        let c = l.markers[0].corners_world();
        assert_eq!(c[0], DVec3::new(-0.05, -0.05, 0.0));
        assert_eq!(c[2], DVec3::new(0.05, 0.05, 0.0));
        for (bad, expect) in [
            (ok.replace("tag36h11", "tag16h5"), "only `tag36h11`"),
            (ok.replace("\"id\":5", "\"id\":600"), "ids 0..587"),
            (ok.replace("0.1", "-1"), "size_m must be positive"),
            (ok.replace("[0,1,0,0]", "[0,2,0,0]"), "not a rotation"),
            (ok.replace("[0,0,0,1]]", "[0,0,1,1]]"), "last row"),
            (
                r#"{"family":"tag36h11","markers":[]}"#.to_string(),
                "is empty",
            ),
        ] {
            let e = layout(&bad).unwrap_err();
            assert!(e.contains(expect), "{bad}: {e}");
        }
        let twice = ok.replace(
            "}]}",
            &format!(r#"}},{{"id":5,"size_m":0.1,"world_from_marker_rows":{EYE}}}]}}"#),
        );
        assert!(layout(&twice).unwrap_err().contains("appears twice"));
    }

    #[test]
    fn a_missing_file_names_its_path() {
        let e = MarkerLayout::load(Path::new("/nonexistent/markers.json")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/markers.json"), "{e}");
    }

    #[test]
    fn rays_meet_the_printed_tag_from_the_front_only() {
        let l = layout(&format!(
            r#"{{"family":"tag36h11","markers":[{{"id":0,"size_m":0.8,"world_from_marker_rows":{EYE}}}]}}"#
        ))
        .unwrap();
        let printed = PrintedMarkers::new(&l);
        let down = DVec3::new(0.0, 0.0, -1.0);
        // The black border's corner cell, the quiet zone, off the paper.
        let hit = printed.trace(DVec3::new(-0.36, 0.36, 2.0), down).unwrap();
        assert_eq!(
            hit,
            PaperHit {
                distance: 2.0,
                white: false
            }
        );
        assert!(
            printed
                .trace(DVec3::new(-0.45, 0.0, 2.0), down)
                .unwrap()
                .white
        );
        assert!(printed.trace(DVec3::new(-0.6, 0.0, 2.0), down).is_none());
        assert!(
            printed.trace(DVec3::new(0.0, 0.0, -2.0), -down).is_none(),
            "back side"
        );
    }
}
