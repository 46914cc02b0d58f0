// Inverse texturing: every triangle is drawn at its UV coordinates into the
// observation atlas (vertex stage vs_uv of geometry.wgsl); each fragment
// projects its own world point into the observation image (perspective
// correct by construction), checks the id buffer, samples the image
// (mip-mapped: big atlas triangles may cover few pixels) and writes
// radiance and the paper's confidence.

struct Frame {
    camera_from_world: mat4x4<f32>,
    camera_position: vec3<f32>,
    near: f32,
    // fx, fy, cx, cy (pixels)
    intrinsics: vec4<f32>,
    // k1, k2, p1, p2 (OPENCV); zero for PINHOLE
    distortion: vec4<f32>,
    image_size: vec2<f32>,
    far: f32,
    speed_term: f32,
    // distance, angle, centre, speed
    weights: vec4<f32>,
    grazing_cosine: f32,
    radiance_scale: f32,
    same_surface_cosine: f32,
    depth_tolerance: f32,
    // The pixels the camera sent (x0, y0, x1, y1): the whole image unless
    // it sent only the object's region; nothing outside is observed.
    region: vec4<f32>,
};

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var observation: texture_2d<f32>;
@group(0) @binding(2) var linear_sampler: sampler;
// Per pixel: facet id (+1) and the bits of its view depth (idbuffer.wgsl).
@group(0) @binding(3) var id_facets: texture_2d<u32>;
@group(0) @binding(4) var<storage, read> face_normals: array<vec4<f32>>;
// The mesh's vertices (resources::Vertex: position, normal, uv; 8 f32),
// for the vertex stage's test of its whole triangle.
@group(0) @binding(5) var<storage, read> mesh_vertices: array<f32>;

struct TexturingIn {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) @interpolate(flat) facet: u32,
    // The facet's own normal (face_normals), so that the id taps load
    // only the normal of the facet they see.
    @location(3) @interpolate(flat) facet_normal: vec3<f32>,
};

// Triangle t cannot be observed if every vertex normal faces away from
// the camera as seen from every vertex (n_i·(c − p_k) < 0 for all i, k):
// the interpolated normal then faces away at every point of the triangle
// and each texel would get 0, what it is cleared to. Such triangles are
// not drawn (on a software rasterizer they cost as much as the others).
// The margin keeps the triangles at the silhouette.
fn faces_away(t: u32) -> bool {
    var away = true;
    for (var i = 0u; i < 3u; i++) {
        let b = (3u * t + i) * 8u;
        let n = vec3<f32>(mesh_vertices[b + 3u], mesh_vertices[b + 4u], mesh_vertices[b + 5u]);
        for (var k = 0u; k < 3u; k++) {
            let c = (3u * t + k) * 8u;
            let to_camera = frame.camera_position - vec3<f32>(mesh_vertices[c], mesh_vertices[c + 1u], mesh_vertices[c + 2u]);
            away = away && dot(n, to_camera) < -1e-3 * length(n) * length(to_camera);
        }
    }
    return away;
}

@vertex
fn vs_texturing(@builtin(vertex_index) vi: u32, @location(0) position: vec3<f32>, @location(1) normal: vec3<f32>, @location(2) uv: vec2<f32>) -> TexturingIn {
    let base = uv_vertex(vi, position, normal, uv);
    var out: TexturingIn;
    out.clip = base.clip;
    out.world = base.world;
    out.normal = base.normal;
    out.facet = base.facet;
    out.facet_normal = face_normals[base.facet - 1u].xyz;
    if (faces_away(vi / 3u)) {
        // Outside the clip volume at every vertex: nothing is drawn.
        out.clip = vec4<f32>(2.0, 2.0, 2.0, 0.0);
    }
    return out;
}

// Does facet a (seen in the id buffer) belong to the smooth surface of
// facet b, whose normal is b_normal?
fn same_surface(a: u32, b: u32, b_normal: vec3<f32>) -> bool {
    if (a == b) {
        return true;
    }
    return dot(face_normals[a - 1u].xyz, b_normal) >= frame.same_surface_cosine;
}

@fragment
fn fs_texturing(in: TexturingIn) -> @location(0) vec4<f32> {
    let pc = (frame.camera_from_world * vec4<f32>(in.world, 1.0)).xyz;
    // Normalised image coordinates, OpenCV axes (y down), then distortion.
    let inv_z = 1.0 / max(-pc.z, 1e-20);
    let x = pc.x * inv_z;
    let y = -pc.y * inv_z;
    let r2 = x * x + y * y;
    let k = frame.distortion;
    let radial = 1.0 + k.x * r2 + k.y * r2 * r2;
    let xd = x * radial + 2.0 * k.z * x * y + k.w * (r2 + 2.0 * x * x);
    let yd = y * radial + k.z * (r2 + 2.0 * y * y) + 2.0 * k.w * x * y;
    let f = frame.intrinsics;
    let pixel = vec2<f32>(f.x * xd + f.z, f.y * yd + f.w);
    let undistorted = vec2<f32>(f.x * x + f.z, f.y * y + f.w);
    // Sample first: implicit derivatives need uniform control flow.
    // Alpha is 0 at invalid pixels (NaN, ±∞, negative; zeroed on upload):
    // a filtered alpha below 1 means a tap touched one.
    let tap = textureSample(observation, linear_sampler, pixel / frame.image_size);
    let sample = tap.rgb;

    if (pc.z >= 0.0) {
        return vec4<f32>(0.0);
    }
    let size = frame.image_size;
    if (pixel.x < 0.5 || pixel.y < 0.5 || pixel.x > size.x - 0.5 || pixel.y > size.y - 0.5) {
        return vec4<f32>(0.0);
    }
    let region = frame.region;
    if (pixel.x < region.x + 0.5 || pixel.y < region.y + 0.5 || pixel.x > region.z - 0.5 || pixel.y > region.w - 0.5) {
        return vec4<f32>(0.0);
    }
    if (!(tap.a >= 0.999)) {
        return vec4<f32>(0.0);
    }
    let n = normalize(in.normal);
    let to_camera = frame.camera_position - in.world;
    let dist = length(to_camera);
    let cos_view = dot(n, to_camera / dist);
    if (!(cos_view > 0.0)) {
        return vec4<f32>(0.0);
    }
    // The paper's oracle, normalised by the sum of the weights.
    let w = frame.weights;
    let depth_term = 1.0 - clamp((dist - frame.near) / (frame.far - frame.near), 0.0, 1.0);
    let half_diagonal = 0.5 * length(size);
    let centre_term = 1.0 - clamp(length(pixel - 0.5 * size) / half_diagonal, 0.0, 1.0);
    let total = w.x + w.y + w.z + w.w;
    var confidence = (w.x * depth_term + w.y * cos_view + w.z * centre_term + w.w * frame.speed_term) / total;
    if (frame.grazing_cosine > 0.0) {
        confidence *= min(cos_view / frame.grazing_cosine, 1.0);
    }
    // Id buffer: the four taps around the texel's point must show the
    // texel's own smooth surface at its depth.
    let footprint = -pc.z / min(f.x, f.y);
    let tolerance = frame.depth_tolerance * (-pc.z) + 4.0 * footprint / max(cos_view, 0.1);
    let dims = vec2<i32>(textureDimensions(id_facets));
    let base = vec2<i32>(floor(undistorted - vec2<f32>(0.5)));
    for (var t = 0; t < 4; t++) {
        let tap = clamp(base + vec2<i32>(t & 1, t >> 1u), vec2<i32>(0), dims - vec2<i32>(1));
        let seen = textureLoad(id_facets, tap, 0);
        let id = seen.r;
        if (id == 0u || !same_surface(id, in.facet, in.facet_normal)) {
            return vec4<f32>(0.0);
        }
        let d = bitcast<f32>(seen.g);
        if (!(abs(d - (-pc.z)) <= tolerance)) {
            return vec4<f32>(0.0);
        }
    }
    let radiance = sample * frame.radiance_scale;
    if (any(radiance != radiance) || any(radiance < vec3<f32>(0.0))) {
        return vec4<f32>(0.0);
    }
    return vec4<f32>(radiance, clamp(confidence, 0.0, 1.0));
}
