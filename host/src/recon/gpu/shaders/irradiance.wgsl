// Irradiance atlas: per texel, E = Σ_j I_j · cap factor(n·ω_j) · V_j with
// V_j from the packed shadow maps. Only texels observed this frame are
// computed (the others cannot be estimated anyway): on a typical view that
// is a third of the atlas.

// Lights and their shadow frames come as uniforms: every invocation reads
// the same light at the same time, which a uniform load broadcasts (a
// storage load would be gathered lane by lane on software rasterizers).
@group(0) @binding(0) var<uniform> lights: array<Light, 1024>;
@group(0) @binding(1) var<storage, read> light_count: array<u32>;
@group(0) @binding(2) var<uniform> params: ShadowParams;
@group(0) @binding(3) var<storage, read> shadow_depths: array<f32>;
@group(0) @binding(4) var geometry_position: texture_2d<f32>;
@group(0) @binding(5) var geometry_normal: texture_2d<f32>;
@group(0) @binding(6) var<storage, read_write> irradiance: array<vec4<f32>>;
@group(0) @binding(7) var observation_atlas: texture_2d<f32>;
@group(0) @binding(8) var<uniform> light_frames: array<mat3x3<f32>, 1024>;
@group(0) @binding(9) var<storage, read> cap_lut: array<f32>;

// The "lights without shadows" rung of the lighting ladder is this pass
// with SHADOWS = false (the shadow pass is not run then).
override SHADOWS: bool = true;
// The "sun + SH9" rung: the lights are the sun alone, with its shadow, and
// the rest of the sky comes from nine coefficients without visibility.
override SKY_SH9: bool = false;
// The ray-traced rung: a shadow ray per texel and light through the BVH
// instead of the shadow maps (ray_trace.wgsl).
override RAY_TRACED: bool = false;
@group(0) @binding(10) var<uniform> sky_sh: array<vec4<f32>, 9>;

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

@compute @workgroup_size(8, 8)
fn cs_irradiance(@builtin(global_invocation_id) gid: vec3<u32>) {
    let size = textureDimensions(geometry_position);
    if (gid.x >= size.x || gid.y >= size.y) {
        return;
    }
    let index = gid.y * size.x + gid.x;
    let pos = textureLoad(geometry_position, vec2<i32>(gid.xy), 0);
    let observed = textureLoad(observation_atlas, vec2<i32>(gid.xy), 0).w > 0.0;
    if (pos.w == 0.0 || !observed) {
        irradiance[index] = vec4<f32>(0.0);
        return;
    }
    let n = textureLoad(geometry_normal, vec2<i32>(gid.xy), 0).xyz;
    var e = vec3<f32>(0.0);
    let count = min(light_count[0], params.light_count_max);
    for (var j = 0u; j < count; j++) {
        let light = lights[j];
        let f = cap_factor(j, dot(n, light.direction), light.sin2_half_angle);
        if (f <= 0.0) {
            continue;
        }
        var v = 1.0;
        if (RAY_TRACED) {
            // The CPU's origin offset: 10⁻⁴ of the mesh's size along n.
            let o = pos.xyz / params.radius + n * 2e-4;
            if (ray_occluded(o, shadow_ray_direction(light.direction, n))) {
                v = 0.0;
            }
        } else if (SHADOWS) {
            v = shadow_visibility(params, j, light_frames[j], pos.xyz, n);
        }
        e += light.irradiance * (f * v);
    }
    if (SKY_SH9) {
        let y = sh9_basis(n);
        var sky = vec3<f32>(0.0);
        for (var k = 0u; k < 9u; k++) {
            sky += sky_sh[k].xyz * y[k];
        }
        e += max(sky, vec3<f32>(0.0));
    }
    irradiance[index] = vec4<f32>(e, 1.0);
}
