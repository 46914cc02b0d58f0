// Light extraction, importance inversion: every texel goes to its nearest
// seed (the first on a tie, as on the CPU), and each seed's region records
// the columns and rows it spans (so that its reduction reads only those).
//
// Nearest by squared chord length |s − d|², which ranks like the CPU's
// dot product but keeps f32 precision for seeds a texel apart.
//
// `sort_seeds` orders the seeds by y; `label` then searches outwards in y
// from each texel and stops where no nearer seed can remain.

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tables: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> seeds: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> state: State;
@group(0) @binding(4) var<storage, read_write> labels: array<u32>;
// (c0, c1, r0, r1) per region, as flat u32s.
@group(0) @binding(5) var<storage, read_write> bounds: array<atomic<u32>>;

// The seeds sorted by y (then index), with the index in w.
@group(0) @binding(6) var<storage, read_write> sorted: array<vec4<f32>>;
// The same, copied into a uniform for `label`: every texel searches them,
// and on a software rasterizer a uniform load is a vector gather where a
// storage load is a loop over the lanes.
@group(0) @binding(7) var<uniform> sorted_seeds: array<vec4<f32>, 1024>;

// Rank sort (N ≤ 1024: a million comparisons, no barriers).
@compute @workgroup_size(64)
fn sort_seeds(@builtin(global_invocation_id) gid: vec3<u32>) {
    let found = state.found;
    let i = gid.x;
    if i >= found {
        return;
    }
    let s = seeds[i];
    var rank = 0u;
    for (var j = 0u; j < found; j++) {
        let y = seeds[j].y;
        if y < s.y || (y == s.y && j < i) {
            rank += 1u;
        }
    }
    sorted[rank] = vec4<f32>(s.xyz, bitcast<f32>(i));
}

// The nearest seed, scanning outwards in y from the texel's own: a seed
// with |Δy|² above the best squared distance so far cannot be nearer.
// The same squared distances and the same tie rule (lowest index) as a
// scan over all seeds. A region's bounds (columns and rows) grow once per
// run of its texels within a row of the workgroup, not once per texel:
// the atomics all go to few addresses.
var<workgroup> wg_labels: array<u32, 256>;

@compute @workgroup_size(256)
fn label(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let w = params.width;
    let h = params.height;
    let found = state.found;
    let i = gid.x;
    if gid.x == 0u {
        // The regions to reduce are the seeds.
        state.regions = found;
    }
    let inside = i < w * h && found > 0u;
    var best = 0xffffffffu;
    if inside {
        best = nearest_seed(i, found);
        labels[i] = best;
    }
    wg_labels[lid] = best;
    workgroupBarrier();
    if inside {
        let row = i / w;
        let col = i % w;
        let first = lid == 0u || col == 0u || wg_labels[lid - 1u] != best;
        let last = lid == 255u || col == w - 1u || i + 1u == w * h || wg_labels[lid + 1u] != best;
        if first {
            atomicMin(&bounds[4u * best], col);
            atomicMin(&bounds[4u * best + 2u], row);
        }
        if last {
            atomicMax(&bounds[4u * best + 1u], col + 1u);
            atomicMax(&bounds[4u * best + 3u], row + 1u);
        }
    }
}

fn nearest_seed(i: u32, found: u32) -> u32 {
    let w = params.width;
    let h = params.height;
    let row = i / w;
    let col = i % w;
    let rt = tables[row];
    let ct = tables[h + col];
    let d = vec3<f32>(rt.x * ct.x, rt.y, -rt.x * ct.y);
    // First sorted seed with y ≥ d.y.
    var lo = 0u;
    var hi = found;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        if sorted_seeds[mid].y < d.y {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    var best = 0xffffffffu;
    var best_d2 = 1e30;
    for (var k = lo; k < found; k++) {
        let s = sorted_seeds[k];
        let e = s.xyz - d;
        if e.y * e.y > best_d2 {
            break;
        }
        let d2 = dot(e, e);
        let idx = bitcast<u32>(s.w);
        if d2 < best_d2 || (d2 == best_d2 && idx < best) {
            best_d2 = d2;
            best = idx;
        }
    }
    for (var k = lo; k > 0u; k--) {
        let s = sorted_seeds[k - 1u];
        let e = s.xyz - d;
        if e.y * e.y > best_d2 {
            break;
        }
        let d2 = dot(e, e);
        let idx = bitcast<u32>(s.w);
        if d2 < best_d2 || (d2 == best_d2 && idx < best) {
            best_d2 = d2;
            best = idx;
        }
    }
    return best;
}
