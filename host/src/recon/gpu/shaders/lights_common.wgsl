// Shared by the light-extraction passes (prepended to each module): the
// parameters, the extraction state the passes hand on to each other, the
// output light layout (as GpuLight in lights.rs), and two constants.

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

struct Light {
    direction: vec3<f32>,
    sin2_half_angle: f32,
    irradiance: vec3<f32>,
    pad: f32,
}

// A texel no seed has claimed yet.
const FREE: u32 = 0xffffffffu;
const MAX_LIGHTS: u32 = 1024u;
