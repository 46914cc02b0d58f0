//! Where to film next: which texels still need observations, and the
//! direction from which most of them would be seen head-on.
//!
//! A texel inside the UV layout is *unobserved* (no fused estimate yet),
//! *uncertain* (its σ, the atlas's total uncertainty, above a threshold) or
//! *good*. The next view is the candidate direction `d` (a Fibonacci set
//! over the sphere, leaving out views from far below the support plane)
//! that maximises Σ w·max(0, n·d)² over the texels still needing work,
//! n the texel's normal: a texel faces such a camera, so it would be
//! observed with a high confidence (the oracle's angle term). Self-occlusion
//! is not modelled: on a concave object the hint may point at a face that a
//! nearer part hides.

use crate::image::RgbaImage;
use crate::scene::{GeometryAtlas, Mesh};
use glam::DVec3;

/// What one layout texel still needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TexelNeed {
    /// Outside the UV layout: no surface.
    Outside,
    Unobserved,
    Uncertain,
    Good,
}

/// Per-texel needs of an atlas (its albedo and total uncertainty),
/// row-major like the atlas.
pub fn texel_needs(
    geometry: &GeometryAtlas,
    albedo: &RgbaImage,
    uncertainty: &RgbaImage,
    uncertain_above: f64,
) -> Vec<TexelNeed> {
    let albedo = &albedo.pixels;
    let sigma = &uncertainty.pixels;
    geometry
        .texels
        .iter()
        .enumerate()
        .map(|(i, t)| {
            if t.is_none() {
                return TexelNeed::Outside;
            }
            match (albedo.get(i), sigma.get(i)) {
                (Some(a), Some(s)) if a[3] > 0.0 => {
                    // A σ that is not finite says nothing is known (and
                    // f32::max would pass over a NaN).
                    let finite = s[..3].iter().all(|v| v.is_finite());
                    let worst = s[0].max(s[1]).max(s[2]) as f64;
                    if finite && worst <= uncertain_above {
                        TexelNeed::Good
                    } else {
                        TexelNeed::Uncertain
                    }
                }
                _ => TexelNeed::Unobserved,
            }
        })
        .collect()
}

/// Weight of a texel's need in the choice of the next view: an unobserved
/// texel counts twice an uncertain one (it has no estimate at all).
fn need_weight(n: TexelNeed) -> f64 {
    match n {
        TexelNeed::Unobserved => 1.0,
        TexelNeed::Uncertain => 0.5,
        TexelNeed::Outside | TexelNeed::Good => 0.0,
    }
}

/// Counts of the layout's texels by need.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NeedCounts {
    pub layout: usize,
    pub unobserved: usize,
    pub uncertain: usize,
}

pub fn count_needs(needs: &[TexelNeed]) -> NeedCounts {
    let mut c = NeedCounts::default();
    for n in needs {
        match n {
            TexelNeed::Outside => continue,
            TexelNeed::Unobserved => c.unobserved += 1,
            TexelNeed::Uncertain => c.uncertain += 1,
            TexelNeed::Good => {}
        }
        c.layout += 1;
    }
    c
}

/// The suggested next viewing direction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NextView {
    /// Unit direction from the object's centre towards the suggested camera.
    pub direction_world: DVec3,
    /// Share of the needing texels' weight this view would face (n·d > 0.5,
    /// within 60° of head-on).
    pub share_faced: f64,
}

/// Candidate directions: `n` points of a Fibonacci sphere, without those
/// more than `max_below_deg` below the horizontal plane of `up`.
fn candidates(n: usize, up: DVec3, max_below_deg: f64) -> Vec<DVec3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let (u, v) = up.any_orthonormal_pair();
    let floor = -(max_below_deg.to_radians()).sin();
    (0..n)
        .filter_map(|i| {
            let h = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - h * h).sqrt();
            let phi = golden * i as f64;
            let d = up * h + u * (r * phi.cos()) + v * (r * phi.sin());
            (h >= floor).then_some(d)
        })
        .collect()
}

/// Surface area per texel of each triangle (m²): texels count by the area
/// they stand for, since a UV layout need not be uniform (a lat-long
/// sphere crowds texels at its poles).
fn area_per_texel(mesh: &Mesh, geometry: &GeometryAtlas) -> Vec<f64> {
    let (w, h) = (geometry.width as f64, geometry.height as f64);
    mesh.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
            let [p, q, r] = t.map(|i| mesh.uvs[i as usize] * glam::DVec2::new(w, h));
            let world = 0.5 * (b - a).cross(c - a).length();
            let texels = 0.5 * (q - p).perp_dot(r - p).abs();
            if texels > 1e-12 { world / texels } else { 0.0 }
        })
        .collect()
}

/// The best next view for `needs` over `geometry`, or `None` when nothing
/// needs work. `up` is the world's up (+y for captures on a marker board).
pub fn next_view(
    mesh: &Mesh,
    geometry: &GeometryAtlas,
    needs: &[TexelNeed],
    up: DVec3,
) -> Option<NextView> {
    let area = area_per_texel(mesh, geometry);
    // Normals of needing texels, weighted; binned coarsely so a 2048² atlas
    // costs a few thousand dot products per candidate, not millions.
    const BINS: usize = 24;
    let mut bins = vec![(DVec3::ZERO, 0.0f64); BINS * BINS * BINS];
    let cell = |x: f64| (((x + 1.0) * 0.5 * BINS as f64) as usize).min(BINS - 1);
    let mut total = 0.0;
    for (t, need) in geometry.texels.iter().zip(needs) {
        let Some(t) = t else {
            continue;
        };
        let w = need_weight(*need) * area.get(t.triangle as usize).copied().unwrap_or(0.0);
        if w == 0.0 || !t.normal.is_finite() {
            continue;
        }
        let n = t.normal;
        let b = &mut bins[(cell(n.x) * BINS + cell(n.y)) * BINS + cell(n.z)];
        b.0 += n * w;
        b.1 += w;
        total += w;
    }
    if total <= 0.0 {
        return None;
    }
    let bins: Vec<(DVec3, f64)> = bins
        .into_iter()
        .filter(|b| b.1 > 0.0)
        .map(|(s, w)| (s.normalize_or_zero(), w))
        .collect();
    let score = |d: DVec3| -> f64 {
        bins.iter()
            .map(|(n, w)| {
                let c = n.dot(d).max(0.0);
                w * c * c
            })
            .sum()
    };
    let best = candidates(256, up.normalize_or(DVec3::Y), 20.0)
        .into_iter()
        .map(|d| (score(d), d))
        .max_by(|a, b| a.0.total_cmp(&b.0))?;
    let faced: f64 = bins
        .iter()
        .filter(|(n, _)| n.dot(best.1) > 0.5)
        .map(|(_, w)| w)
        .sum();
    Some(NextView {
        direction_world: best.1,
        share_faced: faced / total,
    })
}

/// Angle between two directions, degrees.
pub fn angle_deg(a: DVec3, b: DVec3) -> f64 {
    a.normalize_or_zero()
        .dot(b.normalize_or_zero())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A UV sphere whose atlas is its longitude × latitude.
    fn sphere() -> Mesh {
        let (nu, nv) = (32u32, 16u32);
        let mut positions = Vec::new();
        let mut uvs = Vec::new();
        for j in 0..=nv {
            for i in 0..=nu {
                let (u, v) = (i as f64 / nu as f64, j as f64 / nv as f64);
                let (theta, phi) = (v * std::f64::consts::PI, u * std::f64::consts::TAU);
                positions.push(DVec3::new(
                    theta.sin() * phi.cos(),
                    theta.cos(),
                    theta.sin() * phi.sin(),
                ));
                uvs.push(glam::DVec2::new(u, 1.0 - v));
            }
        }
        let mut triangles = Vec::new();
        for j in 0..nv {
            for i in 0..nu {
                let a = j * (nu + 1) + i;
                let (b, c, d) = (a + 1, a + nu + 1, a + nu + 2);
                triangles.push([a, c, b]);
                triangles.push([b, c, d]);
            }
        }
        let mut mesh = Mesh {
            positions,
            normals: Vec::new(),
            uvs,
            triangles,
        };
        mesh.compute_normals();
        mesh
    }

    /// Atlases where the texels for whose normal `sigma` gives a σ are
    /// estimated with that σ.
    fn atlases(g: &GeometryAtlas, sigma: impl Fn(DVec3) -> Option<f32>) -> (RgbaImage, RgbaImage) {
        let mut albedo = RgbaImage::new(g.width, g.height);
        let mut uncertainty = RgbaImage::new(g.width, g.height);
        for (i, t) in g.texels.iter().enumerate() {
            if let Some(t) = t
                && let Some(sigma) = sigma(t.normal)
            {
                albedo.pixels[i] = [0.5, 0.5, 0.5, 1.0];
                uncertainty.pixels[i] = [sigma, sigma, sigma, 1.0];
            }
        }
        (albedo, uncertainty)
    }

    fn check(sigma: impl Fn(DVec3) -> Option<f32>, expect: Option<DVec3>, within_deg: f64) {
        let mesh = sphere();
        let g = GeometryAtlas::build(&mesh, 96, 96);
        let a = atlases(&g, sigma);
        let needs = texel_needs(&g, &a.0, &a.1, 0.02);
        let got = next_view(&mesh, &g, &needs, DVec3::Y);
        match (got, expect) {
            (None, None) => {}
            (Some(v), Some(e)) => {
                let angle = angle_deg(v.direction_world, e);
                assert!(
                    angle <= within_deg,
                    "suggested {:?}, expected {e:?} ({angle:.1}° apart)",
                    v.direction_world
                );
                assert!(v.share_faced > 0.0 && v.share_faced <= 1.0);
            }
            (got, e) => panic!("suggested {got:?}, expected {e:?}"),
        }
    }

    #[test]
    fn the_next_view_faces_what_is_missing() {
        // Seen from +x only: the far side (−x) is what is missing.
        let good = Some(0.005);
        check(|n| (n.x > 0.0).then_some(0.005), Some(-DVec3::X), 25.0);
        // Seen from everywhere but +z: look from +z.
        check(|n| (n.z < 0.3).then_some(0.005), Some(DVec3::Z), 25.0);
        // Everything seen, but too uncertain on the −z half: go there.
        check(
            |n| if n.z < 0.0 { Some(0.05) } else { good },
            Some(-DVec3::Z),
            25.0,
        );
        // All seen well: nothing to suggest.
        check(|_| good, None, 0.0);
    }

    #[test]
    fn views_from_below_the_support_plane_are_not_suggested() {
        // Only the bottom is missing; the best allowed view is 20° below
        // the horizon at most, never straight from under the table.
        let mesh = sphere();
        let g = GeometryAtlas::build(&mesh, 96, 96);
        let a = atlases(&g, |n| (n.y > -0.5).then_some(0.005));
        let needs = texel_needs(&g, &a.0, &a.1, 0.02);
        let v = next_view(&mesh, &g, &needs, DVec3::Y).unwrap();
        assert!(v.direction_world.y >= -(20f64.to_radians().sin()) - 1e-9);
    }

    #[test]
    fn needs_count_unobserved_and_uncertain_texels() {
        let mesh = sphere();
        let g = GeometryAtlas::build(&mesh, 64, 64);
        let mut a = atlases(&g, |n| (n.x > 0.0).then_some(0.005));
        // One estimated texel with a NaN σ is uncertain, not good.
        let i = a.0.pixels.iter().position(|p| p[3] > 0.0).unwrap();
        a.1.pixels[i] = [f32::NAN, 0.0, 0.0, 1.0];
        let c = count_needs(&texel_needs(&g, &a.0, &a.1, 0.02));
        assert_eq!(c.layout, g.covered());
        assert_eq!(c.uncertain, 1);
        let seen = a.0.pixels.iter().filter(|p| p[3] > 0.0).count();
        assert_eq!(c.unobserved, c.layout - seen);
    }
}
