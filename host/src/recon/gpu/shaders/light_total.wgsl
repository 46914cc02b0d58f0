// Once per frame: Σ_j I_j per channel (the frame's largest possible E, for
// the small-irradiance rule) and each light's shadow-map basis, so that
// the per-texel passes do not rebuild it for every texel.

@group(0) @binding(0) var<storage, read> lights: array<Light>;
@group(0) @binding(1) var<storage, read> light_count: array<u32>;
@group(0) @binding(2) var<storage, read_write> light_total: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> light_frames: array<mat3x3<f32>>;
@group(0) @binding(4) var<storage, read_write> cap_lut: array<f32>;
// Light the lights do not carry (the sky of the sun + SH9 rung): ∫L dΩ.
@group(0) @binding(5) var<uniform> extra_total: vec4<f32>;

@compute @workgroup_size(1)
fn cs_light_total() {
    var total = vec3<f32>(0.0);
    for (var j = 0u; j < light_count[0]; j++) {
        total += lights[j].irradiance;
        light_frames[j] = light_basis(lights[j].direction);
        let table = cap_lut_fill(0u, lights[j].sin2_half_angle);
        for (var k = 0u; k < CAP_LUT_STRIDE; k++) {
            cap_lut[j * CAP_LUT_STRIDE + k] = table[k];
        }
    }
    light_total[0] = vec4<f32>(total + extra_total.xyz, f32(light_count[0]));
}
