//! CPU twin of `shaders/rollout.wgsl`: a batch of MPC samples rolled out by a built-in model and
//! costed (SPEC §5), one sample per rayon task. The per-sample math (steps, gyration, task cost)
//! is the kernel contract's, `kernel::rollout`, which the shader mirrors.

use glam::{Vec2, Vec3};
use rayon::prelude::*;

use crate::camera::Camera;
use crate::kernel::push_net::PushNet;
use crate::kernel::rollout::{gyration, sample_cost, RolloutModel, RolloutProblem, TaskCost};

/// A [`RolloutProblem`] the CPU backend keeps between batches.
#[derive(Debug, Clone)]
pub(crate) struct RolloutData {
    points: Vec<Vec3>,
    targets: Vec<Vec2>,
    weights: Vec<f32>,
    camera: Camera,
    pivot: Vec3,
    model: RolloutModel,
    horizon: usize,
    gyration: f32,
    net: Option<PushNet>,
}

impl RolloutData {
    /// An owned copy of `problem`.
    pub(crate) fn of(problem: &RolloutProblem<'_>) -> Self {
        let c = &problem.cost;
        Self {
            points: c.points.to_vec(),
            targets: c.targets.to_vec(),
            weights: c.weights.to_vec(),
            camera: *c.camera,
            pivot: c.pivot,
            model: problem.model,
            horizon: problem.horizon,
            gyration: gyration(c.points, c.pivot),
            net: problem.net.cloned(),
        }
    }

    /// The problem it holds.
    pub(crate) fn problem(&self) -> RolloutProblem<'_> {
        RolloutProblem {
            cost: TaskCost {
                points: &self.points,
                targets: &self.targets,
                weights: &self.weights,
                camera: &self.camera,
                pivot: self.pivot,
            },
            model: self.model,
            horizon: self.horizon,
            net: self.net.as_ref(),
        }
    }

    /// Every sample's cost; `actions` holds `M × horizon × action_dim` numbers (checked).
    pub(crate) fn costs(&self, actions: &[f32]) -> Vec<f32> {
        let problem = self.problem();
        let per_sample = problem.horizon * problem.model.action_dim();
        actions.par_chunks_exact(per_sample).map(|seq| sample_cost(&problem, self.gyration, seq)).collect()
    }
}
