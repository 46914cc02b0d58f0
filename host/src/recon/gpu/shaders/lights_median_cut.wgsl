// Light extraction, median cut: a summed-area table of importance, then
// the CPU's split loop in one workgroup (the argmax over regions in
// parallel, each split by one invocation reading the table).
//
// The table is double-f32 (hi + lo, error-free transformations): an f32
// table would lose a small region's energy to cancellation against the
// map's total, and the splits compare energies and half-energies.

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

const NONE: u32 = 0xffffffffu;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tables: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> texels: array<vec4<f32>>;
// (h + 1) × (w + 1): sat[r][c] = Σ importance over rows < r, columns < c.
@group(0) @binding(3) var<storage, read_write> sat: array<vec2<f32>>;
// (c0, c1, r0, r1) per region.
@group(0) @binding(4) var<storage, read_write> bounds: array<vec4<u32>>;
@group(0) @binding(5) var<storage, read_write> state: State;

fn two_sum(a: f32, b: f32) -> vec2<f32> {
    let s = a + b;
    let bb = s - a;
    return vec2<f32>(s, (a - (s - bb)) + (b - bb));
}

fn quick_two_sum(a: f32, b: f32) -> vec2<f32> {
    let s = a + b;
    return vec2<f32>(s, b - (s - a));
}

fn df_add(a: vec2<f32>, b: vec2<f32>) -> vec2<f32> {
    let s = two_sum(a.x, b.x);
    let t = two_sum(a.y, b.y);
    let u = quick_two_sum(s.x, s.y + t.x);
    return quick_two_sum(u.x, u.y + t.y);
}

fn df_sub(a: vec2<f32>, b: vec2<f32>) -> vec2<f32> {
    return df_add(a, -b);
}

// a > b for normalised pairs.
fn df_gt(a: vec2<f32>, b: vec2<f32>) -> bool {
    return a.x > b.x || (a.x == b.x && a.y > b.y);
}

@compute @workgroup_size(64)
fn sat_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let w = params.width;
    let h = params.height;
    let r = gid.x;
    if r > h {
        return;
    }
    let stride = w + 1u;
    sat[r * stride] = vec2<f32>(0.0);
    var acc = vec2<f32>(0.0);
    for (var c = 0u; c < w; c++) {
        if r > 0u {
            acc = df_add(acc, vec2<f32>(texels[(r - 1u) * w + c].w, 0.0));
        }
        sat[r * stride + c + 1u] = acc;
    }
}

@compute @workgroup_size(64)
fn sat_columns(@builtin(global_invocation_id) gid: vec3<u32>) {
    let w = params.width;
    let h = params.height;
    let c = gid.x;
    if c > w {
        return;
    }
    let stride = w + 1u;
    var acc = vec2<f32>(0.0);
    for (var r = 1u; r <= h; r++) {
        acc = df_add(acc, sat[r * stride + c]);
        sat[r * stride + c] = acc;
    }
}

fn sat_at(c: u32, r: u32) -> vec2<f32> {
    return sat[r * (params.width + 1u) + c];
}

fn energy(c0: u32, c1: u32, r0: u32, r1: u32) -> vec2<f32> {
    return df_add(df_sub(sat_at(c1, r1), sat_at(c1, r0)), df_sub(sat_at(c0, r0), sat_at(c0, r1)));
}

// Energy of the first k + 1 bins along the split axis.
fn prefix_energy(b: vec4<u32>, cols: bool, k: u32) -> vec2<f32> {
    if cols {
        return energy(b.x, b.x + k + 1u, b.z, b.w);
    }
    return energy(b.x, b.y, b.z, b.z + k + 1u);
}

// The CPU's median_index: the first bin where the cumulative energy
// reaches half, that bin going to the lighter side; within 1..len−1.
fn median_index(b: vec4<u32>, cols: bool, len: u32, total: vec2<f32>) -> u32 {
    var lo = 0u;
    var hi = len;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        let acc = prefix_energy(b, cols, mid);
        if df_sub(df_add(acc, acc), total).x >= 0.0 {
            hi = mid;
        } else {
            lo = mid + 1u;
        }
    }
    if lo >= len {
        return len / 2u;
    }
    let acc = prefix_energy(b, cols, lo);
    var prev = vec2<f32>(0.0);
    if lo > 0u {
        prev = prefix_energy(b, cols, lo - 1u);
    }
    // acc − s/2 > total/2, with s = acc − prev.
    var cut = lo + 1u;
    if df_sub(df_add(acc, prev), total).x > 0.0 {
        cut = lo;
    }
    return clamp(cut, 1u, len - 1u);
}

var<workgroup> energies: array<vec2<f32>, 1024>;
var<workgroup> candidate_energy: array<vec2<f32>, 64>;
var<workgroup> candidate_index: array<u32, 64>;
var<workgroup> wg_best: u32;
var<workgroup> wg_tie: f32;

// What the argmax sees: the energy of a rect that can still be split, else 0.
fn selectable(b: vec4<u32>, e: vec2<f32>) -> vec2<f32> {
    if b.y - b.x > 1u || b.w - b.z > 1u {
        return e;
    }
    return vec2<f32>(0.0);
}

// Whether candidate a (energy ea, index ia) wins over b: more energy, or,
// within `tie` (the table's rounding noise), the later index, as the
// CPU's max_by does on its exact ties (symmetric maps have many).
fn beats(ea: vec2<f32>, ia: u32, eb: vec2<f32>, ib: u32, tie: f32) -> bool {
    if ia == NONE {
        return false;
    }
    if ib == NONE {
        return true;
    }
    let d = df_sub(ea, eb).x;
    if d > tie {
        return true;
    }
    if d < -tie {
        return false;
    }
    return ia > ib;
}

fn split(best: u32, n: u32) {
    let w = params.width;
    let h = params.height;
    let b = bounds[best];
    let cw = b.y - b.x;
    let rh = b.w - b.z;
    // width_rad ≥ height_rad ⇔ cw·2π/w·lat ≥ rh·π/h ⇔ cw·2h·lat ≥ rh·w.
    let lat = tables[h + w + b.z + b.w].x;
    let cols = (f32(cw) * 2.0 * f32(h) * lat >= f32(rh) * f32(w) && cw > 1u) || rh <= 1u;
    let total = energy(b.x, b.y, b.z, b.w);
    var first = b;
    var second = b;
    if cols {
        let cut = b.x + median_index(b, true, cw, total);
        first.y = cut;
        second.x = cut;
    } else {
        let cut = b.z + median_index(b, false, rh, total);
        first.w = cut;
        second.z = cut;
    }
    bounds[best] = first;
    bounds[n] = second;
    energies[best] = selectable(first, energy(first.x, first.y, first.z, first.w));
    energies[n] = selectable(second, energy(second.x, second.y, second.z, second.w));
}

// Invocation 0 does the splits (and alone touches `bounds`); all scan the
// energies for the argmax candidates. Two barriers per split.
@compute @workgroup_size(64)
fn split_regions(@builtin(local_invocation_index) lid: u32) {
    let w = params.width;
    let h = params.height;
    if lid == 0u {
        let b = vec4<u32>(0u, w, 0u, h);
        bounds[0] = b;
        let e = energy(0u, w, 0u, h);
        energies[0] = selectable(b, e);
        // Rounding noise of the table, well above 2^-48 × depth.
        wg_tie = max(e.x, 0.0) * 1e-11;
    }
    let tie = workgroupUniformLoad(&wg_tie);
    var n = 1u;
    loop {
        if n >= params.count {
            break;
        }
        // The region with the most energy that can still be split.
        var best_e = vec2<f32>(0.0);
        var best_i = NONE;
        for (var i = lid; i < n; i += 64u) {
            let e = energies[i];
            if e.x > 0.0 && beats(e, i, best_e, best_i, tie) {
                best_e = e;
                best_i = i;
            }
        }
        candidate_energy[lid] = best_e;
        candidate_index[lid] = best_i;
        workgroupBarrier();
        if lid == 0u {
            for (var k = 1u; k < 64u; k++) {
                let e = candidate_energy[k];
                let i = candidate_index[k];
                if beats(e, i, best_e, best_i, tie) {
                    best_e = e;
                    best_i = i;
                }
            }
            if best_i != NONE {
                split(best_i, n);
            }
            wg_best = best_i;
        }
        let best = workgroupUniformLoad(&wg_best);
        if best == NONE {
            break;
        }
        n += 1u;
    }
    if lid == 0u {
        state.regions = n;
    }
}
