// The object in 3-D with its current albedo, for the viewer's orbit panel.
// The atlas arrives sRGB-encoded (as egui shows every picture) and is drawn
// unlit, so what the panel shows is the estimate itself; `shading` > 0 adds
// a head-light term for the shape. Positions are relative to the mesh
// centre (f32 keeps its precision for an object far from the origin).

struct View {
    clip_from_local: mat4x4<f32>,
    eye_local: vec4<f32>,
    // x: shading strength in [0, 1]; yzw unused (16-byte rows).
    params: vec4<f32>,
};

@group(0) @binding(0) var<uniform> view: View;
@group(0) @binding(1) var albedo: texture_2d<f32>;
@group(0) @binding(2) var albedo_sampler: sampler;

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) uv: vec2<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) position_local: vec3<f32>,
};

@vertex
fn vs_main(
    @location(0) position_local: vec3<f32>,
    @location(1) uv: vec2<f32>,
    @location(2) normal: vec3<f32>,
) -> VertexOut {
    var out: VertexOut;
    out.clip = view.clip_from_local * vec4<f32>(position_local, 1.0);
    out.uv = uv;
    out.normal = normal;
    out.position_local = position_local;
    return out;
}

@fragment
fn fs_main(in: VertexOut) -> @location(0) vec4<f32> {
    let c = textureSample(albedo, albedo_sampler, in.uv).rgb;
    let to_eye = normalize(view.eye_local.xyz - in.position_local);
    let n = normalize(in.normal);
    let lit = mix(1.0, 0.35 + 0.65 * abs(dot(n, to_eye)), view.params.x);
    return vec4<f32>(c * lit, 1.0);
}
