//! Synthetic frames of printed markers: the bench's input and the
//! detector tests' ground truth. Pixels near a tag are supersampled so
//! edges are anti-aliased as a lens would blur them, which is what the
//! detector's sub-pixel edge refinement expects.

use super::layout::PrintedMarkers;
use glam::{DMat4, DVec2};
use rhocap_shared::camera::Calibration;

/// Reflectance of the printed tag's white and black.
pub const PAPER_WHITE: f64 = 0.8;
pub const INK_BLACK: f64 = 0.04;

/// Luminance seen by `camera` at `world_from_camera`: paper under
/// `irradiance` (white or black, Lambertian), `background` elsewhere.
pub fn render_luminance(
    printed: &PrintedMarkers,
    camera: &Calibration,
    world_from_camera: &DMat4,
    irradiance: f64,
    background: f64,
) -> Vec<f32> {
    let origin = world_from_camera.w_axis.truncate();
    let shade = |px: DVec2| -> Option<f64> {
        let d = camera.unproject(px)?;
        let dir = world_from_camera.transform_vector3(d).normalize();
        printed.trace(origin, dir).map(|hit| {
            let rho = if hit.white { PAPER_WHITE } else { INK_BLACK };
            rho * irradiance / std::f64::consts::PI
        })
    };
    const N: u32 = 4;
    let (w, h) = (camera.width, camera.height);
    (0..w * h)
        .map(|i| {
            let corner = DVec2::new((i % w) as f64, (i / w) as f64);
            let centre = shade(corner + 0.5);
            // Only pixels whose corners disagree need the subsamples.
            let edge = [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)]
                .iter()
                .any(|&(x, y)| shade(corner + DVec2::new(x, y)) != centre);
            if !edge {
                return centre.unwrap_or(background) as f32;
            }
            let mut sum = 0.0;
            for s in 0..N * N {
                let sub = DVec2::new(
                    ((s % N) as f64 + 0.5) / N as f64,
                    ((s / N) as f64 + 0.5) / N as f64,
                );
                sum += shade(corner + sub).unwrap_or(background);
            }
            (sum / (N * N) as f64) as f32
        })
        .collect()
}
