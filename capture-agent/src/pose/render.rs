//! Synthetic frames of printed markers: the bench's input and the
//! detector tests' ground truth. Pixels near a tag are supersampled so
//! edges are anti-aliased as a lens would blur them, which is what the
//! detector's sub-pixel edge refinement expects.

use super::layout::PrintedMarkers;
use glam::{DMat4, DVec2, DVec3};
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
    render_luminance_with_rays(
        printed,
        camera.width,
        camera.height,
        |px| camera.unproject(px),
        world_from_camera,
        irradiance,
        background,
    )
}

/// [`render_luminance`] through any lens: `ray` gives the direction
/// (OpenGL camera axes) through a pixel position, `None` where the lens
/// sees nothing. A caller with a faster inverse than
/// `Calibration::unproject` (whose fisheye branch searches the model's
/// monotone range on every call) passes it here.
pub fn render_luminance_with_rays(
    printed: &PrintedMarkers,
    width: u32,
    height: u32,
    ray: impl Fn(DVec2) -> Option<DVec3>,
    world_from_camera: &DMat4,
    irradiance: f64,
    background: f64,
) -> Vec<f32> {
    let origin = world_from_camera.w_axis.truncate();
    let shade = |px: DVec2| -> Option<f64> {
        let d = ray(px)?;
        let dir = world_from_camera.transform_vector3(d).normalize();
        printed.trace(origin, dir).map(|hit| {
            let rho = if hit.white { PAPER_WHITE } else { INK_BLACK };
            rho * irradiance / std::f64::consts::PI
        })
    };
    const N: u32 = 4;
    let (w, h) = (width, height);
    // Pixel corners are shared by four pixels: shaded once each.
    let corners: Vec<Option<f64>> = (0..(w + 1) * (h + 1))
        .map(|i| shade(DVec2::new((i % (w + 1)) as f64, (i / (w + 1)) as f64)))
        .collect();
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let corner = DVec2::new(x as f64, y as f64);
            let centre = shade(corner + 0.5);
            // Only pixels whose corners disagree need the subsamples.
            let at = |dx: u32, dy: u32| corners[((y + dy) * (w + 1) + x + dx) as usize];
            let edge = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .any(|&(dx, dy)| at(dx, dy) != centre);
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
