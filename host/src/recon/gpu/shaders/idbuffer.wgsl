// The id buffer: facet ids (+1, 0 = background) seen from the observation
// camera, with depth testing. Culling is off: depth alone decides, so an
// open mesh seen from behind still shows its own facets.

struct IdCamera {
    view_proj: mat4x4<f32>,
};
@group(0) @binding(0) var<uniform> camera: IdCamera;

struct IdOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) @interpolate(flat) facet: u32,
};

@vertex
fn vs_id(@builtin(vertex_index) vi: u32, @location(0) position: vec3<f32>) -> IdOut {
    var out: IdOut;
    out.clip = camera.view_proj * vec4<f32>(position, 1.0);
    out.facet = vi / 3u + 1u;
    return out;
}

@fragment
fn fs_id(in: IdOut) -> @location(0) u32 {
    return in.facet;
}
