// Pile rollouts (contract: `kernel::pile`; CPU twin: `cpu::pile`): a batch of push sequences
// rolled out on a pile's particles and costed by their Chamfer distance to the goal particles.
//
// One workgroup per sample, its particles in workgroup memory. The sweep moves each particle on
// its own, so a thread keeps the particles i ≡ lid (mod WG) through every push with no barrier;
// one barrier before the goal-to-pile term, which reads them all. The goal particles are read
// from storage by every workgroup (the same few KB: cache-resident on a GPU). Two reductions per
// sample.
//
// The learned model (`kernel::pile::learned_step`) adds, per push, a correction of the
// particles near the pusher from their neighbours after the sweep. The GPU layout: a thread
// scans the whole pile in workgroup memory for its near particles' neighbours (at most 1024
// reads from shared memory per particle, the cost of the Chamfer term's scan; a grid would
// need its own workgroup memory, which the pile's 8 KB already half fills), keeps the corrected
// positions in registers until every thread has read the pile, then writes them back. The
// network's weights are read from storage, the same addresses by every thread at once.

const WG: u32 = 64u;
const REDUCE_WG: u32 = 64u;
const MAX_PARTICLES: u32 = 1024u;
// `kernel::rollout::MIN_PUSH`: a push shorter than this has no direction.
const MIN_PUSH: f32 = 1e-6;
const BIG: f32 = 3.0e38;
// Particles per thread at most: MAX_PARTICLES / WG.
const PER_THREAD: u32 = 16u;
// `kernel::pile`'s learned model.
const NET_HIDDEN: u32 = 16u;
const NET_INPUTS: u32 = 8u;
const NET_RADIUS: f32 = 0.01;
const NET_MARGIN: f32 = 0.03;
const NET_SCALE: f32 = 20.0;
const NET_COUNT_SCALE: f32 = 16.0;
// Offsets of the tensors in `net`: l1.weight, l1.bias, l2.weight, l2.bias, l3.weight, l3.bias.
const W1: u32 = 0u;
const B1: u32 = 128u;
const W2: u32 = 144u;
const B2: u32 = 400u;
const W3: u32 = 416u;
const B3: u32 = 448u;

struct PileParams {
    n_particles: u32,
    n_goal: u32,
    horizon: u32,
    n_samples: u32,
    max_length: f32,
    half_width: f32,
    // Workgroups per row of the dispatch: sample = x + y · row_groups.
    row_groups: u32,
    // 0: the sweep; 1: the learned model.
    learned: u32,
}

@group(0) @binding(0) var<uniform> params: PileParams;
@group(0) @binding(1) var<storage, read> particles: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read> goal: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> actions: array<f32>;
@group(0) @binding(4) var<storage, read_write> costs: array<f32>;
@group(0) @binding(5) var<storage, read> net: array<f32>;

var<workgroup> pile: array<vec2<f32>, MAX_PARTICLES>;

fn squared(d: vec2<f32>) -> f32 {
    return d.x * d.x + d.y * d.y;
}

// One output of a dense layer: the `inputs` weights from `net[w]` times `x`, summed in order,
// plus the bias `net[b]`.
fn neuron(w: u32, b: u32, x: ptr<function, array<f32, 16>>, inputs: u32) -> f32 {
    var s = 0.0;
    for (var k = 0u; k < inputs; k++) {
        s += net[w + k] * (*x)[k];
    }
    return s + net[b];
}

// The learned model's correction for inputs `x` (`PileNet::forward`).
fn net_forward(x: array<f32, 8>) -> vec2<f32> {
    var input: array<f32, 16>;
    for (var k = 0u; k < NET_INPUTS; k++) {
        input[k] = x[k];
    }
    var h1: array<f32, 16>;
    for (var o = 0u; o < NET_HIDDEN; o++) {
        h1[o] = max(neuron(W1 + o * NET_INPUTS, B1 + o, &input, NET_INPUTS), 0.0);
    }
    var h2: array<f32, 16>;
    for (var o = 0u; o < NET_HIDDEN; o++) {
        h2[o] = max(neuron(W2 + o * NET_HIDDEN, B2 + o, &h1, NET_HIDDEN), 0.0);
    }
    return vec2<f32>(neuron(W3, B3, &h2, NET_HIDDEN), neuron(W3 + NET_HIDDEN, B3 + 1u, &h2, NET_HIDDEN));
}

fn is_near(u: f32, across: f32, l: f32, band: f32) -> bool {
    return u >= -(l + NET_MARGIN) && u <= NET_MARGIN && abs(across) <= band;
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
    let learned = params.learned == 1u;
    let band = params.half_width + NET_MARGIN;
    for (var t = 0u; t < params.horizon; t++) {
        let a = base + t * 4u;
        let start = vec2<f32>(actions[a], actions[a + 1u]);
        let d = vec2<f32>(actions[a + 2u], actions[a + 3u]) - start;
        let len = sqrt(squared(d));
        let pushes = len > MIN_PUSH;
        let dir = d / max(len, MIN_PUSH);
        let l = min(len, params.max_length);
        // This thread's particles in the push frame: u, across, along, swept.
        var frame: array<vec4<f32>, PER_THREAD>;
        if pushes {
            for (var i = lid; i < n; i += WG) {
                let r = pile[i] - start;
                let along = r.x * dir.x + r.y * dir.y;
                let across = r.x * dir.y - r.y * dir.x;
                let swept = abs(across) <= params.half_width && along >= 0.0 && along < l;
                if swept {
                    pile[i] = pile[i] + dir * (l - along);
                }
                if learned {
                    frame[i / WG] = vec4<f32>(select(along - l, 0.0, swept), across, along, select(0.0, 1.0, swept));
                }
            }
        }
        // Uniform: `learned` comes from the uniform buffer, so every thread reaches the barriers.
        if learned {
            // Every thread's sweep is done before any thread reads its neighbours.
            workgroupBarrier();
            var moved: array<vec2<f32>, PER_THREAD>;
            let right = vec2<f32>(dir.y, -dir.x);
            let r2 = NET_RADIUS * NET_RADIUS;
            for (var i = lid; i < n; i += WG) {
                let q = pile[i];
                moved[i / WG] = q;
                let f = frame[i / WG];
                if !pushes || !is_near(f.x, f.y, l, band) {
                    continue;
                }
                var count = 0.0;
                var su = 0.0;
                var sv = 0.0;
                for (var j = 0u; j < n; j++) {
                    let v = pile[j] - q;
                    if j != i && v.x * v.x + v.y * v.y < r2 {
                        count += 1.0;
                        su += v.x * dir.x + v.y * dir.y;
                        sv += v.x * dir.y - v.y * dir.x;
                    }
                }
                let k = max(count, 1.0);
                let x = array<f32, 8>(
                    f.x * NET_SCALE,
                    f.y * NET_SCALE,
                    f.z * NET_SCALE,
                    l * NET_SCALE,
                    f.w,
                    count / NET_COUNT_SCALE,
                    su / k * NET_SCALE,
                    sv / k * NET_SCALE,
                );
                let c = net_forward(x);
                moved[i / WG] = q + (dir * c.x + right * c.y) / NET_SCALE;
            }
            // Every thread has read the pile before any thread moves its particles.
            workgroupBarrier();
            for (var i = lid; i < n; i += WG) {
                pile[i] = moved[i / WG];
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
