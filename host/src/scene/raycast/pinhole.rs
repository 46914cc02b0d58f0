//! Every pixel of an undistorted (pinhole) camera at once: the triangles
//! drawn into an id-and-distance image, the CPU's counterpart of the
//! paper's id buffer, eight pixels at a time as the shadow maps are drawn.
//! A ray per pixel through image-plane bins ([`RayCaster::closest_hits_from`])
//! costs a search per pixel; drawing costs a few multiply-adds per pixel
//! of each triangle's box. Edges are straight only without distortion, so
//! other lenses cast rays.
//!
//! Inverse depth is affine in a pinhole image, so each pixel's is its
//! row start's plus a multiple of a step; the distance along the pixel's
//! unit ray is the ray's length per unit depth over it.

use super::RayCaster;
use crate::scene::Closure;
use glam::{DMat3, DVec3};
use rayon::prelude::*;
use rhocap_shared::camera::{Calibration, CameraModel};
use wide::{CmpGe, CmpLt, f32x8, i32x8};

/// Rows of the image drawn by one task: a triangle of a 55k-triangle
/// object at 1280×1024 spans a few rows, so few are drawn in two bands.
const BAND_ROWS: usize = 32;

/// Pixels `x0..x1` × `y0..y1`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PixelRect {
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl PixelRect {
    /// The whole of a `width` × `height` image.
    pub fn image(width: u32, height: u32) -> Self {
        Self {
            x0: 0,
            y0: 0,
            x1: width,
            y1: height,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.x0 >= self.x1 || self.y0 >= self.y1
    }

    /// The smallest rect holding both (an empty one holds nothing).
    fn union(self, other: Self) -> Self {
        match (self.is_empty(), other.is_empty()) {
            (true, _) => other,
            (_, true) => self,
            _ => Self {
                x0: self.x0.min(other.x0),
                y0: self.y0.min(other.y0),
                x1: self.x1.max(other.x1),
                y1: self.y1.max(other.y1),
            },
        }
    }
}

/// A vertex in the image: pixel position and inverse depth (1/m).
#[derive(Clone, Copy, Debug)]
struct Projected {
    x: f64,
    y: f64,
    inverse_depth: f64,
}

impl RayCaster {
    /// Draws what each pixel centre of `cam` within `within` sees from
    /// `origin` (camera axes `world_from_camera`, looking along −z): where
    /// a triangle is nearer than the pixel's key (start from ∞), the key
    /// `keys[y · width + x]` becomes its −1/depth (m⁻¹: nearer is smaller,
    /// and [`drawn_distance`] reads it as a distance) and `ids[…]` its
    /// index. The closest surface as [`Self::closest_hit`] finds it, up to
    /// which of two triangles meeting at a pixel centre is named and f32's
    /// rounding at an edge. Returns the pixels written to (within the
    /// triangles' boxes).
    ///
    /// None, with nothing written, where `cam` is not a pinhole or a
    /// triangle reaches the camera's plane (nearer than [`Self::epsilon`]
    /// but not wholly behind it): it cannot be projected, and rays decide.
    ///
    /// `closure`: the mesh's own [`crate::scene::Mesh::closure`]. A closed
    /// mesh seen from outside draws only its faces towards the camera:
    /// the first surface a ray from outside meets faces it, so the others
    /// are never nearest (half the triangles, and their pixels, of a
    /// closed object). That holds for a surface that does not pass
    /// through itself, which `closure` does not check: where a closed
    /// mesh folds through itself, a pixel may show the surface behind
    /// the fold (as its shadow maps do).
    #[allow(clippy::too_many_arguments)]
    pub fn draw_pinhole(
        &self,
        origin: DVec3,
        world_from_camera: DMat3,
        cam: &Calibration,
        within: PixelRect,
        closure: Option<Closure>,
        keys: &mut [f32],
        ids: &mut [u32],
    ) -> Option<PixelRect> {
        if cam.model != CameraModel::Pinhole {
            return None;
        }
        let width = cam.width as usize;
        let pixels = width * cam.height as usize;
        assert!(keys.len() == pixels && ids.len() == pixels, "image size");
        let within = PixelRect {
            x1: within.x1.min(cam.width),
            y1: within.y1.min(cam.height),
            ..within
        };
        if self.empty || within.is_empty() {
            return Some(PixelRect::default());
        }
        let camera_from_world = world_from_camera.transpose();
        // Drawn, a face towards the camera turns clockwise in the image
        // (y down) where the mesh's faces turn counter-clockwise seen from
        // the side they face (`Closure::Outward`). The camera is outside:
        // a closed surface around it reaches its plane, and such a view is
        // left to rays (below).
        let towards_camera = closure.map(|c| match c {
            Closure::Outward => -1.0,
            Closure::Inward => 1.0,
        });
        let eye = origin - self.centre;
        let near = self.epsilon;
        // Each vertex's depth and place in the image, once.
        let projected: Vec<(f64, Projected)> = self
            .points
            .par_iter()
            .map(|v| {
                let p = camera_from_world * (v.as_dvec3() - eye);
                let depth = -p.z;
                let projected = Projected {
                    x: cam.fl_x * p.x / depth + cam.cx,
                    y: cam.fl_y * -p.y / depth + cam.cy,
                    inverse_depth: 1.0 / depth,
                };
                (depth, projected)
            })
            .collect();
        // Each triangle's box of pixels, or None (behind the camera, off
        // the rect, or degenerate); Err where one reaches the plane.
        let boxes: Vec<Option<PixelRect>> = self
            .corners
            .par_iter()
            .map(|corners| {
                let v = corners.map(|i| projected[i as usize]);
                if v.iter().all(|(z, _)| *z <= 0.0) {
                    return Ok(None);
                }
                // NaN is not beyond the plane either.
                if !v.iter().all(|(z, _)| *z > near) {
                    return Err(());
                }
                let v = v.map(|v| v.1);
                if let Some(sign) = towards_camera
                    && !(signed_area(v) * sign > 0.0)
                {
                    return Ok(None);
                }
                Ok(pixel_box(v, within))
            })
            .collect::<Result<_, ()>>()
            .ok()?;
        let bands = (within.y1 as usize).div_ceil(BAND_ROWS);
        let ranges: Vec<Option<[usize; 4]>> = boxes
            .par_iter()
            .map(|b| {
                b.map(|b| {
                    [
                        0,
                        0,
                        b.y0 as usize / BAND_ROWS,
                        (b.y1 as usize - 1) / BAND_ROWS,
                    ]
                })
            })
            .collect();
        let (starts, listed) =
            super::cell_lists(1, bands, &ranges, usize::MAX).expect("no bound on the entries");
        keys.par_chunks_mut(BAND_ROWS * width)
            .zip(ids.par_chunks_mut(BAND_ROWS * width))
            .take(bands)
            .enumerate()
            .for_each(|(band, (keys, ids))| {
                let rows = (band * BAND_ROWS) as u32..((band + 1) * BAND_ROWS) as u32;
                for &t in &listed[starts[band] as usize..starts[band + 1] as usize] {
                    let b = boxes[t as usize].expect("only boxed triangles are listed");
                    let clip = PixelRect {
                        y0: b.y0.max(rows.start),
                        y1: b.y1.min(rows.end),
                        ..b
                    };
                    let v = self.corners[t as usize].map(|i| projected[i as usize].1);
                    let band = Band {
                        keys: &mut *keys,
                        ids: &mut *ids,
                        first_row: rows.start,
                        width,
                    };
                    draw(band, clip, v, t);
                }
            });
        Some(
            boxes
                .par_iter()
                .flatten()
                .copied()
                .reduce(PixelRect::default, PixelRect::union),
        )
    }
}

/// Twice the signed area of a drawn triangle (pixels², y down).
fn signed_area([a, b, c]: [Projected; 3]) -> f64 {
    (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x)
}

/// The distance along pixel (x, y)'s unit ray of the surface whose key
/// [`RayCaster::draw_pinhole`] wrote (−1/depth).
pub fn drawn_distance(cam: &Calibration, x: u32, y: u32, key: f32) -> f64 {
    let inverse_focal = glam::DVec2::new(1.0 / cam.fl_x, 1.0 / cam.fl_y);
    ray_length2(cam, inverse_focal, x, y).sqrt() / -f64::from(key)
}

/// The square of pixel (x, y)'s ray length per unit depth, |(xd, yd, 1)|²
/// (`inverse_focal`: 1 / `cam`'s focal lengths).
#[inline]
pub fn ray_length2(cam: &Calibration, inverse_focal: glam::DVec2, x: u32, y: u32) -> f64 {
    let xd = (f64::from(x) + 0.5 - cam.cx) * inverse_focal.x;
    let yd = (f64::from(y) + 0.5 - cam.cy) * inverse_focal.y;
    1.0 + xd * xd + yd * yd
}

/// The pixels of `within` whose centres a triangle's box may hold.
fn pixel_box(v: [Projected; 3], within: PixelRect) -> Option<PixelRect> {
    let (lo_x, hi_x) = (
        v[0].x.min(v[1].x).min(v[2].x),
        v[0].x.max(v[1].x).max(v[2].x),
    );
    let (lo_y, hi_y) = (
        v[0].y.min(v[1].y).min(v[2].y),
        v[0].y.max(v[1].y).max(v[2].y),
    );
    // Pixel i's centre is i + 0.5; the box is a pixel wider each way than
    // the centres it holds, for the edge's rounding. A float-to-int cast
    // saturates (NaN to 0).
    let first = |lo: f64, at: u32| (lo.max(0.0) as u32).max(at);
    let last = |hi: f64, end: u32| ((hi.max(0.0) as u32).saturating_add(1)).min(end);
    let b = PixelRect {
        x0: first(lo_x, within.x0),
        y0: first(lo_y, within.y0),
        x1: last(hi_x, within.x1),
        y1: last(hi_y, within.y1),
    };
    (!b.is_empty()).then_some(b)
}

/// One task's rows of the image.
struct Band<'a> {
    keys: &'a mut [f32],
    ids: &'a mut [u32],
    first_row: u32,
    width: usize,
}

/// Triangle `v` (index `triangle`) drawn over rows `clip.y0..y1` and
/// columns `clip.x0..x1` of `band`.
fn draw(band: Band<'_>, clip: PixelRect, [a, b, c]: [Projected; 3], triangle: u32) {
    let area = signed_area([a, b, c]);
    if !(area.abs() > 1e-12) || clip.is_empty() {
        return;
    }
    // Along a row the barycentric weights and the inverse depth step by
    // constants; each row starts from them at its first pixel centre, in
    // f64 relative to the triangle, then f32 lanes from there (a row is at
    // most an image wide: a few 10⁻⁷ of a weight, as the GPU's is).
    let inv = 1.0 / area;
    let (ax, bx) = ((b.y - c.y) * inv, (c.y - a.y) * inv);
    let qx = ax * (a.inverse_depth - c.inverse_depth) + bx * (b.inverse_depth - c.inverse_depth);
    let lane = f32x8::from([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]);
    let (ax8, bx8, kx8) = (
        f32x8::splat(ax as f32),
        f32x8::splat(bx as f32),
        f32x8::splat(-qx as f32),
    );
    let n = (clip.x1 - clip.x0) as usize;
    let n8 = f32x8::splat(n as f32);
    let id8 = i32x8::splat(triangle as i32);
    // The first row's start, then a step down per row (f64: a thousand
    // steps stay within 10⁻¹³ of a weight).
    let (x, y) = (clip.x0 as f64 + 0.5, clip.y0 as f64 + 0.5);
    let mut w0 = ((b.x - x) * (c.y - y) - (b.y - y) * (c.x - x)) * inv;
    let mut w1 = ((c.x - x) * (a.y - y) - (c.y - y) * (a.x - x)) * inv;
    let (ay, by) = ((c.x - b.x) * inv, (a.x - c.x) * inv);
    for py in clip.y0..clip.y1 {
        let q = w0 * a.inverse_depth + w1 * b.inverse_depth + (1.0 - w0 - w1) * c.inverse_depth;
        let (u0, v0, key) = (
            f32x8::splat(w0 as f32),
            f32x8::splat(w1 as f32),
            f32x8::splat(-q as f32),
        );
        (w0, w1) = (w0 + ay, w1 + by);
        let start = (py - band.first_row) as usize * band.width + clip.x0 as usize;
        // To the band's end: a group may reach past the box (masked).
        let (keys, ids) = (&mut band.keys[start..], &mut band.ids[start..]);
        let mut k = 0;
        while k < n {
            let kf = f32x8::splat(k as f32) + lane;
            let (u, v) = (u0 + ax8 * kf, v0 + bx8 * kf);
            let key_k = key + kx8 * kf;
            let nearer = |old: f32x8| {
                u.cmp_ge(f32x8::ZERO)
                    & v.cmp_ge(f32x8::ZERO)
                    & (f32x8::ONE - u - v).cmp_ge(f32x8::ZERO)
                    & key_k.cmp_lt(f32x8::ZERO)
                    & kf.cmp_lt(n8)
                    & key_k.cmp_lt(old)
            };
            match (keys.get_mut(k..k + 8), ids.get_mut(k..k + 8)) {
                (Some(keys), Some(ids)) => {
                    let keys: &mut [f32; 8] = keys.try_into().expect("eight");
                    let ids: &mut [u32; 8] = ids.try_into().expect("eight");
                    let old = f32x8::from(*keys);
                    let nearer = nearer(old);
                    *keys = nearer.blend(key_k, old).to_array();
                    let old_ids = i32x8::from(bytemuck::cast::<[u32; 8], [i32; 8]>(*ids));
                    let nearer: i32x8 = bytemuck::cast(nearer);
                    *ids = bytemuck::cast(nearer.blend(id8, old_ids).to_array());
                }
                _ => {
                    // The band's last pixels.
                    let end = keys.len();
                    let mut old = [f32::INFINITY; 8];
                    old[..end - k].copy_from_slice(&keys[k..end]);
                    let nearer = nearer(f32x8::from(old)).move_mask();
                    let key_k = key_k.to_array();
                    for i in (0..end - k).filter(|i| nearer & (1 << i) != 0) {
                        keys[k + i] = key_k[i];
                        ids[k + i] = triangle;
                    }
                }
            }
            k += 8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::shapes::shader_ball;
    use rhocap_shared::camera::CameraModel;

    /// What is drawn against the BVH's ray through every pixel centre of
    /// `cam` within `within`, from `eye` (in bounding radii from the
    /// object's centre) looking at the centre (rolled by `roll` radians).
    /// Returns the share of pixels with a hit, or None where nothing was
    /// drawn.
    ///
    /// The (closed) mesh is drawn twice: every face, and only those towards
    /// the camera; each is checked, and they differ at no more than one
    /// pixel in a thousand hit (which of two triangles at a shared edge).
    fn check(eye: DVec3, roll: f64, cam: &Calibration, within: PixelRect) -> Option<f64> {
        let mesh = shader_ball(6_000);
        let closure = mesh.closure();
        assert_eq!(closure, Some(Closure::Outward));
        let caster = RayCaster::new(&mesh);
        let (eye, world_from_camera) = super::super::camera_looking_at_centre(&mesh, eye, roll);
        let whole = check_drawn(&caster, eye, world_from_camera, cam, within, None);
        let culled = check_drawn(&caster, eye, world_from_camera, cam, within, closure);
        match (whole, culled) {
            (None, None) => None,
            (Some((share, keys, ids)), Some((culled_share, culled_keys, culled_ids))) => {
                let differ = (keys.iter().zip(&ids))
                    .zip(culled_keys.iter().zip(&culled_ids))
                    .filter(|(a, b)| a != b)
                    .count();
                let hit = ids.iter().filter(|t| **t != u32::MAX).count();
                assert!(
                    differ * 1000 <= hit,
                    "{differ} of {hit} pixels differ culled"
                );
                assert!(
                    (share - culled_share).abs() <= 1e-3,
                    "{share} vs {culled_share}"
                );
                Some(share)
            }
            (whole, culled) => panic!(
                "drawn whole: {}, culled: {}",
                whole.is_some(),
                culled.is_some()
            ),
        }
    }

    /// [`check`]'s draw with `closure` and its checks against the BVH: the
    /// share of pixels hit, the keys and the ids.
    fn check_drawn(
        caster: &RayCaster,
        eye: DVec3,
        world_from_camera: DMat3,
        cam: &Calibration,
        within: PixelRect,
        closure: Option<Closure>,
    ) -> Option<(f64, Vec<f32>, Vec<u32>)> {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let (mut keys, mut ids) = (vec![f32::INFINITY; w * h], vec![u32::MAX; w * h]);
        let drawn = caster.draw_pinhole(
            eye,
            world_from_camera,
            cam,
            within,
            closure,
            &mut keys,
            &mut ids,
        );
        let Some(drawn) = drawn else {
            assert!(
                keys.iter().all(|k| *k == f32::INFINITY) && ids.iter().all(|t| *t == u32::MAX),
                "nothing is written where nothing is drawn"
            );
            return None;
        };
        let (mut hits, mut other_triangle, mut edge_misses) = (0, 0, 0);
        for y in 0..h {
            for x in 0..w {
                let got = (keys[y * w + x], ids[y * w + x]);
                let inside = (within.x0 as usize..within.x1 as usize).contains(&x)
                    && (within.y0 as usize..within.y1 as usize).contains(&y);
                if !inside {
                    assert_eq!(got, (f32::INFINITY, u32::MAX), "({x}, {y}) is off the rect");
                    continue;
                }
                let d = cam
                    .unproject(glam::DVec2::new(x as f64 + 0.5, y as f64 + 0.5))
                    .expect("a pinhole unprojects every pixel");
                let want = caster.closest_hit(eye, world_from_camera * d, 0.0, f64::INFINITY);
                match (want, got) {
                    (None, (d, t)) => assert_eq!((d, t), (f32::INFINITY, u32::MAX), "({x}, {y})"),
                    (Some(want), (key, triangle)) if triangle != u32::MAX => {
                        hits += 1;
                        let distance = drawn_distance(cam, x as u32, y as u32, key);
                        let (xu, yu) = (x as u32, y as u32);
                        assert!(
                            (drawn.x0..drawn.x1).contains(&xu)
                                && (drawn.y0..drawn.y1).contains(&yu),
                            "({x}, {y}) is written but off {drawn:?}"
                        );
                        // Ties at a shared edge may name either triangle,
                        // with the other's distance.
                        if want.triangle != triangle {
                            other_triangle += 1;
                            assert!(
                                (want.distance - distance).abs() <= 1e-3 * want.distance,
                                "({x}, {y}): {want:?} vs {distance} on {triangle}"
                            );
                        } else {
                            assert!(
                                (want.distance - distance).abs() <= 1e-5 * want.distance,
                                "({x}, {y}): {want:?} vs {distance}"
                            );
                        }
                    }
                    // A centre on an edge that f32's rounding puts outside
                    // both triangles.
                    (Some(_), _) => edge_misses += 1,
                }
            }
        }
        eprintln!("{hits} hits, {other_triangle} other, {edge_misses} missed");
        let pixels_within = ((within.x1 - within.x0) * (within.y1 - within.y0)) as usize;
        assert!(
            other_triangle * 1000 <= hits && edge_misses * 10_000 <= hits,
            "{other_triangle} on another triangle and {edge_misses} missed of {hits}"
        );
        Some((hits as f64 / pixels_within as f64, keys, ids))
    }

    fn camera(width: u32, height: u32, fl: f64) -> Calibration {
        Calibration::pinhole(
            width,
            height,
            fl,
            fl * 1.1,
            width as f64 * 0.45,
            height as f64 * 0.55,
        )
    }

    #[test]
    fn drawn_pixels_see_what_the_bvh_sees() {
        let cam = camera(160, 120, 150.0);
        let all = PixelRect::image(160, 120);
        // Outside, near and far, rolled (edges of every slope).
        for (eye, roll, min_share) in [
            (DVec3::new(0.5, 1.2, 3.0), 0.0, 0.3),
            (DVec3::new(-0.3, 0.4, 1.8), 0.7, 0.6),
            (DVec3::new(2.0, -1.5, -6.0), 2.1, 0.05),
        ] {
            let share = check(eye, roll, &cam, all).expect("drawn from outside");
            assert!(share > min_share, "{share} of the pixels hit from {eye}");
        }
        // Part of the image only (a sent region), off-centre.
        let part = PixelRect {
            x0: 37,
            y0: 21,
            x1: 111,
            y1: 90,
        };
        assert!(check(DVec3::new(0.5, 1.2, 3.0), 0.3, &cam, part).expect("drawn") > 0.3);
        // A rect reaching past the image is the image's part.
        let past = PixelRect {
            x1: 1000,
            y1: 1000,
            ..PixelRect::default()
        };
        assert!(check(DVec3::new(0.5, 1.2, 3.0), 0.0, &camera(23, 300, 90.0), past).is_some());
    }

    #[test]
    fn a_triangle_at_the_cameras_plane_or_a_lens_is_left_to_rays() {
        let cam = camera(64, 48, 60.0);
        let all = PixelRect::image(64, 48);
        // Inside the bowl, looking through its wall: triangles reach
        // behind the camera.
        assert_eq!(check(DVec3::new(0.0, 0.2, 0.3), 0.0, &cam, all), None);
        // A lens with distortion.
        let lens = Calibration {
            model: CameraModel::OpenCv {
                k1: 0.1,
                k2: 0.0,
                p1: 0.0,
                p2: 0.0,
            },
            ..cam
        };
        assert_eq!(check(DVec3::new(0.5, 1.2, 3.0), 0.0, &lens, all), None);
        // Looking away from the object, it is wholly behind: nothing hit.
        let mesh = shader_ball(600);
        let caster = RayCaster::new(&mesh);
        let (mut keys, mut ids) = (vec![f32::INFINITY; 64 * 48], vec![u32::MAX; 64 * 48]);
        let away = DMat3::from_cols(-DVec3::X, DVec3::Y, -DVec3::Z);
        let eye = DVec3::new(0.0, 0.0, 5.0);
        let drawn = caster.draw_pinhole(eye, away, &cam, all, mesh.closure(), &mut keys, &mut ids);
        assert_eq!(drawn, Some(PixelRect::default()));
        assert!(ids.iter().all(|t| *t == u32::MAX));
    }

    #[test]
    fn culling_draws_the_faces_towards_the_camera_and_no_others() {
        // Named the wrong way round, the closure culls the faces towards
        // the camera: what is left is the far side, farther at nearly
        // every pixel, so the culling sees which faces are which.
        let mesh = shader_ball(6_000);
        let caster = RayCaster::new(&mesh);
        let cam = camera(160, 120, 150.0);
        let all = PixelRect::image(160, 120);
        let (eye, world_from_camera) =
            super::super::camera_looking_at_centre(&mesh, DVec3::new(0.5, 1.2, 3.0), 0.0);
        let draw = |closure| {
            let (mut keys, mut ids) = (vec![f32::INFINITY; 160 * 120], vec![u32::MAX; 160 * 120]);
            let drawn = caster.draw_pinhole(
                eye,
                world_from_camera,
                &cam,
                all,
                closure,
                &mut keys,
                &mut ids,
            );
            assert!(drawn.is_some());
            (keys, ids)
        };
        let (near, _) = draw(Some(Closure::Outward));
        let (far, far_ids) = draw(Some(Closure::Inward));
        let hit = near.iter().filter(|k| k.is_finite()).count();
        // The far side covers the same outline (culling it all would not
        // pass), and keys are −1/depth: farther is larger.
        let far_hit = far.iter().filter(|k| k.is_finite()).count();
        assert!(
            far_hit * 100 >= hit * 99,
            "{far_hit} of {hit} hit from behind"
        );
        let farther = (near.iter().zip(&far))
            .filter(|(n, f)| n.is_finite() && f.is_finite() && f > n)
            .count();
        assert!(farther * 100 >= hit * 99, "{farther} of {hit} farther");
        // And the far side's faces turn away from the camera.
        for t in far_ids.iter().filter(|t| **t != u32::MAX) {
            let normal = mesh
                .face_normal(*t as usize)
                .expect("drawn faces have area");
            let corner = mesh.positions[mesh.triangles[*t as usize][0] as usize];
            assert!(
                normal.dot(corner - eye) > 0.0,
                "triangle {t} faces the camera"
            );
        }
    }
}
