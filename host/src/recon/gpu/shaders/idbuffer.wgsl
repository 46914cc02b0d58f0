// The id buffer: facet ids (+1, 0 = background) seen from the observation
// camera, with depth testing, and each pixel's distance along the view
// axis (bits of an f32) beside its id: inverse texturing's taps then
// read both with one fetch. Culling is off: depth alone decides, so an
// open mesh seen from behind still shows its own facets.

struct IdCamera {
    view_proj: mat4x4<f32>,
};
@group(0) @binding(0) var<uniform> camera: IdCamera;

struct IdOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) @interpolate(flat) facet: u32,
    // −z in camera space: the clip w of this projection, interpolated
    // perspective-correctly.
    @location(1) view_depth: f32,
};

@vertex
fn vs_id(@builtin(vertex_index) vi: u32, @location(0) position: vec3<f32>) -> IdOut {
    var out: IdOut;
    out.clip = camera.view_proj * vec4<f32>(position, 1.0);
    out.facet = vi / 3u + 1u;
    out.view_depth = out.clip.w;
    return out;
}

@fragment
fn fs_id(in: IdOut) -> @location(0) vec2<u32> {
    return vec2<u32>(in.facet, bitcast<u32>(in.view_depth));
}
