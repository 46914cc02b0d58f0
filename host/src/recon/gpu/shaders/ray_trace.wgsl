// Shadow rays through the mesh's BVH (recon::gpu::bvh): the ray-traced
// rung. Coordinates are the shadow atlas's: relative to the mesh centre,
// divided by params.radius.

struct BvhNode {
    min: vec3<f32>,
    left_first: u32,
    max: vec3<f32>,
    count: u32,
};

@group(0) @binding(11) var<storage, read> bvh_nodes: array<BvhNode>;
@group(0) @binding(12) var<storage, read> bvh_triangles: array<vec4<f32>>;

const BVH_STACK: u32 = 48u;

// Möller–Trumbore: does the ray o + t·d, t > 0, cross triangle (a, b, c)?
fn ray_hits_triangle(o: vec3<f32>, d: vec3<f32>, a: vec3<f32>, b: vec3<f32>, c: vec3<f32>) -> bool {
    let e1 = b - a;
    let e2 = c - a;
    let p = cross(d, e2);
    let det = dot(e1, p);
    if (abs(det) < 1e-14) {
        return false;
    }
    let inv_det = 1.0 / det;
    let s = o - a;
    let u = dot(s, p) * inv_det;
    if (u < 0.0 || u > 1.0) {
        return false;
    }
    let q = cross(s, e1);
    let v = dot(d, q) * inv_det;
    if (v < 0.0 || u + v > 1.0) {
        return false;
    }
    return dot(e2, q) * inv_det > 1e-6;
}

fn ray_occluded(o: vec3<f32>, d: vec3<f32>) -> bool {
    // No division by an exact zero: a tiny component of the right sign.
    let dd = select(d, vec3<f32>(1e-20), d == vec3<f32>(0.0));
    let inv = 1.0 / dd;
    var stack: array<u32, 48>;
    stack[0] = 0u;
    var sp = 1u;
    loop {
        if (sp == 0u) {
            break;
        }
        sp -= 1u;
        let node = bvh_nodes[stack[sp]];
        let t0 = (node.min - o) * inv;
        let t1 = (node.max - o) * inv;
        let near = max(max(min(t0.x, t1.x), min(t0.y, t1.y)), min(t0.z, t1.z));
        let far = min(min(max(t0.x, t1.x), max(t0.y, t1.y)), max(t0.z, t1.z));
        if (far < max(near, 0.0)) {
            continue;
        }
        if (node.count > 0u) {
            for (var i = 0u; i < node.count; i++) {
                let k = (node.left_first + i) * 3u;
                if (ray_hits_triangle(o, d, bvh_triangles[k].xyz, bvh_triangles[k + 1u].xyz, bvh_triangles[k + 2u].xyz)) {
                    return true;
                }
            }
        } else if (sp + 2u <= BVH_STACK) {
            stack[sp] = node.left_first;
            stack[sp + 1u] = node.left_first + 1u;
            sp += 2u;
        }
    }
    return false;
}

// DirectionalLight::shadow_direction: the light's centre, or just above the
// horizon where the centre is below it but part of the cap is above.
fn shadow_ray_direction(l: vec3<f32>, n: vec3<f32>) -> vec3<f32> {
    let c = dot(n, l);
    if (c >= 0.02) {
        return l;
    }
    var t = l - n * c;
    let len = length(t);
    if (len < 1e-6) {
        let axis = select(vec3<f32>(1.0, 0.0, 0.0), vec3<f32>(0.0, 1.0, 0.0), abs(n.x) > 0.9);
        t = normalize(cross(n, axis));
    } else {
        t = t / len;
    }
    return normalize(t + n * 0.02);
}
