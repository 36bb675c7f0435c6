//! Contract of `shaders/mpc.wgsl`: a whole sampling-MPC solve (SPEC §5, supplement Algorithm 2)
//! over a prepared rollout problem, and the per-iteration math every path shares: drawing a
//! batch around the current sequence from per-sample streams, the MPPI (or best-sample) update,
//! the best sequence so far.
//!
//! Iteration `i` draws sample `m ≥ 1` from its own SplitMix64 stream, seeded
//! [`sample_seed`]`(bases[i], m)`; sample 0 is the current sequence. Per step `t` and action
//! dimension `d` the noise is the AR(1) process `ε_t = β ε_{t−1} + √(1 − β²) n_t` (`ε_0 = n_0`),
//! `n` the stream's standard normals in order (Box–Muller pairs), and the sample is
//! `clamp(nominal + scales[i] · noise_d · ε, lower_d, upper_d)`. The batch is rolled out and
//! costed; the best finite cost (first on ties) replaces the best so far when lower; MPPI sets
//! the sequence to the softmax-weighted mean (weights `exp(−ĉ / λ)` on costs range-normalised
//! over the batch's finite ones, clipped to the bounds), `Best` to the lowest-cost sample.
//!
//! [`solve`] runs that loop on the host around any batch evaluator (the CPU backend's
//! rollouts, the GPU's when a batch does not fit one binding, dynamics the kernels do not
//! know); the GPU kernel records every iteration (sampling, rollouts, update) in one submission
//! and draws the same streams (64-bit arithmetic emulated on u32 pairs; its normals are float32,
//! the host's float64 rounded, so samples agree to a few ulps and MPPI means, summed in float32
//! there and float64 here, to about 1e-6).

use std::time::{Duration, Instant};

use crate::rng::Rng;

use super::rollout::RolloutTimings;

/// How the sequence is updated from a batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Optimizer {
    /// Softmax-weighted mean, weights `exp(−ĉ / λ)` on range-normalised costs ĉ.
    Mppi {
        /// λ.
        temperature: f32,
    },
    /// The lowest-cost sample.
    Best,
}

/// Most numbers per action the device kernel takes (the AR(1) state per dimension lives in
/// registers).
pub(crate) const MAX_ACTION_DIM: usize = 8;

/// The multiplier that spreads sample indices over stream seeds.
const SPREAD: u64 = 0x9E37_79B9_7F4A_7C15;

/// The seed of sample `m`'s stream in an iteration drawn with `base`.
pub(crate) fn sample_seed(base: u64, m: usize) -> u64 {
    base ^ (m as u64 + 1).wrapping_mul(SPREAD)
}

/// A solve over a prepared rollout problem: the starting sequence, bounds, noise and the
/// per-iteration stream bases and noise scales.
#[derive(Debug, Clone, Copy)]
pub struct MpcProblem<'a> {
    /// Samples per iteration, M (sample 0 is the current sequence).
    pub samples: usize,
    /// Steps per sequence, T.
    pub horizon: usize,
    /// The starting sequence, `horizon × action_dim` (within the bounds).
    pub nominal: &'a [f32],
    /// Lower bound per action dimension.
    pub lower: &'a [f32],
    /// Upper bound per action dimension.
    pub upper: &'a [f32],
    /// Noise scale per action dimension.
    pub noise: &'a [f32],
    /// Temporal smoothing β of the noise, in [0, 1).
    pub smoothing: f32,
    /// Per iteration the base of its sample streams.
    pub bases: &'a [u64],
    /// Per iteration the factor on the noise.
    pub scales: &'a [f32],
    /// The update rule.
    pub optimizer: Optimizer,
}

impl MpcProblem<'_> {
    /// Numbers per action.
    pub fn action_dim(&self) -> usize {
        self.lower.len()
    }

    /// Iterations, N.
    pub fn iterations(&self) -> usize {
        self.bases.len()
    }

    /// Numbers per sequence.
    pub fn per_sample(&self) -> usize {
        self.horizon * self.action_dim()
    }

    /// Whether the parts agree (the planner builds them so; a backend refuses otherwise).
    pub fn check(&self) -> Result<(), super::rollout::RolloutError> {
        use super::rollout::RolloutError::Solve;
        let a = self.action_dim();
        if self.samples == 0 || self.horizon == 0 || a == 0 || self.bases.is_empty() {
            return Err(Solve("an MPC solve needs samples, a horizon, action numbers and iterations".into()));
        }
        if self.upper.len() != a || self.noise.len() != a || self.nominal.len() != self.per_sample() {
            return Err(Solve(format!(
                "bounds, noise and the {}-step sequence need {a} numbers per action",
                self.horizon
            )));
        }
        if self.scales.len() != self.bases.len() {
            return Err(Solve(format!("{} noise scales for {} iterations", self.scales.len(), self.bases.len())));
        }
        if !(0.0..1.0).contains(&self.smoothing) {
            return Err(Solve(format!("smoothing {} must be in [0, 1)", self.smoothing)));
        }
        Ok(())
    }
}

/// Where a solve's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MpcTimings {
    /// Sampling the batches (zero when the device samples).
    pub sampling: Duration,
    /// Rolling out and costing (the backend's share; on the device, the whole solve).
    pub rollout: RolloutTimings,
    /// Updating the sequence (zero when the device updates).
    pub update: Duration,
    /// Host round trips: one per iteration when the host drives the loop, one per solve when the
    /// device does.
    pub round_trips: usize,
}

/// A solve's result.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcSolution {
    /// The best sequence evaluated, `horizon × action_dim`.
    pub best: Vec<f32>,
    /// Its cost (∞ when no sample had a finite cost).
    pub best_cost: f32,
    /// The best cost after each iteration (non-increasing).
    pub history: Vec<f32>,
    /// Where the time went.
    pub timings: MpcTimings,
}

/// A batch of `samples` sequences around `nominal` (sample 0 is `nominal` itself) from streams
/// seeded with `base`, noise scaled by `scale`.
pub(crate) fn sample_batch(p: &MpcProblem<'_>, nominal: &[f32], base: u64, scale: f32) -> Vec<f32> {
    use rayon::prelude::*;
    let (t_len, a) = (p.horizon, p.action_dim());
    let per = t_len * a;
    let beta = p.smoothing;
    let fresh = (1.0 - beta * beta).sqrt();
    let mut out = vec![0.0f32; p.samples * per];
    out[..per].copy_from_slice(nominal);
    // Every sample has its own stream, so samples are drawn in parallel and the batch does not
    // depend on the thread count.
    out[per..].par_chunks_mut(per).enumerate().for_each(|(i, seq)| {
        let mut rng = Rng::new(sample_seed(base, i + 1));
        let mut eps = vec![0.0f32; a];
        for t in 0..t_len {
            for (d, e) in eps.iter_mut().enumerate() {
                let n = rng.normal();
                *e = if t == 0 { n } else { beta * *e + fresh * n };
                let v = nominal[t * a + d] + scale * p.noise[d] * *e;
                seq[t * a + d] = v.clamp(p.lower[d], p.upper[d]);
            }
        }
    });
    out
}

/// The lowest finite cost and its index (the first on ties); `(0, ∞)` when none is finite.
pub(crate) fn best_of(costs: &[f32]) -> (usize, f32) {
    costs.iter().enumerate().fold((0, f32::INFINITY), |b, (i, &c)| if c < b.1 { (i, c) } else { b })
}

/// Clamps each number of a sequence to its dimension's bounds.
pub(crate) fn clip(seq: &mut [f32], lower: &[f32], upper: &[f32]) {
    let a = lower.len();
    for (i, v) in seq.iter_mut().enumerate() {
        *v = v.clamp(lower[i % a], upper[i % a]);
    }
}

/// Updates `nominal` from a batch and its costs.
pub(crate) fn update(
    nominal: &mut [f32],
    batch: &[f32],
    costs: &[f32],
    lower: &[f32],
    upper: &[f32],
    optimizer: Optimizer,
) {
    let per = nominal.len();
    let (best, _) = best_of(costs);
    match optimizer {
        Optimizer::Best => nominal.copy_from_slice(&batch[best * per..(best + 1) * per]),
        Optimizer::Mppi { temperature } => {
            let (lo, hi) = costs
                .iter()
                .filter(|c| c.is_finite())
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &c| (l.min(c), h.max(c)));
            let range = (hi - lo).max(f32::MIN_POSITIVE);
            let mut mean = vec![0.0f64; per];
            let mut total = 0.0f64;
            for (seq, &c) in batch.chunks_exact(per).zip(costs) {
                if !c.is_finite() {
                    continue;
                }
                let w = (-(((c - lo) / range) as f64) / temperature as f64).exp();
                total += w;
                mean.iter_mut().zip(seq).for_each(|(m, &v)| *m += w * v as f64);
            }
            if total > 0.0 {
                nominal.iter_mut().zip(&mean).for_each(|(n, m)| *n = (m / total) as f32);
            }
            clip(nominal, lower, upper);
        }
    }
}

/// [`solve`] around `costs` of a batch, each batch's time counted as compute (for backends
/// whose batches have no kernel or transfer times of their own).
pub(crate) fn solve_timed<E>(
    p: &MpcProblem<'_>,
    mut costs: impl FnMut(&[f32]) -> Result<Vec<f32>, E>,
) -> Result<MpcSolution, E> {
    solve(p, |batch| {
        let t0 = Instant::now();
        let costs = costs(batch)?;
        Ok((costs, RolloutTimings { compute: t0.elapsed(), ..Default::default() }))
    })
}

/// The solve on the host around `evaluate` (costs of a batch and the backend's time), one
/// round trip per iteration.
pub(crate) fn solve<E>(
    p: &MpcProblem<'_>,
    mut evaluate: impl FnMut(&[f32]) -> Result<(Vec<f32>, RolloutTimings), E>,
) -> Result<MpcSolution, E> {
    let mut timings = MpcTimings::default();
    let mut nominal = p.nominal.to_vec();
    let per = nominal.len();
    let mut best = nominal.clone();
    let mut best_cost = f32::INFINITY;
    let mut history = Vec::with_capacity(p.iterations());
    for (&base, &scale) in p.bases.iter().zip(p.scales) {
        let t0 = Instant::now();
        let batch = sample_batch(p, &nominal, base, scale);
        timings.sampling += t0.elapsed();
        let (costs, rollout) = evaluate(&batch)?;
        timings.rollout += rollout;
        timings.round_trips += 1;
        let t0 = Instant::now();
        let (i, c) = best_of(&costs);
        if c < best_cost {
            best_cost = c;
            best.copy_from_slice(&batch[i * per..(i + 1) * per]);
        }
        update(&mut nominal, &batch, &costs, p.lower, p.upper, p.optimizer);
        history.push(best_cost);
        timings.update += t0.elapsed();
    }
    Ok(MpcSolution { best, best_cost, history, timings })
}
