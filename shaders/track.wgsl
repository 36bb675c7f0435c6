// Keypoint tracking (SPEC §4). Contract: `src/kernel/track.rs`; CPU twin: `src/cpu/track/`.
//
// The host records every iteration of one frame's optimisation in one pass and submits it
// once: per iteration `keypoint_terms` (all keypoints of all instances) then `adam_step` (all
// instances); after the last, `keypoint_terms`, `final_loss` and `keypoint_terms` again.
//
// `keypoint_terms`: one workgroup per keypoint. Thread 0 moves the keypoint by its instance's
// current motion, x' = R(ω)ᵀ (x − c) + c + t, and runs the differentiable fusion geometry:
// the fused distance and its gradient, and the bilinear taps of every view that sees x' (cell,
// weight = view coefficient × bilinear weight, and the weight's gradient), shared through
// workgroup memory. Every thread then takes channel pairs lid, lid + 64, ...: the fused
// descriptor f, the difference to the reference, the sums for ‖f − f⁰‖² and the cosine, and
// Σ_taps ∂weight · ((f − f⁰) · A_tap); a tree reduction adds the threads' parts and thread 0
// writes the keypoint's terms, the gradient chained to (t, ω).
//
// `adam_step`: one workgroup per instance: the mean of its keypoints' terms (summed by the
// workgroup's threads and a tree reduction) plus the regulariser
// ‖t‖ + ‖ω‖, the loss recorded, the best motion so far kept, one Adam step. An instance whose
// loss has not improved by more than `tolerance` of its best for `patience` steps stops: its
// motion stays, `keypoint_terms` skips its keypoints, and its loss is recorded unchanged
// (CPU twin: `cpu::track::Convergence`). `final_loss`: the loss after the last step, then the
// best motion becomes the result and every instance runs again (a last `keypoint_terms`
// evaluates the keypoints there).

const WG: u32 = 64u;
// The workgroup reductions (`reduce.wgsl`) over a workgroup of WG threads.
const REDUCE_WG: u32 = WG;
// Most taps of one keypoint: four per view, at most 16 views (`kernel::track::MAX_VIEWS`).
const MAX_TAPS: u32 = 64u;
// A fused descriptor shorter than this fraction of its reference has cosine 0
// (`kernel::track::VANISHING`).
const VANISHING: f32 = 1e-6;
// Below this angle the Rodrigues coefficients come from their series.
const SMALL_ANGLE: f32 = 0.1;

// Host mirror: `gpu::layout::TrackParams`.
struct TrackParams {
    n_points: u32,
    n_views: u32,
    n_instances: u32,
    // Channel pairs per map cell and per reference row.
    pairs: u32,
    mu: f32,
    eps: f32,
    far: f32,
    normalized: u32,
    f16_maps: u32,
    // Workgroups per dispatch row of `keypoint_terms`.
    row_groups: u32,
    free_weight: f32,
    regularizer: f32,
    learning_rate: f32,
    beta1: f32,
    beta2: f32,
    epsilon: f32,
    // Early stop: relative improvement that counts, and steps without one before stopping.
    tolerance: f32,
    patience: u32,
    _pad0: u32,
    _pad1: u32,
}

// One instance's keypoints [begin, end) and rotation centre. Host mirror: `gpu::layout::GpuSpan`.
struct Span {
    begin: u32,
    end: u32,
    _pad0: u32,
    _pad1: u32,
    pivot: vec4<f32>,
}

// An instance's motion, Adam moments and the best motion seen; `m_t.w` counts the steps
// taken, `best_t.w` is the best loss, `v_t.w` the steps since the loss last improved by more
// than the tolerance, `v_omega.w` is 1 once the instance has stopped. Host mirror:
// `gpu::layout::GpuMotion`.
struct MotionState {
    t: vec4<f32>,
    omega: vec4<f32>,
    best_t: vec4<f32>,
    best_omega: vec4<f32>,
    m_t: vec4<f32>,
    m_omega: vec4<f32>,
    v_t: vec4<f32>,
    v_omega: vec4<f32>,
}

// One keypoint's terms: moved point and desc, ∂/∂t (= ∂/∂x') and free, ∂/∂ω and cosine.
// Host mirror: `gpu::layout::GpuTerm`.
struct Term {
    point_desc: vec4<f32>,
    grad_t_free: vec4<f32>,
    grad_omega_cosine: vec4<f32>,
    views: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: TrackParams;
@group(0) @binding(1) var<storage, read> cameras: array<Camera>;
@group(0) @binding(2) var<storage, read> depth: array<f32>;
@group(0) @binding(3) var<storage, read> maps_meta: array<MapMeta>;
@group(0) @binding(4) var<storage, read> maps_f32: array<vec2<f32>>;
@group(0) @binding(5) var<storage, read> maps_f16: array<u32>;
@group(0) @binding(6) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> references: array<vec2<f32>>;
@group(0) @binding(8) var<storage, read> owner: array<u32>;
@group(0) @binding(9) var<storage, read> spans: array<Span>;
@group(0) @binding(10) var<storage, read_write> motions: array<MotionState>;
@group(0) @binding(11) var<storage, read_write> terms: array<Term>;
@group(0) @binding(12) var<storage, read_write> losses: array<f32>;

fn load_pair(i: u32) -> vec2<f32> {
    if params.f16_maps != 0u {
        return unpack2x16float(maps_f16[i]);
    }
    return maps_f32[i];
}

// (a, b, α, β) of R(φ) y = y + a (φ × y) + b φ × (φ × y): a = sin θ/θ, b = (1 − cos θ)/θ²,
// α = a'(θ)/θ, β = b'(θ)/θ.
fn rodrigues(theta2: f32) -> vec4<f32> {
    if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        let t4 = theta2 * theta2;
        return vec4<f32>(
            1.0 - theta2 / 6.0 + t4 / 120.0,
            0.5 - theta2 / 24.0 + t4 / 720.0,
            -1.0 / 3.0 + theta2 / 30.0 - t4 / 840.0,
            -1.0 / 12.0 + theta2 / 180.0 - t4 / 6720.0,
        );
    }
    let theta = sqrt(theta2);
    let s = sin(theta);
    let c = cos(theta);
    let half_s = sin(0.5 * theta);
    let one_minus_cos = 2.0 * half_s * half_s;
    return vec4<f32>(
        s / theta,
        one_minus_cos / theta2,
        (theta * c - s) / (theta2 * theta),
        (theta * s - 2.0 * one_minus_cos) / (theta2 * theta2),
    );
}

fn rotate(phi: vec3<f32>, y: vec3<f32>) -> vec3<f32> {
    let k = rodrigues(dot(phi, phi));
    let c = cross(phi, y);
    return y + k.x * c + k.y * cross(phi, c);
}

fn outer(u: vec3<f32>, v: vec3<f32>) -> mat3x3<f32> {
    return mat3x3<f32>(u * v.x, u * v.y, u * v.z);
}

// ∂(R(φ) y)/∂φ, columns along φ's components.
fn rotate_jacobian(phi: vec3<f32>, y: vec3<f32>) -> mat3x3<f32> {
    let k = rodrigues(dot(phi, phi));
    let c = cross(phi, y);
    let cc = cross(phi, c);
    let minus_skew_y = mat3x3<f32>(
        cross(vec3<f32>(1.0, 0.0, 0.0), y),
        cross(vec3<f32>(0.0, 1.0, 0.0), y),
        cross(vec3<f32>(0.0, 0.0, 1.0), y),
    );
    let pd = dot(phi, y);
    let d_cc = mat3x3<f32>(vec3<f32>(pd, 0.0, 0.0), vec3<f32>(0.0, pd, 0.0), vec3<f32>(0.0, 0.0, pd))
        + outer(phi, y) - outer(y, phi) * 2.0;
    return minus_skew_y * k.x + outer(c, phi) * k.z + d_cc * k.y + outer(cc, phi) * k.w;
}

var<workgroup> tap_index: array<u32, MAX_TAPS>;
var<workgroup> tap_weight: array<f32, MAX_TAPS>;
var<workgroup> tap_grad: array<vec4<f32>, MAX_TAPS>;
var<workgroup> tap_count: u32;
// 1 when the keypoint's instance has stopped (`keypoint_terms` skips it).
var<workgroup> skip: u32;

// Thread 0's view of one keypoint.
struct Geometry {
    x: vec3<f32>,
    jac: mat3x3<f32>,
    dist: f32,
    dist_grad: vec3<f32>,
    views: f32,
}

// What view i reads for x when it sees it (the CPU twin's `fuse::reading`): camera point,
// pixel, r = d − z, and whether the view sees x at all.
struct Reading {
    p: vec3<f32>,
    uv: vec2<f32>,
    r: f32,
    seen: bool,
}

fn reading(cam: Camera, x: vec3<f32>) -> Reading {
    var out: Reading;
    out.p = to_camera(cam, x);
    out.seen = false;
    if out.p.z <= MIN_DEPTH {
        return out;
    }
    out.uv = to_pixel(cam, out.p);
    let idx = nearest_index(out.uv, cam.size.x, cam.size.y);
    var d = 0.0;
    if idx >= 0 {
        d = depth[cam.size.z + u32(idx)];
    }
    out.r = d - out.p.z;
    out.seen = d > 0.0 && out.r > -params.mu;
    return out;
}

// Thread 0: moves keypoint k and fills the tap table (the CPU twin's `apply_motion` then
// `tap_geometry`, in the same order).
fn keypoint_geometry(k: u32) -> Geometry {
    var g: Geometry;
    let s = owner[k];
    let m = motions[s];
    let pivot = spans[s].pivot.xyz;
    let y = points[k].xyz - pivot;
    g.x = rotate(-m.omega.xyz, y) + pivot + m.t.xyz;
    g.jac = rotate_jacobian(-m.omega.xyz, y) * -1.0;
    g.dist = params.far;
    g.dist_grad = vec3<f32>(0.0);
    g.views = 0.0;
    let mu = params.mu;
    var sum_v = 0.0;
    var sum_vw = 0.0;
    var sum_vd = 0.0;
    var d_sum_vw = vec3<f32>(0.0);
    var d_sum_vd = vec3<f32>(0.0);
    // First pass: sums over the views that see x'.
    for (var i = 0u; i < params.n_views; i++) {
        let cam = cameras[i];
        let rd = reading(cam, g.x);
        if !rd.seen {
            continue;
        }
        let r = rd.r;
        let dz = cam.row2.xyz;
        let w = exp(min(mu - abs(r), 0.0) / mu);
        sum_v += 1.0;
        sum_vw += w;
        sum_vd += clamp(r, -mu, mu);
        if abs(r) < mu {
            d_sum_vd -= dz;
        }
        if mu - abs(r) < 0.0 {
            d_sum_vw += dz * (w / mu);
        }
    }
    tap_count = 0u;
    if sum_v == 0.0 {
        return g;
    }
    g.views = sum_v;
    g.dist = sum_vd / (sum_v + params.eps);
    g.dist_grad = d_sum_vd / (sum_v + params.eps);
    var denom = sum_v + params.eps;
    if params.normalized != 0u {
        denom = sum_vw + params.eps;
    }
    // Second pass: each seeing view's taps.
    var n = 0u;
    for (var i = 0u; i < params.n_views; i++) {
        let cam = cameras[i];
        let rd = reading(cam, g.x);
        if !rd.seen {
            continue;
        }
        let p = rd.p;
        let uv = rd.uv;
        let r = rd.r;
        let dz = cam.row2.xyz;
        let w = exp(min(mu - abs(r), 0.0) / mu);
        var dw = vec3<f32>(0.0);
        if mu - abs(r) < 0.0 {
            dw = dz * (w / mu);
        }
        let iz = 1.0 / p.z;
        let du = (cam.row0.xyz - dz * (p.x * iz)) * (cam.intrinsics.x * iz);
        let dv = (cam.row1.xyz - dz * (p.y * iz)) * (cam.intrinsics.y * iz);
        let coef = w / denom;
        var d_coef = dw / denom;
        if params.normalized != 0u {
            d_coef -= d_sum_vw * (w / (denom * denom));
        }
        let mm = maps_meta[i];
        let msize = vec2<u32>(mm.width, mm.height);
        let c = map_coord(uv, cam.size.xy, msize);
        let scale = map_coord(vec2<f32>(1.0), cam.size.xy, msize);
        let dcx = du * scale.x;
        let dcy = dv * scale.y;
        let c0 = floor(c);
        let a = c.x - c0.x;
        let b = c.y - c0.y;
        let x0 = i32(c0.x);
        let y0 = i32(c0.y);
        let xs = vec4<i32>(x0, x0 + 1, x0, x0 + 1);
        let ys = vec4<i32>(y0, y0, y0 + 1, y0 + 1);
        let ws = vec4<f32>((1.0 - a) * (1.0 - b), a * (1.0 - b), (1.0 - a) * b, a * b);
        var gs = array<vec3<f32>, 4>(
            -dcx * (1.0 - b) - dcy * (1.0 - a),
            dcx * (1.0 - b) - dcy * a,
            -dcx * b + dcy * (1.0 - a),
            dcx * b + dcy * a,
        );
        for (var j = 0; j < 4; j++) {
            if xs[j] >= 0 && ys[j] >= 0 && xs[j] < i32(mm.width) && ys[j] < i32(mm.height) {
                let cell = u32(ys[j]) * mm.width + u32(xs[j]);
                tap_index[n] = mm.offset + cell * params.pairs;
                tap_weight[n] = coef * ws[j];
                tap_grad[n] = vec4<f32>(d_coef * ws[j] + gs[j] * coef, 0.0);
                n += 1u;
            }
        }
    }
    tap_count = n;
    return g;
}

@compute @workgroup_size(64)
fn keypoint_terms(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let k = wid.y * params.row_groups + wid.x;
    if k >= params.n_points {
        return;
    }
    // A stopped instance's keypoints keep their terms.
    if lid == 0u {
        skip = u32(motions[owner[k]].v_omega.w > 0.5);
    }
    if workgroupUniformLoad(&skip) == 1u {
        return;
    }
    var g: Geometry;
    if lid == 0u {
        g = keypoint_geometry(k);
    }
    let count = workgroupUniformLoad(&tap_count);
    var acc = vec4<f32>(0.0);
    var grad = vec3<f32>(0.0);
    for (var q = lid; q < params.pairs; q += WG) {
        var f = vec2<f32>(0.0);
        for (var j = 0u; j < count; j++) {
            f += tap_weight[j] * load_pair(tap_index[j] + q);
        }
        let r = references[k * params.pairs + q];
        let diff = f - r;
        acc += vec4<f32>(dot(diff, diff), dot(f, r), dot(f, f), dot(r, r));
        for (var j = 0u; j < count; j++) {
            grad += tap_grad[j].xyz * dot(diff, load_pair(tap_index[j] + q));
        }
    }
    let reduced = reduce_sum4_pair(lid, acc, vec4<f32>(grad, 0.0));
    if lid != 0u {
        return;
    }
    // An unseen keypoint (no taps) fuses to zero, so its descriptor term is ‖f⁰‖ (see the CPU
    // twin's `keypoint_term`).
    let sums = reduced[0];
    let desc = sqrt(sums.x);
    var t: Term;
    t.point_desc = vec4<f32>(g.x, desc);
    t.grad_t_free = vec4<f32>(0.0);
    t.grad_omega_cosine = vec4<f32>(0.0);
    t.views = 0u;
    if g.views > 0.0 {
        var gx = vec3<f32>(0.0);
        if desc > 0.0 {
            gx = reduced[1].xyz / desc;
        }
        let free = max(g.dist, 0.0);
        if g.dist > 0.0 {
            gx += g.dist_grad * params.free_weight;
        }
        // A descriptor below VANISHING of its reference's norm has no direction (CPU twin).
        let norms = sqrt(sums.z * sums.w);
        var cosine = 0.0;
        if sums.z > VANISHING * VANISHING * sums.w {
            cosine = sums.y / norms;
        }
        t.grad_t_free = vec4<f32>(gx, free);
        t.grad_omega_cosine = vec4<f32>(transpose(g.jac) * gx, cosine);
        t.views = u32(g.views);
    }
    terms[k] = t;
}

// An instance's loss and its gradient with respect to (t, ω) (the CPU twin's `instance_loss`).
struct LossGrad {
    loss: f32,
    g_t: vec3<f32>,
    g_omega: vec3<f32>,
}

fn instance_loss(s: u32, m: MotionState, lid: u32) -> LossGrad {
    // The instance's keypoint terms summed by the workgroup: thread lid takes keypoints
    // begin + lid, begin + lid + 64, ... (consecutive threads read consecutive terms), then a
    // tree reduction. Every thread gets the result.
    let span = spans[s];
    var a = vec4<f32>(0.0);
    var b = vec4<f32>(0.0);
    for (var k = span.begin + lid; k < span.end; k += WG) {
        let t = terms[k];
        a += vec4<f32>(t.grad_t_free.xyz, t.point_desc.w);
        b += vec4<f32>(t.grad_omega_cosine.xyz, t.grad_t_free.w);
    }
    let reduced = reduce_sum4_pair(lid, a, b);
    let sa = reduced[0];
    let sb = reduced[1];
    let desc = sa.w;
    let free = sb.w;
    let gt = sa.xyz;
    let gw = sb.xyz;
    let n = f32(max(span.end - span.begin, 1u));
    let reg = params.regularizer;
    let nt = length(m.t.xyz);
    let nw = length(m.omega.xyz);
    var out: LossGrad;
    out.loss = desc / n + params.free_weight * free / n + reg * (nt + nw);
    out.g_t = gt / n;
    out.g_omega = gw / n;
    if nt > 0.0 {
        out.g_t += m.t.xyz / nt * reg;
    }
    if nw > 0.0 {
        out.g_omega += m.omega.xyz / nw * reg;
    }
    return out;
}

@compute @workgroup_size(64)
fn adam_step(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let s = wid.x;
    if s >= params.n_instances {
        return;
    }
    var m = motions[s];
    let lg = instance_loss(s, m, lid);
    if lid != 0u {
        return;
    }
    let step = u32(m.m_t.w);
    losses[step * params.n_instances + s] = lg.loss;
    if m.v_omega.w > 0.5 {
        // Stopped: the motion stays, the step count goes on.
        m.m_t.w = f32(step + 1u);
        motions[s] = m;
        return;
    }
    var stall = m.v_t.w + 1.0;
    if step == 0u || lg.loss < m.best_t.w * (1.0 - params.tolerance) {
        stall = 0.0;
    }
    if step == 0u || lg.loss < m.best_t.w {
        m.best_t = vec4<f32>(m.t.xyz, lg.loss);
        m.best_omega = m.omega;
    }
    if params.patience > 0u && stall >= f32(params.patience) {
        m.m_t.w = f32(step + 1u);
        m.v_t.w = stall;
        m.v_omega.w = 1.0;
        motions[s] = m;
        return;
    }
    let n = f32(step + 1u);
    let c1 = 1.0 - pow(params.beta1, n);
    let c2 = 1.0 - pow(params.beta2, n);
    let b1 = params.beta1;
    let b2 = params.beta2;
    m.m_t = vec4<f32>(m.m_t.xyz * b1 + lg.g_t * (1.0 - b1), n);
    m.m_omega = vec4<f32>(m.m_omega.xyz * b1 + lg.g_omega * (1.0 - b1), 0.0);
    m.v_t = vec4<f32>(m.v_t.xyz * b2 + lg.g_t * lg.g_t * (1.0 - b2), stall);
    m.v_omega = vec4<f32>(m.v_omega.xyz * b2 + lg.g_omega * lg.g_omega * (1.0 - b2), 0.0);
    let lr = params.learning_rate;
    m.t = vec4<f32>(m.t.xyz - (m.m_t.xyz / c1) * lr / (sqrt(m.v_t.xyz / c2) + params.epsilon), 0.0);
    m.omega = vec4<f32>(m.omega.xyz - (m.m_omega.xyz / c1) * lr / (sqrt(m.v_omega.xyz / c2) + params.epsilon), 0.0);
    motions[s] = m;
}

@compute @workgroup_size(64)
fn final_loss(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let s = wid.x;
    if s >= params.n_instances {
        return;
    }
    var m = motions[s];
    let loss = instance_loss(s, m, lid).loss;
    if lid != 0u {
        return;
    }
    let step = u32(m.m_t.w);
    losses[step * params.n_instances + s] = loss;
    if step == 0u || loss < m.best_t.w {
        m.best_t = vec4<f32>(m.t.xyz, loss);
        m.best_omega = m.omega;
    }
    m.t = vec4<f32>(m.best_t.xyz, 0.0);
    m.omega = m.best_omega;
    // Every instance is evaluated at its result.
    m.v_omega.w = 0.0;
    motions[s] = m;
}
