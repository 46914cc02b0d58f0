// Light extraction, pass 1: per-texel power and importance, state reset.
//
// `prepare` (one invocation per texel, and per light slot): radiance ×
// solid angle per channel and its luminance (the importance density),
// with the CPU's sanitising (a NaN or −∞ channel counts 0, a +∞ channel
// zeroes the texel); every texel unclaimed; every region's bounds empty
// (in columns and rows).
// `reduce_total` (one workgroup): Σ importance, hierarchically, and the
// extraction state reset.

const LUMINANCE: vec3<f32> = vec3<f32>(0.2126, 0.7152, 0.0722);

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> pixels: array<f32>;
// [0, h): (sin θ, cos θ, solid angle, 0) of each row's centre;
// [h, h + w): (sin φ, cos φ, 0, 0) of each column's centre;
// [h + w, h + w + 2h + 1): (latitude scale of mid-row k/2, 0, 0, 0).
@group(0) @binding(2) var<storage, read> tables: array<vec4<f32>>;
// (power r, g, b, importance) per texel.
@group(0) @binding(3) var<storage, read_write> texels: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> claim: array<u32>;
@group(0) @binding(5) var<storage, read_write> bounds: array<vec4<u32>>;
@group(0) @binding(6) var<storage, read_write> state: State;

// max(v, 0) as the CPU computes it in f64 (NaN and −∞ give 0); a +∞ sets
// `*infinite`.
fn sanitise(v: f32, infinite: ptr<function, bool>) -> f32 {
    let bits = bitcast<u32>(v);
    if (bits & 0x7f800000u) == 0x7f800000u {
        if bits == 0x7f800000u {
            *infinite = true;
        }
        return 0.0;
    }
    return max(v, 0.0);
}

@compute @workgroup_size(256)
fn prepare(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    let w = params.width;
    let n = w * params.height;
    if i < n {
        var infinite = false;
        let l = vec3<f32>(
            sanitise(pixels[3u * i], &infinite),
            sanitise(pixels[3u * i + 1u], &infinite),
            sanitise(pixels[3u * i + 2u], &infinite),
        );
        let omega = tables[i / w].z;
        var power = l * omega;
        if infinite {
            power = vec3<f32>(0.0);
        }
        texels[i] = vec4<f32>(power, dot(power, LUMINANCE));
        claim[i] = FREE;
    }
    if i < MAX_LIGHTS {
        bounds[i] = vec4<u32>(FREE, 0u, FREE, 0u);
    }
}

var<workgroup> partial: array<f32, 256>;

@compute @workgroup_size(256)
fn reduce_total(@builtin(local_invocation_index) lid: u32) {
    let n = params.width * params.height;
    var acc = 0.0;
    for (var i = lid; i < n; i += 256u) {
        acc += texels[i].w;
    }
    partial[lid] = acc;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s >>= 1u) {
        if lid < s {
            partial[lid] += partial[lid + s];
        }
        workgroupBarrier();
    }
    if lid == 0u {
        state = State(0u, 0u, 0u, partial[0]);
    }
}
