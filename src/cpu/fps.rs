//! CPU twin of `shaders/fps.wgsl`: farthest point sampling (SPEC §4; contract:
//! `kernel::fps`).
//!
//! Keeps each candidate's squared distance to its nearest pick; each round the candidate
//! farthest from all picks (ties: the lowest index) is picked next.

use crate::kernel::fps::{FpsError, FpsProblem};

/// Picks `problem.picks()` candidates starting from `problem.start`; returns the picked indices
/// in order, or why the problem is rejected.
pub fn farthest_point_sampling(problem: &FpsProblem<'_>) -> Result<Vec<usize>, FpsError> {
    problem.check()?;
    let (points, k) = (problem.points, problem.picks());
    if k == 0 {
        return Ok(Vec::new());
    }
    let mut nearest = vec![f32::MAX; points.len()];
    let mut picks = Vec::with_capacity(k);
    picks.push(problem.start);
    let mut last = problem.start;
    for _ in 1..k {
        let p = points[last];
        let (mut bd, mut bi) = (-1.0f32, 0usize);
        for (i, (q, m)) in points.iter().zip(nearest.iter_mut()).enumerate() {
            let d = *q - p;
            *m = m.min(d.dot(d));
            if *m > bd {
                (bd, bi) = (*m, i);
            }
        }
        picks.push(bi);
        last = bi;
    }
    Ok(picks)
}
