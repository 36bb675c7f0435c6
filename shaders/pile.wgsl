// Pile rollouts (contract: `kernel::pile`; CPU twin: `cpu::pile`): a batch of push sequences
// rolled out on a pile's particles and costed by their Chamfer distance to the goal particles.
//
// One workgroup per sample, its particles in workgroup memory. The sweep moves each particle on
// its own, so a thread keeps the particles i ≡ lid (mod WG) through every push with no barrier;
// one barrier before the goal-to-pile term, which reads them all. The goal particles are read
// from storage by every workgroup (the same few KB: cache-resident on a GPU). Two reductions per
// sample.

const WG: u32 = 64u;
const REDUCE_WG: u32 = 64u;
const MAX_PARTICLES: u32 = 1024u;
// `kernel::rollout::MIN_PUSH`: a push shorter than this has no direction.
const MIN_PUSH: f32 = 1e-6;
const BIG: f32 = 3.0e38;

struct PileParams {
    n_particles: u32,
    n_goal: u32,
    horizon: u32,
    n_samples: u32,
    max_length: f32,
    half_width: f32,
    // Workgroups per row of the dispatch: sample = x + y · row_groups.
    row_groups: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> params: PileParams;
@group(0) @binding(1) var<storage, read> particles: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read> goal: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> actions: array<f32>;
@group(0) @binding(4) var<storage, read_write> costs: array<f32>;

var<workgroup> pile: array<vec2<f32>, MAX_PARTICLES>;

fn squared(d: vec2<f32>) -> f32 {
    return d.x * d.x + d.y * d.y;
}

@compute @workgroup_size(64)
fn pile_rollout(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let sample = wid.x + wid.y * params.row_groups;
    // Uniform over the workgroup: the whole group leaves, so no barrier below is half reached.
    if sample >= params.n_samples {
        return;
    }
    let n = params.n_particles;
    let g = params.n_goal;
    for (var i = lid; i < n; i += WG) {
        pile[i] = particles[i];
    }
    let base = sample * params.horizon * 4u;
    for (var t = 0u; t < params.horizon; t++) {
        let a = base + t * 4u;
        let start = vec2<f32>(actions[a], actions[a + 1u]);
        let d = vec2<f32>(actions[a + 2u], actions[a + 3u]) - start;
        let len = sqrt(squared(d));
        if len > MIN_PUSH {
            let dir = d / len;
            let l = min(len, params.max_length);
            for (var i = lid; i < n; i += WG) {
                let r = pile[i] - start;
                let along = r.x * dir.x + r.y * dir.y;
                let across = r.x * dir.y - r.y * dir.x;
                if abs(across) <= params.half_width && along >= 0.0 && along < l {
                    pile[i] = pile[i] + dir * (l - along);
                }
            }
        }
    }
    var forward = 0.0;
    for (var i = lid; i < n; i += WG) {
        var m = BIG;
        for (var j = 0u; j < g; j++) {
            m = min(m, squared(pile[i] - goal[j]));
        }
        forward += m;
    }
    // Every thread's particles are in place before any thread reads them all.
    workgroupBarrier();
    var backward = 0.0;
    for (var j = lid; j < g; j += WG) {
        let q = goal[j];
        var m = BIG;
        for (var i = 0u; i < n; i++) {
            m = min(m, squared(pile[i] - q));
        }
        backward += m;
    }
    let f = reduce_sum(lid, forward);
    let b = reduce_sum(lid, backward);
    if lid == 0u {
        costs[sample] = f / f32(n) + b / f32(g);
    }
}
