// A whole sampling-MPC solve on the device (SPEC §5). Contract: `src/kernel/mpc.rs`; CPU twin:
// `src/cpu/mpc.rs` (the contract's host loop around the CPU rollouts).
//
// The host records, per iteration, `mpc_sample` (a thread per sample: its SplitMix64 stream,
// the AR(1) noise, the clamped sequence), the rollout kernel of `rollout.wgsl` over the batch,
// and `mpc_update` (one workgroup: the batch's best cost, the best sequence so far, the MPPI or
// best-sample update of the current sequence, the history); all in one pass and one submission.
// The iteration index lives on the device (`result[0]`), so the recorded dispatches are the
// same every iteration.
//
// 64-bit stream arithmetic is emulated on (lo, hi) u32 pairs. Normals are float32 Box–Muller
// of the same bits the host turns into float64 ones.

// Host mirror: `gpu::layout::MpcParams`.
struct MpcParams {
    samples: u32,
    // Numbers per sequence (horizon × action_dim).
    per: u32,
    action_dim: u32,
    iterations: u32,
    smoothing: f32,
    // √(1 − β²), computed by the host as the contract does.
    fresh: f32,
    // 1: MPPI, 0: the best sample.
    mppi: u32,
    temperature: f32,
}

const WG: u32 = 256u;
// The workgroup reductions (`reduce.wgsl`) over `mpc_update`'s WG threads.
const REDUCE_WG: u32 = WG;
// `kernel::mpc::MAX_ACTION_DIM`.
const MAX_ACTION_DIM: u32 = 8u;
const F32_MAX: f32 = 3.4028235e38;
const MIN_POSITIVE: f32 = 1.1754944e-38;
const TAU: f32 = 6.2831855;

@group(0) @binding(0) var<uniform> params: MpcParams;
// lower (action_dim) | upper (action_dim) | noise (action_dim) | per-iteration scale (iterations).
@group(0) @binding(1) var<storage, read> consts: array<f32>;
// Per (iteration, sample) the stream's initial SplitMix64 state (seed ^ the generator's
// constant, as `Rng::new`), (lo, hi).
@group(0) @binding(2) var<storage, read> seeds: array<vec2<u32>>;
// The current sequence.
@group(0) @binding(3) var<storage, read_write> nominal: array<f32>;
// The batch, samples × per.
@group(0) @binding(4) var<storage, read_write> batch: array<f32>;
// The batch's costs (written by the rollout kernel).
@group(0) @binding(5) var<storage, read> costs: array<f32>;
// [0]: the iteration (bits of a u32), [1]: the best cost so far, [2, 2 + iterations): the
// history, then the best sequence (per).
@group(0) @binding(6) var<storage, read_write> result: array<f32>;
// MPPI weights, one per sample.
@group(0) @binding(7) var<storage, read_write> weights: array<f32>;

// --- 64-bit arithmetic on (lo, hi) ---

fn add64(a: vec2<u32>, b: vec2<u32>) -> vec2<u32> {
    let lo = a.x + b.x;
    return vec2<u32>(lo, a.y + b.y + select(0u, 1u, lo < a.x));
}

// The full 64-bit product of two u32.
fn mul32(a: u32, b: u32) -> vec2<u32> {
    let a0 = a & 0xffffu;
    let a1 = a >> 16u;
    let b0 = b & 0xffffu;
    let b1 = b >> 16u;
    let p00 = a0 * b0;
    let p01 = a0 * b1;
    let p10 = a1 * b0;
    let p11 = a1 * b1;
    let mid = (p00 >> 16u) + (p01 & 0xffffu) + (p10 & 0xffffu);
    let lo = (p00 & 0xffffu) | (mid << 16u);
    let hi = p11 + (p01 >> 16u) + (p10 >> 16u) + (mid >> 16u);
    return vec2<u32>(lo, hi);
}

// The low 64 bits of a × b.
fn mul64(a: vec2<u32>, b: vec2<u32>) -> vec2<u32> {
    let p = mul32(a.x, b.x);
    return vec2<u32>(p.x, p.y + a.x * b.y + a.y * b.x);
}

// a >> s for 0 < s < 32.
fn shr64(a: vec2<u32>, s: u32) -> vec2<u32> {
    return vec2<u32>((a.x >> s) | (a.y << (32u - s)), a.y >> s);
}

// --- SplitMix64, as `crate::rng::Rng` ---

struct Stream {
    state: vec2<u32>,
    cached: f32,
    has_cached: bool,
}

fn next_u64(s: ptr<function, Stream>) -> vec2<u32> {
    (*s).state = add64((*s).state, vec2<u32>(0x7F4A7C15u, 0x9E3779B9u));
    var z = (*s).state;
    z = mul64(z ^ shr64(z, 30u), vec2<u32>(0x1CE4E5B9u, 0xBF58476Du));
    z = mul64(z ^ shr64(z, 27u), vec2<u32>(0x133111EBu, 0x94D049BBu));
    return z ^ shr64(z, 31u);
}

// (bits >> 11) as a float: the 53 high bits of a 64-bit draw.
fn high53(z: vec2<u32>) -> f32 {
    let x = shr64(z, 11u);
    return f32(x.y) * 4294967296.0 + f32(x.x);
}

fn normal(s: ptr<function, Stream>) -> f32 {
    if (*s).has_cached {
        (*s).has_cached = false;
        return (*s).cached;
    }
    // 2⁻⁵³.
    let unit = 1.1102230246251565e-16;
    let u = (high53(next_u64(s)) + 0.5) * unit;
    let v = high53(next_u64(s)) * unit;
    let r = sqrt(-2.0 * log(u));
    let a = TAU * v;
    (*s).cached = r * sin(a);
    (*s).has_cached = true;
    return r * cos(a);
}

@compute @workgroup_size(64)
fn mpc_sample(@builtin(global_invocation_id) gid: vec3<u32>) {
    let m = gid.x;
    if m >= params.samples {
        return;
    }
    let it = bitcast<u32>(result[0]);
    let per = params.per;
    let a = params.action_dim;
    if m == 0u {
        for (var j = 0u; j < per; j++) {
            batch[j] = nominal[j];
        }
        return;
    }
    let scale = consts[3u * a + it];
    var s: Stream;
    s.state = seeds[it * params.samples + m];
    s.has_cached = false;
    var eps: array<f32, MAX_ACTION_DIM>;
    let steps = per / a;
    for (var t = 0u; t < steps; t++) {
        for (var d = 0u; d < a; d++) {
            let n = normal(&s);
            var e = n;
            if t > 0u {
                e = params.smoothing * eps[d] + params.fresh * n;
            }
            eps[d] = e;
            let v = nominal[t * a + d] + scale * consts[2u * a + d] * e;
            batch[m * per + t * a + d] = clamp(v, consts[d], consts[a + d]);
        }
    }
}

fn is_finite(c: f32) -> bool {
    return abs(c) <= F32_MAX;
}

// An index no sample has: the batch had no finite cost.
const NONE: u32 = 0xffffffffu;

@compute @workgroup_size(256)
fn mpc_update(@builtin(local_invocation_index) lid: u32) {
    let n = params.samples;
    let per = params.per;
    let a = params.action_dim;
    let it = bitcast<u32>(result[0]);
    // The finite costs' range and the lowest one (first on ties), which is the range's low end.
    var hi = -F32_MAX;
    var best = F32_MAX;
    var index = NONE;
    for (var m = lid; m < n; m += WG) {
        let c = costs[m];
        if is_finite(c) {
            hi = max(hi, c);
            if index == NONE || c < best {
                best = c;
                index = m;
            }
        }
    }
    let first_best = reduce_argmin(lid, best, index);
    let batch_hi = reduce_max(lid, hi);
    let batch_best = first_best.value;
    let best_index = first_best.index;
    let finite = best_index != NONE;
    // MPPI weights and their sum (computed whatever the rule, so the barriers stay in uniform
    // control flow).
    let range = max(batch_hi - batch_best, MIN_POSITIVE);
    var total = 0.0;
    for (var m = lid; m < n; m += WG) {
        let c = costs[m];
        var w = 0.0;
        if is_finite(c) {
            w = exp(-((c - batch_best) / range) / params.temperature);
        }
        weights[m] = w;
        total += w;
    }
    // Every thread reads every sample's weight below.
    storageBarrier();
    let sum = reduce_sum(lid, total);
    // The best sequence so far (`result[1]` is F32_MAX until a finite cost is seen).
    let improved = finite && batch_best < result[1];
    let best_at = 2u + params.iterations;
    for (var j = lid; j < per; j += WG) {
        if improved {
            result[best_at + j] = batch[best_index * per + j];
        }
        // The update of the current sequence; consecutive threads on consecutive numbers, so
        // every sample's row is read coalesced.
        if finite && params.mppi == 1u {
            var acc = 0.0;
            for (var m = 0u; m < n; m++) {
                acc += weights[m] * batch[m * per + j];
            }
            let d = j % a;
            if sum > 0.0 {
                nominal[j] = clamp(acc / sum, consts[d], consts[a + d]);
            }
        } else if finite {
            nominal[j] = batch[best_index * per + j];
        }
    }
    storageBarrier();
    workgroupBarrier();
    if lid == 0u {
        if improved {
            result[1] = batch_best;
        }
        result[2u + it] = result[1];
        result[0] = bitcast<f32>(it + 1u);
    }
}
