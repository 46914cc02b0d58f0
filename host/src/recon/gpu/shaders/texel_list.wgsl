// Reading the observed-texel list (texels.wgsl) from a pass dispatched
// over it: workgroups of TEXEL_GROUP, rows of header.groups.x workgroups.

const TEXEL_GROUP: u32 = 64u;

// The list entry of this invocation (may be ≥ the count in the last group).
fn texel_slot(group: vec3<u32>, groups: vec3<u32>, local: u32) -> u32 {
    return (group.y * groups.x + group.x) * TEXEL_GROUP + local;
}
