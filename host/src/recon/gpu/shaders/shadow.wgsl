// Packed shadow maps: light j's orthographic depth map is drawn into tile j
// of one depth texture (the viewport selects the tile; the instance index
// selects the light), as in the paper.

@group(0) @binding(0) var<storage, read> lights: array<Light>;
@group(0) @binding(1) var<storage, read> light_count: array<u32>;
@group(0) @binding(2) var<uniform> params: ShadowParams;

@vertex
fn vs_shadow(@builtin(instance_index) j: u32, @location(0) position: vec3<f32>) -> @builtin(position) vec4<f32> {
    if (j >= light_count[0]) {
        // No such light this frame: a degenerate primitive draws nothing.
        return vec4<f32>(2.0, 2.0, 2.0, 0.0);
    }
    let ls = light_space(position, lights[j].direction, params.radius);
    return vec4<f32>(ls.x, ls.y, ls.z, 1.0);
}
