// Light extraction, both extractors: one workgroup per region sums its
// texels' importance P, first moment m = Σ w·d and per-channel moments
// (strided per invocation, then a tree), and makes its light: direction
// m/|m|, irradiance per channel m_c·direction, cap cos α = 2|m|/P − 1,
// rotated into the world. Inversion regions are the texels labelled with
// the region within its box of columns and rows; median-cut regions are
// rectangles.

// `pad` is 1 for a region that makes a light, 0 otherwise.
const EXTRACTOR_INVERSION: u32 = 0u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tables: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> texels: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> labels: array<u32>;
@group(0) @binding(4) var<storage, read> bounds: array<vec4<u32>>;
@group(0) @binding(5) var<storage, read> state: State;
@group(0) @binding(6) var<storage, read_write> region_lights: array<Light>;

var<workgroup> sum_y: array<vec4<f32>, 128>;
var<workgroup> sum_r: array<vec4<f32>, 128>;
var<workgroup> sum_g: array<vec4<f32>, 128>;
var<workgroup> sum_b: array<vec4<f32>, 128>;
var<workgroup> wg_regions: u32;
var<workgroup> wg_bounds: vec4<u32>;

@compute @workgroup_size(128)
fn reduce_regions(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let w = params.width;
    let h = params.height;
    let region = wid.x;
    if lid == 0u {
        wg_regions = state.regions;
        wg_bounds = bounds[region];
    }
    let regions = workgroupUniformLoad(&wg_regions);
    let b = workgroupUniformLoad(&wg_bounds);
    let labelled = params.extractor == EXTRACTOR_INVERSION;
    var y = vec4<f32>(0.0);
    var r = vec4<f32>(0.0);
    var g = vec4<f32>(0.0);
    var bl = vec4<f32>(0.0);
    if region < regions && b.w > b.z && b.y > b.x {
        let cw = b.y - b.x;
        let n = cw * (b.w - b.z);
        // Texel k of the box at (b.x + k % cw, b.z + k / cw), stepped by
        // 128 without a division per texel (a loop of divisions over the
        // lanes on a software rasterizer).
        let step_rows = 128u / cw;
        let step_cols = 128u % cw;
        var row = b.z + lid / cw;
        var col = b.x + lid % cw;
        for (var k = lid; k < n; k += 128u) {
            let t = row * w + col;
            if !labelled || labels[t] == region {
                let tx = texels[t];
                let rt = tables[row];
                let ct = tables[h + col];
                let d = vec3<f32>(rt.x * ct.x, rt.y, -rt.x * ct.y);
                y += vec4<f32>(d * tx.w, tx.w);
                r += vec4<f32>(d * tx.x, 0.0);
                g += vec4<f32>(d * tx.y, 0.0);
                bl += vec4<f32>(d * tx.z, 0.0);
            }
            col += step_cols;
            if col >= b.y {
                col -= cw;
                row += 1u;
            }
            row += step_rows;
        }
    }
    sum_y[lid] = y;
    sum_r[lid] = r;
    sum_g[lid] = g;
    sum_b[lid] = bl;
    workgroupBarrier();
    for (var s = 64u; s > 0u; s >>= 1u) {
        if lid < s {
            sum_y[lid] += sum_y[lid + s];
            sum_r[lid] += sum_r[lid + s];
            sum_g[lid] += sum_g[lid + s];
            sum_b[lid] += sum_b[lid + s];
        }
        workgroupBarrier();
    }
    if lid == 0u {
        let m = sum_y[0].xyz;
        let power = sum_y[0].w;
        let len = length(m);
        var light = Light(vec3<f32>(0.0), 0.0, vec3<f32>(0.0), 0.0);
        if region < regions && len > state.total * 1e-12 && power > 0.0 {
            let dir = m / len;
            let irradiance = max(vec3<f32>(dot(sum_r[0].xyz, dir), dot(sum_g[0].xyz, dir), dot(sum_b[0].xyz, dir)), vec3<f32>(0.0));
            // The cap with this region's power and moment.
            let cos_alpha = clamp(2.0 * len / power - 1.0, 0.0, 1.0);
            let rot = mat3x3<f32>(params.rot0.xyz, params.rot1.xyz, params.rot2.xyz);
            light = Light(normalize(rot * dir), (1.0 - cos_alpha) * (1.0 + cos_alpha), irradiance, 1.0);
        }
        region_lights[region] = light;
    }
}
