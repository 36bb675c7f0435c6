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
    mpc::solve(problem, |batch| {
        let t0 = Instant::now();
        let costs = data.costs(batch);
        Ok::<_, FieldError>((costs, RolloutTimings { compute: t0.elapsed(), ..Default::default() }))
    })
}

/// Solves `mpc` over the pile rollouts of `problem`.
pub(crate) fn solve_pile(problem: &PileProblem<'_>, mpc: &MpcProblem<'_>) -> Result<MpcSolution, FieldError> {
    mpc::solve(mpc, |batch| {
        let t0 = Instant::now();
        let costs = super::pile::costs(problem, batch);
        Ok::<_, FieldError>((costs, RolloutTimings { compute: t0.elapsed(), ..Default::default() }))
    })
}
