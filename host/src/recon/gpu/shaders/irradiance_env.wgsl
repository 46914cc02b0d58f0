// The environment rung: per observed texel, E = Σ_k V_k · L_k dΩ_k · max(0, n·ω_k)
// over a direction grid, with the visibility bits V traced once on the CPU
// (the object does not move) and the grid radiance × solid angle given per
// frame. Two 32-bit words hold each 64-direction mask word. Masks over one
// storage binding come in chunks of whole rows, one dispatch each: a
// dispatch writes the texels whose rows its chunk holds, the first also
// those with no row.

struct EnvParams {
    directions: u32,
    words_per_texel: u32, // 32-bit words
    // The traced rows this dispatch's chunk of the masks holds.
    first_row: u32,
    chunk_rows: u32,
};

@group(0) @binding(0) var geometry_position: texture_2d<f32>;
@group(0) @binding(1) var geometry_normal: texture_2d<f32>;
@group(0) @binding(2) var observation_atlas: texture_2d<f32>;
@group(0) @binding(3) var<storage, read_write> irradiance: array<vec4<f32>>;
@group(0) @binding(4) var<uniform> params: EnvParams;
// Per atlas texel: its row in the masks, 0xffffffff where not traced.
@group(0) @binding(5) var<storage, read> rows: array<u32>;
@group(0) @binding(6) var<storage, read> masks: array<u32>;
// xyz: direction; and per frame rgb: radiance × solid angle.
@group(0) @binding(7) var<storage, read> directions: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read> weights: array<vec4<f32>>;

// With bounces every covered texel needs its direct light (each reflects
// onto others), not only the observed ones.
override ALL_TEXELS: bool = false;

@compute @workgroup_size(8, 8)
fn cs_environment(@builtin(global_invocation_id) gid: vec3<u32>) {
    let size = textureDimensions(geometry_position);
    if (gid.x >= size.x || gid.y >= size.y) {
        return;
    }
    let index = gid.y * size.x + gid.x;
    let pos = textureLoad(geometry_position, vec2<i32>(gid.xy), 0);
    let observed = textureLoad(observation_atlas, vec2<i32>(gid.xy), 0).w > 0.0;
    let row = rows[index];
    if (pos.w == 0.0 || !(observed || ALL_TEXELS) || row == 0xffffffffu) {
        if (params.first_row == 0u) {
            irradiance[index] = vec4<f32>(0.0);
        }
        return;
    }
    if (row < params.first_row || row - params.first_row >= params.chunk_rows) {
        return;
    }
    let n = textureLoad(geometry_normal, vec2<i32>(gid.xy), 0).xyz;
    var e = vec3<f32>(0.0);
    let base = (row - params.first_row) * params.words_per_texel;
    for (var w = 0u; w < params.words_per_texel; w++) {
        var bits = masks[base + w];
        while (bits != 0u) {
            let b = firstTrailingBit(bits);
            bits = bits & (bits - 1u);
            let k = w * 32u + b;
            e += weights[k].xyz * max(dot(n, directions[k].xyz), 0.0);
        }
    }
    irradiance[index] = vec4<f32>(e, 1.0);
}
