//! CPU twin of `shaders/track.wgsl`: the tracking loss of SPEC §4 at one keypoint with its
//! analytic gradient and the per-instance Adam step (the rigid motion and its Jacobian are the
//! kernel contract's, `kernel::track`).
//!
//! The gradient follows everything the forward pass computes except the nearest-pixel depth
//! reading (piecewise constant): the projection, the bilinear descriptor taps, the view weights
//! `w_i(r_i)` and their normalisation, and the truncated distance. A point crossing a depth
//! pixel edge or a view's visibility edge jumps; there the gradient is one-sided, as in the
//! autograd of the public pipeline.

pub(crate) mod gram;

use glam::{Vec2, Vec3};
use rayon::prelude::*;

use super::common::{reading, MapData, ViewData};
use crate::kernel::common::map_coord;
use crate::kernel::fuse::{FieldParams, Normalization, EPS};
use crate::kernel::track::{
    apply_motion, InstanceSpan, KeypointTerm, Motion, TrackProblem, TrackSettings, TrackSolution, TrackTimings,
    MAX_VIEWS, VANISHING,
};

/// Buffers [`keypoint_term`] reuses between calls.
#[derive(Debug, Clone, Default)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct TermScratch {
    taps: Vec<Tap>,
    row: Vec<f32>,
}

/// One bilinear tap of a keypoint: a cell of one view's map, its weight (view coefficient
/// times bilinear weight) and the weight's gradient with respect to the point.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Tap {
    /// The view.
    pub view: u32,
    /// The cell (row · width + column) in that view's map.
    pub cell: u32,
    /// Its weight.
    pub weight: f32,
    /// `∂weight / ∂x`.
    pub grad: Vec3,
}

/// The differentiable geometry of a point: fused distance and its gradient, the number of
/// views that see it, and its taps (pushed to `taps`, view by view, corner by corner).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct TapGeometry {
    /// Fused truncated distance (`far` when unseen).
    pub dist: f32,
    /// `∂dist / ∂x`.
    pub dist_grad: Vec3,
    /// Views that see the point.
    pub views: u32,
}

/// One view's part of [`tap_geometry`] before normalisation.
#[derive(Clone, Copy, Default)]
struct ViewPart {
    seen: bool,
    uv: Vec2,
    duv: [Vec3; 2],
    w: f32,
    dw: Vec3,
}

/// The fusion rule's geometry at `x` with derivatives (SPEC §2), the taps of `maps`.
pub(crate) fn tap_geometry(
    x: Vec3,
    views: &[ViewData],
    maps: &[MapData],
    params: &FieldParams,
    taps: &mut Vec<Tap>,
) -> TapGeometry {
    taps.clear();
    let mu = params.mu;
    let mut parts = [ViewPart::default(); MAX_VIEWS];
    let (mut sum_v, mut sum_vw, mut sum_vd) = (0.0f32, 0.0f32, 0.0f32);
    let (mut d_sum_vw, mut d_sum_vd) = (Vec3::ZERO, Vec3::ZERO);
    for (view, part) in views.iter().zip(parts.iter_mut()) {
        let Some((p, uv, r)) = reading(view, x, mu) else { continue };
        let dz = view.rows[2].truncate();
        let w = ((mu - r.abs()).min(0.0) / mu).exp();
        // w depends on r only beyond mu (r > mu here, as r > −mu): ∂w/∂x = (w/mu)·∂z/∂x.
        let dw = if mu - r.abs() < 0.0 { dz * (w / mu) } else { Vec3::ZERO };
        sum_v += 1.0;
        sum_vw += w;
        sum_vd += r.clamp(-mu, mu);
        if r.abs() < mu {
            d_sum_vd -= dz;
        }
        d_sum_vw += dw;
        let [fx, fy, _, _] = view.intrinsics;
        let iz = 1.0 / p.z;
        let du = (view.rows[0].truncate() - dz * (p.x * iz)) * (fx * iz);
        let dv = (view.rows[1].truncate() - dz * (p.y * iz)) * (fy * iz);
        *part = ViewPart { seen: true, uv, duv: [du, dv], w, dw };
    }
    if sum_v == 0.0 {
        return TapGeometry { dist: params.far, dist_grad: Vec3::ZERO, views: 0 };
    }
    let dist = sum_vd / (sum_v + EPS);
    let dist_grad = d_sum_vd / (sum_v + EPS);
    let weighted = params.normalization == Normalization::Weighted;
    let denom = if weighted { sum_vw + EPS } else { sum_v + EPS };
    for (i, ((part, view), map)) in parts.iter().zip(views).zip(maps).enumerate() {
        if !part.seen {
            continue;
        }
        let coef = part.w / denom;
        let mut d_coef = part.dw / denom;
        if weighted {
            d_coef -= d_sum_vw * (part.w / (denom * denom));
        }
        let c = map_coord(part.uv, (view.width, view.height), (map.width, map.height));
        let scale = map_coord(Vec2::ONE, (view.width, view.height), (map.width, map.height));
        let (dcx, dcy) = (part.duv[0] * scale.x, part.duv[1] * scale.y);
        let c0 = c.floor();
        let (a, b) = (c.x - c0.x, c.y - c0.y);
        let (x0, y0) = (c0.x as i64, c0.y as i64);
        let corners = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
        let weights = [(1.0 - a) * (1.0 - b), a * (1.0 - b), (1.0 - a) * b, a * b];
        let grads = [
            -dcx * (1.0 - b) - dcy * (1.0 - a),
            dcx * (1.0 - b) - dcy * a,
            -dcx * b + dcy * (1.0 - a),
            dcx * b + dcy * a,
        ];
        let (w, h) = (map.width as i64, map.height as i64);
        for k in 0..4 {
            let (cx, cy) = corners[k];
            if cx >= 0 && cy >= 0 && cx < w && cy < h {
                taps.push(Tap {
                    view: i as u32,
                    cell: (cy * w + cx) as u32,
                    weight: coef * weights[k],
                    grad: d_coef * weights[k] + grads[k] * coef,
                });
            }
        }
    }
    TapGeometry { dist, dist_grad, views: sum_v as u32 }
}

/// The tracking terms of one keypoint at its moved position `x` (SPEC §4): the descriptor
/// distance `‖f(x) − f⁰‖`, the free-space term `max(valid · d(x), 0)`, and the gradient of
/// `desc + free_weight · free` with respect to `x`.
///
/// An unseen point's fused descriptor is zero (SPEC §2), so its descriptor term is `‖f⁰‖`, with
/// no gradient. (SPEC §4 writes `valid · ‖f − f⁰‖`, which makes an unseen keypoint free: pushing
/// keypoints behind a surface and out of every view is then the cheapest motion, and on the
/// bundled scene the optimiser finds it. Costing them the reference's norm removes that.)
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn keypoint_term(
    x: Vec3,
    reference: &[f32],
    views: &[ViewData],
    maps: &[MapData],
    params: &FieldParams,
    free_weight: f32,
    scratch: &mut TermScratch,
) -> KeypointTerm {
    let TermScratch { taps, row } = scratch;
    let geo = tap_geometry(x, views, maps, params, taps);
    direct_term(x, &geo, taps, reference, maps, free_weight, row)
}

/// [`keypoint_term`] from the keypoint's geometry and taps: the fused descriptor summed over the
/// channels (`row` holds it between calls).
pub(crate) fn direct_term(
    x: Vec3,
    geo: &TapGeometry,
    taps: &[Tap],
    reference: &[f32],
    maps: &[MapData],
    free_weight: f32,
    row: &mut Vec<f32>,
) -> KeypointTerm {
    let c = reference.len();
    row.clear();
    row.resize(c, 0.0);
    for tap in taps.iter() {
        let cell = &maps[tap.view as usize].data[tap.cell as usize * c..][..c];
        for (o, &a) in row.iter_mut().zip(cell) {
            *o += tap.weight * a;
        }
    }
    let (mut dd, mut fr, mut ff, mut rr) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
    for (f, &r) in row.iter_mut().zip(reference) {
        let diff = *f - r;
        dd += diff * diff;
        fr += *f * r;
        ff += *f * *f;
        rr += r * r;
        *f = diff;
    }
    // ∂‖f − f⁰‖/∂x = Σ_taps ∂weight · ((f − f⁰) · A_tap) / ‖f − f⁰‖.
    let mut g = Vec3::ZERO;
    for tap in taps.iter() {
        let cell = &maps[tap.view as usize].data[tap.cell as usize * c..][..c];
        let s: f32 = row.iter().zip(cell).map(|(&d, &a)| d * a).sum();
        g += tap.grad * s;
    }
    finish_term(x, geo, dd, g, ff, fr, rr, free_weight)
}

/// A keypoint's term from `dd = ‖f − f⁰‖²`, `g = Σ_taps ∂weight · ((f − f⁰)·A_tap)`,
/// `ff = ‖f‖²`, `fr = f·f⁰`, `rr = ‖f⁰‖²` and its geometry (both evaluations end here).
#[expect(clippy::too_many_arguments, reason = "the sums a term is made of, named as in the doc")]
pub(crate) fn finish_term(
    x: Vec3,
    geo: &TapGeometry,
    dd: f32,
    g: Vec3,
    ff: f32,
    fr: f32,
    rr: f32,
    free_weight: f32,
) -> KeypointTerm {
    let desc = dd.sqrt();
    let mut grad = if desc > 0.0 { g / desc } else { Vec3::ZERO };
    let seen = geo.views > 0;
    let free = if seen { geo.dist.max(0.0) } else { 0.0 };
    if seen && geo.dist > 0.0 {
        grad += geo.dist_grad * free_weight;
    }
    // A fused descriptor below 1e-6 of its reference's norm (a view whose weight underflowed,
    // r ≫ mu) has no meaningful direction: its squares are float32 subnormals.
    let norms = if ff > VANISHING * VANISHING * rr { (ff * rr).sqrt() } else { 0.0 };
    KeypointTerm {
        point: x,
        desc,
        free,
        grad_x: grad,
        views: geo.views,
        cosine: if norms > 0.0 { fr / norms } else { 0.0 },
        ..Default::default()
    }
}

/// Adam moments and step count of one instance's motion.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct AdamState {
    /// First moments of (t, ω).
    pub m: [Vec3; 2],
    /// Second moments of (t, ω).
    pub v: [Vec3; 2],
    /// Steps taken.
    pub step: u32,
}

/// An instance's loss (SPEC §4, per instance) and its gradient with respect to (t, ω), from
/// its keypoints' terms: `mean(desc) + free_weight · mean(free) + reg · (‖t‖ + ‖ω‖)`.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn instance_loss(terms: &[KeypointTerm], motion: &Motion, settings: &TrackSettings) -> (f32, [Vec3; 2]) {
    let n = terms.len().max(1) as f32;
    let (mut desc, mut free, mut gt, mut gw) = (0.0f32, 0.0f32, Vec3::ZERO, Vec3::ZERO);
    for t in terms {
        desc += t.desc;
        free += t.free;
        gt += t.grad_x;
        gw += t.grad_omega;
    }
    let reg = settings.regularizer;
    let (nt, nw) = (motion.t.length(), motion.omega.length());
    let loss = desc / n + settings.free_weight * free / n + reg * (nt + nw);
    let unit = |v: Vec3, len: f32| if len > 0.0 { v / len } else { Vec3::ZERO };
    (loss, [gt / n + unit(motion.t, nt) * reg, gw / n + unit(motion.omega, nw) * reg])
}

/// One Adam step (PyTorch's form: bias-corrected moments, `eps` added to `√v̂`).
pub(crate) fn adam_step(motion: &mut Motion, state: &mut AdamState, grad: [Vec3; 2], settings: &TrackSettings) {
    state.step += 1;
    let (b1, b2) = (settings.beta1, settings.beta2);
    let c1 = 1.0 - b1.powf(state.step as f32);
    let c2 = 1.0 - b2.powf(state.step as f32);
    let params = [&mut motion.t, &mut motion.omega];
    for (k, p) in params.into_iter().enumerate() {
        state.m[k] = state.m[k] * b1 + grad[k] * (1.0 - b1);
        state.v[k] = state.v[k] * b2 + grad[k] * grad[k] * (1.0 - b2);
        let m_hat = state.m[k] / c1;
        let v_hat = state.v[k] / c2;
        *p -= m_hat * settings.learning_rate / (v_hat.map(f32::sqrt) + settings.epsilon);
    }
}

/// The terms of every keypoint of `span` at `motion`, with the gradient chained to (t, ω).
fn span_terms(
    problem: &TrackProblem<'_>,
    span: &InstanceSpan,
    motion: &Motion,
    views: &[ViewData],
    maps: &[MapData],
    params: &FieldParams,
    out: &mut [KeypointTerm],
) {
    let c = problem.channels;
    let begin = span.begin as usize;
    out.par_iter_mut().enumerate().with_min_len(16).for_each_init(TermScratch::default, |scratch, (j, term)| {
        let k = begin + j;
        let (x, jac) = apply_motion(motion, span.pivot, problem.points[k]);
        let reference = &problem.references[k * c..(k + 1) * c];
        *term = keypoint_term(x, reference, views, maps, params, problem.settings.free_weight, scratch);
        term.grad_omega = jac.transpose() * term.grad_x;
    });
}

/// How the CPU backend evaluates the keypoint terms; both give the same terms (to float
/// rounding, the cached one more accurately).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub enum TermMethod {
    /// Dot products of the tapped cells cached per instance for the frame ([`gram`]): the
    /// channels are read once per cell, not once per iteration.
    #[default]
    Cached,
    /// [`keypoint_term`] at every iteration: the shader's own evaluation, side by side.
    #[cfg_attr(not(feature = "internals"), allow(dead_code, reason = "chosen by the parity tests and benches"))]
    Direct,
}

/// The whole optimisation of SPEC §4 for every instance of `problem` (the shader's host loop:
/// `iterations` × (terms, Adam step), the loss after the last step, and the terms at each
/// instance's best motion, the one of lowest loss among all iterates), with the terms evaluated
/// by `method`.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn solve(
    problem: &TrackProblem<'_>,
    views: &[ViewData],
    maps: &[MapData],
    params: &FieldParams,
    method: TermMethod,
) -> TrackSolution {
    let start = std::time::Instant::now();
    let n = problem.spans.len();
    let iterations = problem.settings.iterations as usize;
    // Instances are independent: with at least as many as threads each runs on its own (no
    // synchronisation inside its 100 iterations), else each spreads its keypoints over the threads.
    let solve_span = |s: usize| solve_span(problem, s, views, maps, params, method);
    let spans: Vec<SpanSolution> = if n >= rayon::current_num_threads() {
        (0..n).into_par_iter().map(solve_span).collect()
    } else {
        (0..n).map(solve_span).collect()
    };
    let mut solution = TrackSolution {
        motions: Vec::with_capacity(n),
        terms: Vec::with_capacity(problem.points.len()),
        loss: vec![0.0f32; (iterations + 1) * n],
        timings: TrackTimings::default(),
    };
    for (s, span) in spans.into_iter().enumerate() {
        solution.motions.push(span.motion);
        solution.terms.extend(span.terms);
        for (it, l) in span.loss.into_iter().enumerate() {
            solution.loss[it * n + s] = l;
        }
        let t = &mut solution.timings;
        (t.terms, t.cache, t.adam) =
            (t.terms + span.timings.terms, t.cache + span.timings.cache, t.adam + span.timings.adam);
    }
    solution.timings.compute = start.elapsed();
    solution
}

/// One instance's share of a [`solve`].
struct SpanSolution {
    motion: Motion,
    terms: Vec<KeypointTerm>,
    loss: Vec<f32>,
    timings: TrackTimings,
}

/// Whether an instance stops early: its loss has not improved by more than `tolerance` of its
/// best for `patience` iterations (`patience` 0: never). Both backends apply this rule.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Convergence {
    best: f32,
    stall: u32,
}

impl Convergence {
    /// Records the loss of iteration `it`; whether the instance has converged.
    pub(crate) fn record(&mut self, it: usize, loss: f32, settings: &TrackSettings) -> bool {
        if it == 0 || loss < self.best * (1.0 - settings.tolerance) {
            self.stall = 0;
        } else {
            self.stall += 1;
        }
        if it == 0 || loss < self.best {
            self.best = loss;
        }
        settings.patience > 0 && self.stall >= settings.patience
    }
}

fn solve_span(
    problem: &TrackProblem<'_>,
    s: usize,
    views: &[ViewData],
    maps: &[MapData],
    params: &FieldParams,
    method: TermMethod,
) -> SpanSolution {
    let span = &problem.spans[s];
    let k = (span.end - span.begin) as usize;
    let iterations = problem.settings.iterations as usize;
    let mut motion = problem.start[s];
    let mut best = (f32::INFINITY, motion);
    let mut state = AdamState::default();
    let mut convergence = Convergence::default();
    let mut terms = vec![KeypointTerm::default(); k];
    let mut loss = Vec::with_capacity(iterations + 1);
    let mut timings = TrackTimings::default();
    let mut cached = match method {
        TermMethod::Cached => Some(CachedSpan::new(problem, span, maps)),
        TermMethod::Direct => None,
    };
    let mut evaluate = |motion: &Motion, out: &mut [KeypointTerm], timings: &mut TrackTimings| match cached
        .as_mut()
        .filter(|c| !c.cache.overflowed())
    {
        Some(cs) => cs.terms(problem, span, motion, views, maps, params, out, timings),
        None => {
            let t0 = std::time::Instant::now();
            span_terms(problem, span, motion, views, maps, params, out);
            timings.terms += t0.elapsed();
        }
    };
    for it in 0..=iterations {
        evaluate(&motion, &mut terms, &mut timings);
        let t0 = std::time::Instant::now();
        let (l, grad) = instance_loss(&terms, &motion, &problem.settings);
        loss.push(l);
        if it == 0 || l < best.0 {
            best = (l, motion);
        }
        let converged = convergence.record(it, l, &problem.settings);
        if it < iterations && !converged {
            adam_step(&mut motion, &mut state, grad, &problem.settings);
        }
        timings.adam += t0.elapsed();
        if converged {
            // The loss stays where it stopped for the iterations not run.
            loss.resize(iterations + 1, l);
            break;
        }
    }
    motion = best.1;
    evaluate(&motion, &mut terms, &mut timings);
    SpanSolution { motion, terms, loss, timings }
}

/// One span's state for [`TermMethod::Cached`]: the cache, each keypoint's reference dots,
/// and reused tap buffers.
struct CachedSpan {
    cache: gram::SpanCache,
    refs: Vec<(Vec<f64>, f64)>,
    taps: Vec<Vec<Tap>>,
    positions: Vec<Vec3>,
    jacobians: Vec<glam::Mat3>,
}

impl CachedSpan {
    fn new(problem: &TrackProblem<'_>, span: &InstanceSpan, maps: &[MapData]) -> Self {
        let c = problem.channels;
        let k = (span.end - span.begin) as usize;
        let refs = &problem.references[span.begin as usize * c..span.end as usize * c];
        Self {
            cache: gram::SpanCache::new(maps),
            refs: gram::reference_norms(refs, c),
            taps: vec![Vec::new(); k],
            positions: vec![Vec3::ZERO; k],
            jacobians: vec![glam::Mat3::ZERO; k],
        }
    }

    #[expect(clippy::too_many_arguments, reason = "the span's inputs, as span_terms takes them")]
    fn terms(
        &mut self,
        problem: &TrackProblem<'_>,
        span: &InstanceSpan,
        motion: &Motion,
        views: &[ViewData],
        maps: &[MapData],
        params: &FieldParams,
        out: &mut [KeypointTerm],
        timings: &mut TrackTimings,
    ) {
        let c = problem.channels;
        let begin = span.begin as usize;
        let t0 = std::time::Instant::now();
        let points = &problem.points[begin..span.end as usize];
        self.positions.par_iter_mut().zip(self.jacobians.par_iter_mut()).zip(points).for_each(|((x, j), &p)| {
            (*x, *j) = apply_motion(motion, span.pivot, p);
        });
        let geos = gram::geometries(&self.positions, views, maps, params, &mut self.taps);
        timings.terms += t0.elapsed();
        let t1 = std::time::Instant::now();
        self.cache.add_cells(&self.taps, maps, c);
        timings.cache += t1.elapsed();
        let t2 = std::time::Instant::now();
        if self.cache.overflowed() {
            span_terms(problem, span, motion, views, maps, params, out);
        } else {
            let cache = &self.cache;
            out.par_iter_mut().zip(self.refs.par_iter_mut()).enumerate().with_min_len(16).for_each(
                |(j, (term, refs))| {
                    let reference = &problem.references[(begin + j) * c..(begin + j + 1) * c];
                    let x = self.positions[j];
                    *term = cache.term(refs, x, &self.taps[j], &geos[j], reference, maps, problem.settings.free_weight);
                    term.grad_omega = self.jacobians[j].transpose() * term.grad_x;
                },
            );
        }
        timings.terms += t2.elapsed();
    }
}
