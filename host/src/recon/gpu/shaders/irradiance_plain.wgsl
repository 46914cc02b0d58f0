// The irradiance pass without subgroup operations: every light for every
// listed texel (lights below a texel's horizon add nothing).

@compute @workgroup_size(64)
fn cs_irradiance(@builtin(workgroup_id) group: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>, @builtin(local_invocation_index) local: u32) {
    let slot = texel_slot(group, groups, local);
    if (slot >= texel_header[0]) {
        return;
    }
    let index = texels[slot];
    let size = textureDimensions(geometry_position);
    let xy = vec2<i32>(vec2<u32>(index % size.x, index / size.x));
    let pos = textureLoad(geometry_position, xy, 0);
    if (pos.w == 0.0) {
        irradiance[index] = vec4<f32>(0.0);
        return;
    }
    let n = textureLoad(geometry_normal, xy, 0).xyz;
    let cone = texel_cone(pos.w);
    var e = vec3<f32>(0.0);
    let count = min(light_count[0], params.light_count_max);
    for (var j = 0u; j < count; j++) {
        let r = light_record(records[4u * j], records[4u * j + 1u], records[4u * j + 2u], records[4u * j + 3u]);
        e += light_term(r, j, pos.xyz, n, cone);
    }
    irradiance[index] = vec4<f32>(e + sky_term(n), 1.0);
}
