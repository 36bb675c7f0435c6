// Farthest point sampling (SPEC §4) in one submission, two ways. CPU twin: `src/cpu/fps.rs`.
//
// `fps` (one workgroup: what a CPU adapter runs fastest) keeps the loop over picks inside the
// kernel, at most `per_dispatch` picks a dispatch, resuming from `state` (after `fps_init`);
// `fps_update` and `fps_select` spread each pick over many workgroups (what a hardware GPU
// wants: every SM, not one).
//
// Per candidate the squared distance to the nearest pick so far (`nearest`). Each pick is two
// dispatches: `fps_update` (one thread per candidate, over as many workgroups as the
// candidates fill) folds the last pick into `nearest` and leaves each workgroup's farthest
// candidate in `partial_*`; `fps_select` (one workgroup) reduces those to the farthest
// candidate overall (ties: the lowest index), records it as the next pick and advances `state`.
// The host records `fps_init` and then k − 1 such pairs back to back: no host round trip
// between picks (a two-level argmax).

// Host mirror: `gpu::layout::FpsParams`.
struct FpsParams {
    n: u32,
    k: u32,
    start: u32,
    // Workgroups of `fps_init` and `fps_update`.
    groups: u32,
    // Picks per dispatch of the one-workgroup `fps`: the host bounds each thread's work per
    // dispatch (lavapipe returned wrong picks once one invocation had walked ~65 000
    // candidates: 46 301 candidates, pick 342).
    per_dispatch: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const WG: u32 = 256u;
// The workgroup reductions (`reduce.wgsl`) over a workgroup of WG threads.
const REDUCE_WG: u32 = WG;

@group(0) @binding(0) var<uniform> fparams: FpsParams;
@group(0) @binding(1) var<storage, read> candidates: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> nearest: array<f32>;
@group(0) @binding(3) var<storage, read_write> picks: array<u32>;
// The farthest candidate of each `fps_update` workgroup: squared distance and index.
@group(0) @binding(4) var<storage, read_write> partial_d: array<f32>;
@group(0) @binding(5) var<storage, read_write> partial_i: array<u32>;
// [0]: the index of the next pick, [1]: the last pick.
@group(0) @binding(6) var<storage, read_write> state: array<u32, 2>;

// Whether candidate (d, i) beats (bd, bi): farther, or as far with a lower index.
fn better(d: f32, i: u32, bd: f32, bi: u32) -> bool {
    return d > bd || (d == bd && i < bi);
}

// Folds pick `p` into `nearest` for candidates first, first + stride, ... and returns the
// farthest of them (squared distance, index); indices rise along the walk, so a strict
// comparison keeps the lowest index of equals.
fn fold_pick(p: vec3<f32>, first: u32, stride: u32) -> Ranked {
    var bd = -1.0;
    var bi = 0u;
    for (var i = first; i < fparams.n; i += stride) {
        let d = candidates[i].xyz - p;
        let m = min(nearest[i], dot(d, d));
        nearest[i] = m;
        if m > bd {
            bd = m;
            bi = i;
        }
    }
    return Ranked(bd, bi);
}

@compute @workgroup_size(256)
fn fps_init(@builtin(global_invocation_id) gid: vec3<u32>) {
    for (var i = gid.x; i < fparams.n; i += fparams.groups * WG) {
        nearest[i] = 3.4e38;
    }
    if gid.x == 0u {
        picks[0] = fparams.start;
        state[0] = 1u;
        state[1] = fparams.start;
    }
}

@compute @workgroup_size(256)
fn fps_update(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) g: vec3<u32>) {
    // Consecutive threads read consecutive candidates.
    let mine = fold_pick(candidates[state[1]].xyz, g.x * WG + t, fparams.groups * WG);
    let best = reduce_argmax(t, mine.value, mine.index);
    if t == 0u {
        partial_d[g.x] = best.value;
        partial_i[g.x] = best.index;
    }
}

@compute @workgroup_size(256)
fn fps_select(@builtin(local_invocation_index) t: u32) {
    var bd = -1.0;
    var bi = 0u;
    for (var g = t; g < fparams.groups; g += WG) {
        if better(partial_d[g], partial_i[g], bd, bi) {
            bd = partial_d[g];
            bi = partial_i[g];
        }
    }
    let best = reduce_argmax(t, bd, bi);
    if t == 0u {
        let j = state[0];
        picks[j] = best.index;
        state[1] = best.index;
        state[0] = j + 1u;
    }
}

// Up to `per_dispatch` picks in one workgroup, from the pick `state` names: per pick, fold the
// last pick in and reduce; every thread gets the pick from the reduction, so the next fold needs
// no shared variable. The host records `fps_init` (one workgroup) and then enough of these.
var<workgroup> fps_from: u32;
var<workgroup> fps_last: u32;

@compute @workgroup_size(256)
fn fps(@builtin(local_invocation_index) t: u32) {
    if t == 0u {
        fps_from = state[0];
        fps_last = state[1];
    }
    let first = workgroupUniformLoad(&fps_from);
    var last = workgroupUniformLoad(&fps_last);
    let to = min(fparams.k, first + fparams.per_dispatch);
    for (var j = first; j < to; j++) {
        let mine = fold_pick(candidates[last].xyz, t, WG);
        let best = reduce_argmax(t, mine.value, mine.index);
        if t == 0u {
            picks[j] = best.index;
        }
        last = best.index;
    }
    if t == 0u {
        state[0] = to;
        state[1] = last;
    }
}
