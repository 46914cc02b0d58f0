// Visibility of point p (relative to the mesh centre) from light j, read
// from the packed shadow atlas; 3×3 PCF within the light's tile when on.
// The atlas is read from a buffer copy of the depth texture: on software
// rasterizers (lavapipe) buffer loads cost a fraction of texture fetches.
// `frame` is the light's basis (light_basis), computed once per frame.
fn shadow_visibility(params: ShadowParams, j: u32, frame: mat3x3<f32>, p: vec3<f32>, n: vec3<f32>) -> f32 {
    let origin = vec2<f32>(f32(j % params.tiles_x), f32(j / params.tiles_x)) * f32(params.tile_size);
    let q = p + n * params.normal_offset;
    let ls = vec3<f32>(dot(q, frame[0]) / params.radius, dot(q, frame[1]) / params.radius, (params.radius - dot(q, frame[2])) / (2.0 * params.radius));
    let t = f32(params.tile_size);
    let pixel = origin + vec2<f32>((ls.x * 0.5 + 0.5) * t, (0.5 - ls.y * 0.5) * t);
    let lo = vec2<i32>(origin);
    let hi = lo + vec2<i32>(i32(params.tile_size) - 1);
    let centre = vec2<i32>(floor(pixel));
    let depth = ls.z - params.depth_bias;
    var lit = 0.0;
    var taps = 0.0;
    let r = select(0, 1, params.pcf != 0u);
    for (var dy = -r; dy <= r; dy++) {
        for (var dx = -r; dx <= r; dx++) {
            let c = clamp(centre + vec2<i32>(dx, dy), lo, hi);
            let stored = shadow_depths[u32(c.y) * params.row_pitch + u32(c.x)];
            lit += select(0.0, 1.0, depth <= stored);
            taps += 1.0;
        }
    }
    return lit / taps;
}
