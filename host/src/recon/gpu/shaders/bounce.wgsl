// Light bounced inside the object (the environment rung's bounces): the
// radiosity B = ρ·E/π of every texel, then per texel the sum of what it sees
// of the others, E = E_direct + Σ w·B[seen]; repeated per bounce. ρ is the
// fused estimate where there is one, else this frame's own πL/E, else the
// prior (as the CPU reference does).

struct BounceParams {
    prior: vec4<f32>,
    width: u32,
    height: u32,
    _pad0: u32,
    _pad1: u32,
};

@group(0) @binding(0) var<uniform> params: BounceParams;
@group(0) @binding(1) var<storage, read> total_in: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> acc_mean: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> acc_count: array<u32>;
@group(0) @binding(4) var observation_atlas: texture_2d<f32>;
@group(0) @binding(5) var<storage, read_write> radiosity: array<vec4<f32>>;

@compute @workgroup_size(8, 8)
fn cs_radiosity(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= params.width || gid.y >= params.height) {
        return;
    }
    let index = gid.y * params.width + gid.x;
    let e = total_in[index].xyz;
    var rho = params.prior.xyz;
    if (acc_count[index] > 0u) {
        rho = acc_mean[index].xyz;
    } else {
        let obs = textureLoad(observation_atlas, vec2<i32>(gid.xy), 0);
        if (obs.w > 0.0 && all(e > vec3<f32>(0.0))) {
            rho = clamp(3.14159265358979 * obs.xyz / e, vec3<f32>(0.0), vec3<f32>(1.0));
        }
    }
    radiosity[index] = vec4<f32>(rho * e / 3.14159265358979, 0.0);
}
