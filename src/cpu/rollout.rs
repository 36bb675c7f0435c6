//! CPU twin of `shaders/rollout.wgsl`: the built-in dynamics models and the batched task cost
//! of MPC samples (SPEC §5). Each sample's actions are applied step by step to a planar pose
//! of the object; the cost is the confidence-weighted mean squared pixel distance between the
//! final keypoints, projected into the reference camera, and their goal pixels.

use glam::{Vec2, Vec3};
use rayon::prelude::*;

use super::common::{to_camera, to_pixel, MIN_DEPTH};
use crate::plan::dynamics::{PlanarPose, RolloutModel};
use crate::plan::{RolloutProblem, TaskCost};

/// Squared pixel distance charged for a keypoint at or behind the reference camera's plane: it
/// has no pixel, and a plan that puts it there is as bad as one 10⁴ px off.
pub const BEHIND_PENALTY: f32 = 1e8;

/// Pushes shorter than this (metres) do not move anything (no direction).
pub const MIN_PUSH: f32 = 1e-6;

/// Pick-and-place (see [`crate::plan::dynamics::PickPlace`]): the target pose, whatever the
/// pose before.
#[inline]
pub fn pick_place_step(pivot: Vec3, _pose: PlanarPose, action: &[f32]) -> PlanarPose {
    PlanarPose { t: Vec2::new(action[0] - pivot.x, action[1] - pivot.y), yaw: action[2] }
}

/// The push's unit direction and length (capped), `None` for a push too short to move.
#[inline]
pub fn push_geometry(action: &[f32], max_length: f32) -> Option<(Vec2, Vec2, f32)> {
    let start = Vec2::new(action[0], action[1]);
    let d = Vec2::new(action[2], action[3]) - start;
    let len = d.length();
    // NaN lengths fail the test too.
    (len > MIN_PUSH).then(|| (start, d / len, len.min(max_length)))
}

/// Pushing (see [`crate::plan::dynamics::Push`]): the contact is the swept keypoint nearest
/// along the push; the object translates by the push length left after it.
pub fn push_step(
    points: &[Vec3],
    pivot: Vec3,
    pose: PlanarPose,
    action: &[f32],
    max_length: f32,
    half_width: f32,
) -> PlanarPose {
    let Some((start, dir, length)) = push_geometry(action, max_length) else {
        return pose;
    };
    let contact = points.iter().fold(f32::INFINITY, |m, &p| m.min(sweep(pose.apply(pivot, p), start, dir, half_width)));
    let advance = length - contact;
    if advance > 0.0 {
        PlanarPose { t: pose.t + dir * advance, yaw: pose.yaw }
    } else {
        pose
    }
}

/// How far along the push the pusher meets `x`; infinite when it does not sweep it.
#[inline]
pub fn sweep(x: Vec3, start: Vec2, dir: Vec2, half_width: f32) -> f32 {
    let r = Vec2::new(x.x, x.y) - start;
    let along = r.x * dir.x + r.y * dir.y;
    let across = r.x * dir.y - r.y * dir.x;
    if along >= 0.0 && across.abs() <= half_width {
        along
    } else {
        f32::INFINITY
    }
}

/// One step of a built-in model.
#[inline]
pub fn model_step(model: RolloutModel, points: &[Vec3], pivot: Vec3, pose: PlanarPose, action: &[f32]) -> PlanarPose {
    match model {
        RolloutModel::PickPlace => pick_place_step(pivot, pose, action),
        RolloutModel::Push { max_length, half_width } => push_step(points, pivot, pose, action, max_length, half_width),
    }
}

/// The task cost of the object at `pose`: Σ w_k ‖π(x_k) − u*_k‖² / Σ w_k.
pub fn task_cost(problem: &TaskCost<'_>, pose: PlanarPose) -> f32 {
    let rows = problem.camera.rows();
    let intrinsics = problem.camera.intrinsics().to_array();
    let mut sum = 0.0f32;
    let mut weight = 0.0f32;
    for ((&p, &target), &w) in problem.points.iter().zip(problem.targets).zip(problem.weights) {
        let c = to_camera(&rows, pose.apply(problem.pivot, p));
        let d2 = if c.z > MIN_DEPTH { (to_pixel(intrinsics, c) - target).length_squared() } else { BEHIND_PENALTY };
        sum += w * d2;
        weight += w;
    }
    sum / weight
}

/// The final pose of one sample's action sequence (`horizon × action_dim` numbers).
pub fn roll_out(problem: &RolloutProblem<'_>, actions: &[f32]) -> PlanarPose {
    let a = problem.model.action_dim();
    actions.chunks_exact(a).take(problem.horizon).fold(PlanarPose::default(), |pose, action| {
        model_step(problem.model, problem.cost.points, problem.cost.pivot, pose, action)
    })
}

/// Every sample's cost; `actions` holds `M × horizon × action_dim` numbers (checked by the
/// caller).
pub fn rollout_costs(problem: &RolloutProblem<'_>, actions: &[f32]) -> Vec<f32> {
    let per_sample = problem.horizon * problem.model.action_dim();
    actions.par_chunks_exact(per_sample).map(|seq| task_cost(&problem.cost, roll_out(problem, seq))).collect()
}
