// The irradiance pass with subgroup operations (on lavapipe a subgroup is
// one SIMD vector of texels, and code under a branch runs for all lanes,
// masked; only a loop that no lane enters is skipped). What it saves, for
// the result of irradiance_plain.wgsl up to the order of the sum:
// - a cone around the subgroup's normals bounds n·ω for each light: a
//   light whose cap lies wholly below every texel's horizon adds exactly
//   nothing (cap factor 0) and is skipped; one wholly above every
//   horizon has cap factor n·ω, and skips the table lookup of the lights
//   that cross a horizon (its own loop);
// - a light inside the unoccluded cone every lane's facet cone contains
//   (scene::cones; its centre for shadow maps, its whole cap for rays)
//   needs no visibility: its loops (above every horizon, or crossing one)
//   have neither lookup nor ray;
// - a light's record is loaded once per subgroup (lane k the k-th vec4)
//   and broadcast, instead of gathered by every lane; with 8 lanes or
//   more, two lights' at a time (lanes 4..7 the second), each loop turn
//   then adding both in the order of the sum.

// Slack on the cone test (as a cosine) for f32 rounding; only ever keeps
// a light that adds nothing.
const CULL_MARGIN: f32 = 1e-3;

// Lights j0 and j1's records: lanes 0..3 load j0's (one vec4 each),
// lanes 4..7 j1's.
fn load_records(j0: u32, j1: u32, lane: u32) -> vec4<f32> {
    return records[4u * select(j0, j1, lane >= 4u) + (lane & 3u)];
}

// The next lights of a class (`bits`, lights word..word + 31), removed
// from it: (j0, j1, 1) for two, (j0, j0, 0) for one or without pairs.
fn pop_lights(bits: ptr<function, u32>, word: u32, pairs: bool) -> vec3<u32> {
    let j0 = word + firstTrailingBit(*bits);
    *bits &= *bits - 1u;
    let second = pairs && *bits != 0u;
    var j1 = j0;
    if (second) {
        j1 = word + firstTrailingBit(*bits);
        *bits &= *bits - 1u;
    }
    return vec3<u32>(j0, j1, select(0u, 1u, second));
}

fn first_record(mine: vec4<f32>) -> LightRecord {
    return light_record(
        subgroupBroadcast(mine, 0u),
        subgroupBroadcast(mine, 1u),
        subgroupBroadcast(mine, 2u),
        subgroupBroadcast(mine, 3u),
    );
}

fn second_record(mine: vec4<f32>) -> LightRecord {
    return light_record(
        subgroupBroadcast(mine, 4u),
        subgroupBroadcast(mine, 5u),
        subgroupBroadcast(mine, 6u),
        subgroupBroadcast(mine, 7u),
    );
}

// Wholly above every horizon: cap factor n·ω.
fn whole_term(r: LightRecord, p: vec3<f32>, n: vec3<f32>, cone: Cone) -> vec3<f32> {
    return light_term_with(r, max(dot(n, r.w), 0.0), p, n, cone);
}

// Wholly above every horizon and inside every lane's unoccluded cone:
// whole_term with visibility 1.
fn free_term(r: LightRecord, n: vec3<f32>) -> vec3<f32> {
    return r.irradiance * max(dot(n, r.w), 0.0);
}

// Crossing a horizon, visibility 1: light_term's cap factor alone.
fn band_free_term(r: LightRecord, j: u32, n: vec3<f32>) -> vec3<f32> {
    return r.irradiance * (cap_factor(j, dot(n, r.w), r.sin2_half_angle) * 1.0);
}

@compute @workgroup_size(64)
fn cs_irradiance(
    @builtin(workgroup_id) group: vec3<u32>,
    @builtin(num_workgroups) groups: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(subgroup_size) lanes: u32,
) {
    // No lane returns early: the broadcasts read other lanes.
    let listed_count = texel_header[0];
    let slot = texel_slot(group, groups, local);
    let index = texels[min(slot, max(listed_count, 1u) - 1u)];
    let size = textureDimensions(geometry_position);
    let xy = vec2<i32>(vec2<u32>(index % size.x, index / size.x));
    let pos = textureLoad(geometry_position, xy, 0);
    let n = textureLoad(geometry_normal, xy, 0).xyz;
    let in_use = slot < listed_count && pos.w != 0.0;
    let cone = texel_cone(pos.w);

    // Every listed normal is within the cone (axis, cos_cone). The axis is
    // the mean of lanes 0..7's normals (constant-lane broadcasts; on
    // lavapipe every reduction is a loop over the lanes, and any axis is
    // correct: the cone is widened to every lane in use). A lane not in
    // use still holds a listed texel's normal (its index is clamped).
    var axis_sum = subgroupBroadcast(n, 0u) + subgroupBroadcast(n, 1u) + subgroupBroadcast(n, 2u) + subgroupBroadcast(n, 3u);
    let upper = subgroupBroadcast(n, 4u) + subgroupBroadcast(n, 5u) + subgroupBroadcast(n, 6u) + subgroupBroadcast(n, 7u);
    axis_sum += select(vec3<f32>(0.0), upper, lanes >= 8u);
    let len = length(axis_sum);
    let axis = axis_sum / max(len, 1e-30);
    // 2 where no lane is in use.
    let widest = subgroupMin(select(2.0, dot(n, axis), in_use));
    let any_in_use = widest < 1.5;
    let cos_cone = select(-1.0, clamp(widest, -1.0, 1.0), len > 1e-6);
    let sin_cone = sqrt(max(1.0 - cos_cone * cos_cone, 0.0));
    // The cone around the facets' axis inside every lane's unoccluded cone
    // (room: its half-angle), the widest facet normal's angle to that axis,
    // and whether every lane's facet has the closed mesh's inside below.
    // A light inside the shared cone (with twice the lanes' margin, so that
    // each lane's own test frees it too) needs no visibility at any lane;
    // one whose cap lies at least 90° + the widest angle from the axis
    // (twice the margin) is visibility_is_zero at every lane.
    // Mostly every lane lies on lane 0's facet: its cone is the shared one,
    // without reductions or trigonometry.
    let one_facet = subgroupAll(!in_use || pos.w == subgroupBroadcast(pos.w, 0u));
    var facet_axis = subgroupBroadcast(cone.normal, 0u);
    var cos_room = subgroupBroadcast(cone.cos_half, 0u);
    var sin_room = subgroupBroadcast(cone.sin_half, 0u);
    var room_open = cos_room < 1.0;
    var all_inside = subgroupBroadcast(select(0u, 1u, cone.inside_below), 0u) != 0u;
    var sin_widest = 0.0;
    var cos_widest = 1.0;
    if (!one_facet) {
        let facet_sum = subgroupAdd(select(vec3<f32>(0.0), cone.normal, in_use));
        facet_axis = facet_sum / max(length(facet_sum), 1e-30);
        let facet_angle = acos(clamp(dot(facet_axis, cone.normal), -1.0, 1.0));
        let room = subgroupMin(select(2.0, acos(cone.cos_half) - facet_angle, in_use));
        all_inside = subgroupAll(cone.inside_below || !in_use);
        let widest_facet = subgroupMax(select(0.0, facet_angle, in_use));
        sin_widest = sin(widest_facet);
        cos_widest = cos(widest_facet);
        cos_room = cos(room);
        sin_room = sin(room);
        room_open = room > 0.0;
    }

    let count = min(light_count[0], params.light_count_max);
    // Lanes that classify lights at a time (ballot words are 32 bits).
    let step = min(lanes, 32u);
    // Two records per load need lanes 4..7.
    let pairs = lanes >= 8u;
    var e = vec3<f32>(0.0);
    // Lights are classified 32 at a time, then each class runs in its own
    // loop: a loop in a branch no lane takes still runs once, masked, so
    // there are few loops, each over many lights.
    var word = 0u;
    if (count > 0u) {
        loop {
            var needed_bits = 0u;
            var whole_bits = 0u;
            var free_bits = 0u;
            var chunk = 0u;
            loop {
                // Lane k classifies light word + chunk + k against the
                // cone: can any normal see part of its cap (n·ω > −sin α),
                // do all see all of it (n·ω ≥ sin α, or a point light)?
                let k = word + chunk + lane;
                var needed = false;
                var whole = false;
                var free = false;
                if (any_in_use && lane < step && k < count) {
                    let a = records[4u * k];
                    let cos_phi = dot(axis, a.xyz);
                    let sin_phi = sqrt(max(1.0 - cos_phi * cos_phi, 0.0));
                    let sin_alpha = sqrt(max(a.w, 0.0));
                    needed = cos_phi >= cos_cone || cos_phi * cos_cone + sin_phi * sin_cone > -sin_alpha - CULL_MARGIN;
                    // cos(90° + β + α) = −sin(β + α), while β + α < 90°.
                    let cos_alpha = sqrt(max(1.0 - a.w, 0.0));
                    let sin_sum = sin_widest * cos_alpha + cos_widest * sin_alpha;
                    let dark = SHADOWS && !RAY_TRACED && all_inside && cos_widest * cos_alpha > sin_widest * sin_alpha && dot(facet_axis, a.xyz) <= -sin_sum - 2.0 * CONE_COS_MARGIN;
                    needed = needed && !dark;
                    // cos(φ + θ) bounds n·ω from below while φ + θ < π.
                    whole = a.w <= 1e-12 || (cos_phi > 0.0 && cos_cone > 0.0 && cos_phi * cos_cone - sin_phi * sin_cone >= sin_alpha + CULL_MARGIN);
                    // visibility_is_one for every lane: the centre (shadow
                    // maps) or the whole cap (rays) inside the shared cone.
                    let s2 = select(0.0, a.w, RAY_TRACED);
                    let sin_a = sqrt(max(s2, 0.0));
                    let cos_a = sqrt(max(1.0 - s2, 0.0));
                    free = room_open && cos_room <= cos_a && dot(facet_axis, a.xyz) >= cos_room * cos_a + sin_room * sin_a + 2.0 * CONE_COS_MARGIN;
                }
                // Three ballots (each a loop over the lanes on lavapipe)
                // make the four classes below.
                needed_bits |= subgroupBallot(needed).x << chunk;
                whole_bits |= subgroupBallot(needed && whole).x << chunk;
                free_bits |= subgroupBallot(needed && free).x << chunk;
                chunk += step;
                continuing {
                    break if chunk >= 32u;
                }
            }
            // Whole and free ⊂ needed.
            var band_bits = needed_bits & ~(whole_bits | free_bits);
            var band_free_bits = free_bits & ~whole_bits;
            free_bits &= whole_bits;
            whole_bits &= ~free_bits;
            if (free_bits != 0u) {
                loop {
                    let p = pop_lights(&free_bits, word, pairs);
                    let mine = load_records(p.x, p.y, lane);
                    e += free_term(first_record(mine), n);
                    if (pairs) {
                        e += select(vec3<f32>(0.0), free_term(second_record(mine), n), p.z != 0u);
                    }
                    // The test at the end: a loop's test at the top runs the
                    // body once more with every lane masked off.
                    continuing {
                        break if free_bits == 0u;
                    }
                }
            }
            if (band_free_bits != 0u) {
                loop {
                    let p = pop_lights(&band_free_bits, word, pairs);
                    let mine = load_records(p.x, p.y, lane);
                    e += band_free_term(first_record(mine), p.x, n);
                    if (pairs) {
                        e += select(vec3<f32>(0.0), band_free_term(second_record(mine), p.y, n), p.z != 0u);
                    }
                    continuing {
                        break if band_free_bits == 0u;
                    }
                }
            }
            if (whole_bits != 0u) {
                loop {
                    let p = pop_lights(&whole_bits, word, pairs);
                    let mine = load_records(p.x, p.y, lane);
                    e += whole_term(first_record(mine), pos.xyz, n, cone);
                    if (pairs) {
                        e += select(vec3<f32>(0.0), whole_term(second_record(mine), pos.xyz, n, cone), p.z != 0u);
                    }
                    continuing {
                        break if whole_bits == 0u;
                    }
                }
            }
            if (band_bits != 0u) {
                loop {
                    let p = pop_lights(&band_bits, word, pairs);
                    let mine = load_records(p.x, p.y, lane);
                    e += light_term(first_record(mine), p.x, pos.xyz, n, cone);
                    if (pairs) {
                        e += select(vec3<f32>(0.0), light_term(second_record(mine), p.y, pos.xyz, n, cone), p.z != 0u);
                    }
                    continuing {
                        break if band_bits == 0u;
                    }
                }
            }
            word += 32u;
            continuing {
                break if word >= count;
            }
        }
    }
    if (slot < listed_count) {
        irradiance[index] = select(vec4<f32>(0.0), vec4<f32>(e + sky_term(n), 1.0), in_use);
    }
}
