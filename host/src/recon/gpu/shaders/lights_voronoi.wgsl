// Light extraction, importance inversion: every texel goes to its nearest
// seed (the first on a tie, as on the CPU), and each seed's region records
// the rows it spans (so that its reduction reads only those rows).
//
// Nearest by squared chord length |s − d|², which ranks like the CPU's
// dot product but keeps f32 precision for seeds a texel apart.

struct Params {
    width: u32,
    height: u32,
    count: u32,
    extractor: u32,
    rot0: vec4<f32>,
    rot1: vec4<f32>,
    rot2: vec4<f32>,
}

struct State {
    found: u32,
    round: u32,
    regions: u32,
    total: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tables: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> seeds: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> state: State;
@group(0) @binding(4) var<storage, read_write> labels: array<u32>;
// (c0, c1, r0, r1) per region, as flat u32s.
@group(0) @binding(5) var<storage, read_write> bounds: array<atomic<u32>>;

const TILE: u32 = 256u;
var<workgroup> tile: array<vec4<f32>, 256>;
var<workgroup> wg_found: u32;

@compute @workgroup_size(256)
fn label(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let w = params.width;
    let h = params.height;
    if lid == 0u {
        wg_found = state.found;
        // The regions to reduce are the seeds.
        if gid.x == 0u {
            state.regions = state.found;
        }
    }
    let found = workgroupUniformLoad(&wg_found);
    let i = gid.x;
    let valid = i < w * h;
    let row = min(i / w, h - 1u);
    let col = i % w;
    let rt = tables[row];
    let ct = tables[h + col];
    let d = vec3<f32>(rt.x * ct.x, rt.y, -rt.x * ct.y);
    var best = 0u;
    var best_d2 = 1e30;
    for (var base = 0u; base < found; base += TILE) {
        if base + lid < found {
            tile[lid] = seeds[base + lid];
        }
        workgroupBarrier();
        let m = min(TILE, found - base);
        for (var j = 0u; j < m; j++) {
            let e = tile[j].xyz - d;
            let d2 = dot(e, e);
            if d2 < best_d2 {
                best_d2 = d2;
                best = base + j;
            }
        }
        workgroupBarrier();
    }
    if valid && found > 0u {
        labels[i] = best;
        atomicMin(&bounds[4u * best + 2u], row);
        atomicMax(&bounds[4u * best + 3u], row + 1u);
    }
}
