//! The three ground-truth objects: mesh, UV layout and albedo function.

use glam::{DVec2, DVec3};
use rhocap_host::scene::Mesh;

pub use rhocap_host::eval::Patch;

/// Albedo as a function of the surface point (world position, UV).
pub type AlbedoFn = Box<dyn Fn(DVec3, DVec2) -> [f64; 3] + Send + Sync>;

pub struct SceneObject {
    pub mesh: Mesh,
    pub albedo: AlbedoFn,
    pub patches: Vec<Patch>,
}

/// A UV sphere of radius 1 at the origin with a smooth, coloured albedo
/// that is a function of position (so it is continuous across the seam).
pub fn convex_sphere(segments: u32) -> SceneObject {
    let mesh = rhocap_host::scene::shapes::uv_sphere(segments);
    let albedo: AlbedoFn = Box::new(|p, _uv| {
        [
            0.45 + 0.3 * (2.5 * p.x + 0.3).sin() * (1.5 * p.y).cos(),
            0.40 + 0.25 * (2.0 * p.z - 0.7).sin(),
            0.35 + 0.2 * (1.7 * p.y + 2.0 * p.x).cos(),
        ]
    });
    SceneObject {
        mesh,
        albedo,
        patches: Vec::new(),
    }
}

/// An axis-aligned rectangle chart: a planar quad given by its origin and
/// two edge vectors, to be placed in the atlas by [`pack_charts`].
struct Chart {
    origin: DVec3,
    edge_u: DVec3,
    edge_v: DVec3,
}

/// Shelf-packs charts at one texel density into [0,1]² with a gutter, and
/// builds the mesh. Charts keep their aspect ratio.
fn pack_charts(charts: &[Chart], gutter: f64) -> (Mesh, Vec<[f64; 4]>) {
    let sizes: Vec<DVec2> = charts
        .iter()
        .map(|c| DVec2::new(c.edge_u.length(), c.edge_v.length()))
        .collect();
    let mut order: Vec<usize> = (0..charts.len()).collect();
    order.sort_by(|&a, &b| sizes[b].y.total_cmp(&sizes[a].y));
    let place = |scale: f64| -> Option<Vec<DVec2>> {
        let mut pos = vec![DVec2::ZERO; charts.len()];
        let (mut x, mut y, mut shelf) = (gutter, gutter, 0.0f64);
        for &i in &order {
            let s = sizes[i] * scale;
            if x + s.x + gutter > 1.0 {
                x = gutter;
                y += shelf + gutter;
                shelf = 0.0;
            }
            if x + s.x + gutter > 1.0 || y + s.y + gutter > 1.0 {
                return None;
            }
            pos[i] = DVec2::new(x, y);
            x += s.x + gutter;
            shelf = shelf.max(s.y);
        }
        Some(pos)
    };
    let (mut lo, mut hi) = (0.0, 10.0);
    for _ in 0..50 {
        let mid = 0.5 * (lo + hi);
        if place(mid).is_some() {
            lo = mid
        } else {
            hi = mid
        }
    }
    let pos = place(lo).expect("the smallest scale always fits");
    let mut mesh = Mesh::default();
    let mut rects = Vec::new();
    for (i, c) in charts.iter().enumerate() {
        let s = sizes[i] * lo;
        // UV v grows upwards; the chart's v edge maps to +v.
        let uv0 = DVec2::new(pos[i].x, 1.0 - pos[i].y - s.y);
        let n = c.edge_u.cross(c.edge_v).normalize();
        let base = mesh.positions.len() as u32;
        for (du, dv) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)] {
            mesh.positions
                .push(c.origin + c.edge_u * du + c.edge_v * dv);
            mesh.normals.push(n);
            mesh.uvs.push(uv0 + DVec2::new(s.x * du, s.y * dv));
        }
        mesh.triangles.push([base, base + 1, base + 2]);
        mesh.triangles.push([base, base + 2, base + 3]);
        rects.push([uv0.x, uv0.y, uv0.x + s.x, uv0.y + s.y]);
    }
    (mesh, rects)
}

/// A 2 m × 2 m plate with four pillars of different heights: strong
/// self-shadowing on the plate and between pillars, and pillars hiding each
/// other and the plate from the camera.
pub fn concave_pillars() -> SceneObject {
    let mut charts = vec![Chart {
        origin: DVec3::new(-1.0, 0.0, 1.0),
        edge_u: DVec3::new(2.0, 0.0, 0.0),
        edge_v: DVec3::new(0.0, 0.0, -2.0),
    }];
    // (centre x, centre z, half x, half z, height)
    let pillars = [
        (-0.45, -0.45, 0.22, 0.22, 1.0),
        (0.5, -0.3, 0.18, 0.32, 0.6),
        (-0.25, 0.55, 0.34, 0.14, 0.45),
        (0.55, 0.6, 0.14, 0.14, 1.2),
    ];
    for (cx, cz, hx, hz, height) in pillars {
        let (x0, x1, z0, z1) = (cx - hx, cx + hx, cz - hz, cz + hz);
        let up = DVec3::new(0.0, height, 0.0);
        // Four sides, outward normals (edge_u × edge_v points out).
        charts.push(Chart {
            origin: DVec3::new(x0, 0.0, z1),
            edge_u: DVec3::new(x1 - x0, 0.0, 0.0),
            edge_v: up,
        });
        charts.push(Chart {
            origin: DVec3::new(x1, 0.0, z1),
            edge_u: DVec3::new(0.0, 0.0, z0 - z1),
            edge_v: up,
        });
        charts.push(Chart {
            origin: DVec3::new(x1, 0.0, z0),
            edge_u: DVec3::new(x0 - x1, 0.0, 0.0),
            edge_v: up,
        });
        charts.push(Chart {
            origin: DVec3::new(x0, 0.0, z0),
            edge_u: DVec3::new(0.0, 0.0, z1 - z0),
            edge_v: up,
        });
        charts.push(Chart {
            origin: DVec3::new(x0, height, z1),
            edge_u: DVec3::new(x1 - x0, 0.0, 0.0),
            edge_v: DVec3::new(0.0, 0.0, z0 - z1),
        });
    }
    let (mesh, _) = pack_charts(&charts, 3.0 / 256.0);
    let albedo: AlbedoFn = Box::new(|p, _uv| {
        // Bright, smoothly varying paint: concave + bright is the hard case.
        [
            0.55 + 0.25 * (3.0 * p.x + 1.1 * p.y).sin(),
            0.50 + 0.2 * (2.2 * p.z - 1.7 * p.y).cos(),
            0.40 + 0.2 * (2.6 * p.x + 1.9 * p.z).sin(),
        ]
    });
    SceneObject {
        mesh,
        albedo,
        patches: Vec::new(),
    }
}

/// What is wrong with colorchecker.csv.
#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    #[error("colorchecker.csv: no column `{0}`")]
    Column(String),
    #[error("colorchecker.csv: line {line}: bad number in column {column}")]
    Number { line: usize, column: usize },
    #[error("colorchecker.csv: expected 24 patches, found {0}")]
    Patches(usize),
}

/// The ColorChecker reflectances: (name, linear sRGB).
pub fn colorchecker(csv: &str) -> Result<Vec<(String, [f64; 3])>, ChartError> {
    let mut out = Vec::new();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| ChartError::Column(name.to_owned()))
    };
    let (ni, ri, gi, bi) = (col("name")?, col("R_lin")?, col("G_lin")?, col("B_lin")?);
    for (k, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: usize| -> Result<f64, ChartError> {
            f.get(i)
                .and_then(|s| s.trim().parse().ok())
                .ok_or(ChartError::Number {
                    line: k + 2,
                    column: i,
                })
        };
        // Cyan's red is slightly negative in linear sRGB: clamp to a small
        // positive reflectance (as the data README says).
        let rgb = [num(ri)?, num(gi)?, num(bi)?].map(|v| v.max(0.005));
        out.push((f.get(ni).unwrap_or(&"").to_string(), rgb));
    }
    if out.len() != 24 {
        return Err(ChartError::Patches(out.len()));
    }
    Ok(out)
}

/// A flat 1.2 m × 0.8 m board of 6 × 4 patches on black, tilted 30° from
/// facing +y towards +z, like a chart propped up for a photograph. The tilt
/// puts the board's horizon across the environment, so that the rotating
/// light changes its irradiance and part of the ground lights it.
pub fn checker_board(patches: &[(String, [f64; 3])]) -> SceneObject {
    let (w, h) = (1.2, 0.8);
    let tilt = glam::DMat3::from_rotation_x(30f64.to_radians());
    let mesh = Mesh {
        positions: vec![
            tilt * DVec3::new(-w / 2.0, 0.0, h / 2.0),
            tilt * DVec3::new(w / 2.0, 0.0, h / 2.0),
            tilt * DVec3::new(w / 2.0, 0.0, -h / 2.0),
            tilt * DVec3::new(-w / 2.0, 0.0, -h / 2.0),
        ],
        normals: vec![tilt * DVec3::Y; 4],
        // Same texel density along both axes: v spans 0..2/3.
        uvs: vec![
            DVec2::ZERO,
            DVec2::X,
            DVec2::new(1.0, h / w),
            DVec2::new(0.0, h / w),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
    };
    let black = [0.03, 0.03, 0.03];
    let cell = 1.0 / 6.0; // in u; rows are the same size in v
    let border = 0.1 * cell; // black frame around each patch
    let inset = 0.2 * cell; // what evaluation averages over
    let mut out = Vec::new();
    let mut table = Vec::new();
    for (i, (name, rgb)) in patches.iter().enumerate() {
        // Patch 1 at the top-left of the chart as usually shown (row 0 = top = high v).
        let (col, row) = ((i % 6) as f64, (i / 6) as f64);
        let u0 = col * cell;
        let v1 = h / w - row * cell;
        out.push(Patch {
            name: format!("{:02} {name}", i + 1),
            uv_rect: [u0 + inset, v1 - cell + inset, u0 + cell - inset, v1 - inset],
            albedo: *rgb,
        });
        table.push((u0, v1, *rgb));
    }
    let albedo: AlbedoFn = Box::new(move |_p, uv| {
        for &(u0, v1, rgb) in &table {
            if uv.x >= u0 + border
                && uv.x <= u0 + cell - border
                && uv.y <= v1 - border
                && uv.y >= v1 - cell + border
            {
                return rgb;
            }
        }
        black
    });
    SceneObject {
        mesh,
        albedo,
        patches: out,
    }
}

impl std::fmt::Debug for SceneObject {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneObject")
            .field("triangles", &self.mesh.triangles.len())
            .field("patches", &self.patches.len())
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_is_closed_outward_and_uv_valid() {
        let s = convex_sphere(32);
        s.mesh.validate().unwrap();
        for t in &s.mesh.triangles {
            let [a, b, c] = t.map(|i| s.mesh.positions[i as usize]);
            let n = (b - a).cross(c - a);
            assert!(n.dot(a + b + c) > 0.0, "inward triangle {t:?}");
        }
    }

    #[test]
    fn pillar_charts_do_not_overlap_and_face_outwards() {
        let s = concave_pillars();
        s.mesh.validate().unwrap();
        let atlas = rhocap_host::scene::GeometryAtlas::build(&s.mesh, 256, 256);
        // Every texel claimed once: coverage equals the charts' texel area.
        let area: f64 = s
            .mesh
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| s.mesh.uvs[i as usize]);
                0.5 * (b - a).perp_dot(c - a).abs()
            })
            .sum();
        let expected = area * 65536.0;
        assert!(
            (atlas.covered() as f64 - expected).abs() < 0.05 * expected,
            "{} vs {expected}",
            atlas.covered()
        );
        for t in atlas.texels.iter().flatten() {
            // Side normals are horizontal and point away from the pillar axis; tops and plate up.
            assert!(t.normal.y >= 0.0);
        }
    }
}
