//! A bounding volume hierarchy for shadow rays on the GPU (the ray-traced
//! rung): a binary tree split at the median centroid along the longest
//! axis, flattened with each interior node's children side by side, and
//! the triangles in leaf order. Coordinates are relative to the mesh centre
//! and divided by the shadow atlas's radius, so that 1 mm and 100 m objects
//! trace with the same relative precision.

use crate::scene::Mesh;
use glam::DVec3;

/// At most this many triangles per leaf.
const LEAF_SIZE: usize = 4;

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuBvhNode {
    pub min: [f32; 3],
    /// Interior: the left child (the right one follows it); leaf: the
    /// first triangle.
    pub left_first: u32,
    pub max: [f32; 3],
    /// 0 for an interior node, else the leaf's triangle count.
    pub count: u32,
}

const _: () = assert!(std::mem::size_of::<GpuBvhNode>() == 32);

/// The flattened tree and the triangles (three vec4 corners each).
#[derive(Debug)]
pub struct GpuBvh {
    pub nodes: Vec<GpuBvhNode>,
    pub triangles: Vec<[f32; 4]>,
}

/// Builds the tree over `mesh`, positions mapped by (p − centre) / scale.
pub fn build(mesh: &Mesh, centre: DVec3, scale: f64) -> GpuBvh {
    let corners: Vec<[DVec3; 3]> = mesh
        .triangles
        .iter()
        .map(|t| t.map(|i| (mesh.positions[i as usize] - centre) / scale))
        .collect();
    let centroid: Vec<DVec3> = corners.iter().map(|c| (c[0] + c[1] + c[2]) / 3.0).collect();
    let mut order: Vec<usize> = (0..corners.len()).collect();
    let mut nodes = vec![GpuBvhNode {
        min: [0.0; 3],
        left_first: 0,
        max: [0.0; 3],
        count: 0,
    }];
    let mut work = vec![(0usize, 0usize, corners.len())];
    while let Some((node, start, end)) = work.pop() {
        let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        let (mut clo, mut chi) = (lo, hi);
        for &t in &order[start..end] {
            for p in corners[t] {
                lo = lo.min(p);
                hi = hi.max(p);
            }
            clo = clo.min(centroid[t]);
            chi = chi.max(centroid[t]);
        }
        if start == end {
            (lo, hi) = (DVec3::ZERO, DVec3::ZERO);
        }
        // A hair wider than the triangles, so that flat boxes are hit.
        let pad = DVec3::splat(1e-6);
        nodes[node].min = (lo - pad).as_vec3().to_array();
        nodes[node].max = (hi + pad).as_vec3().to_array();
        let extent = chi - clo;
        let axis = if extent.x >= extent.y && extent.x >= extent.z {
            0
        } else if extent.y >= extent.z {
            1
        } else {
            2
        };
        if end - start <= LEAF_SIZE || !(extent[axis] > 0.0) {
            nodes[node].left_first = start as u32;
            nodes[node].count = (end - start) as u32;
            continue;
        }
        order[start..end].sort_by(|&a, &b| centroid[a][axis].total_cmp(&centroid[b][axis]));
        let mid = (start + end) / 2;
        let left = nodes.len();
        nodes.push(nodes[node]);
        nodes.push(nodes[node]);
        nodes[node].left_first = left as u32;
        nodes[node].count = 0;
        work.push((left, start, mid));
        work.push((left + 1, mid, end));
    }
    let mut triangles = Vec::with_capacity(order.len() * 3);
    for &t in &order {
        for p in corners[t] {
            triangles.push([p.x as f32, p.y as f32, p.z as f32, 0.0]);
        }
    }
    if triangles.is_empty() {
        triangles.push([0.0; 4]);
    }
    GpuBvh { nodes, triangles }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::shapes::uv_sphere;

    #[test]
    fn every_triangle_is_in_exactly_one_leaf_inside_its_boxes() {
        let mesh = uv_sphere(16);
        let (centre, radius) = mesh.bounding_sphere();
        let bvh = build(&mesh, centre, radius);
        assert_eq!(bvh.triangles.len(), mesh.triangles.len() * 3);
        let mut seen = vec![0u32; mesh.triangles.len()];
        // Walk from the root: each leaf's triangles lie in every box above.
        let mut stack = vec![(0usize, [f32::NEG_INFINITY; 3], [f32::INFINITY; 3])];
        while let Some((i, lo, hi)) = stack.pop() {
            let n = bvh.nodes[i];
            for k in 0..3 {
                assert!(n.min[k] >= lo[k] - 1e-5 && n.max[k] <= hi[k] + 1e-5);
            }
            if n.count > 0 {
                for t in n.left_first..n.left_first + n.count {
                    seen[t as usize] += 1;
                    for c in 0..3 {
                        let p = bvh.triangles[t as usize * 3 + c];
                        for k in 0..3 {
                            assert!(p[k] >= n.min[k] && p[k] <= n.max[k]);
                        }
                    }
                }
            } else {
                let l = n.left_first as usize;
                stack.push((l, n.min, n.max));
                stack.push((l + 1, n.min, n.max));
            }
        }
        assert!(seen.iter().all(|&s| s == 1));
    }
}
