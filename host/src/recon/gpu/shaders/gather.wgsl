// E = E_direct + Σ over the texels a texel sees of w · B (see bounce.wgsl).
// entries: (atlas index seen, bitcast weight = cos θ · dΩ), grouped by
// gathering texel (a block's centre gathers for the block's texels on its
// surface, so many texels share a row's sums). cs_gather sums each row's
// entries into gathered[row]; entries over one storage binding come in
// chunks, one dispatch each in order: the first starts from 0, each later
// one adds its entries to what the one before wrote (the same sums in the
// same order as one buffer). spread.wgsl then gives each texel its direct
// light plus its row's sums. GatherParams: gather_params.wgsl.

@group(0) @binding(0) var<uniform> params: GatherParams;
@group(0) @binding(1) var<storage, read> offsets: array<u32>;
@group(0) @binding(2) var<storage, read> entries: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read> radiosity: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> gathered: array<vec4<f32>>;

@compute @workgroup_size(8, 8)
fn cs_gather(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.y * params.width + gid.x;
    if (gid.x >= params.width || row >= params.rows) {
        return;
    }
    let first = params.first_entry == 0u;
    let start = max(offsets[row], params.first_entry);
    let end = min(offsets[row + 1u], params.first_entry + params.chunk_entries);
    if (!first && start >= end) {
        return;
    }
    var e = vec3<f32>(0.0);
    if (!first) {
        e = gathered[row].xyz;
    }
    for (var k = start; k < end; k++) {
        let entry = entries[k - params.first_entry];
        e += bitcast<f32>(entry.y) * radiosity[entry.x].xyz;
    }
    gathered[row] = vec4<f32>(e, 0.0);
}
