// Batched MPC rollouts and their task costs (SPEC §5). CPU twin: `src/cpu/rollout.rs`.
//
// `rollout`: one workgroup per action sequence (sample); `rollout_per_thread`: one thread per
// sample, for CPU adapters (see there), the analytic models only (the learned push model always
// runs a workgroup per sample, a thread per keypoint). The object's state is a planar pose (t, yaw)
// about the pivot, applied to the keypoints at the start of the plan. Each step applies the
// sample's action: pick-and-place sets the pose to the target; a push needs the contact, the
// keypoint in the pusher's band least far along the push (lowest index on ties; one behind the
// start means the pusher lands on the object and nothing moves), which the threads find over
// their keypoints and a tree reduction combines; every thread then advances the same pose by
// the push's translation and turn (see `plan::dynamics::Push`). At the horizon
// the threads project their keypoints into the reference camera and a second reduction sums
// the confidence-weighted squared pixel distances; thread 0 writes the sample's cost.

const WG: u32 = 64u;
// The workgroup reductions (`reduce.wgsl`) over a workgroup of WG threads.
const REDUCE_WG: u32 = WG;
const MODEL_PICK_PLACE: u32 = 0u;
const MODEL_PUSH: u32 = 1u;
const MODEL_LEARNED: u32 = 2u;
// The learned push model, `kernel::push_net`: its constants and the offsets of its tensors in
// `net` (`push_net::offsets`, checked by a test).
const NET_HIDDEN: u32 = 16u;
const NET_STEPS: u32 = 2u;
const NET_RADIUS: f32 = 0.04;
const NET_POSITION_SCALE: f32 = 10.0;
const NET_LENGTH_SCALE: f32 = 5.0;
const NET_ENC1_W: u32 = 0u;
const NET_ENC1_B: u32 = 96u;
const NET_ENC2_W: u32 = 112u;
const NET_ENC2_B: u32 = 368u;
const NET_MSG_A: u32 = 384u;
const NET_MSG_B: u32 = 640u;
const NET_MSG_C: u32 = 672u;
const NET_UPD_W: u32 = 688u;
const NET_UPD_B: u32 = 1200u;
const NET_DEC1_W: u32 = 1216u;
const NET_DEC1_B: u32 = 1472u;
const NET_DEC2_W: u32 = 1488u;
const NET_DEC2_B: u32 = 1520u;
// Weights per ensemble member (`push_net::WEIGHT_COUNT`): member k's tensors start at k times it.
const NET_WEIGHTS: u32 = 1522u;
// `push_net::MAX_MEMBERS`.
const MAX_MEMBERS: u32 = 8u;
// `kernel::rollout::BEHIND_PENALTY`, `kernel::rollout::MIN_PUSH`.
const BEHIND_PENALTY: f32 = 1e8;
const MIN_PUSH: f32 = 1e-6;
// `kernel::rollout::MIN_GYRATION`.
const MIN_GYRATION: f32 = 1e-6;
const INF: f32 = 3.4e38;

// Host mirror: `gpu::layout::RolloutParams`.
struct RolloutParams {
    n_points: u32,
    n_samples: u32,
    horizon: u32,
    action_dim: u32,
    model: u32,
    // Workgroups per dispatch row.
    row_groups: u32,
    max_length: f32,
    half_width: f32,
    // Squared radius of gyration of the keypoints about the pivot (`kernel::rollout::gyration`).
    gyration: f32,
    // The learned model's ensemble members (1 otherwise), and the weight of their disagreement in
    // the cost (`kernel::rollout::ensemble_cost`).
    members: u32,
    disagreement: f32,
    // 1: the learned model's displacements start from where the analytic push (pusher
    // `half_width`) puts the keypoints, a correction to the rule; 2: the same, but a push the
    // rule says misses the object, or meets it less than `clearance` ahead of its start, moves
    // nothing (`kernel::rollout::RuleBase::contact_clearance`); 0: from where they are.
    on_rule: u32,
    clearance: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    // xyz; w = 1 / Σ weights.
    pivot: vec4<f32>,
    camera: Camera,
}

@group(0) @binding(0) var<uniform> params: RolloutParams;
// xyz at the start of the plan, w = the keypoint's confidence.
@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> targets: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> actions: array<f32>;
@group(0) @binding(4) var<storage, read_write> costs: array<f32>;
// The learned push model's weights (`kernel::push_net` layout, an ensemble's members one after
// another); 4 unused floats otherwise.
@group(0) @binding(5) var<storage, read> net: array<f32>;

// The learned model's per-keypoint states: hidden vectors after A (a_j), push-frame positions.
var<workgroup> net_a: array<f32, 1024>;
var<workgroup> net_p: array<vec2<f32>, WG>;

struct Pose {
    t: vec2<f32>,
    yaw: f32,
}

// `sc` = (sin, cos) of the pose's yaw, computed once per step.
fn apply(pose: Pose, sc: vec2<f32>, x: vec3<f32>) -> vec3<f32> {
    let s = sc.x;
    let c = sc.y;
    let d = x - params.pivot.xyz;
    return vec3<f32>(
        c * d.x - s * d.y + params.pivot.x + pose.t.x,
        s * d.x + c * d.y + params.pivot.y + pose.t.y,
        x.z,
    );
}

// Offset of x across the push line (positive to its right).
fn across(x: vec2<f32>, start: vec2<f32>, dir: vec2<f32>) -> f32 {
    let r = x - start;
    return r.x * dir.y - r.y * dir.x;
}

// How far along the push the pusher meets x (negative behind the start); INF outside the band.
fn sweep(x: vec3<f32>, start: vec2<f32>, dir: vec2<f32>) -> f32 {
    let r = x.xy - start;
    let along = r.x * dir.x + r.y * dir.y;
    let across = r.x * dir.y - r.y * dir.x;
    if abs(across) <= params.half_width {
        return along;
    }
    return INF;
}

// One learned push from `pose` (`kernel::rollout::learned_step`) by the ensemble member whose
// weights start at `net[w]`: thread `lid` carries keypoint `lid` (the learned model takes at most
// WG keypoints) through the graph network in the push's frame, then four sum-reductions give the
// 2D Procrustes fit of the displaced keypoints. With `on_rule` the displacements start from the
// analytic push's keypoints (its contact found by one more reduction); `on_rule` 2 leaves the
// pose where the rule's pusher misses the object or meets it within `clearance` of the start.
fn learned_push(pose: Pose, lid: u32, start: vec2<f32>, dir: vec2<f32>, len: f32, w0: u32) -> Pose {
    let n = params.n_points;
    let live = lid < n;
    let left = vec2<f32>(-dir.y, dir.x);
    let sc = vec2<f32>(sin(pose.yaw), cos(pose.yaw));
    var q = vec2<f32>(0.0);
    var z = 0.0;
    if live {
        let x = apply(pose, sc, points[lid].xyz);
        q = x.xy;
        z = x.z;
    }
    let r = q - start;
    let p = vec2<f32>(dot(r, dir), dot(r, left)) * NET_POSITION_SCALE;
    var w = 0.0;
    if live {
        w = 1.0;
    }
    let count_all = f32(n);
    let c = vec2<f32>(reduce_sum(lid, p.x * w), reduce_sum(lid, p.y * w)) / count_all;
    var input = array<f32, 6>(
        p.x, p.y, z * NET_POSITION_SCALE, min(len, params.max_length) * NET_LENGTH_SCALE, p.x - c.x, p.y - c.y,
    );
    var h: array<f32, 16>;
    var t: array<f32, 16>;
    var m: array<f32, 16>;
    for (var o = 0u; o < NET_HIDDEN; o++) {
        var s = 0.0;
        for (var k = 0u; k < 6u; k++) {
            s += net[w0 + NET_ENC1_W + o * 6u + k] * input[k];
        }
        t[o] = max(s + net[w0 + NET_ENC1_B + o], 0.0);
    }
    for (var o = 0u; o < NET_HIDDEN; o++) {
        var s = 0.0;
        for (var k = 0u; k < NET_HIDDEN; k++) {
            s += net[w0 + NET_ENC2_W + o * NET_HIDDEN + k] * t[k];
        }
        h[o] = max(s + net[w0 + NET_ENC2_B + o], 0.0);
    }
    let r2 = (NET_RADIUS * NET_POSITION_SCALE) * (NET_RADIUS * NET_POSITION_SCALE);
    // The message σ(a_j + B (p_j − p_i) + c) as σ(a′_j − b_i): b = B p, a′ = (A h + c) + b, so
    // an edge reads one neighbour's a′ and no weights (`PushNet::forward` computes the same).
    var bp: array<f32, 16>;
    for (var o = 0u; o < NET_HIDDEN; o++) {
        bp[o] = net[w0 + NET_MSG_B + 2u * o] * p.x + net[w0 + NET_MSG_B + 2u * o + 1u] * p.y;
    }
    for (var step = 0u; step < NET_STEPS; step++) {
        if live {
            for (var o = 0u; o < NET_HIDDEN; o++) {
                var s = 0.0;
                for (var k = 0u; k < NET_HIDDEN; k++) {
                    s += net[w0 + NET_MSG_A + o * NET_HIDDEN + k] * h[k];
                }
                net_a[lid * NET_HIDDEN + o] = (s + net[w0 + NET_MSG_C + o]) + bp[o];
            }
            net_p[lid] = p;
        }
        workgroupBarrier();
        var count = 0u;
        for (var o = 0u; o < NET_HIDDEN; o++) {
            m[o] = 0.0;
        }
        if live {
            for (var j = 0u; j < n; j++) {
                let d = net_p[j] - p;
                if j != lid && dot(d, d) < r2 {
                    for (var o = 0u; o < NET_HIDDEN; o++) {
                        m[o] += max(net_a[j * NET_HIDDEN + o] - bp[o], 0.0);
                    }
                    count++;
                }
            }
        }
        let inv = 1.0 / f32(max(count, 1u));
        for (var o = 0u; o < NET_HIDDEN; o++) {
            var s = 0.0;
            for (var k = 0u; k < NET_HIDDEN; k++) {
                s += net[w0 + NET_UPD_W + o * 2u * NET_HIDDEN + k] * h[k];
            }
            for (var k = 0u; k < NET_HIDDEN; k++) {
                s += net[w0 + NET_UPD_W + o * 2u * NET_HIDDEN + NET_HIDDEN + k] * (m[k] * inv);
            }
            t[o] = max(s + net[w0 + NET_UPD_B + o], 0.0);
        }
        for (var o = 0u; o < NET_HIDDEN; o++) {
            h[o] += t[o];
        }
        // Every thread has read its neighbours before the next step overwrites them.
        workgroupBarrier();
    }
    for (var o = 0u; o < NET_HIDDEN; o++) {
        var s = 0.0;
        for (var k = 0u; k < NET_HIDDEN; k++) {
            s += net[w0 + NET_DEC1_W + o * NET_HIDDEN + k] * h[k];
        }
        t[o] = max(s + net[w0 + NET_DEC1_B + o], 0.0);
    }
    var dx = 0.0;
    var dy = 0.0;
    for (var k = 0u; k < NET_HIDDEN; k++) {
        dx += net[w0 + NET_DEC2_W + k] * t[k];
        dy += net[w0 + NET_DEC2_W + NET_HIDDEN + k] * t[k];
    }
    let disp = vec2<f32>(dx + net[w0 + NET_DEC2_B], dy + net[w0 + NET_DEC2_B + 1u]) / NET_POSITION_SCALE;
    var base = q;
    var misses = false;
    // Uniform: every thread reads the same parameter, so the reduction's barriers are reached by all.
    if params.on_rule != 0u {
        let ruled = pushed_by_group(pose, sc, start, dir, len, lid);
        misses = !ruled.moves || ruled.contact < params.clearance;
        if live {
            base = apply(ruled.pose, vec2<f32>(sin(ruled.pose.yaw), cos(ruled.pose.yaw)), points[lid].xyz).xy;
        }
    }
    let moved = base + dir * disp.x + left * disp.y;
    let cq = vec2<f32>(reduce_sum(lid, q.x * w), reduce_sum(lid, q.y * w)) / count_all;
    let cm = vec2<f32>(reduce_sum(lid, moved.x * w), reduce_sum(lid, moved.y * w)) / count_all;
    let u = q - cq;
    let v = moved - cm;
    let cross = reduce_sum(lid, (u.x * v.y - u.y * v.x) * w);
    let along = reduce_sum(lid, (u.x * v.x + u.y * v.y) * w);
    let theta = atan2(cross, along);
    let rot = vec2<f32>(cos(theta), sin(theta));
    let a = params.pivot.xy + pose.t - cq;
    let t_new = vec2<f32>(rot.x * a.x - rot.y * a.y, rot.y * a.x + rot.x * a.y) + cm - params.pivot.xy;
    // Chosen after every reduction, so that all threads reach each of them.
    var out = Pose(t_new, pose.yaw + theta);
    if params.on_rule == 2u && misses {
        out = pose;
    }
    return out;
}

// A push action at `a`: its start, unit direction and length (uncapped); a push of length at
// most MIN_PUSH has no direction (zero) and moves nothing (`kernel::rollout::push_geometry`).
struct PushAction {
    start: vec2<f32>,
    dir: vec2<f32>,
    len: f32,
}

fn push_action(a: u32) -> PushAction {
    let start = vec2<f32>(actions[a], actions[a + 1u]);
    let d = vec2<f32>(actions[a + 2u], actions[a + 3u]) - start;
    let len = length(d);
    return PushAction(start, select(vec2<f32>(0.0), d / len, len > MIN_PUSH), len);
}

// The pose a pick-and-place action at `a` sets.
fn place(a: u32) -> Pose {
    return Pose(vec2<f32>(actions[a] - params.pivot.x, actions[a + 1u] - params.pivot.y), actions[a + 2u]);
}

// The pose after the analytic push and whether the pusher moves the object
// (`kernel::rollout::push_moves`).
struct Ruled {
    pose: Pose,
    moves: bool,
    // How far along the push the contact lies (with `moves`).
    contact: f32,
}

// The pose after a push of `len` (> MIN_PUSH) along `dir` from `start` whose contact candidate
// is keypoint `index` (`kernel::rollout::push_step`).
fn pushed(pose: Pose, sc: vec2<f32>, start: vec2<f32>, dir: vec2<f32>, len: f32, index: u32) -> Ruled {
    let hit = apply(pose, sc, points[index].xyz);
    let along = sweep(hit, start, dir);
    let advance = min(len, params.max_length) - along;
    // A contact behind the start: the pusher is lowered onto (or behind) the object.
    if along < 0.0 || !(advance > 0.0) {
        return Ruled(pose, false, along);
    }
    let centre = params.pivot.xy + pose.t;
    let b = across(hit.xy, start, dir) - across(centre, start, dir);
    let rho2 = max(params.gyration, MIN_GYRATION);
    let denom = rho2 + b * b;
    return Ruled(Pose(pose.t + dir * (advance * rho2 / denom), pose.yaw + advance * b / denom), true, along);
}

// `pushed` with the contact searched by the whole workgroup (thread `lid` takes keypoints lid,
// lid + WG, ...; one reduction). Every thread of the group must call it: it has barriers.
fn pushed_by_group(pose: Pose, sc: vec2<f32>, start: vec2<f32>, dir: vec2<f32>, len: f32, lid: u32) -> Ruled {
    let mine = nearest_swept(pose, sc, start, dir, lid, WG);
    return pushed(pose, sc, start, dir, len, reduce_argmin(lid, mine.along, mine.index).index);
}

// The keypoint in the band least far along the push among k = first, first + stride, ... (the lowest
// index on ties); `along` is INF when none is swept.
struct Contact {
    along: f32,
    index: u32,
}

fn nearest_swept(pose: Pose, sc: vec2<f32>, start: vec2<f32>, dir: vec2<f32>, first: u32, stride: u32) -> Contact {
    var best = Contact(INF, 0u);
    for (var k = first; k < params.n_points; k += stride) {
        let a = sweep(apply(pose, sc, points[k].xyz), start, dir);
        if a < best.along {
            best = Contact(a, k);
        }
    }
    return best;
}

// Σ of the weighted squared pixel distances of keypoints first, first + stride, ... at `pose`.
fn cost_sum(pose: Pose, first: u32, stride: u32) -> f32 {
    let sc = vec2<f32>(sin(pose.yaw), cos(pose.yaw));
    var sum = 0.0;
    for (var k = first; k < params.n_points; k += stride) {
        sum += keypoint_cost(pose, sc, k);
    }
    return sum;
}

// Σ of the weighted ensemble costs (`kernel::rollout::ensemble_cost`) of keypoints first,
// first + stride, ... at the members' poses: the squared distance of the members' mean pixel
// from the goal plus `disagreement` times the members' mean squared distance from that mean.
fn ensemble_cost_sum(poses: array<Pose, MAX_MEMBERS>, first: u32, stride: u32) -> f32 {
    let members = params.members;
    var sc: array<vec2<f32>, MAX_MEMBERS>;
    for (var k = 0u; k < members; k++) {
        sc[k] = vec2<f32>(sin(poses[k].yaw), cos(poses[k].yaw));
    }
    var sum = 0.0;
    var px: array<vec2<f32>, MAX_MEMBERS>;
    for (var i = first; i < params.n_points; i += stride) {
        let p = points[i];
        var seen = true;
        var mean = vec2<f32>(0.0);
        for (var k = 0u; k < members; k++) {
            let c = to_camera(params.camera, apply(poses[k], sc[k], p.xyz));
            seen = seen && c.z > MIN_DEPTH;
            px[k] = to_pixel(params.camera, c);
            mean += px[k];
        }
        var d2 = BEHIND_PENALTY;
        if seen {
            mean = mean / f32(members);
            var spread = 0.0;
            for (var k = 0u; k < members; k++) {
                let e = px[k] - mean;
                spread += dot(e, e);
            }
            let e = mean - targets[i];
            d2 = dot(e, e) + params.disagreement * (spread / f32(members));
        }
        sum += p.w * d2;
    }
    return sum;
}

// Keypoint k's weighted squared pixel distance at `pose`.
fn keypoint_cost(pose: Pose, sc: vec2<f32>, k: u32) -> f32 {
    let p = points[k];
    let c = to_camera(params.camera, apply(pose, sc, p.xyz));
    var d2 = BEHIND_PENALTY;
    if c.z > MIN_DEPTH {
        let e = to_pixel(params.camera, c) - targets[k];
        d2 = dot(e, e);
    }
    return p.w * d2;
}

// A workgroup per sample, the keypoints spread over its threads (hardware GPUs).
@compute @workgroup_size(64)
fn rollout(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let m = wid.y * params.row_groups + wid.x;
    // Uniform per workgroup: the whole group returns together, before any barrier.
    if m >= params.n_samples {
        return;
    }
    // This thread's share of the sample's cost (uniform branches: every thread reads the same
    // model and actions, so the reductions' barriers are reached by all).
    var mine_cost = 0.0;
    if params.model == MODEL_LEARNED {
        // Every member rolls the sample out; the cost weighs their mean and spread.
        var poses: array<Pose, MAX_MEMBERS>;
        for (var k = 0u; k < params.members; k++) {
            var pose = Pose(vec2<f32>(0.0), 0.0);
            for (var step = 0u; step < params.horizon; step++) {
                let p = push_action((m * params.horizon + step) * params.action_dim);
                if p.len > MIN_PUSH {
                    pose = learned_push(pose, lid, p.start, p.dir, p.len, k * NET_WEIGHTS);
                }
            }
            poses[k] = pose;
        }
        mine_cost = ensemble_cost_sum(poses, lid, WG);
    } else {
        var pose = Pose(vec2<f32>(0.0), 0.0);
        for (var step = 0u; step < params.horizon; step++) {
            let a = (m * params.horizon + step) * params.action_dim;
            if params.model == MODEL_PICK_PLACE {
                pose = place(a);
            } else {
                let p = push_action(a);
                if p.len > MIN_PUSH {
                    pose = pushed_by_group(pose, vec2<f32>(sin(pose.yaw), cos(pose.yaw)), p.start, p.dir, p.len, lid).pose;
                }
            }
        }
        mine_cost = cost_sum(pose, lid, WG);
    }
    let sum = reduce_sum(lid, mine_cost);
    if lid == 0u {
        costs[m] = sum * params.pivot.w;
    }
}

// A thread per sample, no barriers (CPU adapters, where a workgroup's barriers are expensive
// and its threads are SIMD lanes anyway), for the analytic models only. The same steps and
// cost as `rollout`, but one thread walks every keypoint: the contact search and the cost sum
// run serially in keypoint order instead of by tree reductions, so the float32 sums can differ
// from `rollout`'s in the last bits (the parity tests hold both to the CPU twin). `row_groups`
// counts workgroups.
@compute @workgroup_size(64)
fn rollout_per_thread(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let m = (wid.y * params.row_groups + wid.x) * WG + lid;
    if m >= params.n_samples {
        return;
    }
    var pose = Pose(vec2<f32>(0.0), 0.0);
    for (var step = 0u; step < params.horizon; step++) {
        let a = (m * params.horizon + step) * params.action_dim;
        if params.model == MODEL_PICK_PLACE {
            pose = place(a);
        } else {
            let p = push_action(a);
            if p.len > MIN_PUSH {
                let sc = vec2<f32>(sin(pose.yaw), cos(pose.yaw));
                pose = pushed(pose, sc, p.start, p.dir, p.len, nearest_swept(pose, sc, p.start, p.dir, 0u, 1u).index).pose;
            }
        }
    }
    costs[m] = cost_sum(pose, 0u, 1u) * params.pivot.w;
}
