//! Triangles whose plane has the whole mesh behind it (the faces of its
//! convex hull, up to rounding). A ray that starts ahead of such a plane
//! and moves away from it meets nothing, so the accurate rungs' setup
//! need not trace it: on the shader ball that is every ray from its outer
//! shell, about half the layout's texels.

use super::RayCaster;
use glam::DVec3;

/// Points per bounding sphere of the search's lower level, and lower
/// spheres per upper one.
const FAN_OUT: usize = 16;

/// A triangle's plane with every vertex of the mesh at most `lead` ahead
/// of it (coordinates relative to the caster's centre).
#[derive(Clone, Copy, Debug)]
struct Plane {
    normal: DVec3,
    offset: f64,
    lead: f64,
}

/// Per triangle of a [`RayCaster`], its supporting plane if it has one:
/// see [`SupportingPlanes::escape`].
#[derive(Debug)]
pub struct SupportingPlanes {
    planes: Vec<Option<Plane>>,
    centre: DVec3,
    /// How far a ray's origin must be ahead of the farthest vertex: well
    /// over the f32 test's rounding, well under the lift off a surface.
    margin: f64,
}

/// A bounding sphere over a run of points (or of spheres).
#[derive(Clone, Copy, Debug)]
struct Sphere {
    centre: DVec3,
    radius: f64,
}

impl Sphere {
    fn around(points: impl Iterator<Item = (DVec3, f64)> + Clone) -> Self {
        let (mut lo, mut hi) = (DVec3::INFINITY, DVec3::NEG_INFINITY);
        for (p, r) in points.clone() {
            lo = lo.min(p - DVec3::splat(r));
            hi = hi.max(p + DVec3::splat(r));
        }
        let centre = (lo + hi) * 0.5;
        let radius = points
            .map(|(p, r)| (p - centre).length() + r)
            .fold(0.0, f64::max);
        // Over the rounding of the lengths and of the dot products that
        // [`Sphere::reach`] stands in for: a sphere must hold its points.
        Self {
            centre,
            radius: radius + 1e-12 * (radius + centre.length()),
        }
    }

    /// The most any point inside reaches along unit `m`.
    fn reach(&self, m: DVec3) -> f64 {
        self.centre.dot(m) + self.radius
    }
}

impl RayCaster {
    /// Every triangle's supporting plane, where its plane has the mesh
    /// behind it to within less than the lift off a surface.
    pub fn supporting_planes(&self) -> SupportingPlanes {
        use rayon::prelude::*;
        // The triangles' vertices as the ray test sees them (f32), in
        // space order so that near points share a sphere.
        let points: Vec<DVec3> = self
            .tris
            .iter()
            .flat_map(|t| [t.v0, t.v1, t.v2].map(|p| p.as_dvec3()))
            .collect();
        let order = super::spatial_order(&points);
        let points: Vec<DVec3> = order.iter().map(|&i| points[i as usize]).collect();
        let lower: Vec<Sphere> = points
            .chunks(FAN_OUT)
            .map(|c| Sphere::around(c.iter().map(|&p| (p, 0.0))))
            .collect();
        let upper: Vec<Sphere> = lower
            .chunks(FAN_OUT)
            .map(|c| Sphere::around(c.iter().map(|s| (s.centre, s.radius))))
            .collect();
        // A plane is of use only if an origin lifted by `epsilon` can be
        // `margin` ahead of the mesh.
        let margin = self.epsilon / 4.0;
        let cap = self.epsilon - margin;
        let planes = self
            .tris
            .par_iter()
            .map(|t| {
                let [a, b, c] = [t.v0, t.v1, t.v2].map(|p| p.as_dvec3());
                let normal = (b - a).cross(c - a).try_normalize()?;
                // Either side of the plane may face away from the mesh
                // (the winding need not be consistent).
                let side = |normal: DVec3| {
                    let offset = normal.dot(a).max(normal.dot(b)).max(normal.dot(c));
                    let mut lead = 0f64;
                    for (u, high) in upper.iter().enumerate() {
                        if high.reach(normal) - offset <= lead {
                            continue;
                        }
                        let low = &lower[u * FAN_OUT..((u + 1) * FAN_OUT).min(lower.len())];
                        for (l, s) in low.iter().enumerate() {
                            if s.reach(normal) - offset <= lead {
                                continue;
                            }
                            let first = (u * FAN_OUT + l) * FAN_OUT;
                            for p in &points[first..(first + FAN_OUT).min(points.len())] {
                                lead = lead.max(p.dot(normal) - offset);
                            }
                            if lead >= cap {
                                return None;
                            }
                        }
                    }
                    Some(Plane {
                        normal,
                        offset,
                        lead,
                    })
                };
                side(normal).or_else(|| side(-normal))
            })
            .collect();
        SupportingPlanes {
            planes,
            centre: self.centre,
            margin,
        }
    }
}

impl SupportingPlanes {
    /// For a ray origin `origin` lifted off triangle `triangle`: the unit
    /// normal m such that no ray from it along a direction d with m·d > 0
    /// meets the mesh (the whole mesh lies behind a plane the origin is
    /// ahead of); None where there is no such guarantee.
    pub fn escape(&self, triangle: u32, origin: DVec3) -> Option<DVec3> {
        let p = self.planes.get(triangle as usize).copied().flatten()?;
        let ahead = (origin - self.centre).dot(p.normal) - p.offset;
        (ahead > p.lead + self.margin).then_some(p.normal)
    }

    /// How many triangles have a supporting plane.
    pub fn count(&self) -> usize {
        self.planes.iter().flatten().count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::shapes::shader_ball;
    use crate::scene::{GeometryAtlas, Mesh};

    /// The search's planes against every vertex (by brute force): a
    /// triangle has one exactly where the mesh reaches less than the cap
    /// ahead of its plane, and its lead is the farthest vertex's.
    fn check(mesh: &Mesh, expect_supporting: impl Fn(usize) -> bool) {
        let caster = RayCaster::new(mesh);
        let planes = caster.supporting_planes();
        let points: Vec<DVec3> = caster
            .tris
            .iter()
            .flat_map(|t| [t.v0, t.v1, t.v2].map(|p| p.as_dvec3()))
            .collect();
        for (i, t) in caster.tris.iter().enumerate() {
            let [a, b, c] = [t.v0, t.v1, t.v2].map(|p| p.as_dvec3());
            let Some(n) = (b - a).cross(c - a).try_normalize() else {
                assert!(planes.planes[i].is_none());
                continue;
            };
            let lead = |n: DVec3| {
                let offset = n.dot(a).max(n.dot(b)).max(n.dot(c));
                points.iter().map(|p| p.dot(n) - offset).fold(0.0, f64::max)
            };
            let cap = caster.epsilon - planes.margin;
            let (front, back) = (lead(n), lead(-n));
            match planes.planes[i] {
                Some(p) if p.normal == n => {
                    assert!(front < cap, "triangle {i}: lead {front}");
                    assert_eq!(p.lead, front, "triangle {i}");
                }
                Some(p) => {
                    assert_eq!(p.normal, -n, "triangle {i}");
                    assert!(front >= cap && back < cap, "triangle {i}: {front}, {back}");
                    assert_eq!(p.lead, back, "triangle {i}");
                }
                None => assert!(
                    front >= cap && back >= cap,
                    "triangle {i}: leads {front}, {back} against {cap}"
                ),
            }
            assert_eq!(
                planes.planes[i].is_some(),
                expect_supporting(i),
                "triangle {i} of {}",
                caster.tris.len()
            );
        }
    }

    #[test]
    fn the_planes_that_support_the_mesh_are_found() {
        // A cube (every face supports it, whichever way it is wound: the
        // odd faces are wound inwards) and the same cube with a second,
        // smaller one inside (its faces have the outer cube ahead).
        let cube = |s: f64| {
            let corner = |i: u32| {
                DVec3::new((i & 1) as f64, (i >> 1 & 1) as f64, (i >> 2 & 1) as f64) * 2.0 * s
                    - DVec3::splat(s)
            };
            let faces = [
                [0, 2, 6, 4],
                [1, 5, 7, 3],
                [0, 4, 5, 1],
                [2, 3, 7, 6],
                [0, 1, 3, 2],
                [4, 6, 7, 5],
            ];
            Mesh {
                positions: (0..8).map(corner).collect(),
                triangles: faces
                    .iter()
                    .enumerate()
                    .flat_map(|(k, &[a, b, c, d])| {
                        let t = [[a, b, c], [a, c, d]];
                        if k % 2 == 1 {
                            t.map(|[a, b, c]| [a, c, b])
                        } else {
                            t
                        }
                    })
                    .collect(),
                ..Mesh::default()
            }
        };
        let outer = cube(1.0);
        check(&outer, |_| true);
        let mut nested = outer.clone();
        nested.append(&cube(0.5));
        let outer_count = outer.triangles.len();
        check(&nested, |i| i < outer_count);
        // The shader ball: its outer shell (the first band) supports it,
        // the inner shell, rim and core do not.
        let ball = shader_ball(6_000);
        let on_shell = |i: usize| {
            ball.triangles[i]
                .iter()
                .all(|&v| (ball.positions[v as usize].length() - 1.0).abs() < 1e-9)
        };
        check(&ball, on_shell);
    }

    /// Every ray the planes let go, traced by the BVH: it meets nothing.
    /// On the shader ball they let go every ray of its outer shell's
    /// texels, about half of them.
    #[test]
    fn rays_the_planes_let_go_meet_nothing() {
        let mesh = shader_ball(6_000);
        let caster = RayCaster::new(&mesh);
        let planes = caster.supporting_planes();
        let atlas = GeometryAtlas::build(&mesh, 64, 64);
        let dirs = crate::lighting::sh::sphere_directions(64);
        let (mut texels, mut escaping, mut rays) = (0, 0, 0);
        for t in atlas.texels.iter().flatten() {
            texels += 1;
            let origin = t.position + t.normal * caster.epsilon;
            let Some(m) = planes.escape(t.triangle, origin) else {
                continue;
            };
            escaping += 1;
            for &d in &dirs {
                if m.dot(d) > 0.0 {
                    rays += 1;
                    let hit = caster.closest_hit(origin, d, caster.epsilon, f64::INFINITY);
                    assert!(hit.is_none(), "{d} from {}: {hit:?}", t.position);
                }
            }
        }
        assert!(
            escaping * 5 > texels * 2 && escaping * 5 < texels * 3,
            "{escaping} of {texels} texels"
        );
        assert!(rays > 50_000, "{rays}");
    }
}
