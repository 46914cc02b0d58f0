// Light extraction, median cut: a summed-area table of importance, then
// the CPU's split loop in one workgroup (all invocations scan the regions
// for the argmax candidates, invocation 0 splits).
//
// The table is exact integer arithmetic: importance / total quantised to
// 2^-52 and summed as u64 (two u32s with carry). Region energies and
// half-energies then compare exactly, so the regions that tie exactly on
// the CPU (congruent regions of a symmetric map) tie here too and split in
// the CPU's order; an f32 table would lose small regions' energy to
// cancellation against the total, and float tricks (double-f32) are
// undone by drivers' algebraic optimisation.

const NONE: u32 = 0xffffffffu;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tables: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> texels: array<vec4<f32>>;
// (h + 1) × (w + 1): sat[r][c] = Σ quantised importance over rows < r,
// columns < c, as u64 (lo, hi).
@group(0) @binding(3) var<storage, read_write> sat: array<vec2<u32>>;
// (c0, c1, r0, r1) per region.
@group(0) @binding(4) var<storage, read_write> bounds: array<vec4<u32>>;
@group(0) @binding(5) var<storage, read_write> state: State;

fn u64_add(a: vec2<u32>, b: vec2<u32>) -> vec2<u32> {
    let lo = a.x + b.x;
    return vec2<u32>(lo, a.y + b.y + select(0u, 1u, lo < a.x));
}

// a − b, for a ≥ b.
fn u64_sub(a: vec2<u32>, b: vec2<u32>) -> vec2<u32> {
    return vec2<u32>(a.x - b.x, a.y - b.y - select(0u, 1u, a.x < b.x));
}

fn u64_gt(a: vec2<u32>, b: vec2<u32>) -> bool {
    return a.y > b.y || (a.y == b.y && a.x > b.x);
}

fn u64_is_zero(a: vec2<u32>) -> bool {
    return a.x == 0u && a.y == 0u;
}

// x ∈ [0, 1] (a little over from rounding) as floor(x · 2^52).
fn quantise(x: f32) -> vec2<u32> {
    let y = max(x, 0.0) * 1048576.0;
    let hi = floor(y);
    let lo = min((y - hi) * 4294967296.0, 4294967040.0);
    return vec2<u32>(u32(lo), u32(hi));
}

@compute @workgroup_size(64)
fn sat_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let w = params.width;
    let h = params.height;
    let r = gid.x;
    if r > h {
        return;
    }
    let total = state.total;
    let stride = w + 1u;
    sat[r * stride] = vec2<u32>(0u);
    var acc = vec2<u32>(0u);
    for (var c = 0u; c < w; c++) {
        if r > 0u && total > 0.0 {
            acc = u64_add(acc, quantise(texels[(r - 1u) * w + c].w / total));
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
    var acc = vec2<u32>(0u);
    for (var r = 1u; r <= h; r++) {
        acc = u64_add(acc, sat[r * stride + c]);
        sat[r * stride + c] = acc;
    }
}

fn sat_at(c: u32, r: u32) -> vec2<u32> {
    return sat[r * (params.width + 1u) + c];
}

fn energy(c0: u32, c1: u32, r0: u32, r1: u32) -> vec2<u32> {
    return u64_sub(u64_add(sat_at(c1, r1), sat_at(c0, r0)), u64_add(sat_at(c1, r0), sat_at(c0, r1)));
}

// Energy of the first k + 1 bins along the split axis.
fn prefix_energy(b: vec4<u32>, cols: bool, k: u32) -> vec2<u32> {
    if cols {
        return energy(b.x, b.x + k + 1u, b.z, b.w);
    }
    return energy(b.x, b.y, b.z, b.z + k + 1u);
}

// The CPU's median_index: the first bin where the cumulative energy
// reaches half, that bin going to the lighter side; within 1..len−1.
fn median_index(b: vec4<u32>, cols: bool, len: u32, total: vec2<u32>) -> u32 {
    var lo = 0u;
    var hi = len;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        let acc = prefix_energy(b, cols, mid);
        // acc ≥ total/2
        if !u64_gt(total, u64_add(acc, acc)) {
            hi = mid;
        } else {
            lo = mid + 1u;
        }
    }
    if lo >= len {
        return len / 2u;
    }
    let acc = prefix_energy(b, cols, lo);
    var prev = vec2<u32>(0u);
    if lo > 0u {
        prev = prefix_energy(b, cols, lo - 1u);
    }
    // acc − s/2 > total/2, with s = acc − prev.
    var cut = lo + 1u;
    if u64_gt(u64_add(acc, prev), total) {
        cut = lo;
    }
    return clamp(cut, 1u, len - 1u);
}

var<workgroup> energies: array<vec2<u32>, 1024>;
var<workgroup> candidate_energy: array<vec2<u32>, 64>;
var<workgroup> candidate_index: array<u32, 64>;
var<workgroup> wg_best: u32;

// What the argmax sees: the energy of a rect that can still be split, else 0.
fn selectable(b: vec4<u32>, e: vec2<u32>) -> vec2<u32> {
    if b.y - b.x > 1u || b.w - b.z > 1u {
        return e;
    }
    return vec2<u32>(0u);
}

// Whether candidate a (energy ea, index ia) wins over b: more energy, or
// as much and a later index (Iterator::max_by keeps the last maximum).
fn beats(ea: vec2<u32>, ia: u32, eb: vec2<u32>, ib: u32) -> bool {
    if ia == NONE {
        return false;
    }
    if ib == NONE {
        return true;
    }
    if u64_gt(ea, eb) {
        return true;
    }
    if u64_gt(eb, ea) {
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
        energies[0] = selectable(b, energy(0u, w, 0u, h));
    }
    workgroupBarrier();
    var n = 1u;
    loop {
        if n >= params.count {
            break;
        }
        // The region with the most energy that can still be split.
        var best_e = vec2<u32>(0u);
        var best_i = NONE;
        for (var i = lid; i < n; i += 64u) {
            let e = energies[i];
            if !u64_is_zero(e) && beats(e, i, best_e, best_i) {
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
                if beats(e, i, best_e, best_i) {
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
