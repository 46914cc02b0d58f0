// ρ_t = πL/E with the reference's rules, fused into per-texel accumulators
// (the same update as recon::fusion::TexelAccumulator, in f32: the mean is
// updated incrementally, never as a growing sum, so it does not drift),
// for the texels observed this frame.

// Per texel, split in three arrays so that each stays under the storage
// binding limit (128 MiB on lavapipe) at a 2048² atlas:
// mean.xyz + weight, spread.xyz + weight², observation count.
struct Fusion {
    // 0: confidence-weighted mean, 1: exponential blend
    rule: u32,
    lambda: f32,
    min_irradiance_fraction: f32,
    reject_above: f32,
    width: u32,
    height: u32,
    pad0: u32,
    pad1: u32,
};

// observed, fused, withheld (small E), withheld (implausible), clamped
struct Stats {
    counters: array<atomic<u32>, 8>,
};

@group(0) @binding(0) var<uniform> fusion: Fusion;
@group(0) @binding(1) var observation_atlas: texture_2d<f32>;
@group(0) @binding(2) var<storage, read> irradiance: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> light_total: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> acc_mean: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> stats: Stats;
@group(0) @binding(6) var<storage, read_write> acc_spread: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> acc_count: array<u32>;
// This frame's observed texels (texels.wgsl): the pass runs over them.
@group(0) @binding(8) var<storage, read> texels: array<u32>;
@group(0) @binding(9) var<storage, read> texel_header: array<u32>;

// --precision f16: the fused estimate and its spread are kept as half
// floats between frames (arithmetic stays f32), as the CPU's f16 storage.
override STORAGE_F16: bool = false;

// What became of a texel: the index of its counter in Stats (NOTHING for
// an invocation past the list).
const FUSED: u32 = 1u;
const WITHHELD_LOW: u32 = 2u;
const WITHHELD_IMPLAUSIBLE: u32 = 3u;
const CLAMPED: u32 = 4u;
const NOTHING: u32 = 5u;

// The workgroup's counts, added to the frame's once per workgroup: one
// global atomic per texel would contend across the workgroups.
var<workgroup> group_counts: array<atomic<u32>, 6>;

@compute @workgroup_size(64)
fn cs_fusion(@builtin(workgroup_id) group: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>, @builtin(local_invocation_index) local: u32) {
    let listed = texel_header[0];
    let slot = texel_slot(group, groups, local);
    var clamped = false;
    let outcome = fuse_slot(slot, &clamped);
    atomicAdd(&group_counts[outcome], 1u);
    if (outcome == FUSED && clamped) {
        atomicAdd(&group_counts[CLAMPED], 1u);
    }
    workgroupBarrier();
    if (local == 0u) {
        for (var k = FUSED; k <= CLAMPED; k++) {
            let n = atomicLoad(&group_counts[k]);
            if (n > 0u) {
                atomicAdd(&stats.counters[k], n);
            }
        }
        // Every listed texel was observed.
        if (slot == 0u) {
            atomicAdd(&stats.counters[0], listed);
        }
    }
}

// What became of the texel in list slot `slot` (NOTHING past the list).
fn fuse_slot(slot: u32, clamped: ptr<function, bool>) -> u32 {
    if (slot < texel_header[0]) {
        return fuse(texels[slot], clamped);
    }
    return NOTHING;
}

// The ratio's rules and the running mean for texel `index` (observed).
fn fuse(index: u32, clamped: ptr<function, bool>) -> u32 {
    let xy = vec2<i32>(vec2<u32>(index % fusion.width, index / fusion.width));
    let obs = textureLoad(observation_atlas, xy, 0);
    let confidence = obs.w;
    let e = irradiance[index].xyz;
    let max_e = light_total[0].xyz;
    var rho = vec3<f32>(0.0);
    for (var c = 0; c < 3; c++) {
        let floor_e = max(max_e[c] * fusion.min_irradiance_fraction, 1e-30);
        if (!(e[c] > floor_e)) {
            return WITHHELD_LOW;
        }
        let r = 3.14159265358979 * obs[c] / e[c];
        if (!(r <= fusion.reject_above)) {
            return WITHHELD_IMPLAUSIBLE;
        }
        *clamped = *clamped || r > 1.0;
        rho[c] = clamp(r, 0.0, 1.0);
    }
    let m = acc_mean[index];
    let sp = acc_spread[index];
    let count = acc_count[index];
    var mean = m.xyz;
    var weight = m.w;
    var spread = sp.xyz;
    if (fusion.rule == 0u) {
        let w_new = weight + confidence;
        let delta = rho - mean;
        let r = delta * (confidence / w_new);
        mean += r;
        spread += weight * delta * r;
        weight = w_new;
    } else {
        let alpha = clamp(fusion.lambda * confidence, 0.0, 1.0);
        if (count == 0u) {
            mean = rho;
            spread = vec3<f32>(0.0);
        } else {
            let delta = rho - mean;
            mean += alpha * delta;
            spread = (1.0 - alpha) * (spread + alpha * delta * delta);
        }
        weight += confidence;
    }
    if (STORAGE_F16) {
        mean = quantizeToF16(mean);
        spread = quantizeToF16(spread);
    }
    acc_mean[index] = vec4<f32>(mean, weight);
    acc_spread[index] = vec4<f32>(spread, sp.w + confidence * confidence);
    acc_count[index] = count + 1u;
    return FUSED;
}
