// Irradiance atlas: per texel, E = Σ_j I_j · cap factor(n·ω_j) · V_j with
// V_j from the packed shadow maps. Only texels observed this frame are
// computed (the others cannot be estimated anyway): the pass runs over the
// observed-texel list (texels.wgsl); the other texels keep what earlier
// frames left (nothing reads them; readbacks zero them).
// The entry points (one light at a time, or with subgroups a subgroup's
// lights culled together) are in irradiance_plain.wgsl and
// irradiance_subgroups.wgsl.

// Per light, four vec4 written once per frame by cs_light_total (see
// LightRecord). A uniform: on software rasterizers a uniform load is a
// plain vector gather, a storage load a loop over the lanes.
@group(0) @binding(0) var<uniform> records: array<vec4<f32>, 4096>;
@group(0) @binding(1) var<storage, read> light_count: array<u32>;
@group(0) @binding(2) var<uniform> params: ShadowParams;
@group(0) @binding(3) var<storage, read> shadow_depths: array<f32>;
@group(0) @binding(4) var geometry_position: texture_2d<f32>;
@group(0) @binding(5) var geometry_normal: texture_2d<f32>;
@group(0) @binding(6) var<storage, read_write> irradiance: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> texels: array<u32>;
@group(0) @binding(8) var<storage, read> texel_header: array<u32>;
// Per light, its cap table (common.wgsl) as CAP_LUT_STEPS pairs of
// neighbouring samples (xy; zw unused): one load per lookup. Where the
// lights' tables fit in a uniform (CAP_PAIRS_UNIFORM), they are read from
// its copy: a uniform load is a vector gather on software rasterizers,
// a storage load a loop over the lanes.
@group(0) @binding(9) var<storage, read> cap_pairs: array<vec4<f32>>;
@group(0) @binding(13) var<uniform> cap_pairs_uniform: array<vec4<f32>, 4096>;
override CAP_PAIRS_UNIFORM: bool = false;
// Per facet, its unoccluded cone (scene::cones): unit geometric normal and
// cos of the half-angle, CONE_ROW facets a row. A light whose cap lies
// inside the texel's facet's cone lights it fully: no lookup, no ray.
@group(0) @binding(14) var facet_cones: texture_2d<f32>;
const CONE_ROW: u32 = 4096u;
// scene::cones::COS_MARGIN.
const CONE_COS_MARGIN: f32 = 1e-3;

struct Cone {
    normal: vec3<f32>,
    cos_half: f32,
    sin_half: f32,
    // The mesh is closed and its inside lies below the facet.
    inside_below: bool,
};

// The cone of the facet a geometry-atlas texel lies on (position.w is its
// facet id + 1); w holds cos of the half-angle, + 4 with inside_below.
fn texel_cone(position_w: f32) -> Cone {
    let facet = max(u32(position_w), 1u) - 1u;
    let c = textureLoad(facet_cones, vec2<u32>(facet % CONE_ROW, facet / CONE_ROW), 0);
    let inside = c.w > 2.0;
    let cos_half = select(c.w, c.w - 4.0, inside);
    return Cone(c.xyz, cos_half, sqrt(max(1.0 - cos_half * cos_half, 0.0)), inside);
}

// UnoccludedCone::darkens: the cap (w, sin² α) wholly below the facet into
// a closed mesh.
fn cone_darkens(c: Cone, w: vec3<f32>, s2: f32) -> bool {
    return c.inside_below && dot(c.normal, w) <= -sqrt(max(s2, 0.0)) - CONE_COS_MARGIN;
}

// UnoccludedCone::frees: the cap (w, sin² α) inside the cone, with margin.
fn cone_frees(c: Cone, w: vec3<f32>, s2: f32) -> bool {
    let sin_a = sqrt(max(s2, 0.0));
    let cos_a = sqrt(max(1.0 - s2, 0.0));
    return c.cos_half <= cos_a && dot(c.normal, w) >= c.cos_half * cos_a + c.sin_half * sin_a + CONE_COS_MARGIN;
}

// The "lights without shadows" rung of the lighting ladder is this pass
// with SHADOWS = false (the shadow pass is not run then).
override SHADOWS: bool = true;
// The "sun + SH9" rung: the lights are the sun alone, with its shadow, and
// the rest of the sky comes from nine coefficients without visibility.
override SKY_SH9: bool = false;
// The ray-traced rung: a shadow ray per texel and light through the BVH
// instead of the shadow maps (ray_trace.wgsl).
override RAY_TRACED: bool = false;
// 3×3 PCF (Settings::pcf), as a constant so that the taps unroll.
override PCF: bool = false;
@group(0) @binding(10) var<uniform> sky_sh: array<vec4<f32>, 9>;

// cosine_factor through light j's table (see common.wgsl); sin α as the
// table has it (cap_lut_fill).
fn cap_factor(j: u32, cos_theta: f32, s2: f32) -> f32 {
    if (s2 <= 1e-12 || cos_theta * cos_theta >= s2) {
        return max(cos_theta, 0.0);
    }
    let s = sqrt(max(s2, 0.0));
    let t = clamp((cos_theta + s) / (2.0 * s), 0.0, 1.0) * f32(CAP_LUT_STEPS);
    let i = min(u32(t), CAP_LUT_STEPS - 1u);
    let f = t - f32(i);
    var pair: vec2<f32>;
    if (CAP_PAIRS_UNIFORM) {
        pair = cap_pairs_uniform[j * CAP_LUT_STEPS + i].xy;
    } else {
        pair = cap_pairs[j * CAP_LUT_STEPS + i].xy;
    }
    return mix(pair.x, pair.y, f);
}

// A light as the texel passes need it: records[4j..4j+4] hold
// (w, sin²α), (I, c.x), (u', c.y), (v', 0), with (u, v, w) its shadow
// map's basis (w the direction towards the light), u' = u·t/2R and
// v' = v·t/2R (t the tile size, R the maps' radius), c the centre of its
// tile in the atlas (texels): the shadow lookup at q is at texel
// (c.x + q·u', c.y − q·v'), as shadow_visibility_at with fewer operations.
struct LightRecord {
    w: vec3<f32>,
    sin2_half_angle: f32,
    irradiance: vec3<f32>,
    tile_centre: vec2<f32>,
    u_texels: vec3<f32>,
    v_texels: vec3<f32>,
};

fn light_record(a: vec4<f32>, b: vec4<f32>, c: vec4<f32>, d: vec4<f32>) -> LightRecord {
    return LightRecord(a.xyz, a.w, b.xyz, vec2<f32>(b.w, c.w), c.xyz, d.xyz);
}

// shadow_visibility_at for a light record.
fn record_visibility(r: LightRecord, p: vec3<f32>, n: vec3<f32>) -> f32 {
    let q = p + n * params.normal_offset;
    let pixel = vec2<f32>(r.tile_centre.x + dot(q, r.u_texels), r.tile_centre.y - dot(q, r.v_texels));
    let depth = (0.5 - params.depth_bias) - dot(q, r.w) * (0.5 / params.radius);
    let half_tile = 0.5 * f32(params.tile_size);
    let lo = vec2<i32>(r.tile_centre - vec2<f32>(half_tile));
    let hi = lo + vec2<i32>(i32(params.tile_size) - 1);
    let centre = vec2<i32>(floor(pixel));
    var lit = 0.0;
    var taps = 0.0;
    let radius = select(0, 1, PCF);
    for (var dy = -radius; dy <= radius; dy++) {
        for (var dx = -radius; dx <= radius; dx++) {
            let c = clamp(centre + vec2<i32>(dx, dy), lo, hi);
            let stored = shadow_depths[u32(c.y) * params.row_pitch + u32(c.x)];
            lit += select(0.0, 1.0, depth <= stored);
            taps += 1.0;
        }
    }
    return lit / taps;
}

// V_j at the texel (p relative to the mesh centre, normal n).
// Is light r's visibility 1 by the cone alone? A shadow map answers for the
// light's centre direction (its depth is taken along it), so the centre
// inside the cone is enough; a shadow ray may leave the centre (lifted
// over the horizon), so the ray-traced rung asks for the whole cap.
fn visibility_is_one(r: LightRecord, cone: Cone) -> bool {
    return cone_frees(cone, r.w, select(0.0, r.sin2_half_angle, RAY_TRACED));
}

// Is it 0 by the facet alone? Every direction of a cap wholly below the
// facet leads into the closed mesh: the true visibility is 0 (where the
// lifted lookup of a map may say lit).
fn visibility_is_zero(r: LightRecord, cone: Cone) -> bool {
    return SHADOWS && !RAY_TRACED && cone_darkens(cone, r.w, r.sin2_half_angle);
}

fn visibility(r: LightRecord, p: vec3<f32>, n: vec3<f32>, cone: Cone) -> f32 {
    var v = 1.0;
    if (visibility_is_one(r, cone)) {
        // Nothing of the mesh can shadow it (lanes that take this branch
        // skip their shadow-atlas load or ray).
    } else if (visibility_is_zero(r, cone)) {
        v = 0.0;
    } else if (RAY_TRACED) {
        // The CPU's origin offset: 10⁻⁴ of the mesh's size along n.
        let o = p / params.radius + n * 2e-4;
        if (ray_occluded(o, shadow_ray_direction(r.w, n))) {
            v = 0.0;
        }
    } else if (SHADOWS) {
        v = record_visibility(r, p, n);
    }
    return v;
}

// What light j adds at the texel, with cap factor f.
// With f = 0 the term is exactly 0 (I and V are finite): only a shadow
// ray is worth a branch (its loop stops for the lanes that skip it; a
// branch over straight code is run masked anyway).
fn light_term_with(r: LightRecord, f: f32, p: vec3<f32>, n: vec3<f32>, cone: Cone) -> vec3<f32> {
    var term = vec3<f32>(0.0);
    if (!RAY_TRACED || f > 0.0) {
        term = r.irradiance * (f * visibility(r, p, n, cone));
    }
    return term;
}

fn light_term(r: LightRecord, j: u32, p: vec3<f32>, n: vec3<f32>, cone: Cone) -> vec3<f32> {
    return light_term_with(r, cap_factor(j, dot(n, r.w), r.sin2_half_angle), p, n, cone);
}

// The sky's SH9 irradiance of the sun + SH9 rung (0 in the other modes).
fn sky_term(n: vec3<f32>) -> vec3<f32> {
    var sky = vec3<f32>(0.0);
    if (SKY_SH9) {
        let y = sh9_basis(n);
        for (var k = 0u; k < 9u; k++) {
            sky += sky_sh[k].xyz * y[k];
        }
        sky = max(sky, vec3<f32>(0.0));
    }
    return sky;
}
