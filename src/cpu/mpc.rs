//! CPU twin of `shaders/mpc.wgsl`: a whole MPC solve, the contract's host loop
//! (`kernel::mpc::solve`: the same per-sample streams, the update, the best so far) around the
//! CPU rollouts or pile rollouts.

use std::time::Instant;

use super::rollout::RolloutData;
use crate::kernel::mpc::{self, MpcProblem, MpcSolution};
use crate::kernel::pile::PileProblem;
use crate::kernel::{FieldError, RolloutTimings};

/// Solves `problem` over the prepared rollouts `data`.
pub(crate) fn solve(data: &RolloutData, problem: &MpcProblem<'_>) -> Result<MpcSolution, FieldError> {
    solve_by(problem, |batch| data.costs(batch))
}

/// Solves `mpc` over the pile rollouts of `problem`.
pub(crate) fn solve_pile(problem: &PileProblem<'_>, mpc: &MpcProblem<'_>) -> Result<MpcSolution, FieldError> {
    solve_by(mpc, |batch| super::pile::costs(problem, batch))
}

/// The contract's host loop around `costs` of a batch, timed.
fn solve_by(problem: &MpcProblem<'_>, mut costs: impl FnMut(&[f32]) -> Vec<f32>) -> Result<MpcSolution, FieldError> {
    mpc::solve(problem, |batch| {
        let t0 = Instant::now();
        let costs = costs(batch);
        Ok::<_, FieldError>((costs, RolloutTimings { compute: t0.elapsed(), ..Default::default() }))
    })
}
