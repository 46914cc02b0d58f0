//! Inverse texturing on the CPU: each covered texel is projected into the
//! observation image (exact perspective: the texel's own 3-D point is
//! projected), checked for visibility, and sampled bilinearly.
//!
//! Bilinear sampling reads four pixels; next to an occluding edge or a
//! crease some of them show another surface. A per-frame id-and-depth image
//! (the CPU counterpart of the paper's id buffer: drawn for a pinhole
//! camera, `RayCaster::draw_pinhole`; else one ray per pixel cast through
//! image-plane bins, `RayCaster::closest_hits_from`)
//! rejects texels whose four taps do not all lie on the texel's own smooth
//! surface: at the texel's depth, on facets within a few degrees of its own.
//! Where a tap shows a facet that does not touch the texel's, a ray cast
//! from the texel to the camera decides.

use super::super::{
    Frame,
    confidence::{ConfidenceWeights, FrameContext},
};
use crate::scene::{Mesh, PixelRect, RayCaster, atlas::TexelGeometry, ray_length2};
use glam::{DMat4, DVec2, DVec3};
use rayon::prelude::*;
use rhocap_shared::camera::Calibration;
use std::collections::HashMap;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    pub radiance: [f64; 3],
    pub pixel: DVec2,
    pub confidence: f64,
}

/// One frame's camera, image and depth image, ready to observe texels.
#[derive(Debug)]
pub struct View<'a> {
    frame: &'a Frame<'a>,
    caster: &'a RayCaster,
    facets: &'a FacetTable,
    /// What each pixel centre a texel samples shows: drawn (a pinhole)
    /// or cast (one ray per such pixel; the others read as empty).
    depth: DepthImage,
    /// Where the image was cast: per atlas texel, where it falls in the
    /// image and its confidence, before visibility (None: outside the
    /// image, or confidence 0). Where drawn: empty, and each texel is
    /// projected as it is observed, in the same pass.
    candidates: Vec<Option<Candidate>>,
    camera_from_world: DMat4,
    weights: ConfidenceWeights,
    /// 1 / the camera's focal lengths (pixels⁻¹), for the drawn pixels'
    /// rays.
    inverse_focal: DVec2,
}

/// A texel's projection, before the visibility test.
#[derive(Clone, Copy, Debug)]
struct Candidate {
    pixel: DVec2,
    confidence: f64,
}

/// The facet of a depth-image pixel whose ray met nothing (its depth is ∞).
/// It is never a facet index: a tap on it is never the texel's surface.
const NO_FACET: u32 = u32::MAX;

/// A pixel no ray was cast for or nothing was drawn in, or whose ray met
/// nothing: its depth and facet.
const EMPTY: (f32, u32) = (f32::INFINITY, NO_FACET);

/// A frame's depth image, kept for the next frame ([`View::into_depth`]):
/// a megapixel's 10 MB are allocated once, and a frame clears only the
/// pixels the last one cast or drew, instead of faulting in fresh pages.
#[derive(Debug, Default)]
pub struct DepthImage {
    /// Per pixel: where cast, the distance (metres) along its ray to the
    /// first surface; where drawn, that surface's −1/depth (m⁻¹,
    /// [`RayCaster::draw_pinhole`]); ∞ where nothing is seen.
    depth: Vec<f32>,
    /// That surface's facet, or [`NO_FACET`].
    facets: Vec<u32>,
    /// The pixels cast, or the rect drawn (the others are [`EMPTY`]).
    cast: Vec<usize>,
    drawn: Option<PixelRect>,
    width: usize,
    /// The texels' projections where cast, kept likewise (8 MB at 512²):
    /// every entry is written anew each cast frame.
    candidates: Vec<Option<Candidate>>,
}

impl DepthImage {
    /// Every pixel of a `width`-wide, `pixels`-pixel image empty.
    fn cleared(mut self, width: usize, pixels: usize) -> Self {
        if self.depth.len() == pixels && self.width == width {
            scatter_ascending(&mut self.depth, &self.cast, |_| EMPTY.0);
            scatter_ascending(&mut self.facets, &self.cast, |_| EMPTY.1);
            if let Some(PixelRect { x0, y0, x1, y1 }) = self.drawn {
                let (x0, x1) = (x0 as usize, x1 as usize);
                let rows = y0 as usize * width..y1 as usize * width;
                self.depth[rows.clone()]
                    .par_chunks_mut(width)
                    .zip(self.facets[rows].par_chunks_mut(width))
                    .for_each(|(depth, facets)| {
                        depth[x0..x1].fill(EMPTY.0);
                        facets[x0..x1].fill(EMPTY.1);
                    });
            }
        } else {
            self.depth = vec![EMPTY.0; pixels];
            self.facets = vec![EMPTY.1; pixels];
        }
        self.cast.clear();
        self.drawn = None;
        self.width = width;
        self
    }

    /// The facet pixel (x, y) shows if its surface lies within `tolerance`
    /// of `distance` (metres along the pixel's ray), else None (another
    /// distance, or nothing). A drawn pixel is compared without a square
    /// root: |ℓ·z − d| ≤ t with ℓ the ray's length per unit depth and z the
    /// depth is ℓ²z² within [max(d − t, 0)², (d + t)²], z² = 1/key².
    /// `inverse_focal`: 1 / `cam`'s focal lengths.
    #[inline]
    fn facet_at(
        &self,
        cam: &Calibration,
        inverse_focal: DVec2,
        x: u32,
        y: u32,
        distance: f64,
        tolerance: f64,
    ) -> Option<u32> {
        let i = (y * cam.width + x) as usize;
        let facet = self.facets[i];
        // Checked on its own: with an unbounded tolerance (a footprint of
        // ∞ from a focal length of ~0) the depth test passes even for ∞.
        if facet == NO_FACET {
            return None;
        }
        let depth = f64::from(self.depth[i]);
        let near = match self.drawn {
            Some(_) => {
                let length2 = ray_length2(cam, inverse_focal, x, y);
                let (lo, hi) = ((distance - tolerance).max(0.0), distance + tolerance);
                let key2 = depth * depth;
                length2 >= lo * lo * key2 && length2 <= hi * hi * key2
            }
            None => (depth - distance).abs() <= tolerance,
        };
        near.then_some(facet)
    }
}

/// `pixels[at[k]] = value(k)` for every k, `at` ascending, by every thread:
/// each takes a stretch of `at` and the stretch of `pixels` it writes.
fn scatter_ascending<T: Send>(pixels: &mut [T], at: &[usize], value: impl Fn(usize) -> T + Sync) {
    const STRETCH: usize = 1 << 14;
    let mut parts = Vec::with_capacity(at.len().div_ceil(STRETCH));
    let (mut rest, mut from) = (pixels, 0);
    for (s, stretch) in at.chunks(STRETCH).enumerate() {
        let end = stretch[stretch.len() - 1] + 1;
        let (part, tail) = std::mem::take(&mut rest).split_at_mut(end - from);
        parts.push((s * STRETCH, from, stretch, part));
        (rest, from) = (tail, end);
    }
    parts
        .into_par_iter()
        .for_each(|(first, from, stretch, part)| {
            for (k, i) in stretch.iter().enumerate() {
                part[i - from] = value(first + k);
            }
        });
}

/// Facets whose normals differ by less than this (cosine) count as one
/// smooth surface for the tap test: a tessellated sphere passes, a box
/// edge does not.
const SAME_SURFACE_COSINE: f64 = 0.966; // 15°

/// What the tap test asks of each facet, made once per mesh: its unit
/// normal (None: degenerate) and its corners as point ids, equal where
/// the positions are (`==`, as at a UV seam's split vertices), so that a
/// tap on a neighbour costs no normal and no position compared.
#[derive(Debug, Default)]
pub struct FacetTable {
    normals: Vec<Option<DVec3>>,
    corners: Vec<[u32; 3]>,
}

/// The point id of a corner with a NaN coordinate: it touches nothing.
const NO_POINT: u32 = u32::MAX;

impl FacetTable {
    pub fn new(mesh: &Mesh) -> Self {
        let mut ids: HashMap<[u64; 3], u32> = HashMap::new();
        let mut next = 0u32;
        let points: Vec<u32> = mesh
            .positions
            .iter()
            .map(|p| {
                let mut fresh = || {
                    next += 1;
                    next - 1
                };
                if p.is_nan() {
                    // NaN equals nothing, itself included.
                    return NO_POINT;
                }
                // −0 and +0 are equal: + 0.0 makes every zero +0.
                let key = (*p + DVec3::ZERO).to_array().map(f64::to_bits);
                match ids.get(&key) {
                    Some(id) => *id,
                    None => {
                        let id = fresh();
                        ids.insert(key, id);
                        id
                    }
                }
            })
            .collect();
        Self {
            normals: (0..mesh.triangles.len())
                .into_par_iter()
                .map(|t| mesh.face_normal(t))
                .collect(),
            corners: mesh
                .triangles
                .iter()
                .map(|t| t.map(|i| points[i as usize]))
                .collect(),
        }
    }

    /// Whether facets `a` and `b` (both valid) share a corner point.
    fn touching(&self, a: u32, b: u32) -> bool {
        let (pa, pb) = (self.corners[a as usize], self.corners[b as usize]);
        pa.iter().any(|p| *p != NO_POINT && pb.contains(p))
    }

    /// Whether facets `a` and `b` are one smooth surface (false for an
    /// index past the mesh's facets).
    fn same_surface(&self, a: u32, b: u32) -> bool {
        match (
            self.normals.get(a as usize).copied().flatten(),
            self.normals.get(b as usize).copied().flatten(),
        ) {
            (Some(na), Some(nb)) => na.dot(nb) >= SAME_SURFACE_COSINE,
            _ => false,
        }
    }
}

/// Each pixel centre's unit ray in camera axes (None: the lens gives it
/// none), made once per camera: unprojecting through the lens model every
/// frame costs about as much as the binned cast itself.
#[derive(Debug, Default)]
pub struct PixelRays(std::sync::Mutex<Option<CameraRays>>);

type CameraRays = (Calibration, std::sync::Arc<Vec<Option<DVec3>>>);

impl PixelRays {
    pub fn for_camera(&self, cam: &Calibration) -> std::sync::Arc<Vec<Option<DVec3>>> {
        let mut kept = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((c, rays)) = &*kept
            && c == cam
        {
            return rays.clone();
        }
        let (w, h) = (cam.width, cam.height);
        let rays: Vec<Option<DVec3>> = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let px = DVec2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                cam.unproject(px).map(DVec3::normalize)
            })
            .collect();
        let rays = std::sync::Arc::new(rays);
        *kept = Some((*cam, rays.clone()));
        rays
    }
}

/// The four bilinear taps of `pixel` (kept inside the image).
fn taps(cam: &Calibration, pixel: DVec2) -> [(u32, u32); 4] {
    // A float-to-int cast saturates (below 0 and NaN to 0) and truncates,
    // so it is the floor here, without a call of libm's floor.
    let x0 = ((pixel.x - 0.5) as u32).min(cam.width - 1);
    let y0 = ((pixel.y - 0.5) as u32).min(cam.height - 1);
    [(0, 0), (1, 0), (0, 1), (1, 1)]
        .map(|(dx, dy)| ((x0 + dx).min(cam.width - 1), (y0 + dy).min(cam.height - 1)))
}

/// The pixels the candidates' taps read, ascending: a few pieces per
/// thread (rayon balances them), each with a bitmap (a megapixel's 160 kB
/// to clear and merge) for the pieces that thread takes.
fn tapped_pixels(cam: &Calibration, candidates: &[Option<Candidate>]) -> Vec<usize> {
    let words = ((cam.width * cam.height) as usize).div_ceil(64);
    let piece = candidates
        .len()
        .div_ceil(4 * rayon::current_num_threads())
        .max(1);
    let wanted = candidates
        .par_chunks(piece)
        .fold(
            || vec![0u64; words],
            |mut bits, candidates| {
                for c in candidates.iter().flatten() {
                    for (x, y) in taps(cam, c.pixel) {
                        let i = (y * cam.width + x) as usize;
                        bits[i / 64] |= 1 << (i % 64);
                    }
                }
                bits
            },
        )
        .reduce(
            || vec![0u64; words],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(a, b)| *a |= b);
                a
            },
        );
    wanted
        .par_iter()
        .enumerate()
        .flat_map_iter(|(w, &bits)| {
            std::iter::successors((bits != 0).then_some(bits), |b| {
                let rest = b & (b - 1);
                (rest != 0).then_some(rest)
            })
            .map(move |b| w * 64 + b.trailing_zeros() as usize)
        })
        .collect()
}

impl<'a> View<'a> {
    /// Makes the depth image: a pinhole's is drawn, and each texel is
    /// projected as it is observed (one pass over the atlas, not two);
    /// other lenses' is cast at the pixels the taps of `texels` (the
    /// atlas's) read, projected first (a texel facing away, outside the
    /// image or of confidence 0 reads none, so a 55k-triangle object
    /// filling part of a megapixel frame casts a fraction of its pixels).
    /// `depth`: the last frame's depth image, to be drawn over.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        frame: &'a Frame<'a>,
        caster: &'a RayCaster,
        facets: &'a FacetTable,
        rays: &PixelRays,
        texels: &[Option<TexelGeometry>],
        ctx: &FrameContext,
        weights: &ConfidenceWeights,
        mut depth: DepthImage,
    ) -> Self {
        let cam = frame.camera;
        let camera_from_world = frame.world_from_camera.inverse();
        let pixels = (cam.width * cam.height) as usize;
        let mut candidates = std::mem::take(&mut depth.candidates);
        let origin = frame.world_from_camera.w_axis.truncate();
        // Poses are rigid (checked at every entrance): their rotation part.
        let rotation = glam::DMat3::from_quat(glam::DQuat::from_mat3(&glam::DMat3::from_mat4(
            frame.world_from_camera,
        )));
        let mut depth = depth.cleared(cam.width as usize, pixels);
        // A pinhole's image is drawn; other lenses (and a camera at the
        // object's surface) cast a ray for each pixel a texel's taps read.
        let within = frame
            .observed_region
            .map_or(PixelRect::image(cam.width, cam.height), |r| PixelRect {
                x0: r.x,
                y0: r.y,
                x1: r.x.saturating_add(r.width),
                y1: r.y.saturating_add(r.height),
            });
        let drawn = caster.draw_pinhole(
            origin,
            rotation,
            cam,
            within,
            // A closed mesh's depth image draws only the faces towards
            // the camera.
            caster.closure(),
            &mut depth.depth,
            &mut depth.facets,
        );
        match drawn {
            Some(drawn) => {
                depth.drawn = Some(drawn);
                candidates.clear();
            }
            None => {
                candidates.resize(texels.len(), None);
                candidates
                    .par_iter_mut()
                    .zip(texels.par_iter())
                    .with_min_len(1024)
                    .for_each(|(out, t)| {
                        *out = t
                            .as_ref()
                            .and_then(|t| candidate(frame, &camera_from_world, t, ctx, weights));
                    });
                let wanted = tapped_pixels(cam, &candidates);
                let all = rays.for_camera(cam);
                let hits = caster.closest_hits_from(origin, rotation, &all, &wanted);
                let hit = |k: usize| hits[k].unwrap_or(EMPTY);
                scatter_ascending(&mut depth.depth, &wanted, |k| hit(k).0);
                scatter_ascending(&mut depth.facets, &wanted, |k| hit(k).1);
                depth.cast = wanted;
            }
        }
        Self {
            frame,
            caster,
            facets,
            depth,
            candidates,
            camera_from_world,
            weights: *weights,
            inverse_focal: DVec2::new(1.0 / cam.fl_x, 1.0 / cam.fl_y),
        }
    }

    /// Texel `index` of the atlas (`texel`, as given to [`Self::new`]).
    pub fn observe(
        &self,
        index: usize,
        texel: &TexelGeometry,
        ctx: &FrameContext,
    ) -> Option<Observation> {
        // A drawn image needs no projections first: each texel is projected
        // here, and rated only once it is seen (about a third of those in
        // the image, on a concave object).
        let (pixel, confidence) = match self.depth.drawn {
            Some(_) => (
                projection(self.frame, &self.camera_from_world, texel, ctx)?,
                None,
            ),
            None => {
                let c = (*self.candidates.get(index)?)?;
                (c.pixel, Some(c.confidence))
            }
        };
        let cam = self.frame.camera;
        let distance = ctx.camera_position.distance(texel.position);
        let cos_view = texel
            .normal
            .dot((ctx.camera_position - texel.position) / distance);
        let footprint = distance / cam.fl_x.min(cam.fl_y);
        let tolerance = 0.01 * distance + 4.0 * footprint / cos_view.max(0.1);
        // Whether every tap shows the texel's own facet or one touching it.
        let mut adjacent = true;
        for (x, y) in taps(cam, pixel) {
            let facet = self
                .depth
                .facet_at(cam, self.inverse_focal, x, y, distance, tolerance)?;
            if facet != texel.triangle && !self.facets.same_surface(facet, texel.triangle) {
                return None;
            }
            adjacent &= facet == texel.triangle || self.facets.touching(facet, texel.triangle);
        }
        // The sample is these four pixels: where each shows the texel's own
        // facet or a neighbour at the texel's depth, the texel is what they
        // show. Elsewhere (a tap on another facet of the same orientation:
        // a parallel layer just in front could pass the depth test) the
        // segment to the camera decides.
        if !adjacent
            && !self
                .caster
                .visible_point(texel.position, texel.normal, ctx.camera_position)
        {
            return None;
        }
        let confidence = match confidence {
            Some(c) => c,
            None => {
                let c = self
                    .weights
                    .evaluate(ctx, texel.position, texel.normal, pixel);
                if !(c > 0.0) {
                    return None;
                }
                c
            }
        };
        let radiance = self
            .frame
            .observation
            .sample_bilinear_valid(pixel.x, pixel.y)?
            .map(f64::from);
        if radiance.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return None;
        }
        Some(Observation {
            radiance,
            pixel,
            confidence,
        })
    }
}

/// Where `texel` falls in `frame`'s image and its confidence: None outside
/// the image (all four taps inside), outside the part that was sent, or
/// at confidence 0 (facing away, among others).
fn candidate(
    frame: &Frame<'_>,
    camera_from_world: &DMat4,
    texel: &TexelGeometry,
    ctx: &FrameContext,
    weights: &ConfidenceWeights,
) -> Option<Candidate> {
    let pixel = projection(frame, camera_from_world, texel, ctx)?;
    let confidence = weights.evaluate(ctx, texel.position, texel.normal, pixel);
    (confidence > 0.0).then_some(Candidate { pixel, confidence })
}

/// Where `texel` falls in `frame`'s image: None facing away, outside the
/// image (all four taps inside) or outside the part that was sent.
fn projection(
    frame: &Frame<'_>,
    camera_from_world: &DMat4,
    texel: &TexelGeometry,
    ctx: &FrameContext,
) -> Option<DVec2> {
    // Facing away: confidence 0, known before the projection (about half
    // of a closed object's texels).
    if !(texel.normal.dot(ctx.camera_position - texel.position) > 0.0) {
        return None;
    }
    let cam = frame.camera;
    let p_cam = camera_from_world.transform_point3(texel.position);
    let pixel = cam.project(p_cam)?;
    let (w, h) = (cam.width as f64, cam.height as f64);
    // Keep all four bilinear taps inside the image.
    if !(pixel.x >= 0.5 && pixel.y >= 0.5 && pixel.x <= w - 0.5 && pixel.y <= h - 0.5) {
        return None;
    }
    // And inside the part of the image that was sent, where only part was.
    if let Some(r) = frame.observed_region {
        let (x0, y0) = (r.x as f64, r.y as f64);
        let (x1, y1) = (x0 + r.width as f64, y0 + r.height as f64);
        if !(pixel.x >= x0 + 0.5
            && pixel.y >= y0 + 0.5
            && pixel.x <= x1 - 0.5
            && pixel.y <= y1 - 0.5)
        {
            return None;
        }
    }
    Some(pixel)
}

impl View<'_> {
    /// The depth image (and the projections' buffer), for the next
    /// frame's view.
    pub fn into_depth(self) -> DepthImage {
        let mut depth = self.depth;
        depth.candidates = self.candidates;
        depth
    }
}

#[cfg(test)]
pub(super) mod tests {
    use crate::image::RgbImage;
    use crate::lighting::Environment;
    use crate::recon::cpu::CpuReconstruction;
    use crate::recon::{Frame, Reconstruction, Settings};
    use glam::{DMat3, DVec3};
    use rhocap_shared::camera::{Calibration, CameraModel};
    use std::sync::Arc;

    /// A uniform sky of radiance 1.
    /// Frame `index`: `observation` through `camera` from `eye`, looking
    /// at the origin, under `environment`.
    pub(in crate::recon::cpu) fn frame_from<'a>(
        index: usize,
        observation: &'a RgbImage,
        camera: &'a Calibration,
        environment: &'a Environment,
        eye: DVec3,
    ) -> Frame<'a> {
        Frame {
            index,
            time_secs: 0.0,
            observation,
            camera,
            environment,
            world_from_camera: rhocap_shared::pose::world_from_camera_looking_at(eye, DVec3::ZERO),
            observed_region: None,
        }
    }

    pub(in crate::recon::cpu) fn white_sky() -> Environment {
        Environment::new(
            Arc::new(RgbImage::from_fn(8, 4, |_, _| [1.0; 3])),
            DMat3::IDENTITY,
        )
    }

    /// `pinhole` as a lens model without distortion: the same rays, but
    /// its pixels are cast, not drawn.
    fn undistorted_lens(pinhole: Calibration) -> Calibration {
        Calibration {
            model: CameraModel::OpenCv {
                k1: 0.0,
                k2: 0.0,
                p1: 0.0,
                p2: 0.0,
            },
            ..pinhole
        }
    }

    /// A shader ball of about `triangles` triangles and four lights on a
    /// `atlas_size`² atlas.
    fn ball(triangles: usize, atlas_size: u32) -> (crate::scene::Mesh, Settings) {
        let settings = Settings {
            atlas_size,
            lights: 4,
            ..Settings::default()
        };
        (crate::scene::shapes::shader_ball(triangles), settings)
    }

    /// A depth image drawn over the last frame's (only the pixels that
    /// frame cast or drew are cleared) observes what a fresh one does:
    /// frames from four sides, drawn and cast in turn, then a smaller
    /// camera (the image is made anew).
    #[test]
    fn a_kept_depth_image_observes_what_a_fresh_one_does() {
        let (mesh, settings) = ball(3_000, 64);
        let kept = CpuReconstruction::new(mesh.clone(), settings.clone());
        let environment = white_sky();
        let lights = [crate::lighting::DirectionalLight::point(DVec3::Y, [1.0; 3])];
        let pinhole = Calibration::pinhole(200, 160, 180.0, 180.0, 100.0, 80.0);
        let lens = undistorted_lens(pinhole);
        let cameras = [
            pinhole,
            lens,
            Calibration::pinhole(120, 100, 110.0, 110.0, 60.0, 50.0),
        ];
        // Drawn over drawn, cast over drawn and back, then a smaller image.
        for (k, camera) in [0, 0, 1, 0, 1, 1, 2].into_iter().enumerate() {
            let camera = &cameras[camera];
            let observation = RgbImage::from_fn(camera.width, camera.height, |c, r| {
                [0.1 + 0.001 * (c + r) as f32; 3]
            });
            let a = k as f64 * std::f64::consts::FRAC_PI_2;
            let eye = DVec3::new(a.cos(), 0.6, a.sin()) * 3.0;
            let frame = frame_from(k, &observation, camera, &environment, eye);
            let fresh = CpuReconstruction::new(mesh.clone(), settings.clone());
            let (got, want) = (
                kept.frame_terms(&frame, &lights),
                fresh.frame_terms(&frame, &lights),
            );
            assert!(
                got.iter().flatten().count() > 50,
                "frame {k} observes little"
            );
            assert!(got == want, "frame {k}");
            // What this frame did not cast or draw reads as empty.
            let depth = kept.depth_image.lock().expect("not poisoned");
            let cast: std::collections::HashSet<usize> = depth.cast.iter().copied().collect();
            let drawn = |i: usize| {
                depth.drawn.is_some_and(|r| {
                    let (x, y) = ((i % depth.width) as u32, (i / depth.width) as u32);
                    (r.x0..r.x1).contains(&x) && (r.y0..r.y1).contains(&y)
                })
            };
            assert_eq!(
                (depth.drawn.is_some(), cast.is_empty()),
                (
                    camera.model == CameraModel::Pinhole,
                    camera.model == CameraModel::Pinhole
                ),
                "frame {k}: a pinhole's pixels are drawn, a lens's cast"
            );
            assert_eq!(depth.depth.len(), (camera.width * camera.height) as usize);
            for i in 0..depth.depth.len() {
                assert!(
                    cast.contains(&i)
                        || drawn(i)
                        || (depth.depth[i], depth.facets[i]) == super::EMPTY,
                    "frame {k}: pixel {i}"
                );
            }
        }
    }

    /// A drawn pixel's depth test (squared, without a root) answers as the
    /// test of the distance along its ray does: pixels across an
    /// off-centre camera, near and far surfaces, distances either side of
    /// the tolerance, and tolerances of 0, ∞ and NaN.
    #[test]
    fn a_drawn_pixels_depth_test_answers_as_its_distance_does() {
        use super::{DepthImage, NO_FACET};
        use crate::scene::{PixelRect, drawn_distance};
        let cam = Calibration::pinhole(40, 30, 35.0, 38.0, 12.0, 19.0);
        let pixels = 40 * 30;
        let image = |drawn: bool, depth: Vec<f32>| DepthImage {
            depth,
            facets: (0..pixels as u32)
                .map(|i| if i % 11 == 0 { NO_FACET } else { i })
                .collect(),
            cast: Vec::new(),
            drawn: drawn.then(|| PixelRect::image(40, 30)),
            width: 40,
            candidates: Vec::new(),
        };
        let (mut checked, mut near) = (0, 0);
        for z in [0.3f32, 2.0, 50.0] {
            let drawn = image(true, vec![-1.0 / z; pixels]);
            let d = |x: u32, y: u32| drawn_distance(&cam, x, y, -1.0 / z);
            let cast = image(
                false,
                (0..pixels as u32)
                    .map(|i| d(i % 40, i / 40) as f32)
                    .collect(),
            );
            for (x, y) in [(0, 0), (39, 0), (0, 29), (39, 29), (12, 19), (25, 7)] {
                let d = d(x, y);
                for relative in [-0.2, -0.011, -0.009, 0.0, 0.009, 0.011, 0.2] {
                    for tolerance in [0.01 * d, 0.0, f64::INFINITY, f64::NAN] {
                        let distance = d * (1.0 + relative);
                        let inverse_focal = glam::DVec2::new(1.0 / cam.fl_x, 1.0 / cam.fl_y);
                        let want = cast.facet_at(&cam, inverse_focal, x, y, distance, tolerance);
                        let got = drawn.facet_at(&cam, inverse_focal, x, y, distance, tolerance);
                        // At the tolerance's edge, rounding decides.
                        let edge = ((distance - d).abs() - tolerance).abs() <= 1e-5 * d;
                        if !edge {
                            assert_eq!(got, want, "({x}, {y}) at {z} m: {distance} ± {tolerance}");
                            checked += 1;
                            near += usize::from(want.is_some());
                        }
                    }
                }
            }
        }
        assert!(
            checked > 450 && near > 100 && checked - near > 200,
            "{near} of {checked}"
        );
    }

    /// A pinhole's drawn image observes what rays cast through the same
    /// camera (as a lens without distortion) observe, up to texels whose
    /// taps lie on an edge: the same texels, radiances and confidences.
    #[test]
    fn a_drawn_image_observes_what_cast_rays_do() {
        let (mesh, settings) = ball(6_000, 128);
        let environment = white_sky();
        let lights = [crate::lighting::DirectionalLight::point(DVec3::Y, [1.0; 3])];
        let pinhole = Calibration::pinhole(320, 256, 300.0, 310.0, 150.0, 130.0);
        let lens = undistorted_lens(pinhole);
        let observation = RgbImage::from_fn(320, 256, |c, r| [0.1 + 0.001 * (c + r) as f32; 3]);
        for (k, eye) in [
            DVec3::new(0.5, 1.2, 3.0),
            DVec3::new(-2.0, 0.3, 1.5),
            DVec3::new(0.2, -2.5, -1.0),
        ]
        .into_iter()
        .enumerate()
        {
            let frame = |camera| frame_from(k, &observation, camera, &environment, eye);
            let rec = CpuReconstruction::new(mesh.clone(), settings.clone());
            let drawn = rec.frame_terms(&frame(&pinhole), &lights);
            let cast = rec.frame_terms(&frame(&lens), &lights);
            let (mut both, mut one) = (0, 0);
            for (d, c) in drawn.iter().zip(&cast) {
                match (d, c) {
                    (Some(d), Some(c)) => {
                        both += 1;
                        assert!((d.0.pixel - c.0.pixel).length() < 1e-9, "{d:?} vs {c:?}");
                        assert!((d.0.confidence - c.0.confidence).abs() < 1e-9);
                        for (a, b) in d.0.radiance.iter().zip(c.0.radiance) {
                            assert!((a - b).abs() < 1e-6, "{d:?} vs {c:?}");
                        }
                    }
                    (None, None) => {}
                    _ => one += 1,
                }
            }
            eprintln!("view {k}: {both} both, {one} one");
            assert!(both > 1_000, "view {k}: {both} observed");
            assert!(
                one * 200 <= both,
                "view {k}: {one} of {both} observed by one only"
            );
        }
    }

    /// Writes at ascending places by stretches, against one loop: none,
    /// one, and many stretches (the last one short), on 1 to 3 threads.
    #[test]
    fn an_ascending_scatter_writes_what_one_loop_does() {
        for (len, every) in [(10, 3), (1_000, 1_000), (200_000, 4), (200_000, 1)] {
            let at: Vec<usize> = (0..len).filter(|i| i % every == every / 2).collect();
            let mut want = vec![u64::MAX; len];
            for (k, i) in at.iter().enumerate() {
                want[*i] = k as u64 * 7;
            }
            for threads in 1..=3 {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("a pool");
                let mut got = vec![u64::MAX; len];
                pool.install(|| super::scatter_ascending(&mut got, &at, |k| k as u64 * 7));
                assert!(got == want, "{len} every {every}, {threads} threads");
            }
        }
        let mut none = vec![1u8; 4];
        super::scatter_ascending(&mut none, &[], |_| 0);
        assert_eq!(none, [1; 4]);
    }

    /// The facet table's answers against the mesh's own: corners compared
    /// as positions (a seam's split vertices, −0 against +0, NaN against
    /// itself) and normals from `Mesh::face_normal` (a degenerate facet is
    /// no surface), over every pair of a shader ball's nearby facets.
    #[test]
    fn the_facet_table_answers_as_the_mesh_does() {
        let mut mesh = crate::scene::shapes::shader_ball(2_000);
        let n = mesh.positions.len() as u32;
        // A facet with a −0 corner where another has +0, a degenerate one
        // and one with a NaN corner (no entrance lets one in).
        mesh.positions.extend([
            DVec3::new(0.0, 5.0, 5.0),
            DVec3::new(-0.0, 5.0, 5.0),
            DVec3::new(1.0, 5.0, 5.0),
            DVec3::new(0.0, 6.0, 5.0),
            DVec3::new(f64::NAN, 5.0, 5.0),
            DVec3::new(0.0, 4.0, 5.0),
            DVec3::new(-1.0, 5.0, 5.0),
        ]);
        mesh.triangles.extend([
            [n, n + 2, n + 3],
            // Only the −0 corner in common with the one before.
            [n + 1, n + 5, n + 6],
            [n, n, n + 2],
            [n + 4, n + 2, n + 3],
            [n + 4, n + 4, n + 4],
        ]);
        let (m, t) = (mesh.triangles.len(), super::FacetTable::new(&mesh));
        let corners = |f: usize| mesh.triangles[f].map(|i| mesh.positions[i as usize]);
        let (mut touching, mut smooth) = (0, 0);
        // Every facet against its index neighbours and the added ones.
        for a in 0..m {
            for b in (a.saturating_sub(40)..(a + 40).min(m)).chain([m - 1, m - 3]) {
                let want = corners(a).iter().any(|p| corners(b).contains(p));
                assert_eq!(t.touching(a as u32, b as u32), want, "touching {a}, {b}");
                let want = match (mesh.face_normal(a), mesh.face_normal(b)) {
                    (Some(na), Some(nb)) => na.dot(nb) >= super::SAME_SURFACE_COSINE,
                    _ => false,
                };
                assert_eq!(
                    t.same_surface(a as u32, b as u32),
                    want,
                    "same surface {a}, {b}"
                );
                smooth += usize::from(want);
                touching += usize::from(t.touching(a as u32, b as u32));
            }
        }
        assert!(touching > m && smooth > m, "{touching} {smooth}");
        // The −0 and +0 corners are one point; the NaN corner is none.
        assert!(t.touching(m as u32 - 5, m as u32 - 4));
        assert!(!t.touching(m as u32 - 1, m as u32 - 1));
        assert!(!t.same_surface(m as u32 - 3, m as u32 - 3));
        assert!(!t.same_surface(0, m as u32));
    }

    /// Focal lengths no entrance accepts any more (a tester's: 0 and
    /// subnormals) make the pixel footprint ∞, so the depth test passes for
    /// pixels that see nothing: their empty-pixel facet must never be looked
    /// up (it panicked in `Mesh::face_normal`), and nothing is fused.
    #[test]
    fn a_pixel_that_sees_nothing_is_never_the_texels_surface() {
        let mesh = crate::scene::shapes::uv_sphere(8);
        let mut cpu = CpuReconstruction::new(
            mesh,
            Settings {
                atlas_size: 16,
                lights: 4,
                ..Settings::default()
            },
        );
        let environment = white_sky();
        let observation = RgbImage::from_fn(16, 16, |_, _| [0.5; 3]);
        for fl in [0.0, 1e-320, 5e-324] {
            let camera = Calibration::pinhole(16, 16, fl, fl, 8.0, 8.0);
            let eye = DVec3::new(0.0, 0.0, 3.0);
            let stats = cpu.process(&frame_from(0, &observation, &camera, &environment, eye));
            assert_eq!(stats.fused, 0, "fl = {fl:e}: {stats:?}");
        }
    }
}
