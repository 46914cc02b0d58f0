// The uniform of the bounces' gather and spread passes (gather.wgsl,
// spread.wgsl; GatherParams in gpu/environment.rs).

struct GatherParams {
    // The width of the grid of rows the dispatch covers (row = gid.y ·
    // width + gid.x; spread.wgsl: the atlas side).
    width: u32,
    height: u32,
    // The entries this dispatch's chunk holds.
    first_entry: u32,
    chunk_entries: u32,
    // How many gathering rows there are.
    rows: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
};
