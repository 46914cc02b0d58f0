// The mesh drawn in UV space: every atlas texel inside a triangle gets the
// world position (relative to the mesh centre), normal and facet id (+1).
// Also the vertex stage of inverse texturing, which draws the same way.

struct UvOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) @interpolate(flat) facet: u32,
};

@vertex
fn vs_uv(@builtin(vertex_index) vi: u32, @location(0) position: vec3<f32>, @location(1) normal: vec3<f32>, @location(2) uv: vec2<f32>) -> UvOut {
    return uv_vertex(vi, position, normal, uv);
}

fn uv_vertex(vi: u32, position: vec3<f32>, normal: vec3<f32>, uv: vec2<f32>) -> UvOut {
    var out: UvOut;
    // NDC y up; framebuffer row 0 at the top holds v ≈ 1 (the OBJ convention).
    out.clip = vec4<f32>(uv.x * 2.0 - 1.0, uv.y * 2.0 - 1.0, 0.5, 1.0);
    out.world = position;
    out.normal = normal;
    out.facet = vi / 3u + 1u;
    return out;
}

// position.w holds the facet id + 1 (exact in f32 up to 2^24 facets; 0
// outside the layout): three targets would exceed the 32 bytes per sample
// that every adapter must support.
struct GeometryOut {
    @location(0) position: vec4<f32>,
    @location(1) normal: vec4<f32>,
};

@fragment
fn fs_geometry(in: UvOut) -> GeometryOut {
    var out: GeometryOut;
    out.position = vec4<f32>(in.world, f32(in.facet));
    let l = length(in.normal);
    out.normal = vec4<f32>(select(vec3<f32>(0.0, 1.0, 0.0), in.normal / l, l > 0.0), 0.0);
    return out;
}
