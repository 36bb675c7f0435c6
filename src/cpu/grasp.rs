//! CPU twin of `shaders/grasp.wgsl`: each candidate's template points fused one by one
//! ([`super::fuse::geometry`]), the closing line's with their free-space evidence
//! ([`seen_free`]), then the contract's reductions in the shader's order
//! ([`crate::kernel::grasp`]). Candidates run in parallel.

use glam::Vec3;
use rayon::prelude::*;

use super::common::{reading, ViewData};
use super::fuse::{geometry, TapRecord};
use crate::kernel::fuse::FieldParams;
use crate::kernel::grasp::{self, GraspProblem, GraspScore, LINE, NORMAL_TAPS, TEMPLATE};

/// Scores every candidate of `problem` against `views`.
pub(crate) fn score(problem: &GraspProblem<'_>, views: &[ViewData], params: &FieldParams) -> Vec<GraspScore> {
    let template = grasp::template(&problem.gripper, problem.line_depth);
    let h = problem.gripper.max_opening / 2.0;
    problem
        .poses
        .par_iter()
        .map_init(
            || vec![TapRecord::default(); views.len()],
            |taps, pose| {
                let mut fuse = |x: Vec3| geometry(x, views, params, taps);
                let mut d = [0.0f32; TEMPLATE];
                let mut valid = [false; TEMPLATE];
                let mut free = [false; LINE];
                for (i, q) in template.iter().enumerate() {
                    let x = pose.apply(*q);
                    (d[i], valid[i]) = fuse(x);
                    if i < LINE {
                        free[i] = seen_free(x, views, params.mu, problem.seen_free);
                    }
                }
                let clearance = grasp::clearance(&d[LINE..], &valid[LINE..], params.far);
                match grasp::contacts(&d[..LINE], &valid[..LINE], &free, h) {
                    Err(code) => grasp::failed(code, clearance),
                    Ok(contacts) => {
                        let mut nd = [0.0f32; NORMAL_TAPS];
                        let mut nv = [false; NORMAL_TAPS];
                        for (i, x) in grasp::normal_taps(pose, contacts, problem.normal_step, problem.line_depth)
                            .iter()
                            .enumerate()
                        {
                            (nd[i], nv[i]) = fuse(*x);
                        }
                        grasp::finish(pose, contacts, &nd, &nv, clearance)
                    }
                }
            },
        )
        .collect()
}

/// Whether some view sees `x` at least `margin` in front of the surface its pixel shows
/// (`r = d − z ≥ margin`: the contract's free space).
fn seen_free(x: Vec3, views: &[ViewData], mu: f32, margin: f32) -> bool {
    views.iter().any(|view| reading(view, x, mu).is_some_and(|(_, _, r)| r >= margin))
}
