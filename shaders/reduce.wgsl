// Tree reductions over one workgroup, shared by the kernels that reduce (fps, fuse's similarity,
// goal_match, mpc, rollout, track). A kernel that declares `const REDUCE_WG: u32 = N;` (its
// reducing entry points' workgroup size, a power of two) is composed with this file after its own
// text and before `common.wgsl` (build.rs); the arrays below are sized by it.
//
// Every thread of the workgroup calls a reduction in uniform control flow with its local
// index; each returns the result to every thread and ends with a barrier, so the arrays are free
// for the next call. The tree pairs thread i with i + s for s = N/2, N/4, …, 1, so sums are
// added in the same order whatever the kernel. Storage a kernel wrote and reads back across
// threads still needs its own storageBarrier.

// A value with the index it came from (argmin, argmax).
struct Ranked {
    value: f32,
    index: u32,
}

var<workgroup> reduce_f: array<f32, REDUCE_WG>;
var<workgroup> reduce_u: array<u32, REDUCE_WG>;
var<workgroup> reduce_a: array<vec4<f32>, REDUCE_WG>;
var<workgroup> reduce_b: array<vec4<f32>, REDUCE_WG>;

// The sum of every thread's `value`.
fn reduce_sum(lid: u32, value: f32) -> f32 {
    reduce_f[lid] = value;
    workgroupBarrier();
    for (var s = REDUCE_WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            reduce_f[lid] = reduce_f[lid] + reduce_f[lid + s];
        }
        workgroupBarrier();
    }
    let r = reduce_f[0];
    workgroupBarrier();
    return r;
}

// The largest of every thread's `value`.
fn reduce_max(lid: u32, value: f32) -> f32 {
    reduce_f[lid] = value;
    workgroupBarrier();
    for (var s = REDUCE_WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            reduce_f[lid] = max(reduce_f[lid], reduce_f[lid + s]);
        }
        workgroupBarrier();
    }
    let r = reduce_f[0];
    workgroupBarrier();
    return r;
}

// The (value, index) of every thread's with the lowest value (`lowest`) or the highest, equal
// values going to the lower index.
fn reduce_extreme(lid: u32, value: f32, index: u32, lowest: bool) -> Ranked {
    reduce_f[lid] = value;
    reduce_u[lid] = index;
    workgroupBarrier();
    for (var s = REDUCE_WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            let ov = reduce_f[lid + s];
            let oi = reduce_u[lid + s];
            let mine = reduce_f[lid];
            let beats = select(ov > mine, ov < mine, lowest);
            if beats || (ov == mine && oi < reduce_u[lid]) {
                reduce_f[lid] = ov;
                reduce_u[lid] = oi;
            }
        }
        workgroupBarrier();
    }
    let r = Ranked(reduce_f[0], reduce_u[0]);
    workgroupBarrier();
    return r;
}

// The lowest (value, index), ties to the lower index.
fn reduce_argmin(lid: u32, value: f32, index: u32) -> Ranked {
    return reduce_extreme(lid, value, index, true);
}

// The highest (value, index), ties to the lower index.
fn reduce_argmax(lid: u32, value: f32, index: u32) -> Ranked {
    return reduce_extreme(lid, value, index, false);
}

// The sum of every thread's `value`, four lanes at once.
fn reduce_sum4(lid: u32, value: vec4<f32>) -> vec4<f32> {
    reduce_a[lid] = value;
    workgroupBarrier();
    for (var s = REDUCE_WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            reduce_a[lid] = reduce_a[lid] + reduce_a[lid + s];
        }
        workgroupBarrier();
    }
    let r = reduce_a[0];
    workgroupBarrier();
    return r;
}

// The sums of every thread's `a` and of its `b` in one tree (half the barriers of two calls).
fn reduce_sum4_pair(lid: u32, a: vec4<f32>, b: vec4<f32>) -> array<vec4<f32>, 2> {
    reduce_a[lid] = a;
    reduce_b[lid] = b;
    workgroupBarrier();
    for (var s = REDUCE_WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            reduce_a[lid] = reduce_a[lid] + reduce_a[lid + s];
            reduce_b[lid] = reduce_b[lid] + reduce_b[lid + s];
        }
        workgroupBarrier();
    }
    let r = array<vec4<f32>, 2>(reduce_a[0], reduce_b[0]);
    workgroupBarrier();
    return r;
}
