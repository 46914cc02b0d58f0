// The texels observed this frame (confidence > 0), listed once after
// inverse texturing, so that the per-texel passes after it (irradiance,
// fusion) run over them alone. On a software rasterizer every invocation
// of a workgroup costs whether or not it returns early (branches are
// masked, not skipped), and a typical view observes a third of the atlas.
//
// The list's order depends on which workgroup gets there first; nothing
// computed per texel depends on it.

// count, then the indirect dispatch size of the passes over the list.
struct TexelListHeader {
    count: atomic<u32>,
    pad0: u32,
    pad1: u32,
    pad2: u32,
    groups: vec3<u32>,
    pad3: u32,
};

@group(0) @binding(0) var observation_atlas: texture_2d<f32>;
@group(0) @binding(1) var<storage, read_write> header: TexelListHeader;
@group(0) @binding(2) var<storage, read_write> texels: array<u32>;

var<workgroup> group_count: atomic<u32>;
var<workgroup> group_base: u32;

fn observed_at(gid: vec2<u32>, size: vec2<u32>) -> bool {
    var observed = false;
    if (gid.x < size.x && gid.y < size.y) {
        observed = textureLoad(observation_atlas, vec2<i32>(gid), 0).w > 0.0;
    }
    return observed;
}

// One atomic per workgroup on the global count, not one per texel.
@compute @workgroup_size(8, 8)
fn cs_list(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) local: u32) {
    let size = textureDimensions(observation_atlas);
    let observed = observed_at(gid.xy, size);
    var slot = 0u;
    if (observed) {
        slot = atomicAdd(&group_count, 1u);
    }
    workgroupBarrier();
    if (local == 0u) {
        group_base = atomicAdd(&header.count, atomicLoad(&group_count));
    }
    let base = workgroupUniformLoad(&group_base);
    if (observed) {
        texels[base + slot] = gid.y * size.x + gid.x;
    }
}

// Workgroups of TEXEL_GROUP invocations over the list; rows of at most
// 65535 groups (the per-dimension dispatch limit).
const TEXEL_GROUP: u32 = 64u;
const MAX_GROUPS_X: u32 = 65535u;

@compute @workgroup_size(1)
fn cs_list_dispatch() {
    let groups = (atomicLoad(&header.count) + TEXEL_GROUP - 1u) / TEXEL_GROUP;
    let x = min(groups, MAX_GROUPS_X);
    header.groups = vec3<u32>(x, (groups + x - 1u) / max(x, 1u), 1u);
}
