//! CPU twin of `shaders/rollout.wgsl`: the built-in dynamics models and the batched task cost
//! of MPC samples (SPEC §5). Each sample's actions are applied step by step to a planar pose
//! of the object; the cost is the confidence-weighted mean squared pixel distance between the
//! final keypoints, projected into the reference camera, and their goal pixels.
//! Rotations are about the pivot of the problem, which the planner sets to the keypoints'
//! centroid; the push model's gyration is taken about it too.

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

/// Squared radius of gyration of the keypoints about `pivot` on the table plane:
/// `mean((x − c.x)² + (y − c.y)²)` (0 for a single point).
pub fn gyration(points: &[Vec3], pivot: Vec3) -> f32 {
    let sum: f32 = points.iter().map(|p| (p.x - pivot.x).powi(2) + (p.y - pivot.y).powi(2)).sum();
    sum / points.len().max(1) as f32
}

/// The smallest gyration used, m² (a 1 mm object), so a point-like object still moves.
pub const MIN_GYRATION: f32 = 1e-6;

/// Pushing (see [`crate::plan::dynamics::Push`]): the contact is the swept keypoint nearest
/// along the push (the first in order on ties); with `δ` the push length left after it and `b`
/// its offset across the push from the object's centroid, the object translates by
/// `δ·ρ²/(ρ² + b²)` along the push and turns by `δ·b/(ρ² + b²)` about its centroid (`ρ²` =
/// `gyration`, at least [`MIN_GYRATION`]).
pub fn push_step(points: &[Vec3], pivot: Vec3, pose: PlanarPose, action: &[f32], push: PushParams) -> PlanarPose {
    let Some((start, dir, length)) = push_geometry(action, push.max_length) else {
        return pose;
    };
    let map = pose.mapping(pivot);
    let (contact, index) = points.iter().enumerate().fold((f32::INFINITY, 0usize), |best, (i, &p)| {
        let a = sweep(map(p), start, dir, push.half_width);
        if a < best.0 {
            (a, i)
        } else {
            best
        }
    });
    let advance = length - contact;
    if advance.is_nan() || advance <= 0.0 {
        return pose;
    }
    let across = |x: Vec2| (x.x - start.x) * dir.y - (x.y - start.y) * dir.x;
    let hit = map(points[index]);
    let centre = Vec2::new(pivot.x, pivot.y) + pose.t;
    let b = across(Vec2::new(hit.x, hit.y)) - across(centre);
    let rho2 = push.gyration.max(MIN_GYRATION);
    let denom = rho2 + b * b;
    PlanarPose { t: pose.t + dir * (advance * rho2 / denom), yaw: pose.yaw + advance * b / denom }
}

/// The push model's constants for one object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PushParams {
    /// Longest push, metres.
    pub max_length: f32,
    /// Half the pusher's width, metres.
    pub half_width: f32,
    /// The object's [`gyration`].
    pub gyration: f32,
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
/// One step of a built-in model; `gyration` is the keypoints' [`gyration`] about `pivot`.
pub fn model_step(
    model: RolloutModel,
    points: &[Vec3],
    pivot: Vec3,
    gyration: f32,
    pose: PlanarPose,
    action: &[f32],
) -> PlanarPose {
    match model {
        RolloutModel::PickPlace => pick_place_step(pivot, pose, action),
        RolloutModel::Push { max_length, half_width } => {
            push_step(points, pivot, pose, action, PushParams { max_length, half_width, gyration })
        }
    }
}

/// The task cost of the object at `pose`: Σ w_k ‖π(x_k) − u*_k‖² / Σ w_k.
pub fn task_cost(problem: &TaskCost<'_>, pose: PlanarPose) -> f32 {
    let rows = problem.camera.rows();
    let intrinsics = problem.camera.intrinsics().to_array();
    let mut sum = 0.0f32;
    let mut weight = 0.0f32;
    let map = pose.mapping(problem.pivot);
    for ((&p, &target), &w) in problem.points.iter().zip(problem.targets).zip(problem.weights) {
        let c = to_camera(&rows, map(p));
        let d2 = if c.z > MIN_DEPTH { (to_pixel(intrinsics, c) - target).length_squared() } else { BEHIND_PENALTY };
        sum += w * d2;
        weight += w;
    }
    sum / weight
}

/// The final pose of one sample's action sequence (`horizon × action_dim` numbers).
pub fn roll_out(problem: &RolloutProblem<'_>, actions: &[f32]) -> PlanarPose {
    roll_out_with(problem, gyration(problem.cost.points, problem.cost.pivot), actions)
}

fn roll_out_with(problem: &RolloutProblem<'_>, gyration: f32, actions: &[f32]) -> PlanarPose {
    let (c, a) = (&problem.cost, problem.model.action_dim());
    actions.chunks_exact(a).take(problem.horizon).fold(PlanarPose::default(), |pose, action| {
        model_step(problem.model, c.points, c.pivot, gyration, pose, action)
    })
}

/// Every sample's cost; `actions` holds `M × horizon × action_dim` numbers (checked by the
/// caller).
pub fn rollout_costs(problem: &RolloutProblem<'_>, actions: &[f32]) -> Vec<f32> {
    let per_sample = problem.horizon * problem.model.action_dim();
    let g = gyration(problem.cost.points, problem.cost.pivot);
    actions.par_chunks_exact(per_sample).map(|seq| task_cost(&problem.cost, roll_out_with(problem, g, seq))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 × 4 cm square of keypoints centred at the origin.
    fn square() -> Vec<Vec3> {
        (0..25).map(|i| Vec3::new(-0.02 + (i % 5) as f32 * 0.01, -0.02 + (i / 5) as f32 * 0.01, 0.0)).collect()
    }

    fn push(points: &[Vec3], action: [f32; 4]) -> PlanarPose {
        let params = PushParams { max_length: 0.2, half_width: 0.005, gyration: gyration(points, Vec3::ZERO) };
        push_step(points, Vec3::ZERO, PlanarPose::default(), &action, params)
    }

    #[test]
    fn push_known_answers() {
        let pts = square();
        // Centred along +x from 6 cm behind the object's edge, 10 cm long: 4 cm left after
        // the contact at x = −0.02.
        let p = push(&pts, [-0.08, 0.0, 0.02, 0.0]);
        assert!((p.t - Vec2::new(0.04, 0.0)).length() < 1e-6 && p.yaw.abs() < 1e-6, "{p:?}");
        // Capped at 0.2 m.
        let p = push(&pts, [-0.08, 0.0, 0.5, 0.0]);
        assert!((p.t.x - 0.14).abs() < 1e-6, "{p:?}");
        // Off-centre on the right side (−y for a push along +x): less translation, a positive
        // (counter-clockwise) turn.
        let p = push(&pts, [-0.08, -0.02, 0.02, -0.02]);
        assert!(p.t.x > 0.0 && p.t.x < 0.04 && p.t.y.abs() < 1e-6 && p.yaw > 0.1, "{p:?}");
        let q = push(&pts, [-0.08, 0.02, 0.02, 0.02]);
        assert!((q.yaw + p.yaw).abs() < 1e-6, "mirror image: {q:?} vs {p:?}");
        // Missing the object, too short to reach it, starting past it, zero length.
        for a in [[-0.08, 0.05, 0.02, 0.05], [-0.08, 0.0, -0.03, 0.0], [0.03, 0.0, 0.1, 0.0], [0.0, 0.0, 0.0, 0.0]] {
            assert_eq!(push(&pts, a), PlanarPose::default(), "{a:?}");
        }
    }
}
