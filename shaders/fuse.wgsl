// Field query at points (SPEC §2), in two passes. CPU twin: `src/cpu/fuse.rs`.
//
// `geometry`: one thread per point. Projects the point into every view, reads the nearest depth,
// forms r, visibility, weight and the truncated difference, and writes the fused distance, the
// validity, and for each view a tap record (u, v, coefficient) where the coefficient is
// v_i·w_i / (Σ v + eps) (or / (Σ v w + eps), the normalised variant), 0 when not visible.
//
// `taps`: one thread per (point, view) and attribute set. Turns the record into the four
// bilinear taps of the set's map (cell offsets and coefficient-scaled weights), once, so the
// attribute threads of that point do not each recompute them.
//
// `attributes_f32` / `attributes_f16` (and their float16-output twins `*_out16`): one thread
// per (point, channel pair), flattened so that
// consecutive threads write consecutive output pairs and read consecutive map channels. Each
// thread sums the weighted taps of its pair over the views in [view_begin, view_end) (view by
// view, tap by tap: the CPU twin's order), adding to the output when `accumulate` is set (maps
// split over several buffers).

// Host mirror: `gpu::layout::GeometryParams`.
struct GeometryParams {
    n_points: u32,
    n_views: u32,
    mu: f32,
    eps: f32,
    far: f32,
    normalized: u32,
    _pad0: u32,
    _pad1: u32,
}

// Host mirror: `gpu::layout::AttributeParams`.
struct AttributeParams {
    n_points: u32,
    n_views: u32,
    // Channel pairs per map cell (and per output row).
    pairs: u32,
    view_begin: u32,
    view_end: u32,
    accumulate: u32,
    // Threads per dispatch row: workgroups in x times the workgroup size (`similarity_*`:
    // workgroups per row).
    row_threads: u32,
    // References of a similarity query (K).
    n_refs: u32,
}

@group(0) @binding(0) var<uniform> gparams: GeometryParams;
@group(0) @binding(1) var<storage, read> cameras: array<Camera>;
@group(0) @binding(2) var<storage, read> depth: array<f32>;
@group(0) @binding(3) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> view_records: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> dist: array<f32>;
@group(0) @binding(6) var<storage, read_write> valid: array<u32>;

@compute @workgroup_size(64)
fn geometry(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n = gid.x;
    if n >= gparams.n_points {
        return;
    }
    let x = points[n].xyz;
    let mu = gparams.mu;
    var sum_v = 0.0;
    var sum_vw = 0.0;
    var sum_vd = 0.0;
    // First pass over the views: visibility, weight and truncated difference. The weight is
    // parked in the tap record and turned into a coefficient once the sums are known.
    for (var i = 0u; i < gparams.n_views; i++) {
        let cam = cameras[i];
        let p = to_camera(cam, x);
        var record = vec4<f32>(0.0);
        if p.z > MIN_DEPTH {
            let uv = to_pixel(cam, p);
            let idx = nearest_index(uv, cam.size.x, cam.size.y);
            var d = 0.0;
            if idx >= 0 {
                d = depth[cam.size.z + u32(idx)];
            }
            let r = d - p.z;
            if d > 0.0 && r > -mu {
                let w = exp(min(mu - abs(r), 0.0) / mu);
                sum_v += 1.0;
                sum_vw += w;
                sum_vd += clamp(r, -mu, mu);
                record = vec4<f32>(uv, w, 1.0);
            }
        }
        view_records[n * gparams.n_views + i] = record;
    }
    if sum_v == 0.0 {
        dist[n] = gparams.far;
        valid[n] = 0u;
        return;
    }
    dist[n] = sum_vd / (sum_v + gparams.eps);
    valid[n] = 1u;
    var denom = sum_v + gparams.eps;
    if gparams.normalized != 0u {
        denom = sum_vw + gparams.eps;
    }
    for (var i = 0u; i < gparams.n_views; i++) {
        let k = n * gparams.n_views + i;
        let record = view_records[k];
        view_records[k] = vec4<f32>(record.xy, record.z / denom, record.w);
    }
}

// The bilinear taps of one view for one attribute set: four cell offsets (in pairs, within the
// set's map buffer; 0 where the tap is outside the map) and their weights, already scaled by the
// view's coefficient (0 outside the map or when the view does not see the point).
// Host mirror: `gpu::layout::TapSet`.
struct TapSet {
    index: vec4<u32>,
    weight: vec4<f32>,
}

@group(0) @binding(0) var<uniform> tparams: AttributeParams;
@group(0) @binding(1) var<storage, read> tcameras: array<Camera>;
@group(0) @binding(2) var<storage, read> maps_meta: array<MapMeta>;
@group(0) @binding(3) var<storage, read> records: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> tap_sets: array<TapSet>;

// One thread per (point, view): the four corner-aligned bilinear taps of the view's map.
@compute @workgroup_size(64)
fn taps(@builtin(global_invocation_id) gid: vec3<u32>) {
    let k = gid.y * tparams.row_threads + gid.x;
    if k >= tparams.n_points * tparams.n_views {
        return;
    }
    let i = k % tparams.n_views;
    // Views of other map groups are left to their own pass.
    if i < tparams.view_begin || i >= tparams.view_end {
        return;
    }
    var t: TapSet;
    t.index = vec4<u32>(0u);
    t.weight = vec4<f32>(0.0);
    let record = records[k];
    if record.z != 0.0 {
        let m = maps_meta[i];
        let c = map_coord(record.xy, tcameras[i].size.xy, vec2<u32>(m.width, m.height));
        let c0 = floor(c);
        let f = c - c0;
        let x0 = i32(c0.x);
        let y0 = i32(c0.y);
        let xs = vec4<i32>(x0, x0 + 1, x0, x0 + 1);
        let ys = vec4<i32>(y0, y0, y0 + 1, y0 + 1);
        let ws = vec4<f32>((1.0 - f.x) * (1.0 - f.y), f.x * (1.0 - f.y), (1.0 - f.x) * f.y, f.x * f.y);
        for (var j = 0; j < 4; j++) {
            if xs[j] >= 0 && ys[j] >= 0 && xs[j] < i32(m.width) && ys[j] < i32(m.height) {
                let cell = u32(ys[j]) * m.width + u32(xs[j]);
                t.index[j] = m.offset + cell * tparams.pairs;
                t.weight[j] = record.z * ws[j];
            }
        }
    }
    tap_sets[k] = t;
}

@group(0) @binding(0) var<uniform> aparams: AttributeParams;
@group(0) @binding(3) var<storage, read> atap: array<TapSet>;
@group(0) @binding(4) var<storage, read_write> out: array<vec2<f32>>;
@group(0) @binding(5) var<storage, read> maps_f32: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read> maps_f16: array<u32>;

// The (point, pair) of a flattened thread, or n_points when past the end.
fn attribute_thread(gid: vec3<u32>) -> vec2<u32> {
    let flat = gid.y * aparams.row_threads + gid.x;
    let n = flat / aparams.pairs;
    return vec2<u32>(n, flat - n * aparams.pairs);
}

// `acc` plus the point's taps of the bound views for its channel pair, view by view and tap
// by tap (the CPU twin's order), from float32 or float16 maps.
fn tap_sum_f32(np: vec2<u32>, acc0: vec2<f32>) -> vec2<f32> {
    var acc = acc0;
    for (var i = aparams.view_begin; i < aparams.view_end; i++) {
        let t = atap[np.x * aparams.n_views + i];
        if any(t.weight != vec4<f32>(0.0)) {
            let idx = t.index + vec4<u32>(np.y);
            acc += t.weight.x * maps_f32[idx.x];
            acc += t.weight.y * maps_f32[idx.y];
            acc += t.weight.z * maps_f32[idx.z];
            acc += t.weight.w * maps_f32[idx.w];
        }
    }
    return acc;
}

fn tap_sum_f16(np: vec2<u32>, acc0: vec2<f32>) -> vec2<f32> {
    var acc = acc0;
    for (var i = aparams.view_begin; i < aparams.view_end; i++) {
        let t = atap[np.x * aparams.n_views + i];
        if any(t.weight != vec4<f32>(0.0)) {
            let idx = t.index + vec4<u32>(np.y);
            acc += t.weight.x * unpack2x16float(maps_f16[idx.x]);
            acc += t.weight.y * unpack2x16float(maps_f16[idx.y]);
            acc += t.weight.z * unpack2x16float(maps_f16[idx.z]);
            acc += t.weight.w * unpack2x16float(maps_f16[idx.w]);
        }
    }
    return acc;
}

@compute @workgroup_size(64)
fn attributes_f32(@builtin(global_invocation_id) gid: vec3<u32>) {
    let np = attribute_thread(gid);
    if np.x >= aparams.n_points {
        return;
    }
    let o = np.x * aparams.pairs + np.y;
    var acc = vec2<f32>(0.0);
    if aparams.accumulate != 0u {
        acc = out[o];
    }
    out[o] = tap_sum_f32(np, acc);
}

@compute @workgroup_size(64)
fn attributes_f16(@builtin(global_invocation_id) gid: vec3<u32>) {
    let np = attribute_thread(gid);
    if np.x >= aparams.n_points {
        return;
    }
    let o = np.x * aparams.pairs + np.y;
    var acc = vec2<f32>(0.0);
    if aparams.accumulate != 0u {
        acc = out[o];
    }
    out[o] = tap_sum_f16(np, acc);
}

// Float16 outputs (one map group, no accumulation): each pair summed in float32 as above, then
// packed into one u32, so the output, its copy and its readback are half the size.
@group(0) @binding(10) var<storage, read_write> out16: array<u32>;

@compute @workgroup_size(64)
fn attributes_f32_out16(@builtin(global_invocation_id) gid: vec3<u32>) {
    let np = attribute_thread(gid);
    if np.x >= aparams.n_points {
        return;
    }
    out16[np.x * aparams.pairs + np.y] = pack2x16float(tap_sum_f32(np, vec2<f32>(0.0)));
}

@compute @workgroup_size(64)
fn attributes_f16_out16(@builtin(global_invocation_id) gid: vec3<u32>) {
    let np = attribute_thread(gid);
    if np.x >= aparams.n_points {
        return;
    }
    out16[np.x * aparams.pairs + np.y] = pack2x16float(tap_sum_f16(np, vec2<f32>(0.0)));
}

// Similarity query (after `geometry` and `taps`): K × pairs references, their inverse norms,
// and the points × K cosines.
@group(0) @binding(7) var<storage, read> refs: array<vec2<f32>>;
@group(0) @binding(8) var<storage, read> ref_inv: array<f32>;
@group(0) @binding(9) var<storage, read_write> sim: array<f32>;

// `kernel::fuse::MAX_REFERENCES`.
const MAX_REFS: u32 = 32u;
const SIM_WG: u32 = 64u;
// The workgroup reductions (`reduce.wgsl`) over the similarity kernels' SIM_WG threads.
const REDUCE_WG: u32 = SIM_WG;

// Folds one fused pair into the running sums: [‖f‖², f·r_0, f·r_1, ...].
fn sim_fold(acc: ptr<function, array<f32, 33>>, f: vec2<f32>, p: u32) {
    (*acc)[0] += dot(f, f);
    for (var j = 0u; j < aparams.n_refs; j++) {
        (*acc)[j + 1u] += dot(f, refs[j * aparams.pairs + p]);
    }
}

fn sim_write(lid: u32, n: u32, acc: ptr<function, array<f32, 33>>) {
    let norm2 = reduce_sum(lid, (*acc)[0]);
    var inv = 0.0;
    if norm2 > 0.0 {
        inv = 1.0 / sqrt(norm2);
    }
    for (var j = 0u; j < aparams.n_refs; j++) {
        let d = reduce_sum(lid, (*acc)[j + 1u]);
        if lid == 0u {
            sim[n * aparams.n_refs + j] = d * inv * ref_inv[j];
        }
    }
}

@compute @workgroup_size(64)
fn similarity_f32(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let n = wid.y * aparams.row_threads + wid.x;
    // Uniform per workgroup: the whole group returns together, before any barrier.
    if n >= aparams.n_points {
        return;
    }
    var acc: array<f32, 33>;
    for (var p = lid; p < aparams.pairs; p += SIM_WG) {
        var f = vec2<f32>(0.0);
        for (var i = aparams.view_begin; i < aparams.view_end; i++) {
            let t = atap[n * aparams.n_views + i];
            if any(t.weight != vec4<f32>(0.0)) {
                let idx = t.index + vec4<u32>(p);
                f += t.weight.x * maps_f32[idx.x];
                f += t.weight.y * maps_f32[idx.y];
                f += t.weight.z * maps_f32[idx.z];
                f += t.weight.w * maps_f32[idx.w];
            }
        }
        sim_fold(&acc, f, p);
    }
    sim_write(lid, n, &acc);
}

@compute @workgroup_size(64)
fn similarity_f16(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let n = wid.y * aparams.row_threads + wid.x;
    if n >= aparams.n_points {
        return;
    }
    var acc: array<f32, 33>;
    for (var p = lid; p < aparams.pairs; p += SIM_WG) {
        var f = vec2<f32>(0.0);
        for (var i = aparams.view_begin; i < aparams.view_end; i++) {
            let t = atap[n * aparams.n_views + i];
            if any(t.weight != vec4<f32>(0.0)) {
                let idx = t.index + vec4<u32>(p);
                f += t.weight.x * unpack2x16float(maps_f16[idx.x]);
                f += t.weight.y * unpack2x16float(maps_f16[idx.y]);
                f += t.weight.z * unpack2x16float(maps_f16[idx.z]);
                f += t.weight.w * unpack2x16float(maps_f16[idx.w]);
            }
        }
        sim_fold(&acc, f, p);
    }
    sim_write(lid, n, &acc);
}
