// Once per frame: Σ_j I_j per channel (the frame's largest possible E, for
// the small-irradiance rule) and each light's shadow-map basis, cap table
// and record (irradiance.wgsl), so that the per-texel passes do not
// rebuild them for every texel.

@group(0) @binding(0) var<storage, read> lights: array<Light>;
@group(0) @binding(1) var<storage, read> light_count: array<u32>;
@group(0) @binding(2) var<storage, read_write> light_total: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> light_frames: array<mat3x3<f32>>;
@group(0) @binding(4) var<storage, read_write> cap_lut: array<f32>;
// Light the lights do not carry (the sky of the sun + SH9 rung): ∫L dΩ.
@group(0) @binding(5) var<uniform> extra_total: vec4<f32>;
@group(0) @binding(6) var<uniform> params: ShadowParams;
@group(0) @binding(7) var<storage, read_write> records: array<vec4<f32>>;
// The cap table again as pairs of neighbouring samples (irradiance.wgsl).
@group(0) @binding(8) var<storage, read_write> cap_pairs: array<vec4<f32>>;

@compute @workgroup_size(1)
fn cs_light_total() {
    var total = vec3<f32>(0.0);
    for (var j = 0u; j < light_count[0]; j++) {
        let light = lights[j];
        total += light.irradiance;
        let frame = light_basis(light.direction);
        light_frames[j] = frame;
        let table = cap_lut_fill(0u, light.sin2_half_angle);
        for (var k = 0u; k < CAP_LUT_STRIDE; k++) {
            cap_lut[j * CAP_LUT_STRIDE + k] = table[k];
        }
        for (var i = 0u; i < CAP_LUT_STEPS; i++) {
            cap_pairs[j * CAP_LUT_STEPS + i] = vec4<f32>(table[1u + i], table[2u + i], 0.0, 0.0);
        }
        // The shadow lookup's affine map, folded: pixel = (q·u', o'.x −
        // q·v') with u' = u·t/2R, o' = tile origin + t/2 (see LightRecord).
        let t = f32(params.tile_size);
        let origin = vec2<f32>(f32(j % params.tiles_x), f32(j / params.tiles_x)) * t;
        let texels_per_metre = t / (2.0 * params.radius);
        records[4u * j] = vec4<f32>(frame[2], light.sin2_half_angle);
        records[4u * j + 1u] = vec4<f32>(light.irradiance, origin.x + 0.5 * t);
        records[4u * j + 2u] = vec4<f32>(frame[0] * texels_per_metre, origin.y + 0.5 * t);
        records[4u * j + 3u] = vec4<f32>(frame[1] * texels_per_metre, 0.0);
    }
    light_total[0] = vec4<f32>(total + extra_total.xyz, f32(light_count[0]));
}
