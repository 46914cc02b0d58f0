// cs_list (texels.wgsl) with subgroup operations, one atomic per
// subgroup and no barrier: on a software rasterizer a workgroup barrier
// switches between all of the group's SIMD vectors, which costs more than
// the atomics it saves. The workgroup is the same 8×8 tile, in one
// dimension (subgroup built-ins need that).
@compute @workgroup_size(64)
fn cs_list_subgroups(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) local: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let size = textureDimensions(observation_atlas);
    let gid = group.xy * 8u + vec2<u32>(local % 8u, local / 8u);
    let observed = observed_at(gid, size);
    let one = select(0u, 1u, observed);
    let slot = subgroupExclusiveAdd(one);
    let total = subgroupAdd(one);
    var base = 0u;
    if (lane == 0u && total > 0u) {
        base = atomicAdd(&header.count, total);
    }
    base = subgroupBroadcast(base, 0u);
    if (observed) {
        texels[base + slot] = gid.y * size.x + gid.x;
    }
}
