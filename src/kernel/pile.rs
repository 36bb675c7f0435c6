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

use glam::Vec2;

/// Most particles a pile rolls out (the shader keeps a sample's particles in workgroup
/// memory: 8 KB at this count).
pub const MAX_PARTICLES: usize = 1024;
/// Most goal particles (a thread's Chamfer loop is particles / 64 × goal particles long:
/// 16 384 steps at the limits, under the ~65 000 one invocation of the software adapter
/// runs correctly).
pub const MAX_GOAL: usize = 1024;

/// The pile models `shaders/pile.wgsl` implements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PileModel {
    /// Action `[x_start, y_start, x_end, y_end]` ([`sweep_step`]).
    Sweep {
        /// Longest push, metres.
        max_length: f32,
        /// Half the pusher's width, metres.
        half_width: f32,
    },
}

impl PileModel {
    /// Action dimensions.
    pub fn action_dim(self) -> usize {
        match self {
            Self::Sweep { .. } => 4,
        }
    }
}

/// A batch of pile rollouts for a backend.
#[derive(Debug, Clone, Copy)]
pub struct PileProblem<'a> {
    /// The pile's particles at the start, table plane (x, y), metres.
    pub particles: &'a [Vec2],
    /// The goal particles, table plane.
    pub goal: &'a [Vec2],
    /// The dynamics.
    pub model: PileModel,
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
        let PileModel::Sweep { max_length, half_width } = self.model;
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
    let PileModel::Sweep { max_length, half_width } = problem.model;
    for action in actions.chunks_exact(problem.model.action_dim()).take(problem.horizon) {
        sweep_step(&mut particles, action, max_length, half_width);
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

    #[test]
    fn problems_and_batches_are_checked() {
        let p = [Vec2::ZERO];
        let model = PileModel::Sweep { max_length: 0.2, half_width: 0.02 };
        let ok = PileProblem { particles: &p, goal: &p, model, horizon: 2 };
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
        assert!(matches!(PileProblem { model: flat, ..ok }.check(), Err(PileError::Push { .. })));
        assert_eq!(PileProblem { horizon: 0, ..ok }.check(), Err(PileError::Horizon));
    }
}
