//! Sampling MPC (SPEC §5, supplement Algorithm 2). Each iteration samples `M` action sequences
//! of horizon `T` around the current one: sample 0 is the current sequence itself, the others
//! add Gaussian noise that is smoothed over time (an AR(1) process with unit marginal variance,
//! `ε_t = β ε_{t−1} + √(1 − β²) n_t`), scaled per action dimension, shrunk by `noise_decay`
//! each iteration, and clipped to the action bounds. All samples are rolled out and costed in
//! one batch (on the backend), and the sequence is updated by MPPI (the softmax-weighted mean
//! with temperature `λ` on costs normalised to [0, 1] by their range in the batch, so one
//! temperature serves tasks whose losses differ by orders of magnitude) or by keeping the best
//! sample. The result is the best sequence evaluated. Receding-horizon use: execute the first
//! action, [`Mpc::shift`], plan again from the new state (warm start).
//! A seeded generator ([`crate::rng::Rng`]) makes every run reproducible.
//!
//! The per-iteration math (streams, update, best so far) is the kernel contract's,
//! `crate::kernel::mpc`. With dynamics the kernels know, [`Mpc::optimize_prepared`] hands the
//! whole solve to the backend (on the GPU one submission for all iterations); otherwise
//! [`Mpc::optimize`] drives it from the host around any batch evaluator.

use super::PlanError;
use crate::engine::Rollouts;
use crate::kernel::mpc::{self as contract};
use crate::rng::Rng;

pub use crate::kernel::mpc::{MpcProblem, MpcSolution, MpcTimings, Optimizer};

/// MPC settings.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcSettings {
    /// Samples per iteration, M.
    pub samples: usize,
    /// Steps per sequence, T.
    pub horizon: usize,
    /// Iterations, N.
    pub iterations: usize,
    /// Temporal smoothing β of the noise.
    pub smoothing: f32,
    /// Noise scale per action dimension; `None`: the dynamics' own.
    pub noise: Option<Vec<f32>>,
    /// Factor on the noise per iteration.
    pub noise_decay: f32,
    /// The update rule.
    pub optimizer: Optimizer,
    /// Random seed.
    pub seed: u64,
}

impl Default for MpcSettings {
    /// M = 1024, T = 1, N = 20, β = 0.7 (the public planner's), noise × 0.85 per iteration,
    /// MPPI at λ = 0.02. On the bundled goal these bring the pick-and-place plan to its
    /// optimum within the 20 iterations; λ = 0.02 weights the best percent of a batch.
    fn default() -> Self {
        Self {
            samples: 1024,
            horizon: 1,
            iterations: 20,
            smoothing: 0.7,
            noise: None,
            noise_decay: 0.85,
            optimizer: Optimizer::Mppi { temperature: 0.02 },
            seed: 0,
        }
    }
}

/// One optimisation's result.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcResult {
    /// The best sequence, `horizon × action_dim`.
    pub actions: Vec<f32>,
    /// Its cost.
    pub cost: f32,
    /// The best cost after each iteration (non-increasing).
    pub history: Vec<f32>,
    /// Time.
    pub timings: MpcTimings,
}

/// The optimiser's state: the current sequence, bounds and generator.
#[derive(Debug, Clone)]
pub struct Mpc {
    settings: MpcSettings,
    lower: Vec<f32>,
    upper: Vec<f32>,
    noise: Vec<f32>,
    nominal: Vec<f32>,
    rng: Rng,
}

impl Mpc {
    /// An optimiser for actions of `lower.len()` numbers starting from `initial` (one action,
    /// repeated over the horizon).
    pub fn new(
        settings: MpcSettings,
        lower: Vec<f32>,
        upper: Vec<f32>,
        default_noise: Vec<f32>,
        initial: &[f32],
    ) -> Result<Self, PlanError> {
        let a = lower.len();
        let bad = |m: String| Err(PlanError::Settings(m));
        if settings.samples == 0 {
            return bad("zero samples: MPC needs at least one action sequence per iteration".into());
        }
        if settings.horizon == 0 {
            return bad("horizon 0: a plan needs at least one action".into());
        }
        if settings.iterations == 0 {
            return bad("zero iterations".into());
        }
        if settings.samples.saturating_mul(settings.horizon).saturating_mul(a) > 1 << 28 {
            return bad(format!("{} samples × horizon {} is too large a batch", settings.samples, settings.horizon));
        }
        let decay_ok = settings.noise_decay > 0.0 && settings.noise_decay <= 1.0;
        if !(0.0..1.0).contains(&settings.smoothing) || !decay_ok {
            return bad(format!(
                "smoothing {} must be in [0, 1) and noise decay {} in (0, 1]",
                settings.smoothing, settings.noise_decay
            ));
        }
        if let Optimizer::Mppi { temperature } = settings.optimizer {
            if !(temperature > 0.0 && temperature.is_finite()) {
                return bad(format!("MPPI temperature {temperature} must be positive"));
            }
        }
        let noise = settings.noise.clone().unwrap_or(default_noise);
        if noise.len() != a || upper.len() != a || initial.len() != a {
            return bad(format!("noise, bounds and initial action need {a} numbers each"));
        }
        if noise.iter().any(|n| !(n.is_finite() && *n >= 0.0))
            || lower.iter().zip(&upper).any(|(l, u)| !(l.is_finite() && u.is_finite() && l <= u))
        {
            return bad("noise must be finite and non-negative, bounds finite and ordered".into());
        }
        let mut nominal: Vec<f32> = initial.repeat(settings.horizon);
        contract::clip(&mut nominal, &lower, &upper);
        let rng = Rng::new(settings.seed);
        Ok(Self { settings, lower, upper, noise, nominal, rng })
    }

    /// The current sequence, `horizon × action_dim`.
    pub fn nominal(&self) -> &[f32] {
        &self.nominal
    }

    /// The settings.
    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }

    /// A batch of `samples` sequences around the current one (sample 0 is the current one),
    /// with noise scaled by `scale`.
    pub fn sample(&mut self, scale: f32) -> Vec<f32> {
        let base = self.rng.next_u64();
        let (bases, scales) = ([base], [scale]);
        contract::sample_batch(&self.problem(&bases, &scales), &self.nominal, base, scale)
    }

    /// Updates the current sequence from a batch and its costs.
    pub fn update(&mut self, batch: &[f32], costs: &[f32]) {
        contract::update(&mut self.nominal, batch, costs, &self.lower, &self.upper, self.settings.optimizer);
    }

    /// The per-iteration stream bases (one draw each from the generator, as [`Self::sample`]
    /// makes) and noise scales of a solve.
    fn schedule(&mut self) -> (Vec<u64>, Vec<f32>) {
        let n = self.settings.iterations;
        let bases = (0..n).map(|_| self.rng.next_u64()).collect();
        let mut scale = 1.0f32;
        let scales = (0..n)
            .map(|_| {
                let s = scale;
                scale *= self.settings.noise_decay;
                s
            })
            .collect();
        (bases, scales)
    }

    fn problem<'a>(&'a self, bases: &'a [u64], scales: &'a [f32]) -> MpcProblem<'a> {
        MpcProblem {
            samples: self.settings.samples,
            horizon: self.settings.horizon,
            nominal: &self.nominal,
            lower: &self.lower,
            upper: &self.upper,
            noise: &self.noise,
            smoothing: self.settings.smoothing,
            bases,
            scales,
            optimizer: self.settings.optimizer,
        }
    }

    /// Runs the iterations on the host; `evaluate` costs a batch (`samples × horizon ×
    /// action_dim`) and says how long the backend took. Afterwards the current sequence is the
    /// best one found.
    pub fn optimize(&mut self, evaluate: impl FnMut(&[f32]) -> super::BatchCosts) -> Result<MpcResult, PlanError> {
        let (bases, scales) = self.schedule();
        let solution = contract::solve(&self.problem(&bases, &scales), evaluate)?;
        self.finish(solution)
    }

    /// Runs the whole solve on the backend that holds `rollouts` (the GPU records every
    /// iteration in one submission; the CPU runs `crate::kernel::mpc::solve`), with the
    /// same streams as [`Self::optimize`].
    pub fn optimize_prepared(&mut self, rollouts: &Rollouts) -> Result<MpcResult, PlanError> {
        let (bases, scales) = self.schedule();
        let solution = rollouts.solve(&self.problem(&bases, &scales))?;
        self.finish(solution)
    }

    /// Runs the whole solve of pile pushes on `engine`'s backend ([`crate::Engine::solve_pile`]: a
    /// hardware GPU records every iteration in one submission), with the same streams as
    /// [`Self::optimize`].
    pub fn optimize_pile(
        &mut self,
        engine: &crate::Engine,
        problem: &crate::kernel::pile::PileProblem<'_>,
    ) -> Result<MpcResult, PlanError> {
        let (bases, scales) = self.schedule();
        let solution = engine.solve_pile(problem, &self.problem(&bases, &scales))?;
        self.finish(solution)
    }

    fn finish(&mut self, solution: MpcSolution) -> Result<MpcResult, PlanError> {
        if !solution.best_cost.is_finite() {
            return Err(PlanError::NoFiniteCost);
        }
        self.nominal.copy_from_slice(&solution.best);
        Ok(MpcResult {
            actions: solution.best,
            cost: solution.best_cost,
            history: solution.history,
            timings: solution.timings,
        })
    }

    /// Receding horizon: drops the first action (executed) and repeats the last.
    pub fn shift(&mut self) {
        let a = self.lower.len();
        self.nominal.rotate_left(a);
        let n = self.nominal.len();
        if n >= 2 * a {
            let (head, tail) = self.nominal.split_at_mut(n - a);
            tail.copy_from_slice(&head[n - 2 * a..]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quadratic(batch: &[f32]) -> Result<(Vec<f32>, super::super::RolloutTimings), PlanError> {
        Ok((batch.chunks_exact(2).map(|a| (a[0] - 0.3).powi(2) + (a[1] + 0.2).powi(2)).collect(), Default::default()))
    }

    #[test]
    fn finds_a_quadratic_minimum_reproducibly() {
        for optimizer in [Optimizer::Mppi { temperature: 0.02 }, Optimizer::Best] {
            let settings = MpcSettings { samples: 256, optimizer, ..Default::default() };
            let run = || {
                let mut mpc =
                    Mpc::new(settings.clone(), vec![-1.0; 2], vec![1.0; 2], vec![0.2; 2], &[0.0, 0.0]).unwrap();
                mpc.optimize(quadratic).unwrap()
            };
            let (a, b) = (run(), run());
            assert_eq!((&a.actions, &a.history), (&b.actions, &b.history), "same seed, same result");
            assert!(a.cost < 1e-4, "{optimizer:?}: cost {}", a.cost);
            assert!(a.history.windows(2).all(|w| w[1] <= w[0]));
        }
    }

    #[test]
    fn samples_stay_in_bounds_and_shift_repeats_the_last_action() {
        let settings = MpcSettings { samples: 64, horizon: 3, ..Default::default() };
        let mut mpc = Mpc::new(settings, vec![0.0], vec![1.0], vec![5.0], &[0.5]).unwrap();
        let batch = mpc.sample(1.0);
        assert_eq!(batch.len(), 64 * 3);
        assert!(batch.iter().all(|v| (0.0..=1.0).contains(v)));
        assert_eq!(&batch[..3], &[0.5; 3]);
        mpc.nominal = vec![0.1, 0.2, 0.3];
        mpc.shift();
        assert_eq!(mpc.nominal(), &[0.2, 0.3, 0.3]);
    }
}
