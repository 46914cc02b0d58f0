// Light extraction, importance inversion: rounds of drawing Hammersley
// points through the inverse CDF of importance, one light per texel.
//
// `row_scan` (one workgroup per row): the conditional CDF of each row.
// `draw` (one workgroup) then runs every round: the marginal CDF over the
// rows, then `count − found` points; a point claims its texel with
// atomicMin of (round, index), so the lowest index of the earliest round
// wins, exactly as the CPU's sequential loop; the winners are appended in
// index order (a workgroup prefix sum), so the seed order and therefore
// the light order are the CPU's. Claimed texels count zero from the next
// round on: the rows a round claimed texels in are rescanned within the
// workgroup (one invocation per row, the row_scan's arithmetic), so the
// rounds need no dispatch each (each costs as much as the work on a
// software rasterizer).
//
// The prefix sums are serial within chunks and over the chunk totals:
// a few tens of f32 additions deep, and monotone (a zero-importance texel
// gets an exactly empty CDF bin, so no point ever lands in one).

const PI: f32 = 3.14159265358979;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tables: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> texels: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> claim: array<atomic<u32>>;
// Inclusive prefix sums of importance along each row.
@group(0) @binding(4) var<storage, read_write> row_cdf: array<f32>;
// Inclusive prefix sums of the row totals.
@group(0) @binding(5) var<storage, read_write> marginal: array<f32>;
@group(0) @binding(6) var<storage, read_write> seeds: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> state: State;
// Per row, the last round + 1 that claimed one of its texels: the first
// of the round's points in a row rescans it.
@group(0) @binding(8) var<storage, read_write> dirty: array<atomic<u32>>;

// The rounds of re-drawing the points that fell into already-claimed
// texels (the CPU's count).
const INVERSION_ROUNDS: u32 = 8u;

const ROW_CHUNKS: u32 = 64u;
var<workgroup> row_offsets: array<f32, 64>;

fn free_weight(t: u32) -> f32 {
    if atomicLoad(&claim[t]) != FREE {
        return 0.0;
    }
    return texels[t].w;
}

@compute @workgroup_size(64)
fn row_scan(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let w = params.width;
    let base = wid.x * w;
    let per = (w + ROW_CHUNKS - 1u) / ROW_CHUNKS;
    let start = lid * per;
    let end = min(start + per, w);
    var acc = 0.0;
    for (var c = start; c < end; c++) {
        acc += free_weight(base + c);
        row_cdf[base + c] = acc;
    }
    row_offsets[lid] = acc;
    workgroupBarrier();
    if lid == 0u {
        var off = 0.0;
        for (var k = 0u; k < ROW_CHUNKS; k++) {
            let t = row_offsets[k];
            row_offsets[k] = off;
            off += t;
        }
    }
    workgroupBarrier();
    let off = row_offsets[lid];
    if lid > 0u {
        for (var c = start; c < end; c++) {
            row_cdf[base + c] = off + row_cdf[base + c];
        }
    }
}

// row_scan of row `row` by one invocation, with the same additions in
// the same order (each chunk's running sum, then the chunk's offset).
fn rescan_row(row: u32) {
    let w = params.width;
    let base = row * w;
    let per = (w + ROW_CHUNKS - 1u) / ROW_CHUNKS;
    var off = 0.0;
    for (var k = 0u; k < ROW_CHUNKS; k++) {
        let start = k * per;
        let end = min(start + per, w);
        var acc = 0.0;
        for (var c = start; c < end; c++) {
            acc += free_weight(base + c);
            if k == 0u {
                row_cdf[base + c] = acc;
            } else {
                row_cdf[base + c] = off + acc;
            }
        }
        off += acc;
    }
}

const MARGINAL_CHUNKS: u32 = 16u;
const POINTS_PER_THREAD: u32 = 4u;
var<workgroup> marginal_offsets: array<f32, 16>;
var<workgroup> wins: array<u32, 256>;
var<workgroup> wg_found: u32;
var<workgroup> wg_total: f32;
var<workgroup> wg_wins: u32;

struct Point {
    texel: u32,
    col: u32,
    row: u32,
    f_col: f32,
    f_row: f32,
}

// Number of marginal entries ≤ x, clamped to the last bin.
fn marginal_bin(x: f32) -> u32 {
    var lo = 0u;
    var hi = params.height;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        if marginal[mid] <= x {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    return min(lo, params.height - 1u);
}

fn column_bin(base: u32, x: f32) -> u32 {
    var lo = 0u;
    var hi = params.width;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        if row_cdf[base + mid] <= x {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    return min(lo, params.width - 1u);
}

fn bin_fraction(x: f32, lo: f32, hi: f32) -> f32 {
    let span = hi - lo;
    if span > 0.0 {
        return clamp((x - lo) / span, 0.0, 1.0);
    }
    return 0.5;
}

// Point i of n through the inverse CDF (marginal over rows, then the row's
// conditional over columns).
fn locate(i: u32, n: u32, total: f32) -> Point {
    let w = params.width;
    let a = (f32(i) + 0.5) / f32(n);
    // Radical inverse in base 2: exact in f32 for i < 2^24.
    let b = f32(reverseBits(i)) * 2.3283064365386963e-10;
    let xa = a * total;
    let row = marginal_bin(xa);
    var row_lo = 0.0;
    if row > 0u {
        row_lo = marginal[row - 1u];
    }
    let f_row = bin_fraction(xa, row_lo, marginal[row]);
    let base = row * w;
    let xb = b * row_cdf[base + w - 1u];
    let col = column_bin(base, xb);
    var col_lo = 0.0;
    if col > 0u {
        col_lo = row_cdf[base + col - 1u];
    }
    let f_col = bin_fraction(xb, col_lo, row_cdf[base + col]);
    return Point(base + col, col, row, f_col, f_row);
}

fn sin_small(x: f32) -> f32 {
    let x2 = x * x;
    return x * (1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0)));
}

fn cos_small(x: f32) -> f32 {
    let x2 = x * x;
    return 1.0 - x2 / 2.0 * (1.0 - x2 / 12.0 * (1.0 - x2 / 30.0 * (1.0 - x2 / 56.0)));
}

// Direction towards the light at (col + f_col, row + f_row) texels: the
// texel centre's exact sines and cosines (tables) rotated by the small
// offset, so no GPU sin/cos of a large angle is involved.
fn point_direction(p: Point) -> vec3<f32> {
    let w = params.width;
    let h = params.height;
    let rt = tables[p.row];
    let ct = tables[h + p.col];
    let dt = PI * (p.f_row - 0.5) / f32(h);
    let dp = 2.0 * PI * (p.f_col - 0.5) / f32(w);
    let sdt = sin_small(dt);
    let cdt = cos_small(dt);
    let sdp = sin_small(dp);
    let cdp = cos_small(dp);
    let sin_t = rt.x * cdt + rt.y * sdt;
    let cos_t = rt.y * cdt - rt.x * sdt;
    let sin_p = ct.x * cdp + ct.y * sdp;
    let cos_p = ct.y * cdp - ct.x * sdp;
    return normalize(vec3<f32>(sin_t * sin_p, cos_t, -sin_t * cos_p));
}

@compute @workgroup_size(256)
fn draw(@builtin(local_invocation_index) lid: u32) {
    let w = params.width;
    let h = params.height;
    for (var r = lid; r < h; r += 256u) {
        atomicStore(&dirty[r], 0u);
    }
    storageBarrier();
    for (var round = 0u; round < INVERSION_ROUNDS; round++) {
        if lid == 0u {
            wg_found = state.found;
        }
        let found = workgroupUniformLoad(&wg_found);
        if found >= params.count {
            break;
        }

        // Marginal CDF over the row totals.
        let per = (h + MARGINAL_CHUNKS - 1u) / MARGINAL_CHUNKS;
        let start = lid * per;
        let end = min(start + per, h);
        if lid < MARGINAL_CHUNKS {
            var acc = 0.0;
            for (var r = start; r < end; r++) {
                acc += row_cdf[r * w + w - 1u];
                marginal[r] = acc;
            }
            marginal_offsets[lid] = acc;
        }
        workgroupBarrier();
        if lid == 0u {
            var off = 0.0;
            for (var k = 0u; k < MARGINAL_CHUNKS; k++) {
                let t = marginal_offsets[k];
                marginal_offsets[k] = off;
                off += t;
            }
            wg_total = off;
        }
        let total = workgroupUniformLoad(&wg_total);
        if lid > 0u && lid < MARGINAL_CHUNKS {
            let off = marginal_offsets[lid];
            for (var r = start; r < end; r++) {
                marginal[r] = off + marginal[r];
            }
        }
        storageBarrier();
        workgroupBarrier();
        if !(total > 0.0) {
            // Nothing left to draw from (this round or any later one).
            break;
        }

        let need = params.count - found;
        let key_base = round << 11u;
        var points: array<Point, 4>;
        for (var k = 0u; k < POINTS_PER_THREAD; k++) {
            let i = lid * POINTS_PER_THREAD + k;
            if i < need {
                points[k] = locate(i, need, total);
                atomicMin(&claim[points[k].texel], key_base | i);
            }
        }
        storageBarrier();
        var mine = 0u;
        var won = 0u;
        var rescans = 0u;
        for (var k = 0u; k < POINTS_PER_THREAD; k++) {
            let i = lid * POINTS_PER_THREAD + k;
            if i < need {
                if atomicLoad(&claim[points[k].texel]) == (key_base | i) {
                    won |= 1u << k;
                    mine += 1u;
                }
                if atomicExchange(&dirty[points[k].row], round + 1u) != round + 1u {
                    rescans |= 1u << k;
                }
            }
        }
        wins[lid] = mine;
        workgroupBarrier();
        if lid == 0u {
            var off = 0u;
            for (var k = 0u; k < 256u; k++) {
                let t = wins[k];
                wins[k] = off;
                off += t;
            }
            wg_wins = off;
        }
        workgroupBarrier();
        var slot = found + wins[lid];
        for (var k = 0u; k < POINTS_PER_THREAD; k++) {
            if (won & (1u << k)) != 0u {
                seeds[slot] = vec4<f32>(point_direction(points[k]), 0.0);
                slot += 1u;
            }
            // The texels this round claimed count zero from the next.
            if (rescans & (1u << k)) != 0u {
                rescan_row(points[k].row);
            }
        }
        if lid == 0u {
            state.found = found + wg_wins;
        }
        storageBarrier();
        workgroupBarrier();
    }
    if lid == 0u {
        state.round = INVERSION_ROUNDS;
    }
}
