// The virtual replica: the mesh seen from the observation camera with the
// estimated albedo, lit by the E the frame was estimated with (the rung's
// own per-texel irradiance, with its shadows, sky and bounces), composited
// over the observation frame (texels never estimated let the real frame
// show through). Where this frame computed no E for a texel (the rungs
// that compute it for observed texels only; a visible texel can still go
// unobserved at a grazing angle), the frame's lights with their shadow
// maps light it instead.

struct Replica {
    view_proj: mat4x4<f32>,
    atlas_size: u32,
    radiance_scale: f32,
    // 1 where the rung writes E for every texel of the layout each frame
    // (SH9, the environment), 0 where for this frame's observed texels.
    every_texel: u32,
    pad0: u32,
};

@group(0) @binding(0) var<uniform> replica: Replica;
@group(0) @binding(1) var observation: texture_2d<f32>;
@group(0) @binding(2) var<storage, read> acc_mean: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read> acc_count: array<u32>;
@group(0) @binding(3) var<uniform> lights: array<Light, 1024>;
@group(0) @binding(4) var<uniform> light_frames: array<mat3x3<f32>, 1024>;
@group(0) @binding(5) var<storage, read> light_count: array<u32>;
@group(0) @binding(6) var<uniform> params: ShadowParams;
@group(0) @binding(7) var<storage, read> shadow_depths: array<f32>;
@group(0) @binding(9) var<storage, read> cap_lut: array<f32>;
@group(0) @binding(10) var<storage, read> irradiance: array<vec4<f32>>;
// This frame's inverse texturing: A > 0 where the texel was observed.
@group(0) @binding(11) var observation_atlas: texture_2d<f32>;

// cosine_factor through light j's table (see common.wgsl).
fn cap_factor(j: u32, cos_theta: f32, s2: f32) -> f32 {
    if (s2 <= 1e-12 || cos_theta * cos_theta >= s2) {
        return max(cos_theta, 0.0);
    }
    let base = j * CAP_LUT_STRIDE;
    let s = cap_lut[base];
    let t = clamp((cos_theta + s) / (2.0 * s), 0.0, 1.0) * f32(CAP_LUT_STEPS);
    let i = min(u32(t), CAP_LUT_STEPS - 1u);
    let f = t - f32(i);
    return mix(cap_lut[base + 1u + i], cap_lut[base + 2u + i], f);
}

struct Background {
    @builtin(position) clip: vec4<f32>,
};

@vertex
fn vs_background(@builtin(vertex_index) vi: u32) -> Background {
    let p = vec2<f32>(f32((vi << 1u) & 2u), f32(vi & 2u));
    var out: Background;
    out.clip = vec4<f32>(p * 2.0 - 1.0, 1.0, 1.0);
    return out;
}

@fragment
fn fs_background(in: Background) -> @location(0) vec4<f32> {
    let texel = textureLoad(observation, vec2<i32>(in.clip.xy), 0).rgb;
    return vec4<f32>(texel * replica.radiance_scale, 1.0);
}

struct MeshOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
};

@vertex
fn vs_mesh(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>, @location(2) uv: vec2<f32>) -> MeshOut {
    var out: MeshOut;
    out.clip = replica.view_proj * vec4<f32>(position, 1.0);
    out.world = position;
    out.normal = normal;
    out.uv = uv;
    return out;
}

@fragment
fn fs_mesh(in: MeshOut) -> @location(0) vec4<f32> {
    // Nearest atlas texel (row 0 holds v ≈ 1).
    let n_atlas = replica.atlas_size;
    let col = min(u32(max(in.uv.x, 0.0) * f32(n_atlas)), n_atlas - 1u);
    let row = min(u32(max(1.0 - in.uv.y, 0.0) * f32(n_atlas)), n_atlas - 1u);
    let index = row * n_atlas + col;
    if (acc_count[index] == 0u) {
        discard;
    }
    let own = irradiance[index];
    let observed = textureLoad(observation_atlas, vec2<i32>(i32(col), i32(row)), 0).w > 0.0;
    if (own.w > 0.0 && (replica.every_texel != 0u || observed)) {
        return vec4<f32>(acc_mean[index].xyz * own.xyz / 3.14159265358979, 1.0);
    }
    let n = normalize(in.normal);
    var e = vec3<f32>(0.0);
    let count = min(light_count[0], params.light_count_max);
    for (var j = 0u; j < count; j++) {
        let light = lights[j];
        let f = cap_factor(j, dot(n, light.direction), light.sin2_half_angle);
        if (f <= 0.0) {
            continue;
        }
        e += light.irradiance * (f * shadow_visibility(params, j, light_frames[j], in.world, n));
    }
    return vec4<f32>(acc_mean[index].xyz * e / 3.14159265358979, 1.0);
}
