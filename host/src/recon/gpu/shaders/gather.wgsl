// E = E_direct + Σ over the texels a texel sees of w · B (see bounce.wgsl).
// entries: (atlas index seen, bitcast weight = cos θ · dΩ). Entries over one
// storage binding come in chunks, one dispatch each in order: the first
// starts from the direct light, each later one adds its entries to what the
// one before wrote (the same sums in the same order as one buffer).

struct GatherParams {
    width: u32,
    height: u32,
    // The entries this dispatch's chunk holds.
    first_entry: u32,
    chunk_entries: u32,
};

@group(0) @binding(0) var<uniform> params: GatherParams;
@group(0) @binding(1) var<storage, read> rows: array<u32>;
@group(0) @binding(2) var<storage, read> offsets: array<u32>;
@group(0) @binding(3) var<storage, read> entries: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read> radiosity: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> direct: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> total_out: array<vec4<f32>>;

@compute @workgroup_size(8, 8)
fn cs_gather(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= params.width || gid.y >= params.height) {
        return;
    }
    let index = gid.y * params.width + gid.x;
    let first = params.first_entry == 0u;
    let d = direct[index];
    let row = rows[index];
    if (row == 0xffffffffu) {
        if (first) {
            total_out[index] = d;
        }
        return;
    }
    let start = max(offsets[row], params.first_entry);
    let end = min(offsets[row + 1u], params.first_entry + params.chunk_entries);
    if (!first && start >= end) {
        return;
    }
    var e = d.xyz;
    if (!first) {
        e = total_out[index].xyz;
    }
    for (var k = start; k < end; k++) {
        let entry = entries[k - params.first_entry];
        e += bitcast<f32>(entry.y) * radiosity[entry.x].xyz;
    }
    total_out[index] = vec4<f32>(e, d.w);
}
