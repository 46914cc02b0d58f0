// SH9 irradiance atlas (Ramamoorthi & Hanrahan 2001): E(n) = Σ_k c_k Y_k(n)
// with the coefficients already convolved with the clamped cosine (done on
// the CPU from the environment: 9 × 3 numbers a frame). No visibility.

@group(0) @binding(0) var geometry_position: texture_2d<f32>;
@group(0) @binding(1) var geometry_normal: texture_2d<f32>;
@group(0) @binding(2) var observation_atlas: texture_2d<f32>;
@group(0) @binding(3) var<storage, read_write> irradiance: array<vec4<f32>>;
@group(0) @binding(4) var<uniform> sh: array<vec4<f32>, 9>;

@compute @workgroup_size(8, 8)
fn cs_sh9(@builtin(global_invocation_id) gid: vec3<u32>) {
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
    let y = sh9_basis(n);
    var e = vec3<f32>(0.0);
    for (var k = 0u; k < 9u; k++) {
        e += sh[k].xyz * y[k];
    }
    irradiance[index] = vec4<f32>(max(e, vec3<f32>(0.0)), 1.0);
}
