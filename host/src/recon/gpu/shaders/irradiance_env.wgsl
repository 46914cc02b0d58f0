// The environment rung: per observed texel, E = Σ_k V_k · L_k dΩ_k · (n·ω_k)
// over a direction grid, with the visibility V traced once on the CPU (the
// object does not move; a direction counts only above the texel's plane)
// and kept as runs of visible directions in the grid's order. Per frame
// come the running sums P_k = Σ_{j<k} ω_j · L_j dΩ_j per channel, so that
// E_c = n · Σ_runs (P_end − P_start): tens of runs a texel instead of a
// thousand directions (the CPU's `Transfer::texel_irradiance`).
//
// f32 running sums would lose a shadowed texel's sky to a sun summed
// before it (radiance spans 10⁻³ to 10⁹): each P is two f32, hi = f32(P)
// and lo = f32(P − hi) from the f64 sum, and a difference is
// (hi_e − hi_s) + (lo_e − lo_s), whose first term is exact where the two
// are within a factor of 2 of each other.
//
// Runs over one storage binding come in chunks of whole rows, one
// dispatch each: a dispatch writes the texels whose rows its chunk holds,
// the first also those with no row.

struct EnvParams {
    directions: u32,
    // The traced rows this dispatch's chunk holds.
    first_row: u32,
    chunk_rows: u32,
    _pad: u32,
};

@group(0) @binding(0) var geometry_position: texture_2d<f32>;
@group(0) @binding(1) var geometry_normal: texture_2d<f32>;
@group(0) @binding(2) var observation_atlas: texture_2d<f32>;
@group(0) @binding(3) var<storage, read_write> irradiance: array<vec4<f32>>;
@group(0) @binding(4) var<uniform> params: EnvParams;
// Per atlas texel: its row, 0xffffffff where not traced.
@group(0) @binding(5) var<storage, read> rows: array<u32>;
// Per row of the chunk, where its runs start in `runs`; one more than the rows.
@group(0) @binding(6) var<storage, read> run_offsets: array<u32>;
// start | end << 16, [start, end) in grid order.
@group(0) @binding(7) var<storage, read> runs: array<u32>;
// Per k (directions + 1): hi of channels R, G, B (xyz), then lo of R, G, B.
@group(0) @binding(8) var<storage, read> prefix: array<vec4<f32>>;

// With bounces every covered texel needs its direct light (each reflects
// onto others), not only the observed ones.
override ALL_TEXELS: bool = false;

// P_end − P_start of channel c.
fn difference(start: u32, end: u32, c: u32) -> vec3<f32> {
    let hi = prefix[6u * end + c].xyz - prefix[6u * start + c].xyz;
    let lo = prefix[6u * end + 3u + c].xyz - prefix[6u * start + 3u + c].xyz;
    return hi + lo;
}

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
    let local = row - params.first_row;
    var v_r = vec3<f32>(0.0);
    var v_g = vec3<f32>(0.0);
    var v_b = vec3<f32>(0.0);
    for (var r = run_offsets[local]; r < run_offsets[local + 1u]; r++) {
        let run = runs[r];
        let start = run & 0xffffu;
        let end = run >> 16u;
        v_r += difference(start, end, 0u);
        v_g += difference(start, end, 1u);
        v_b += difference(start, end, 2u);
    }
    // Never below 0 (each term is, up to rounding).
    let e = max(vec3<f32>(dot(n, v_r), dot(n, v_g), dot(n, v_b)), vec3<f32>(0.0));
    irradiance[index] = vec4<f32>(e, 1.0);
}
