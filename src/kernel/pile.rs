//! Contract of `shaders/pile.wgsl`: a batch of MPC push sequences rolled out on a pile of many
//! small pieces, each piece a particle on the table plane, and costed by the particles'
//! Chamfer distance to a goal set (issue 27's Collect Debris; the cost of the same group's
//! pile-manipulation work).
//!
//! **The model** ([`PileModel::Sweep`], the closed-form baseline a learned particle model is
//! measured against): a push from `s` along the unit direction `d` for length `L` (capped at
//! `max_length`) with a pusher of half width `w` carries every particle in the rectangle it
//! sweeps, `|across| ≤ w` and `0 ≤ along < L`, to the pusher's face where the push ends,
//! keeping its offset across the push: `p ← p + d (L − along)`. Particles behind the start,
//! beside the band or beyond its end stay. Pieces pile up in a line at the face rather than a
//! ridge, and nothing spills round the pusher's ends: what a rule can say about a pile.
//!
//! **The cost**: with `P` the particles after the last push and `G` the goal particles,
//! `mean_{p∈P} min_{g∈G} |p − g|² + mean_{g∈G} min_{p∈P} |p − g|²` (m²): the first term
//! brings every piece into the goal region, the second covers the region, so a plan cannot
//! win by heaping the pile on one goal point.
//!
//! **The learned model** ([`PileModel::Learned`], [`learned_step`]): the sweep, then a small
//! network that corrects the particles near the pusher, trained on simulated pile pushes
//! (`python -m d3fields.sim learn-pile`). Where the sweep lines the pieces up at the face, real
//! pieces heap into a ridge in front of it and spill round its ends; the network sees, per
//! particle, where the sweep left it and how crowded it is there. For a push from `s` along `d`
//! of capped length `L` with half width `w`, every particle's `along`, `across` as above,
//! `swept` the sweep's test and `q` its position after the sweep:
//! ```text
//! u = swept ? 0 : along − L                     (along the push from its end face)
//! near = −(L + MARGIN) ≤ u ≤ MARGIN and |across| ≤ w + MARGIN        (corrected particles)
//! N(i) = { j ≠ i : |q_j − q_i|² < RADIUS² }     (neighbours after the sweep, on the table)
//! x = S·[u, across, along, L] ++ [swept, |N|/COUNT_SCALE] ++ S·mean_{j∈N} frame(q_j − q_i)
//! δ = W₃ σ(W₂ σ(W₁ x + b₁) + b₂) + b₃           (σ = ReLU; mean over no neighbours is 0)
//! p ← q + (δ.x d + δ.y r) / S                   (near particles; r = (d.y, −d.x), the right)
//! ```
//! with `frame(v) = (v·d, v·r)`, `S` = [`NET_SCALE`]. A neighbour's sums run in index order;
//! `MARGIN` = [`NET_MARGIN`], `RADIUS` = [`NET_RADIUS`]. Weights (safetensors, float32,
//! PyTorch's `[out, in]` row-major): `l1.weight` (16×8), `l1.bias`, `l2.weight` (16×16),
//! `l2.bias`, `l3.weight` (2×16), `l3.bias`, concatenated in that order ([`PileNet::weights`]).

use std::sync::Arc;

use glam::Vec2;

/// Most particles a pile rolls out (the shader keeps a sample's particles in workgroup
/// memory: 8 KB at this count).
pub const MAX_PARTICLES: usize = 1024;
/// Most goal particles (a thread's Chamfer loop is particles / 64 × goal particles long:
/// 16 384 steps at the limits, under the 65 535 one invocation of the software adapter runs
/// correctly; the learned model's neighbour scans add particles / 64 × particles per push,
/// which at the largest piles passes it, so the GPU backend refuses those there).
pub const MAX_GOAL: usize = 1024;

/// Hidden width of the learned pile model (the shader's `NET_HIDDEN`).
pub(crate) const NET_HIDDEN: usize = 16;
/// Inputs per particle of the learned pile model (module doc).
pub(crate) const NET_INPUTS: usize = 8;
/// The learned model's neighbour radius on the table, metres: about a piece's length, so a
/// particle's neighbours are its own piece's and those touching it (1.5 cm trained no better
/// and scanned twice the neighbours in a heap).
pub(crate) const NET_RADIUS: f32 = 0.01;
/// How far beyond the swept band the learned model corrects particles, metres: a heap's
/// depth in front of the face and the spill beside its ends.
pub(crate) const NET_MARGIN: f32 = 0.03;
/// Positions and lengths are fed in units of 5 cm.
pub(crate) const NET_SCALE: f32 = 20.0;
/// Neighbour counts are fed divided by this.
pub(crate) const NET_COUNT_SCALE: f32 = 16.0;
/// The learned model's tensors in order: name and shape (`[out, in]`; biases `[out, 1]`).
pub(crate) const NET_TENSORS: [(&str, [usize; 2]); 6] = [
    ("l1.weight", [NET_HIDDEN, NET_INPUTS]),
    ("l1.bias", [NET_HIDDEN, 1]),
    ("l2.weight", [NET_HIDDEN, NET_HIDDEN]),
    ("l2.bias", [NET_HIDDEN, 1]),
    ("l3.weight", [2, NET_HIDDEN]),
    ("l3.bias", [2, 1]),
];
/// Where each of [`NET_TENSORS`] starts in the flat weights, and (last) their count.
pub(crate) const NET_OFFSETS: [usize; 7] = {
    let mut o = [0usize; 7];
    let mut i = 0;
    while i < NET_TENSORS.len() {
        o[i + 1] = o[i] + NET_TENSORS[i].1[0] * NET_TENSORS[i].1[1];
        i += 1;
    }
    o
};
/// The learned model's weight count.
pub(crate) const NET_WEIGHTS: usize = NET_OFFSETS[6];

/// The pile models `shaders/pile.wgsl` implements. Both take the action `[x_start, y_start,
/// x_end, y_end]`.
#[derive(Debug, Clone, PartialEq)]
pub enum PileModel {
    /// The closed-form sweep ([`sweep_step`]).
    Sweep {
        /// Longest push, metres.
        max_length: f32,
        /// Half the pusher's width, metres.
        half_width: f32,
    },
    /// The sweep corrected by a learned network ([`learned_step`]): per particle near the
    /// pusher, its place after the sweep in the push's frame, the push's length, whether it was
    /// swept, and its neighbours' count and mean offset within 1 cm, through two ReLU layers of
    /// 16 to a correction. Weights (float32, `[out, in]`): `l1.weight` (16×8), `l1.bias` (16),
    /// `l2.weight` (16×16), `l2.bias` (16), `l3.weight` (2×16), `l3.bias` (2).
    Learned {
        /// Longest push, metres.
        max_length: f32,
        /// Half the pusher's width, metres.
        half_width: f32,
        /// The weights.
        net: Arc<PileNet>,
    },
}

impl PileModel {
    /// Action dimensions.
    pub fn action_dim(&self) -> usize {
        4
    }

    /// The pusher: the longest push and half its width, metres.
    pub fn pusher(&self) -> (f32, f32) {
        match self {
            Self::Sweep { max_length, half_width } | Self::Learned { max_length, half_width, .. } => {
                (*max_length, *half_width)
            }
        }
    }

    /// One push of this model on `particles` ([`sweep_step`] or [`learned_step`]; `work` is the
    /// learned step's scratch).
    pub fn step(&self, particles: &mut [Vec2], action: &[f32], work: &mut PileWork) {
        match self {
            Self::Sweep { max_length, half_width } => sweep_step(particles, action, *max_length, *half_width),
            Self::Learned { max_length, half_width, net } => {
                learned_step(particles, action, *max_length, *half_width, net, work)
            }
        }
    }

    /// The learned model's weights, if it is one.
    pub fn net(&self) -> Option<&PileNet> {
        match self {
            Self::Sweep { .. } => None,
            Self::Learned { net, .. } => Some(net),
        }
    }
}

/// The learned pile model's weights (module doc), checked.
#[derive(Debug, Clone, PartialEq)]
pub struct PileNet {
    weights: Vec<f32>,
    /// The CPU's copy of the three weight matrices, transposed (`in × out`): a layer then runs
    /// over all its outputs at once (one vector register at 16) while each output still sums
    /// its inputs in order, so the results are the row-major dot products' bit for bit.
    transposed: [Vec<f32>; 3],
}

/// Why pile-model weights are rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PileNetError {
    /// A tensor is missing.
    #[error("pile model: tensor '{0}' is missing")]
    Missing(&'static str),
    /// A tensor has another shape.
    #[error("pile model: tensor '{name}' has shape {got:?}, expected {want:?} (hidden width {NET_HIDDEN})")]
    Shape {
        /// The tensor.
        name: &'static str,
        /// Its shape.
        got: Vec<usize>,
        /// The shape wanted.
        want: Vec<usize>,
    },
    /// A weight is NaN or infinite.
    #[error("pile model: tensor '{0}' holds a non-finite weight")]
    NonFinite(&'static str),
}

super::weights::tensor_fault_of!(PileNetError);

impl PileNet {
    /// The model from named tensors (name, shape, values), checked against those
    /// [`PileModel::Learned`] lists; a bias may be given as a vector (`[n]`) or a column
    /// (`[n, 1]`).
    pub fn from_tensors<'a>(
        mut get: impl FnMut(&str) -> Option<(&'a [usize], &'a [f32])>,
    ) -> Result<Self, PileNetError> {
        let mut weights = Vec::with_capacity(NET_WEIGHTS);
        for (name, shape) in NET_TENSORS {
            let values = super::weights::checked(get(name), shape).map_err(|fault| PileNetError::of(name, fault))?;
            weights.extend_from_slice(values);
        }
        // The weight matrices are the even tensors; the biases between them.
        let transposed = [0, 2, 4].map(|i| {
            let [rows, cols] = NET_TENSORS[i].1;
            let w = &weights[NET_OFFSETS[i]..NET_OFFSETS[i + 1]];
            (0..rows * cols).map(|j| w[(j % rows) * cols + j / rows]).collect()
        });
        Ok(Self { weights, transposed })
    }

    /// The flat weights (the shader's `net` buffer): the tensors one after another.
    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    /// The correction `δ` (push frame, units of `1/NET_SCALE` m) for inputs `x` (module doc):
    /// each output sums its inputs in order, then adds its bias, as the shader's loops do.
    pub fn forward(&self, x: &[f32; NET_INPUTS]) -> [f32; 2] {
        // The same code with 256-bit vectors where the CPU has them; no FMA, so the roundings
        // are the plain build's.
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            #[target_feature(enable = "avx2")]
            unsafe fn wide(net: &PileNet, x: &[f32; NET_INPUTS]) -> [f32; 2] {
                net.forward_body(x)
            }
            // SAFETY: the CPU has AVX2 (checked), all `wide` needs.
            return unsafe { wide(self, x) };
        }
        self.forward_body(x)
    }

    #[inline(always)]
    fn forward_body(&self, x: &[f32; NET_INPUTS]) -> [f32; 2] {
        let b = |i: usize| &self.weights[NET_OFFSETS[i]..NET_OFFSETS[i + 1]];
        let h1: [f32; NET_HIDDEN] = dense(&self.transposed[0], b(1), x, true);
        let h2: [f32; NET_HIDDEN] = dense(&self.transposed[1], b(3), &h1, true);
        dense(&self.transposed[2], b(5), &h2, false)
    }
}

/// `W x + b` from the transposed weights `wt` (`I × O`), ReLU when `relu`: each output sums
/// `w·x` over the inputs in order from 0, then adds its bias.
#[inline(always)]
fn dense<const I: usize, const O: usize>(wt: &[f32], b: &[f32], x: &[f32; I], relu: bool) -> [f32; O] {
    let mut acc = [0.0f32; O];
    for (xk, w) in x.iter().zip(wt.chunks_exact(O)) {
        for o in 0..O {
            acc[o] += w[o] * xk;
        }
    }
    for (a, b) in acc.iter_mut().zip(b) {
        *a += b;
        if relu {
            *a = a.max(0.0);
        }
    }
    acc
}

/// A batch of pile rollouts for a backend.
#[derive(Debug, Clone, Copy)]
pub struct PileProblem<'a> {
    /// The pile's particles at the start, table plane (x, y), metres.
    pub particles: &'a [Vec2],
    /// The goal particles, table plane.
    pub goal: &'a [Vec2],
    /// The dynamics.
    pub model: &'a PileModel,
    /// Pushes per sequence.
    pub horizon: usize,
}

/// Why a pile problem or batch is rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PileError {
    /// No particles or no goal particles, or more than the kernel holds.
    #[error(
        "{particles} particles and {goal} goal particles: a pile rollout needs 1 to {MAX_PARTICLES} of each (at most {MAX_GOAL} goal particles)"
    )]
    Particles {
        /// Particles.
        particles: usize,
        /// Goal particles.
        goal: usize,
    },
    /// A particle or goal particle is NaN or infinite.
    #[error("pile particles and goal particles must be finite")]
    NonFinite,
    /// A push model with a non-positive length or width.
    #[error("pile push length {max_length} and pusher half-width {half_width} must be positive and finite")]
    Push {
        /// Longest push.
        max_length: f32,
        /// Half the pusher's width.
        half_width: f32,
    },
    /// Horizon 0.
    #[error("horizon 0: a pile rollout needs at least one push")]
    Horizon,
    /// A batch that is not whole sequences, or non-finite actions.
    #[error("{values} action values for horizon {horizon} × {per_action} per action (all finite)")]
    Actions {
        /// Values given.
        values: usize,
        /// The horizon.
        horizon: usize,
        /// Values per action.
        per_action: usize,
    },
}

impl PileProblem<'_> {
    /// Checks the problem (not yet a batch: [`Self::samples`]).
    pub fn check(&self) -> Result<(), PileError> {
        let (n, g) = (self.particles.len(), self.goal.len());
        if n == 0 || g == 0 || n > MAX_PARTICLES || g > MAX_GOAL {
            return Err(PileError::Particles { particles: n, goal: g });
        }
        if self.particles.iter().chain(self.goal).any(|p| !p.is_finite()) {
            return Err(PileError::NonFinite);
        }
        let (max_length, half_width) = self.model.pusher();
        if !(max_length > 0.0 && max_length.is_finite() && half_width > 0.0 && half_width.is_finite()) {
            return Err(PileError::Push { max_length, half_width });
        }
        if self.horizon == 0 {
            return Err(PileError::Horizon);
        }
        Ok(())
    }

    /// The samples in a batch of `actions` (`samples × horizon × action_dim` finite numbers),
    /// checked.
    pub fn samples(&self, actions: &[f32]) -> Result<usize, PileError> {
        let per = self.horizon * self.model.action_dim();
        if per == 0 || !actions.len().is_multiple_of(per) || actions.iter().any(|a| !a.is_finite()) {
            return Err(PileError::Actions {
                values: actions.len(),
                horizon: self.horizon,
                per_action: self.model.action_dim(),
            });
        }
        Ok(actions.len() / per)
    }
}

/// One push of [`PileModel::Sweep`] on `particles` (module doc); a push too short to have a
/// direction moves nothing.
pub fn sweep_step(particles: &mut [Vec2], action: &[f32], max_length: f32, half_width: f32) {
    let Some((start, dir, length)) = super::rollout::push_geometry(action, max_length) else {
        return;
    };
    for p in particles {
        let (along, across) = push_frame(*p, start, dir);
        if across.abs() <= half_width && along >= 0.0 && along < length {
            *p += dir * (length - along);
        }
    }
}

/// Scratch a sample's learned steps reuse: per particle its push-frame numbers, the neighbour
/// grid, the corrected positions.
#[derive(Debug, Default)]
pub struct PileWork {
    /// Per particle: `u`, `across`, `along`, `swept` (module doc).
    frame: Vec<[f32; 4]>,
    /// Per particle its grid cell (row, column) and index, sorted.
    cells: Vec<(i32, i32, u32)>,
    /// Positions after the step, before they replace the pile's.
    moved: Vec<Vec2>,
}

/// The grid cell of `p` for the neighbour search: cells of [`NET_RADIUS`], so a particle's
/// neighbours lie in its own and the eight around it (casts saturate far away, where cells
/// merge: candidates are still tested by distance).
#[inline]
fn cell(p: Vec2) -> (i32, i32) {
    ((p.y / NET_RADIUS).floor() as i32, (p.x / NET_RADIUS).floor() as i32)
}

/// One push of [`PileModel::Learned`] on `particles` (module doc): the sweep, then the
/// network's correction of the particles near the pusher. The CPU layout: neighbours from a
/// grid of sorted cells of the particles near the corrected region (a particle scans the nine
/// cells around it, not the pile); their sums run in the cells' order, the shader's in index
/// order, so the two differ by float32 rounding.
pub fn learned_step(
    particles: &mut [Vec2],
    action: &[f32],
    max_length: f32,
    half_width: f32,
    net: &PileNet,
    work: &mut PileWork,
) {
    let Some((start, dir, length)) = super::rollout::push_geometry(action, max_length) else {
        return;
    };
    work.frame.clear();
    work.cells.clear();
    let mut any_near = false;
    let band = half_width + NET_MARGIN;
    // A neighbour of a corrected particle lies within the radius of the corrected region: only
    // those particles enter the grid (a millimetre more, for the frame's rounding).
    let reach = NET_RADIUS + 1e-3;
    for (i, p) in particles.iter_mut().enumerate() {
        let (along, across) = push_frame(*p, start, dir);
        let swept = across.abs() <= half_width && along >= 0.0 && along < length;
        if swept {
            *p += dir * (length - along);
        }
        let u = if swept { 0.0 } else { along - length };
        any_near |= near(u, across, length, band, 0.0);
        if near(u, across, length, band, reach) {
            let (r, c) = cell(*p);
            work.cells.push((r, c, i as u32));
        }
        work.frame.push([u, across, along, if swept { 1.0 } else { 0.0 }]);
    }
    if !any_near {
        return;
    }
    work.cells.sort_unstable();
    work.moved.clear();
    work.moved.extend_from_slice(particles);
    let right = Vec2::new(dir.y, -dir.x);
    let r2 = NET_RADIUS * NET_RADIUS;
    for (i, &q) in particles.iter().enumerate() {
        let [u, across, along, swept] = work.frame[i];
        if !near(u, across, length, band, 0.0) {
            continue;
        }
        let (row, col) = cell(q);
        let (mut n, mut su, mut sv) = (0.0f32, 0.0f32, 0.0f32);
        // The rows above, at and below (once each where the cast saturated), and in each the
        // cells left, at and right: one run of the sorted cells.
        let (up, down) = (row.saturating_sub(1), row.saturating_add(1));
        let rows = [Some(up), (row != up).then_some(row), (down != row).then_some(down)];
        for r in rows.into_iter().flatten() {
            let lo = work.cells.partition_point(|&(cr, cc, _)| (cr, cc) < (r, col.saturating_sub(1)));
            let hi = work.cells.partition_point(|&(cr, cc, _)| (cr, cc) <= (r, col.saturating_add(1)));
            for &(_, _, j) in &work.cells[lo..hi] {
                let j = j as usize;
                if j == i {
                    continue;
                }
                let v = particles[j] - q;
                if v.x * v.x + v.y * v.y < r2 {
                    n += 1.0;
                    su += v.x * dir.x + v.y * dir.y;
                    sv += v.x * dir.y - v.y * dir.x;
                }
            }
        }
        let k = n.max(1.0);
        let x = [
            u * NET_SCALE,
            across * NET_SCALE,
            along * NET_SCALE,
            length * NET_SCALE,
            swept,
            n / NET_COUNT_SCALE,
            su / k * NET_SCALE,
            sv / k * NET_SCALE,
        ];
        let [dx, dy] = net.forward(&x);
        work.moved[i] = q + (dir * dx + right * dy) / NET_SCALE;
    }
    particles.copy_from_slice(&work.moved);
}

/// Whether the learned model corrects a particle at `u`, `across` (module doc), the region
/// grown by `grow` metres on every side.
#[inline]
fn near(u: f32, across: f32, length: f32, band: f32, grow: f32) -> bool {
    u >= -(length + NET_MARGIN + grow) && u <= NET_MARGIN + grow && across.abs() <= band + grow
}

/// `p` in the push's frame: how far along the push from `start`, and across it (positive to
/// the right), as the shader computes them.
#[inline]
pub(crate) fn push_frame(p: Vec2, start: Vec2, dir: Vec2) -> (f32, f32) {
    let r = p - start;
    (r.x * dir.x + r.y * dir.y, r.x * dir.y - r.y * dir.x)
}

/// The Chamfer cost of `particles` against `goal` (module doc; both non-empty). The squared
/// distance is `dx² + dy²` and the sums run in index order, the shader's per-thread order
/// within its reduction.
pub fn chamfer(particles: &[Vec2], goal: &[Vec2]) -> f32 {
    let nearest = |p: Vec2, set: &[Vec2]| {
        set.iter().fold(f32::INFINITY, |m, q| {
            let (dx, dy) = (p.x - q.x, p.y - q.y);
            m.min(dx * dx + dy * dy)
        })
    };
    let forward: f32 = particles.iter().map(|&p| nearest(p, goal)).sum();
    let backward: f32 = goal.iter().map(|&g| nearest(g, particles)).sum();
    forward / particles.len() as f32 + backward / goal.len() as f32
}

/// Where one sample's sequence (`horizon × action_dim` numbers) leaves the particles.
pub fn roll_out(problem: &PileProblem<'_>, actions: &[f32]) -> Vec<Vec2> {
    let mut particles = problem.particles.to_vec();
    let mut work = PileWork::default();
    for action in actions.chunks_exact(problem.model.action_dim()).take(problem.horizon) {
        problem.model.step(&mut particles, action, &mut work);
    }
    particles
}

/// One sample's cost: its rollout's [`chamfer`] against the goal.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn sample_cost(problem: &PileProblem<'_>, actions: &[f32]) -> f32 {
    chamfer(&roll_out(problem, actions), problem.goal)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_push_carries_what_it_sweeps_to_its_face() {
        let mut p = vec![
            Vec2::new(0.05, 0.0),   // in the band: carried to x = 0.2
            Vec2::new(0.05, 0.03),  // beside it (half width 0.02): stays
            Vec2::new(-0.01, 0.0),  // behind the start: stays
            Vec2::new(0.25, 0.0),   // beyond the end: stays
            Vec2::new(0.10, -0.02), // on the band's edge: carried
        ];
        sweep_step(&mut p, &[0.0, 0.0, 0.2, 0.0], 0.3, 0.02);
        let want = [(0.2, 0.0), (0.05, 0.03), (-0.01, 0.0), (0.25, 0.0), (0.2, -0.02)];
        for (got, want) in p.iter().zip(want) {
            assert!((*got - Vec2::from(want)).length() < 1e-6, "{got} against {want:?}");
        }
        // Capped at the longest push; a push with no length moves nothing.
        let mut q = vec![Vec2::new(0.05, 0.0)];
        sweep_step(&mut q, &[0.0, 0.0, 1.0, 0.0], 0.3, 0.02);
        assert!((q[0].x - 0.3).abs() < 1e-6);
        sweep_step(&mut q, &[0.3, 0.0, 0.3, 0.0], 0.3, 0.02);
        assert!((q[0].x - 0.3).abs() < 1e-6);
    }

    #[test]
    fn the_chamfer_cost_is_zero_on_the_goal_and_charges_both_ways() {
        let goal = [Vec2::new(0.0, 0.0), Vec2::new(0.1, 0.0)];
        assert_eq!(chamfer(&goal, &goal), 0.0);
        // Every piece on one goal point: the other is 0.1 m from the pile.
        let heaped = [Vec2::new(0.0, 0.0); 3];
        assert!((chamfer(&heaped, &goal) - 0.01 / 2.0).abs() < 1e-8);
        // A piece 0.2 m from the second goal point: charged 0.04 / 2 one way; that goal point's
        // nearest piece is the other one, 0.1 m away.
        let off = [Vec2::new(0.0, 0.0), Vec2::new(0.1, 0.2)];
        assert!((chamfer(&off, &goal) - (0.04 / 2.0 + 0.01 / 2.0)).abs() < 1e-7);
    }

    /// Named tensors: name, shape, values.
    type Tensors = Vec<(&'static str, Vec<usize>, Vec<f32>)>;

    fn net_with(value: f32) -> PileNet {
        let tensors: Tensors =
            NET_TENSORS.iter().map(|(name, [r, c])| (*name, vec![*r, *c], vec![value; r * c])).collect();
        PileNet::from_tensors(|n| tensors.iter().find(|t| t.0 == n).map(|t| (t.1.as_slice(), t.2.as_slice()))).unwrap()
    }

    #[test]
    fn the_learned_step_is_the_sweep_plus_a_correction_near_the_pusher() {
        let p: Vec<Vec2> = (0..35).map(|i| Vec2::new(-0.05 + 0.005 * i as f32, 0.002 * (i % 7) as f32)).collect();
        let far = [Vec2::new(0.5, 0.5), Vec2::new(-0.4, 0.0)];
        let all: Vec<Vec2> = p.iter().chain(&far).copied().collect();
        let action = [-0.06, 0.0, 0.1, 0.0];
        let mut swept = all.clone();
        sweep_step(&mut swept, &action, 0.2, 0.03);
        // Zero weights: no correction, the sweep exactly.
        let mut learned = all.clone();
        learned_step(&mut learned, &action, 0.2, 0.03, &net_with(0.0), &mut PileWork::default());
        assert_eq!(learned, swept);
        // Positive weights: every particle of the pile (all in the corrected region) moves
        // forward and to the right by the same positive outputs; the far ones stay where the
        // sweep left them.
        let mut moved = all.clone();
        learned_step(&mut moved, &action, 0.2, 0.03, &net_with(0.01), &mut PileWork::default());
        for (i, (m, s)) in moved.iter().zip(&swept).enumerate() {
            if i >= p.len() {
                assert_eq!(m, s, "far particle {i}");
            } else {
                assert!(m.x > s.x && m.y < s.y, "particle {i}: {m} against the sweep's {s}");
            }
        }
        // A push too short to have a direction moves nothing.
        let mut still = all.clone();
        learned_step(&mut still, &[0.0, 0.0, 0.0, 0.0], 0.2, 0.03, &net_with(0.01), &mut PileWork::default());
        assert_eq!(still, all);
    }

    /// The shader's constants and tensor offsets are this contract's.
    #[test]
    fn the_shader_uses_the_contracts_constants() {
        let wgsl = include_str!("../../shaders/pile.wgsl");
        let value = |name: &str| -> &str {
            let line =
                wgsl.lines().find(|l| l.starts_with(&format!("const {name}: "))).unwrap_or_else(|| panic!("{name}"));
            line.rsplit(' ').next().unwrap().trim_end_matches(';')
        };
        let int = |name: &str| value(name).trim_end_matches('u').parse::<usize>().unwrap();
        let float = |name: &str| value(name).parse::<f32>().unwrap();
        for (i, name) in ["W1", "B1", "W2", "B2", "W3", "B3"].into_iter().enumerate() {
            assert_eq!(int(name), NET_OFFSETS[i], "{name} ({})", NET_TENSORS[i].0);
        }
        assert_eq!(int("NET_HIDDEN"), NET_HIDDEN);
        assert_eq!(int("NET_INPUTS"), NET_INPUTS);
        assert_eq!(int("MAX_PARTICLES"), MAX_PARTICLES);
        assert_eq!(int("PER_THREAD") * int("WG"), MAX_PARTICLES);
        assert_eq!(float("NET_RADIUS"), NET_RADIUS);
        assert_eq!(float("NET_MARGIN"), NET_MARGIN);
        assert_eq!(float("NET_SCALE"), NET_SCALE);
        assert_eq!(float("NET_COUNT_SCALE"), NET_COUNT_SCALE);
    }

    #[test]
    fn pile_weights_are_checked() {
        let good: Tensors = NET_TENSORS.iter().map(|(name, [r, c])| (*name, vec![*r, *c], vec![0.0; r * c])).collect();
        let with = |edit: &dyn Fn(&mut Tensors)| {
            let mut t = good.clone();
            edit(&mut t);
            PileNet::from_tensors(|n| t.iter().find(|x| x.0 == n).map(|x| (x.1.as_slice(), x.2.as_slice())))
        };
        assert!(with(&|_| {}).is_ok());
        assert_eq!(with(&|t| t.retain(|x| x.0 != "l2.bias")), Err(PileNetError::Missing("l2.bias")));
        assert!(matches!(with(&|t| t[0].1 = vec![8, 16]), Err(PileNetError::Shape { name: "l1.weight", .. })));
        assert_eq!(with(&|t| t[4].2[3] = f32::NAN), Err(PileNetError::NonFinite("l3.weight")));
        // A bias as a vector is accepted.
        assert!(with(&|t| t[1].1 = vec![NET_HIDDEN]).is_ok());
    }

    #[test]
    fn problems_and_batches_are_checked() {
        let p = [Vec2::ZERO];
        let model = PileModel::Sweep { max_length: 0.2, half_width: 0.02 };
        let ok = PileProblem { particles: &p, goal: &p, model: &model, horizon: 2 };
        assert!(ok.check().is_ok());
        assert_eq!(ok.samples(&[0.0; 16]), Ok(2));
        assert!(matches!(ok.samples(&[0.0; 6]), Err(PileError::Actions { .. })));
        assert!(matches!(ok.samples(&[f32::NAN; 8]), Err(PileError::Actions { .. })));
        let none = PileProblem { particles: &[], ..ok };
        assert!(matches!(none.check(), Err(PileError::Particles { particles: 0, .. })));
        let many = vec![Vec2::ZERO; MAX_PARTICLES + 1];
        assert!(matches!(PileProblem { particles: &many, ..ok }.check(), Err(PileError::Particles { .. })));
        let nan = [Vec2::new(f32::NAN, 0.0)];
        assert_eq!(PileProblem { goal: &nan, ..ok }.check(), Err(PileError::NonFinite));
        let flat = PileModel::Sweep { max_length: 0.2, half_width: 0.0 };
        assert!(matches!(PileProblem { model: &flat, ..ok }.check(), Err(PileError::Push { .. })));
        assert_eq!(PileProblem { horizon: 0, ..ok }.check(), Err(PileError::Horizon));
    }
}
