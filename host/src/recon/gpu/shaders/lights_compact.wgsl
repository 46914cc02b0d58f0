// Light extraction, last pass (one workgroup): the regions that made a
// light, in region order, into the light buffer; the rest zero; the count.

const PER_THREAD: u32 = 4u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> region_lights: array<Light>;
@group(0) @binding(2) var<storage, read_write> lights: array<Light>;
@group(0) @binding(3) var<storage, read_write> light_count: array<u32>;

var<workgroup> offsets: array<u32, 256>;

@compute @workgroup_size(256)
fn compact(@builtin(local_invocation_index) lid: u32) {
    var mine = 0u;
    for (var k = 0u; k < PER_THREAD; k++) {
        let i = lid * PER_THREAD + k;
        if i < params.count && region_lights[i].pad > 0.5 {
            mine += 1u;
        }
    }
    offsets[lid] = mine;
    workgroupBarrier();
    for (var s = 1u; s < 256u; s <<= 1u) {
        var v = 0u;
        if lid >= s {
            v = offsets[lid - s];
        }
        workgroupBarrier();
        offsets[lid] += v;
        workgroupBarrier();
    }
    let total = offsets[255];
    var slot = offsets[lid] - mine;
    for (var k = 0u; k < PER_THREAD; k++) {
        let i = lid * PER_THREAD + k;
        if i < params.count && region_lights[i].pad > 0.5 {
            var l = region_lights[i];
            l.pad = 0.0;
            lights[slot] = l;
            slot += 1u;
        }
    }
    for (var i = total + lid; i < MAX_LIGHTS; i += 256u) {
        lights[i] = Light(vec3<f32>(0.0), 0.0, vec3<f32>(0.0), 0.0);
    }
    if lid == 0u {
        light_count[0] = total;
        light_count[1] = 0u;
        light_count[2] = 0u;
        light_count[3] = 0u;
    }
}
