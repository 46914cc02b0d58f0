// Shared by the GPU passes (prepended to each pass's source): lights, the
// cap irradiance factor, shadow-map coordinates and lookups.

struct Light {
    direction: vec3<f32>,
    sin2_half_angle: f32,
    irradiance: vec3<f32>,
    pad: f32,
};

// How the packed shadow atlas is laid out and read.
struct ShadowParams {
    tiles_x: u32,
    tile_size: u32,
    pcf: u32,
    light_count_max: u32,
    // Radius of the bounding sphere the orthographic maps cover (metres).
    radius: f32,
    // Along the normal before the lookup (metres) and in depth units.
    normal_offset: f32,
    depth_bias: f32,
    // Texels per row of the shadow atlas as copied into a buffer.
    row_pitch: u32,
};

// The fraction of a light's irradiance a surface receives at cos θ:
// Snyder's horizon-clipped cap, as DirectionalLight::cosine_factor.
fn cosine_factor(cos_theta_in: f32, s2: f32) -> f32 {
    if (s2 <= 1e-12 || cos_theta_in * cos_theta_in >= s2) {
        return max(cos_theta_in, 0.0);
    }
    let cos_theta = clamp(cos_theta_in, -1.0, 1.0);
    let sin_theta = max(sqrt(max(1.0 - cos_theta * cos_theta, 0.0)), 1e-12);
    let x = sqrt(max(1.0 / s2 - 1.0, 0.0));
    let y = clamp(-x * cos_theta / sin_theta, -1.0, 1.0);
    let sin_theta_sqrt_y = sin_theta * sqrt(max(1.0 - y * y, 0.0));
    let e = (cos_theta * acos(y) - x * sin_theta_sqrt_y) * s2 + atan(sin_theta_sqrt_y / max(x, 1e-30));
    return max(e / (3.14159265358979 * s2), 0.0);
}

// Orthonormal frame of a light's shadow map; w points towards the light.
fn light_basis(w: vec3<f32>) -> mat3x3<f32> {
    var up = vec3<f32>(0.0, 1.0, 0.0);
    if (abs(w.y) > 0.99) {
        up = vec3<f32>(1.0, 0.0, 0.0);
    }
    let u = normalize(cross(up, w));
    let v = cross(w, u);
    return mat3x3<f32>(u, v, w);
}

// (x, y) in [-1, 1] across the map, z in [0, 1] from the light (0 nearest).
fn light_space(p: vec3<f32>, w: vec3<f32>, radius: f32) -> vec3<f32> {
    let b = light_basis(w);
    return vec3<f32>(dot(p, b[0]) / radius, dot(p, b[1]) / radius, (radius - dot(p, w)) / (2.0 * radius));
}

// The cap factor through a per-light table: inside the band where the cap
// crosses the horizon (|cos θ| < sin α) Snyder's formula costs an acos and
// an atan per texel and light; the table, filled once per frame by
// cs_light_total, holds CAP_LUT_STEPS + 1 samples over that band (linear
// interpolation: relative error ~1e-4 on a smooth, monotonic curve).
const CAP_LUT_STEPS: u32 = 32u;
const CAP_LUT_STRIDE: u32 = 34u; // sin α, then the samples

fn cap_lut_fill(lut_base: u32, s2: f32) -> array<f32, 34> {
    var out: array<f32, 34>;
    let s = sqrt(max(s2, 0.0));
    out[0] = s;
    for (var i = 0u; i <= CAP_LUT_STEPS; i++) {
        let c = -s + 2.0 * s * f32(i) / f32(CAP_LUT_STEPS);
        out[i + 1u] = cosine_factor(c, s2);
    }
    return out;
}
