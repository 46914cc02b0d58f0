//! What a light camera films of a lat-long environment map: the images
//! `rhocap-gige-scene --light` serves, the inverse of the agent's
//! `rhocap_agent::reparam::LatLongTable`.
//!
//! Each pixel's centre is unprojected through the calibration to a ray in
//! camera axes (`Calibration::unproject`, OpenGL: the camera looks along
//! −z), rotated into the world by `world_from_camera`, and the map is
//! sampled there (bilinear, in the `rhocap_shared::envmap` convention,
//! wrapping in azimuth). A pixel whose ray lies more than half the field of
//! view from the axis, or that no ray passes through, sees nothing of the
//! lens's field: black. Distant light, so the camera's position does not
//! matter.

use glam::{DMat3, DVec2, DVec3};
use rhocap_shared::camera::Calibration;
use rhocap_shared::envmap;

/// Where each pixel of one camera looks in a lat-long map of one size,
/// worked out once: every frame of a take is sampled through it.
#[derive(Clone, Debug)]
pub struct FisheyeView {
    pub width: u32,
    pub height: u32,
    map_width: u32,
    map_height: u32,
    /// Per pixel, row-major: the four map texels (row-major indices) and
    /// their bilinear weights, or `None` outside the lens's field.
    taps: Vec<Option<([usize; 4], [f32; 4])>>,
}

impl FisheyeView {
    /// `half_fov_radians`: the field from the lens's axis (a rig's
    /// `fov_deg / 2`); the agent masks beyond the same angle.
    pub fn new(
        camera: &Calibration,
        world_from_camera: DMat3,
        half_fov_radians: f64,
        map_width: u32,
        map_height: u32,
    ) -> Self {
        // The agent's test of the field (reparam.rs), so both ends agree
        // on which rays the lens sees.
        let cos_limit = half_fov_radians.min(std::f64::consts::PI).cos();
        let mut taps = Vec::with_capacity((camera.width * camera.height) as usize);
        for y in 0..camera.height {
            for x in 0..camera.width {
                let ray = camera
                    .unproject(DVec2::new(x as f64 + 0.5, y as f64 + 0.5))
                    .filter(|d| -d.z >= cos_limit);
                taps.push(ray.map(|d| {
                    let uv = envmap::uv_from_direction(world_from_camera * d);
                    map_tap(uv, map_width, map_height)
                }));
            }
        }
        Self {
            width: camera.width,
            height: camera.height,
            map_width,
            map_height,
            taps,
        }
    }

    /// Pixels inside the lens's field.
    pub fn seen_pixels(&self) -> usize {
        self.taps.iter().filter(|t| t.is_some()).count()
    }

    /// The image (interleaved RGB radiance, row-major) of `map`
    /// (interleaved RGB, `map_width` × `map_height`, row 0 at the top).
    pub fn render(&self, map: &[f32]) -> Vec<f32> {
        assert_eq!(
            map.len(),
            (self.map_width * self.map_height * 3) as usize,
            "the map is not the size this view was made for"
        );
        let mut out = vec![0.0; self.taps.len() * 3];
        for (pixel, tap) in out.chunks_exact_mut(3).zip(&self.taps) {
            let Some((texels, weights)) = tap else {
                continue;
            };
            for (t, w) in texels.iter().zip(weights) {
                for c in 0..3 {
                    pixel[c] += w * map[t * 3 + c];
                }
            }
        }
        out
    }
}

/// The map (interleaved RGB, `width` × `height`) towards `direction`, as
/// [`FisheyeView::render`] samples it: bilinear between texel centres.
pub fn sample(map: &[f32], width: u32, height: u32, direction: DVec3) -> [f32; 3] {
    let (texels, weights) = map_tap(envmap::uv_from_direction(direction), width, height);
    let mut rgb = [0.0; 3];
    for (t, w) in texels.iter().zip(weights) {
        for c in 0..3 {
            rgb[c] += w * map[t * 3 + c];
        }
    }
    rgb
}

/// Bilinear taps at map coordinates `uv`: texel centres at (i + 0.5)/W,
/// columns wrapping round the azimuth, rows clamped at the poles.
fn map_tap(uv: DVec2, width: u32, height: u32) -> ([usize; 4], [f32; 4]) {
    let (w, h) = (width as i64, height as i64);
    let x = uv.x * width as f64 - 0.5;
    let y = (uv.y * height as f64 - 0.5).clamp(0.0, (height - 1) as f64);
    let (x0, y0) = (x.floor(), y.floor());
    let (tx, ty) = ((x - x0) as f32, (y - y0) as f32);
    let (c0, c1) = ((x0 as i64).rem_euclid(w), (x0 as i64 + 1).rem_euclid(w));
    let (r0, r1) = (y0 as i64, (y0 as i64 + 1).min(h - 1));
    let at = |c: i64, r: i64| (r * w + c) as usize;
    (
        [at(c0, r0), at(c1, r0), at(c0, r1), at(c1, r1)],
        [
            (1.0 - tx) * (1.0 - ty),
            tx * (1.0 - ty),
            (1.0 - tx) * ty,
            tx * ty,
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use rhocap_agent::reparam::LatLongTable;
    use rhocap_shared::camera::CameraModel;

    /// A 200° fisheye with some distortion, its axis tilted off every
    /// world axis: a flip or a transposed rotation anywhere shows.
    fn tilted_fisheye() -> (Calibration, DMat3, f64) {
        let camera = Calibration {
            model: CameraModel::OpenCvFisheye {
                k1: -0.02,
                k2: 0.003,
                k3: 0.0,
                k4: 0.0,
            },
            width: 384,
            height: 320,
            fl_x: 92.0,
            fl_y: 92.0,
            cx: 190.0,
            cy: 162.0,
        };
        camera.validate().unwrap();
        let world_from_camera =
            DMat3::from_axis_angle(DVec3::new(1.0, 0.2, -0.1).normalize(), 120f64.to_radians());
        (camera, world_from_camera, 100f64.to_radians())
    }

    /// A smooth map, different in each channel and along each axis.
    fn smooth_map(width: u32, height: u32) -> Vec<f32> {
        let mut map = Vec::new();
        for row in 0..height {
            for col in 0..width {
                let d = envmap::texel_direction(col, row, width, height);
                map.extend([1.5 + d.x, 1.5 + d.y, 1.5 + d.z].map(|v| v as f32));
            }
        }
        map
    }

    #[test]
    fn the_agents_reparam_of_the_rendered_image_gives_back_the_map_inside_the_field() {
        let (camera, r, half_fov) = tilted_fisheye();
        let (w, h) = (64, 32);
        let map = smooth_map(w, h);
        let view = FisheyeView::new(&camera, r, half_fov, w, h);
        let image = view.render(&map);
        let table = LatLongTable::new(&camera, r, half_fov, w);
        let (back, valid) = table.apply(&image);
        let axis = r * DVec3::NEG_Z;
        let mut checked = 0;
        for row in 0..h {
            for col in 0..w {
                let i = (row * w + col) as usize;
                let d = envmap::texel_direction(col, row, w, h);
                let from_axis = d.dot(axis).clamp(-1.0, 1.0).acos();
                // Well inside the field and the image, the agent sees it.
                if from_axis < half_fov - 0.05 {
                    assert!(valid[i], "texel ({col},{row}) {d}: masked");
                }
                if from_axis > half_fov {
                    assert!(
                        !valid[i],
                        "texel ({col},{row}) {d}: outside the field, seen"
                    );
                }
                // At the field's edge the agent's bilinear taps reach a
                // black pixel beyond it, as on a real lens: compared only
                // a few pixels (0.65° each) inside.
                if !valid[i] || from_axis > half_fov - 2f64.to_radians() {
                    continue;
                }
                for c in 0..3 {
                    let (got, want) = (back[i * 3 + c], map[i * 3 + c]);
                    assert!(
                        (got - want).abs() < 0.01 * want,
                        "texel ({col},{row}) channel {c}: {got} back, {want} in the map"
                    );
                }
                checked += 1;
            }
        }
        // 200° of the sphere: 0.59 of its solid angle, more of its texels.
        assert!(checked > (w * h) as usize / 2, "{checked} texels");
    }

    #[test]
    fn pixels_beyond_the_field_are_black() {
        let (camera, r, half_fov) = tilted_fisheye();
        let view = FisheyeView::new(&camera, r, half_fov, 32, 16);
        let image = view.render(&vec![1.0; 32 * 16 * 3]);
        for y in 0..camera.height {
            for x in 0..camera.width {
                let p = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
                let inside = camera.unproject(p).is_some_and(|d| -d.z >= half_fov.cos());
                let i = ((y * camera.width + x) * 3) as usize;
                let want = if inside { 1.0 } else { 0.0 };
                assert!(
                    (image[i] - want).abs() < 1e-6,
                    "pixel ({x},{y}): {}",
                    image[i]
                );
            }
        }
        // The lens's circle (r = f·θ_d(100°) ≈ 155 px) lies inside the
        // frame: its corners are black, most of it is not.
        let seen = view.seen_pixels() as f64 / (camera.width * camera.height) as f64;
        assert!((0.5..0.9).contains(&seen), "{seen}");
    }
}
