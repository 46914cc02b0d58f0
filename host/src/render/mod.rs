//! The virtual replica on the CPU (the reference for the GPU pass) and the
//! tone mapping that turns an HDR frame into a viewable PNG.

use crate::image::{RgbImage, RgbaImage};
use crate::scene::{Mesh, RayCaster};
use glam::{DMat4, DVec2};
use rhocap_shared::camera::Calibration;

/// The replica as the CPU renders it: a ray per pixel; where it meets the
/// object, the albedo estimate at the hit's texel times the irradiance that
/// `irradiance_at(col, row)` gives for that texel (the backend's own E
/// model, so every lighting rung is shown as it estimated), over `π`; the
/// observation where it misses or the texel has no estimate.
pub fn cpu_replica(
    mesh: &Mesh,
    caster: &RayCaster,
    albedo: &RgbaImage,
    camera: &Calibration,
    world_from_camera: &DMat4,
    observation: &RgbImage,
    irradiance_at: impl Fn(u32, u32) -> Option<[f64; 3]> + Sync,
) -> RgbImage {
    use rayon::prelude::*;
    let origin = world_from_camera.w_axis.truncate();
    let (aw, ah) = (albedo.width, albedo.height);
    let pixels = (0..camera.width * camera.height)
        .into_par_iter()
        .map(|i| {
            let (col, row) = (i % camera.width, i / camera.width);
            let background = observation.get(col, row);
            let px = DVec2::new(col as f64 + 0.5, row as f64 + 0.5);
            let Some(d) = camera.unproject(px) else {
                return background;
            };
            let dir = world_from_camera.transform_vector3(d).normalize();
            let Some(hit) = caster.closest_hit(origin, dir, 0.0, f64::INFINITY) else {
                return background;
            };
            let uv = mesh.uv(hit.triangle as usize, hit.bary);
            let c = ((uv.x.max(0.0) * aw as f64) as u32).min(aw - 1);
            let r = (((1.0 - uv.y).max(0.0) * ah as f64) as u32).min(ah - 1);
            let rho = albedo.get(c, r);
            if !(rho[3] > 0.0) {
                return background;
            }
            let Some(e) = irradiance_at(c, r) else {
                return background;
            };
            [0, 1, 2].map(|k| (rho[k] as f64 * e[k] / std::f64::consts::PI) as f32)
        })
        .collect();
    RgbImage {
        width: camera.width,
        height: camera.height,
        pixels,
    }
}

/// The paper's gamma tone mapping: (L / L_max)^(1/2.2), with L_max the
/// 99th percentile of the frame's luminance, as 8-bit sRGB-ish RGB.
pub fn tone_map(img: &RgbImage) -> Vec<u8> {
    let mut lum: Vec<f32> = img
        .pixels
        .iter()
        .map(|p| 0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2])
        .filter(|v| v.is_finite())
        .collect();
    lum.sort_by(f32::total_cmp);
    let l_max = lum
        .get(lum.len().saturating_sub(1) * 99 / 100)
        .copied()
        .unwrap_or(1.0)
        .max(1e-12);
    img.pixels
        .iter()
        .flat_map(|p| p.map(|v| ((v / l_max).clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0 + 0.5) as u8))
        .collect()
}

/// Writes an 8-bit RGB PNG.
pub fn write_png(
    path: &std::path::Path,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> std::io::Result<()> {
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut enc = png::Encoder::new(file, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(std::io::Error::other)?;
    w.write_image_data(rgb).map_err(std::io::Error::other)?;
    w.finish().map_err(std::io::Error::other)
}

/// Reads an 8-bit RGB PNG (golden images in tests).
pub fn read_png(path: &std::path::Path) -> std::io::Result<(u32, u32, Vec<u8>)> {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path)?));
    let mut reader = decoder.read_info().map_err(std::io::Error::other)?;
    let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let info = reader.next_frame(&mut buf).map_err(std::io::Error::other)?;
    buf.truncate(info.buffer_size());
    Ok((info.width, info.height, buf))
}
