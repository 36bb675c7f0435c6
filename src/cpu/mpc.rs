//! CPU twin of `shaders/mpc.wgsl`: a whole MPC solve, the contract's host loop
//! (`kernel::mpc::solve`: the same per-sample streams, the update, the best so far) around the
//! CPU rollouts or pile rollouts.

use super::rollout::RolloutData;
use crate::kernel::mpc::{solve_timed, MpcProblem, MpcSolution};
use crate::kernel::pile::PileProblem;
use crate::kernel::FieldError;

/// Solves `problem` over the prepared rollouts `data`.
pub(crate) fn solve(data: &RolloutData, problem: &MpcProblem<'_>) -> Result<MpcSolution, FieldError> {
    solve_timed(problem, |batch| Ok(data.costs(batch)))
}

/// Solves `mpc` over the pile rollouts of `problem`.
pub(crate) fn solve_pile(problem: &PileProblem<'_>, mpc: &MpcProblem<'_>) -> Result<MpcSolution, FieldError> {
    solve_timed(mpc, |batch| Ok(super::pile::costs(problem, batch)))
}
