// cs_fusion (fusion.wgsl) with subgroup operations: the counts go to the
// frame's counters once per subgroup, from ballots, with no workgroup
// barrier: on a software rasterizer a barrier switches between all of the
// workgroup's SIMD vectors, and the pass then runs as coroutines.

fn ballot_count(bits: vec4<u32>) -> u32 {
    let c = countOneBits(bits);
    return c.x + c.y + c.z + c.w;
}

@compute @workgroup_size(64)
fn cs_fusion_subgroups(@builtin(workgroup_id) group: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>, @builtin(local_invocation_index) local: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let slot = texel_slot(group, groups, local);
    var clamped = false;
    let outcome = fuse_slot(slot, &clamped);
    let fused = ballot_count(subgroupBallot(outcome == FUSED));
    let low = ballot_count(subgroupBallot(outcome == WITHHELD_LOW));
    let implausible = ballot_count(subgroupBallot(outcome == WITHHELD_IMPLAUSIBLE));
    let clamps = ballot_count(subgroupBallot(outcome == FUSED && clamped));
    if (lane == 0u) {
        if (fused > 0u) {
            atomicAdd(&stats.counters[FUSED], fused);
        }
        if (low > 0u) {
            atomicAdd(&stats.counters[WITHHELD_LOW], low);
        }
        if (implausible > 0u) {
            atomicAdd(&stats.counters[WITHHELD_IMPLAUSIBLE], implausible);
        }
        if (clamps > 0u) {
            atomicAdd(&stats.counters[CLAMPED], clamps);
        }
    }
    // Every listed texel was observed.
    if (slot == 0u) {
        atomicAdd(&stats.counters[0], texel_header[0]);
    }
}
