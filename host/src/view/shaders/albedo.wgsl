// The albedo panels' pictures on the GPU, from the backend's fused estimate
// (a GPU-side copy of it) on the device the window shares with the
// reconstruction: ρ sRGB-encoded to 8 bits, the texels the guidance
// classified (on the host, from the total σ) in their colours, exactly as
// images::albedo_picture makes them on the CPU. Two targets: the atlas panel
// (untinted) and the 3-D panel's texture (uncertain texels half-way to
// the uncertain colour when `tint` is set).

struct Params {
    width: u32,
    height: u32,
    // 1: tint uncertain texels on the object's texture.
    tint: u32,
    pad: u32,
    // 0..255 per channel (w unused).
    outside: vec4<f32>,
    unobserved: vec4<f32>,
    uncertain: vec4<f32>,
};

@group(0) @binding(0) var<uniform> params: Params;
// Per texel: mean ρ (rgb) and the summed confidence (fusion.wgsl's acc_mean).
@group(0) @binding(1) var<storage, read> mean: array<vec4<f32>>;
// Per texel one byte, four to a word (little-endian): 0 outside the layout,
// 1 unobserved, 2 uncertain, 3 good (view::guidance::TexelNeed).
@group(0) @binding(2) var<storage, read> needs: array<u32>;
@group(0) @binding(3) var atlas_out: texture_storage_2d<rgba8unorm, write>;
@group(0) @binding(4) var object_out: texture_storage_2d<rgba8unorm, write>;

const OUTSIDE: u32 = 0u;
const UNOBSERVED: u32 = 1u;
const UNCERTAIN: u32 = 2u;

// output::texture::srgb_from_linear.
fn srgb_from_linear(v: f32) -> f32 {
    let c = clamp(v, 0.0, 1.0);
    if (c >= 1.0) {
        return 1.0;
    }
    if (c <= 0.0031308) {
        return 12.92 * c;
    }
    return 1.055 * pow(c, 1.0 / 2.4) - 0.055;
}

// The CPU's `(x * 255 + 0.5) as u8`, as 0..255.
fn encode(rho: f32) -> f32 {
    return floor(srgb_from_linear(rho) * 255.0 + 0.5);
}

// An 8-bit value k stored as k/255: the unorm conversion gives k exactly.
fn store(c: vec3<f32>) -> vec4<f32> {
    return vec4<f32>(c / 255.0, 1.0);
}

@compute @workgroup_size(8, 8)
fn cs_albedo(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x >= params.width || id.y >= params.height) {
        return;
    }
    let i = id.y * params.width + id.x;
    let need = (needs[i / 4u] >> (8u * (i % 4u))) & 0xffu;
    let at = vec2<i32>(i32(id.x), i32(id.y));
    if (need == OUTSIDE || need == UNOBSERVED) {
        let c = select(params.unobserved.rgb, params.outside.rgb, need == OUTSIDE);
        textureStore(atlas_out, at, store(c));
        textureStore(object_out, at, store(c));
        return;
    }
    let m = mean[i].rgb;
    let c = vec3<f32>(encode(m.x), encode(m.y), encode(m.z));
    textureStore(atlas_out, at, store(c));
    var o = c;
    if (params.tint != 0u && need == UNCERTAIN) {
        // images::blend(c, UNCERTAIN, 0.5)
        o = floor(c * 0.5 + params.uncertain.rgb * 0.5 + 0.5);
    }
    textureStore(object_out, at, store(o));
}
