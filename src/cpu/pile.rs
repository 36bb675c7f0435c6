//! CPU twin of `shaders/pile.wgsl`: a batch of pile rollouts and their Chamfer costs (contract:
//! `kernel::pile`), one sample per rayon task.

use rayon::prelude::*;

use crate::kernel::pile::{sample_cost, PileProblem};

/// Every sample's cost; `actions` holds whole sequences (checked by the caller).
pub(crate) fn costs(problem: &PileProblem<'_>, actions: &[f32]) -> Vec<f32> {
    let per_sample = problem.horizon * problem.model.action_dim();
    actions.par_chunks_exact(per_sample).map(|seq| sample_cost(problem, seq)).collect()
}
