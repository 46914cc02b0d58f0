//! The calibration board: a marker layout whose tags all lie in the plane
//! z = 0 of its frame, and the corners of it found in an image.

use crate::pose::detect::{DetectError, DetectorOptions, Gray8, MarkerDetection, MarkerDetector};
use crate::pose::layout::{MarkerLayout, MarkerPlacement};
use glam::{DMat4, DVec2};
use std::collections::BTreeMap;

/// Tags with a corner nearer the image's edge than this (pixels) are not
/// used.
pub const BORDER_MARGIN_PX: f64 = 3.0;

/// A planar board: each marker's four corners on the plane, in the
/// detector's corner order.
#[derive(Clone, Debug, PartialEq)]
pub struct Board {
    corners: BTreeMap<u32, [DVec2; 4]>,
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BoardError {
    #[error(
        "markers[{index}] (id {id}): a corner lies {z:.3e} m off the board plane z = 0 \
         (a calibration board is flat: every marker's world_from_marker must keep z = 0)"
    )]
    NotPlanar { index: usize, id: u32, z: f64 },
}

/// One corner of the board seen in an image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoardPoint {
    pub marker_id: u32,
    /// On the board plane, metres.
    pub board: DVec2,
    /// In the image, pixels (corner-origin convention).
    pub pixel: DVec2,
}

/// The board as one image shows it.
#[derive(Clone, Debug, PartialEq)]
pub struct BoardView {
    /// The image's name in messages (its path).
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub points: Vec<BoardPoint>,
}

impl BoardView {
    pub fn markers(&self) -> usize {
        let mut ids: Vec<u32> = self.points.iter().map(|p| p.marker_id).collect();
        ids.dedup();
        ids.len()
    }
}

impl Board {
    /// The layout as a board; refused unless every corner is on z = 0.
    pub fn from_layout(layout: &MarkerLayout) -> Result<Self, BoardError> {
        let extent = layout
            .markers
            .iter()
            .flat_map(MarkerPlacement::corners_world)
            .map(|c| c.abs().max_element())
            .fold(1.0, f64::max);
        let mut corners = BTreeMap::new();
        for (index, m) in layout.markers.iter().enumerate() {
            let world = m.corners_world();
            if let Some(c) = world.iter().find(|c| !(c.z.abs() <= 1e-9 * extent)) {
                return Err(BoardError::NotPlanar {
                    index,
                    id: m.id,
                    z: c.z,
                });
            }
            corners.insert(m.id, world.map(|c| c.truncate()));
        }
        Ok(Self { corners })
    }

    pub fn markers(&self) -> usize {
        self.corners.len()
    }

    /// Every marker's corners on the board plane.
    pub fn all_corners(&self) -> Vec<DVec2> {
        self.corners.values().flatten().copied().collect()
    }

    /// The detections' corners that belong to the board. A tag of the
    /// board found twice in one image (a second print in view) cannot be
    /// told apart, so neither is used; nor is a tag with a corner within
    /// [`BORDER_MARGIN_PX`] of the image's edge (or beyond it), whose
    /// edges the frame cuts: the detector extrapolates such corners, up to
    /// 5 px off on rendered boards.
    pub fn view(
        &self,
        name: &str,
        width: u32,
        height: u32,
        detections: &[MarkerDetection],
    ) -> BoardView {
        let mut seen: BTreeMap<u32, usize> = BTreeMap::new();
        for d in detections {
            *seen.entry(d.id).or_default() += 1;
        }
        let points = detections
            .iter()
            .filter(|d| seen[&d.id] == 1)
            .filter(|d| {
                let (w, h) = (f64::from(width), f64::from(height));
                d.corners_px.iter().all(|c| {
                    c.x >= BORDER_MARGIN_PX
                        && c.y >= BORDER_MARGIN_PX
                        && c.x <= w - BORDER_MARGIN_PX
                        && c.y <= h - BORDER_MARGIN_PX
                })
            })
            .filter_map(|d| Some((d, self.corners.get(&d.id)?)))
            .flat_map(|(d, board)| {
                d.corners_px
                    .iter()
                    .zip(board)
                    .map(|(&pixel, &board)| BoardPoint {
                        marker_id: d.id,
                        board,
                        pixel,
                    })
            })
            .collect();
        BoardView {
            name: name.to_owned(),
            width,
            height,
            points,
        }
    }
}

/// Finds the board in images: the agent's AprilTag detector at full
/// resolution (no decimation: corners are worth the time here).
pub struct BoardDetector {
    board: Board,
    detector: MarkerDetector,
}

impl std::fmt::Debug for BoardDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BoardDetector")
            .field("markers", &self.board.markers())
            .finish_non_exhaustive()
    }
}

impl BoardDetector {
    pub fn new(board: Board, threads: u8) -> Result<Self, DetectError> {
        let detector = MarkerDetector::new(DetectorOptions {
            decimate: 1.0,
            threads: threads.max(1),
            ..DetectorOptions::default()
        })?;
        Ok(Self { board, detector })
    }

    pub fn detect(&mut self, name: &str, gray: &Gray8) -> Result<BoardView, DetectError> {
        let detections = self.detect_markers(gray)?;
        Ok(self.board.view(name, gray.width, gray.height, &detections))
    }

    /// The tags in `gray`, board or not.
    pub fn detect_markers(&mut self, gray: &Gray8) -> Result<Vec<MarkerDetection>, DetectError> {
        self.detector.detect(gray)
    }

    pub fn board(&self) -> &Board {
        &self.board
    }
}

/// A `cols` × `rows` grid of tags (ids from `first_id`, row by row from
/// the top left as printed), `size_m` black squares every `pitch_m`, centred
/// on the board's origin, facing +z.
pub fn grid_layout(cols: u32, rows: u32, first_id: u32, size_m: f64, pitch_m: f64) -> MarkerLayout {
    let markers = (0..rows)
        .flat_map(|r| (0..cols).map(move |c| (r, c)))
        .map(|(r, c)| {
            let x = (f64::from(c) - 0.5 * f64::from(cols - 1)) * pitch_m;
            let y = (0.5 * f64::from(rows - 1) - f64::from(r)) * pitch_m;
            MarkerPlacement {
                id: first_id + r * cols + c,
                size_m,
                world_from_marker_rows: rhocap_shared::pose::rows_from_mat4(
                    &DMat4::from_translation(glam::DVec3::new(x, y, 0.0)),
                ),
            }
        })
        .collect();
    MarkerLayout {
        family: "tag36h11".into(),
        markers,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_layout_off_its_plane_is_not_a_board() {
        let mut layout = grid_layout(3, 2, 0, 0.04, 0.05);
        layout.validate().unwrap();
        let board = Board::from_layout(&layout).unwrap();
        assert_eq!(board.markers(), 6);
        // Tilting one marker about x lifts two of its corners off z = 0.
        let m = DMat4::from_rotation_x(0.1);
        layout.markers[4].world_from_marker_rows = rhocap_shared::pose::rows_from_mat4(&m);
        let e = Board::from_layout(&layout).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("markers[4] (id 4): a corner lies"),
            "{e}"
        );
    }

    #[test]
    fn a_tag_seen_twice_is_not_used() {
        let board = Board::from_layout(&grid_layout(2, 1, 7, 0.04, 0.05)).unwrap();
        let d = |id| MarkerDetection {
            id,
            corners_px: [DVec2::splat(5.0); 4],
            decision_margin: 50.0,
            hamming: 0,
        };
        let view = board.view("x.png", 10, 10, &[d(7), d(8), d(8), d(99)]);
        assert_eq!(view.markers(), 1);
        assert_eq!(view.points.len(), 4);
        assert!(view.points.iter().all(|p| p.marker_id == 7));
        // Corners within 3 px of the edge: the tag is cut by the frame.
        let mut near = d(7);
        near.corners_px[2] = DVec2::new(7.5, 5.0);
        assert!(board.view("x.png", 10, 10, &[near]).points.is_empty());
        near.corners_px[2] = DVec2::new(7.0, 5.0);
        assert_eq!(board.view("x.png", 10, 10, &[near]).points.len(), 4);
    }
}
