// E = E_direct + Σ over the texels a texel sees of w · B (see bounce.wgsl).
// entries: (atlas index seen, bitcast weight = cos θ · dΩ).

struct GatherParams {
    width: u32,
    height: u32,
    _pad0: u32,
    _pad1: u32,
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
    let d = direct[index];
    let row = rows[index];
    if (row == 0xffffffffu) {
        total_out[index] = d;
        return;
    }
    var e = d.xyz;
    for (var k = offsets[row]; k < offsets[row + 1u]; k++) {
        let entry = entries[k];
        e += bitcast<f32>(entry.y) * radiosity[entry.x].xyz;
    }
    total_out[index] = vec4<f32>(e, d.w);
}
