// Each atlas texel's E: its direct light plus the bounced light its
// gathering texel's row summed (gather.wgsl); direct light alone outside
// the links (no row). GatherParams: gather_params.wgsl.

@group(0) @binding(0) var<uniform> params: GatherParams;
@group(0) @binding(1) var<storage, read> gatherers: array<u32>;
@group(0) @binding(2) var<storage, read> sums: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> direct: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> total_out: array<vec4<f32>>;

@compute @workgroup_size(8, 8)
fn cs_spread(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= params.width || gid.y >= params.height) {
        return;
    }
    let index = gid.y * params.width + gid.x;
    let d = direct[index];
    let row = gatherers[index];
    if (row == 0xffffffffu) {
        total_out[index] = d;
        return;
    }
    total_out[index] = vec4<f32>(d.xyz + sums[row].xyz, d.w);
}
