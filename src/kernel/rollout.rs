//! Contract of `shaders/rollout.wgsl`: a batch of MPC action sequences rolled out by a built-in
//! dynamics model and costed against goal pixels (SPEC §5), and the per-sample math both
//! backends and the planner share: the planar pose of an object, the pick-and-place and push
//! steps, the radius of gyration, the task cost.
//!
//! Each sample's actions are applied step by step to a planar pose of the object; the cost is
//! the confidence-weighted mean squared pixel distance between the final keypoints, projected
//! into the reference camera, and their goal pixels. Rotations are about the pivot of the
//! problem, which the planner sets to the keypoints' centroid; the push model's gyration is
//! taken about it too.

use std::time::Duration;

use glam::{Vec2, Vec3};

use super::common::{to_camera, to_pixel, MIN_DEPTH};
use super::push_net::{procrustes, PushNet, MAX_MEMBERS, MAX_POINTS};
use crate::camera::Camera;

/// Squared pixel distance charged for a keypoint at or behind the reference camera's plane: it
/// has no pixel, and a plan that puts it there is as bad as one 10⁴ px off.
pub(crate) const BEHIND_PENALTY: f32 = 1e8;

/// Pushes shorter than this (metres) do not move anything (no direction).
pub(crate) const MIN_PUSH: f32 = 1e-6;

/// The smallest gyration used, m² (a 1 mm object), so a point-like object still moves.
pub(crate) const MIN_GYRATION: f32 = 1e-6;

/// A rigid planar motion of the object relative to where it is when the plan starts: rotation
/// `yaw` about the vertical axis through the pivot (the keypoints' centroid), then translation
/// `t` on the table plane.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanarPose {
    /// Translation on the table (x, y), metres.
    pub t: Vec2,
    /// Rotation about +z, radians.
    pub yaw: f32,
}

impl PlanarPose {
    /// Where this pose puts the start point `x`.
    #[inline]
    pub fn apply(&self, pivot: Vec3, x: Vec3) -> Vec3 {
        self.mapping(pivot)(x)
    }

    /// [`Self::apply`] for many points: the rotation's sine and cosine computed once.
    #[inline]
    pub fn mapping(&self, pivot: Vec3) -> impl Fn(Vec3) -> Vec3 + Copy {
        let (s, c) = self.yaw.sin_cos();
        let t = self.t;
        move |x: Vec3| {
            let d = x - pivot;
            Vec3::new(c * d.x - s * d.y + pivot.x + t.x, s * d.x + c * d.y + pivot.y + t.y, x.z)
        }
    }

    /// The world transform (column-major 4×4) from the start pose to this one.
    pub fn matrix(&self, pivot: Vec3) -> glam::Mat4 {
        glam::Mat4::from_translation(pivot + self.t.extend(0.0))
            * glam::Mat4::from_rotation_z(self.yaw)
            * glam::Mat4::from_translation(-pivot)
    }
}

/// The models `shaders/rollout.wgsl` implements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RolloutModel {
    /// Action `[x, y, yaw]`: the object's target pose (`pick_place_step`).
    PickPlace,
    /// Action `[x_start, y_start, x_end, y_end]` (`push_step`).
    Push {
        /// Longest push, metres.
        max_length: f32,
        /// Half the pusher's width, metres.
        half_width: f32,
    },
    /// Action `[x_start, y_start, x_end, y_end]` through the learned push model
    /// (`learned_step`, weights in [`RolloutProblem::net`]); an ensemble's members each roll
    /// the sample out and the cost is `kernel::rollout::ensemble_cost`.
    Learned {
        /// Longest push, metres.
        max_length: f32,
        /// The weight of the members' disagreement in the cost (`kernel::rollout::ensemble_cost`:
        /// 1 makes it the members' mean cost, 0 the cost of their mean prediction; no effect
        /// with one member).
        disagreement: f32,
        /// `Some`: the network is a correction to the analytic rule: it predicts each
        /// keypoint's displacement from where [`RolloutModel::Push`]'s step (a pusher of the
        /// rule's half width) puts it; `None`: from where the keypoint is.
        on_rule: Option<RuleBase>,
    },
}

/// The analytic rule a learned push model corrects ([`RolloutModel::Learned`]'s `on_rule`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RuleBase {
    /// Half the rule's pusher width, metres.
    pub half_width: f32,
    /// `Some(clearance)`: the correction applies only to pushes the rule says move the object
    /// from a contact at least `clearance` (metres) ahead of the push's start; any other push
    /// moves nothing: one that misses, as in the rule, and one whose pusher comes down on the
    /// object or at its edge (file metadata `base = rule-contact`, `clearance`). `None`: the
    /// correction applies to every push (`base = rule`).
    pub contact_clearance: Option<f32>,
}

/// [`RuleBase::contact_clearance`] of a `base = rule-contact` file without `clearance`
/// metadata: the simulator's pusher is 1 cm thick (its centre line is the push's start, so a
/// contact less than 5 mm ahead lies under it) and the keypoints lie up to about 5 mm inside
/// the object's outline. Every push the rule's own planner lowered onto the box in the push
/// task (13 of 130, seeds 80-119) had its rule contact under 1.5 cm, 12 of them under 1 cm;
/// 4 % of those that met it from off the box had.
pub const DEFAULT_CONTACT_CLEARANCE: f32 = 0.01;

impl RuleBase {
    /// A correction to every push (file metadata `base = rule`).
    pub fn everywhere(half_width: f32) -> Self {
        Self { half_width, contact_clearance: None }
    }

    /// A correction only where the rule's contact lies at least `clearance` ahead of the start
    /// (file metadata `base = rule-contact`).
    pub fn on_contact(half_width: f32, clearance: f32) -> Self {
        Self { half_width, contact_clearance: Some(clearance) }
    }

    /// What [`learned_step`] corrects: the rule's step for an object of `gyration` with pushes
    /// of at most `max_length`, and the clearance its correction needs.
    pub(crate) fn step(self, max_length: f32, gyration: f32) -> (PushParams, Option<f32>) {
        (PushParams { max_length, half_width: self.half_width, gyration }, self.contact_clearance)
    }
}

impl RolloutModel {
    /// Action dimensions.
    pub fn action_dim(self) -> usize {
        match self {
            Self::PickPlace => 3,
            Self::Push { .. } | Self::Learned { .. } => 4,
        }
    }
}

/// The data of the task cost: an object's keypoints at the start of the plan, their goal
/// pixels and confidences, the reference camera and the rotation pivot.
#[derive(Debug, Clone, Copy)]
pub struct TaskCost<'a> {
    /// Keypoints at the start.
    pub points: &'a [Vec3],
    /// Their goal pixels in the reference camera.
    pub targets: &'a [Vec2],
    /// Their confidences (weights), non-negative with a positive sum.
    pub weights: &'a [f32],
    /// The reference camera.
    pub camera: &'a Camera,
    /// The pivot of planar poses (the keypoints' centroid).
    pub pivot: Vec3,
}

/// A batch of rollouts for a backend: the cost data, the model and the horizon.
#[derive(Debug, Clone, Copy)]
pub struct RolloutProblem<'a> {
    /// The cost.
    pub cost: TaskCost<'a>,
    /// The dynamics.
    pub model: RolloutModel,
    /// Steps per sequence.
    pub horizon: usize,
    /// The learned push model's weights ([`RolloutModel::Learned`] needs them).
    pub net: Option<&'a PushNet>,
}

/// Why a rollout problem or batch is rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RolloutError {
    /// No keypoints, or not one target and weight per keypoint.
    #[error("{keypoints} keypoints, {targets} targets and {weights} weights: a rollout needs keypoints and one target and weight each")]
    Keypoints {
        /// Keypoints.
        keypoints: usize,
        /// Targets.
        targets: usize,
        /// Weights.
        weights: usize,
    },
    /// A keypoint is NaN or infinite.
    #[error("rollout keypoint {index} is {point}: keypoints must be finite")]
    Point {
        /// Its index.
        index: usize,
        /// Its value.
        point: Vec3,
    },
    /// Weights that are negative, non-finite or all zero.
    #[error("keypoint weights must be finite, non-negative and not all zero")]
    Weights,
    /// A goal pixel or the pivot is NaN or infinite.
    #[error("goal pixels and the pivot must be finite")]
    Targets,
    /// A push model with a non-positive length or width.
    #[error("push length {max_length} and pusher half-width {half_width} must be positive")]
    Push {
        /// Longest push.
        max_length: f32,
        /// Half the pusher's width.
        half_width: f32,
    },
    /// Horizon 0.
    #[error("horizon 0: a rollout needs at least one step")]
    Horizon,
    /// A disagreement weight that is negative or not finite.
    #[error("ensemble disagreement weight {0}: must be finite and non-negative")]
    Disagreement(f32),
    /// A correction's contact clearance that is negative or not finite.
    #[error("contact clearance {0} m: must be finite and non-negative")]
    Clearance(f32),
    /// The learned model without weights.
    #[error("the learned push model needs its weights")]
    NoNet,
    /// More keypoints than the learned model rolls out.
    #[error("{keypoints} keypoints: the learned push model rolls out at most {MAX_POINTS}")]
    LearnedPoints {
        /// Keypoints.
        keypoints: usize,
    },
    /// More keypoints or samples than the kernel indexes.
    #[error("{what} = {count} is more than a rollout indexes (2³² − 1)")]
    TooLarge {
        /// Which count.
        what: &'static str,
        /// Its value.
        count: usize,
    },
    /// A batch that is not whole sequences.
    #[error("{values} action values for horizon {horizon} × {per_action} per action")]
    Actions {
        /// Values given.
        values: usize,
        /// The horizon.
        horizon: usize,
        /// Values per action.
        per_action: usize,
    },
    /// A NaN or infinite action.
    #[error("actions must be finite")]
    NonFiniteActions,
    /// An MPC solve whose parts do not agree with each other or with the prepared problem.
    #[error("MPC solve: {0}")]
    Solve(String),
}

impl RolloutProblem<'_> {
    /// Checks the problem (not yet a batch: `check_actions`).
    pub fn check(&self) -> Result<(), RolloutError> {
        let c = &self.cost;
        let k = c.points.len();
        if k == 0 || c.targets.len() != k || c.weights.len() != k {
            return Err(RolloutError::Keypoints { keypoints: k, targets: c.targets.len(), weights: c.weights.len() });
        }
        if k >= u32::MAX as usize {
            return Err(RolloutError::TooLarge { what: "keypoints", count: k });
        }
        if let Some(index) = c.points.iter().position(|p| !p.is_finite()) {
            return Err(RolloutError::Point { index, point: c.points[index] });
        }
        let total: f32 = c.weights.iter().sum();
        if c.weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) || !(total > 0.0 && total.is_finite()) {
            return Err(RolloutError::Weights);
        }
        if c.targets.iter().any(|t| !t.is_finite()) || !c.pivot.is_finite() {
            return Err(RolloutError::Targets);
        }
        if let RolloutModel::Push { max_length, half_width } = self.model {
            if !(max_length > 0.0 && max_length.is_finite() && half_width > 0.0 && half_width.is_finite()) {
                return Err(RolloutError::Push { max_length, half_width });
            }
        }
        if let RolloutModel::Learned { max_length, disagreement, on_rule } = self.model {
            // Without a rule there is no pusher width to check (0 in the message).
            let half_width = on_rule.map_or(0.0, |r| r.half_width);
            let width_ok = on_rule.is_none_or(|r| r.half_width > 0.0 && r.half_width.is_finite());
            if !(max_length > 0.0 && max_length.is_finite() && width_ok) {
                return Err(RolloutError::Push { max_length, half_width });
            }
            if let Some(c) = on_rule.and_then(|r| r.contact_clearance).filter(|c| !(*c >= 0.0 && c.is_finite())) {
                return Err(RolloutError::Clearance(c));
            }
            if !(disagreement >= 0.0 && disagreement.is_finite()) {
                return Err(RolloutError::Disagreement(disagreement));
            }
            if self.net.is_none() {
                return Err(RolloutError::NoNet);
            }
            if k > MAX_POINTS {
                return Err(RolloutError::LearnedPoints { keypoints: k });
            }
        }
        if self.horizon == 0 {
            return Err(RolloutError::Horizon);
        }
        Ok(())
    }
}

/// Checks a batch of actions for a model and horizon; the number of samples.
pub(crate) fn check_actions(model: RolloutModel, horizon: usize, actions: &[f32]) -> Result<usize, RolloutError> {
    let per = horizon.saturating_mul(model.action_dim()).max(1);
    if !actions.len().is_multiple_of(per) {
        return Err(RolloutError::Actions { values: actions.len(), horizon, per_action: model.action_dim() });
    }
    if actions.iter().any(|a| !a.is_finite()) {
        return Err(RolloutError::NonFiniteActions);
    }
    let samples = actions.len() / per;
    if samples >= u32::MAX as usize {
        return Err(RolloutError::TooLarge { what: "samples", count: samples });
    }
    Ok(samples)
}

/// Where a batch's time went on the backend.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RolloutTimings {
    /// Writing the batch (and problem) to the device.
    pub upload: Duration,
    /// Rolling out and costing (the dispatch until its completion).
    pub compute: Duration,
    /// Reading the costs back.
    pub readback: Duration,
    /// The device's own time for the kernels (GPU timestamp queries), where the device has
    /// them.
    pub kernel: Option<Duration>,
}

impl std::ops::AddAssign for RolloutTimings {
    fn add_assign(&mut self, o: Self) {
        self.upload += o.upload;
        self.compute += o.compute;
        self.readback += o.readback;
        self.kernel = match (self.kernel, o.kernel) {
            (Some(a), Some(b)) => Some(a + b),
            (a, b) => a.or(b),
        };
    }
}

/// Pick-and-place (`plan::dynamics::PickPlace`): the target pose `[x, y, yaw]` (the keypoints'
/// centroid placed at (x, y), turned by yaw), whatever the pose before.
#[inline]
pub(crate) fn pick_place_step(pivot: Vec3, _pose: PlanarPose, action: &[f32]) -> PlanarPose {
    PlanarPose { t: Vec2::new(action[0] - pivot.x, action[1] - pivot.y), yaw: action[2] }
}

/// The push's start, unit direction and length (capped), `None` for a push too short to move.
#[inline]
pub(crate) fn push_geometry(action: &[f32], max_length: f32) -> Option<(Vec2, Vec2, f32)> {
    let start = Vec2::new(action[0], action[1]);
    let d = Vec2::new(action[2], action[3]) - start;
    let len = d.length();
    // NaN lengths fail the test too.
    (len > MIN_PUSH).then(|| (start, d / len, len.min(max_length)))
}

/// Squared radius of gyration of the keypoints about `pivot` on the table plane:
/// `mean((x − c.x)² + (y − c.y)²)` (0 for a single point).
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn gyration(points: &[Vec3], pivot: Vec3) -> f32 {
    let sum: f32 = points.iter().map(|p| (p.x - pivot.x).powi(2) + (p.y - pivot.y).powi(2)).sum();
    sum / points.len().max(1) as f32
}

/// The push model's constants for one object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PushParams {
    /// Longest push, metres.
    pub max_length: f32,
    /// Half the pusher's width, metres.
    pub half_width: f32,
    /// The object's [`gyration`].
    pub gyration: f32,
}

/// How far along the push the pusher meets `x` (negative when `x` lies behind the start point
/// on the pusher's line); infinite when `x` is outside the pusher's band.
#[inline]
pub(crate) fn sweep(x: Vec3, start: Vec2, dir: Vec2, half_width: f32) -> f32 {
    let r = Vec2::new(x.x, x.y) - start;
    let along = r.x * dir.x + r.y * dir.y;
    let across = r.x * dir.y - r.y * dir.x;
    if across.abs() <= half_width {
        along
    } else {
        f32::INFINITY
    }
}

/// Pushing (`plan::dynamics::Push`): the contact is the keypoint in the pusher's band least far
/// along the push (the first in order on ties); when it lies behind the start point, the
/// pusher is lowered onto (or behind) the object and does not move it; else, with `δ` the push
/// length left after it and `b` its offset
/// across the push from the object's centroid, the object translates by `δ·ρ²/(ρ² + b²)` along
/// the push and turns by `δ·b/(ρ² + b²)` about its centroid (`ρ²` = `gyration`, at least
/// [`MIN_GYRATION`]).
pub(crate) fn push_step(
    points: &[Vec3],
    pivot: Vec3,
    pose: PlanarPose,
    action: &[f32],
    push: PushParams,
) -> PlanarPose {
    push_moves(points, pivot, pose, action, push).map_or(pose, |(moved, _)| moved)
}

/// [`push_step`]'s pose when its pusher moves the object and how far along the push the
/// contact lies, `None` when it does not (a push too short, no keypoint in the band, a contact
/// behind the start or beyond the push's length).
pub(crate) fn push_moves(
    points: &[Vec3],
    pivot: Vec3,
    pose: PlanarPose,
    action: &[f32],
    push: PushParams,
) -> Option<(PlanarPose, f32)> {
    let (start, dir, length) = push_geometry(action, push.max_length)?;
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
    if contact < 0.0 || advance.is_nan() || advance <= 0.0 {
        return None;
    }
    let across = |x: Vec2| (x.x - start.x) * dir.y - (x.y - start.y) * dir.x;
    let hit = map(points[index]);
    let centre = Vec2::new(pivot.x, pivot.y) + pose.t;
    let b = across(Vec2::new(hit.x, hit.y)) - across(centre);
    let rho2 = push.gyration.max(MIN_GYRATION);
    let denom = rho2 + b * b;
    Some((PlanarPose { t: pose.t + dir * (advance * rho2 / denom), yaw: pose.yaw + advance * b / denom }, contact))
}

/// One learned push from `pose` by ensemble member `member`: the keypoints where `pose` puts
/// them, in the push's frame, through the network, back to the world, projected onto a planar
/// rigid motion (module doc). With `rule` the network's displacements start from where the
/// analytic [`push_step`] puts the keypoints (a correction to the rule), else from where they
/// are; with `rule` only on contact (a clearance, [`RuleBase::contact_clearance`]) a push the
/// rule says misses, or meets less than the clearance ahead of its start, leaves the pose. A
/// push too short to have a direction leaves the pose.
#[expect(clippy::too_many_arguments, reason = "the step's inputs, each separate")]
pub(crate) fn learned_step(
    net: &PushNet,
    member: usize,
    points: &[Vec3],
    pivot: Vec3,
    pose: PlanarPose,
    action: &[f32],
    max_length: f32,
    rule: Option<(PushParams, Option<f32>)>,
) -> PlanarPose {
    let Some((start, dir, length)) = push_geometry(action, max_length) else {
        return pose;
    };
    let ruled_pose = match rule {
        None => None,
        Some((rule, clearance)) => {
            let moved = push_moves(points, pivot, pose, action, rule);
            // Only on contact: a push the rule says misses, or meets nearer than the
            // clearance, moves nothing.
            if clearance.is_some_and(|c| !moved.is_some_and(|(_, contact)| contact >= c)) {
                return pose;
            }
            Some(moved.map_or(pose, |(ruled, _)| ruled))
        }
    };
    let left = Vec2::new(-dir.y, dir.x);
    let map = pose.mapping(pivot);
    let now: Vec<Vec2> = points.iter().map(|&p| map(p).truncate()).collect();
    let local: Vec<Vec3> = points
        .iter()
        .zip(&now)
        .map(|(p, q)| {
            let r = *q - start;
            Vec3::new(r.dot(dir), r.dot(left), p.z)
        })
        .collect();
    // Where the displacements start: the rule's keypoints, or where they are now.
    let ruled: Vec<Vec2>;
    let base: &[Vec2] = match ruled_pose {
        Some(ruled_pose) => {
            let map = ruled_pose.mapping(pivot);
            ruled = points.iter().map(|&p| map(p).truncate()).collect();
            &ruled
        }
        None => &now,
    };
    let moved: Vec<Vec2> =
        net.forward(member, &local, length).iter().zip(base).map(|(d, q)| *q + dir * d.x + left * d.y).collect();
    then_fitted(pose, pivot, &now, &moved)
}

/// `pose` followed by the planar rigid motion nearest taking `from` (the keypoints where `pose`
/// puts them) to `to` (2D Procrustes), as one pose about `pivot`.
pub(crate) fn then_fitted(pose: PlanarPose, pivot: Vec3, from: &[Vec2], to: &[Vec2]) -> PlanarPose {
    let (theta, c_from, c_to) = procrustes(from, to);
    then_rigid(pose, pivot, theta, c_from, c_to)
}

/// `pose` followed by the planar rigid motion that turns by `theta` about `c_from` and takes
/// `c_from` to `c_to`, as one pose about `pivot`.
pub(crate) fn then_rigid(pose: PlanarPose, pivot: Vec3, theta: f32, c_from: Vec2, c_to: Vec2) -> PlanarPose {
    // x ↦ R(θ)(R(ψ)(x − p) + p + t − c) + c′ = R(ψ + θ)(x − p) + [R(θ)(p + t − c) + c′].
    let p = pivot.truncate();
    let rot = Vec2::from_angle(theta);
    PlanarPose { t: rot.rotate(p + pose.t - c_from) + c_to - p, yaw: pose.yaw + theta }
}

/// One step of a built-in model; `gyration` is the keypoints' [`gyration`] about `pivot`, `net`
/// the learned model's weights and `member` the ensemble member stepping (a learned step
/// without them leaves the pose; problems are checked to have them).
#[inline]
#[expect(clippy::too_many_arguments, reason = "the step's inputs, each separate")]
pub(crate) fn model_step(
    model: RolloutModel,
    net: Option<&PushNet>,
    member: usize,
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
        RolloutModel::Learned { max_length, on_rule, .. } => match net {
            Some(net) => {
                let rule = on_rule.map(|r| r.step(max_length, gyration));
                learned_step(net, member, points, pivot, pose, action, max_length, rule)
            }
            None => pose,
        },
    }
}

/// The task cost of the object at `pose`: Σ w_k ‖π(x_k) − u*_k‖² / Σ w_k.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn task_cost(problem: &TaskCost<'_>, pose: PlanarPose) -> f32 {
    ensemble_cost(problem, &[pose], 0.0)
}

/// The task cost of an ensemble's predictions `poses` (one per member, at least one), with
/// `disagreement` weighting their spread: for each keypoint, `ū` the mean of its members'
/// pixels `u_m`, the cost charges `‖ū − u*‖² + disagreement · mean_m ‖u_m − ū‖²` (weighted
/// and averaged over the keypoints as [`task_cost`]). With weight 1 it is the members' mean
/// cost (the expected cost were one of them right); a keypoint any member puts behind the
/// camera costs [`BEHIND_PENALTY`]. Member sums run in member order, as the shader's.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn ensemble_cost(problem: &TaskCost<'_>, poses: &[PlanarPose], disagreement: f32) -> f32 {
    let rows = problem.camera.rows();
    let intrinsics = problem.camera.intrinsics().to_array();
    let members = poses.len().clamp(1, MAX_MEMBERS);
    let mut maps = [PlanarPose::default().mapping(problem.pivot); MAX_MEMBERS];
    for (m, pose) in maps.iter_mut().zip(poses) {
        *m = pose.mapping(problem.pivot);
    }
    let mut sum = 0.0f32;
    let mut weight = 0.0f32;
    let mut pixels = [Vec2::ZERO; MAX_MEMBERS];
    for ((&p, &target), &w) in problem.points.iter().zip(problem.targets).zip(problem.weights) {
        let mut seen = true;
        let mut mean = Vec2::ZERO;
        for (px, map) in pixels.iter_mut().zip(&maps).take(members) {
            let c = to_camera(&rows, map(p));
            seen &= c.z > MIN_DEPTH;
            *px = to_pixel(intrinsics, c);
            mean += *px;
        }
        let d2 = if seen {
            let mean = mean / members as f32;
            let mut spread = 0.0f32;
            for px in &pixels[..members] {
                spread += (*px - mean).length_squared();
            }
            (mean - target).length_squared() + disagreement * (spread / members as f32)
        } else {
            BEHIND_PENALTY
        };
        sum += w * d2;
        weight += w;
    }
    sum / weight
}

/// The final pose of one sample's action sequence (`horizon × action_dim` numbers) by ensemble
/// member `member` (0 for every model but an ensemble's); `gyration` is the keypoints'
/// [`gyration`] about the pivot.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn roll_out(problem: &RolloutProblem<'_>, gyration: f32, member: usize, actions: &[f32]) -> PlanarPose {
    let (c, a) = (&problem.cost, problem.model.action_dim());
    actions.chunks_exact(a).take(problem.horizon).fold(PlanarPose::default(), |pose, action| {
        model_step(problem.model, problem.net, member, c.points, c.pivot, gyration, pose, action)
    })
}

/// One sample's cost: its rollout's [`task_cost`], or for the learned model every member's
/// rollout and their [`ensemble_cost`].
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn sample_cost(problem: &RolloutProblem<'_>, gyration: f32, actions: &[f32]) -> f32 {
    match (problem.model, problem.net) {
        (RolloutModel::Learned { disagreement, .. }, Some(net)) => {
            let members = net.members().min(MAX_MEMBERS);
            let mut poses = [PlanarPose::default(); MAX_MEMBERS];
            for (m, pose) in poses.iter_mut().enumerate().take(members) {
                *pose = roll_out(problem, gyration, m, actions);
            }
            ensemble_cost(&problem.cost, &poses[..members], disagreement)
        }
        _ => task_cost(&problem.cost, roll_out(problem, gyration, 0, actions)),
    }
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
        // Lowered onto the object (keypoints of its band behind and ahead of the start): it
        // sits on the object and moves nothing, however long the push; just behind its edge it
        // pushes.
        for start in [-0.015, 0.0, 0.015] {
            assert_eq!(push(&pts, [start, 0.0, start + 0.1, 0.0]), PlanarPose::default(), "start {start}");
        }
        let p = push(&pts, [-0.021, 0.0, 0.079, 0.0]);
        assert!((p.t.x - 0.099).abs() < 1e-5, "{p:?}");
    }

    #[test]
    fn pose_matrix_matches_apply() {
        let pose = PlanarPose { t: Vec2::new(0.1, -0.05), yaw: 0.7 };
        let pivot = Vec3::new(0.02, 0.03, 0.01);
        let x = Vec3::new(-0.04, 0.08, 0.05);
        let m = pose.matrix(pivot);
        assert!((m.transform_point3(x) - pose.apply(pivot, x)).length() < 1e-6);
    }
    /// The ensemble cost with weight 1 is the members' mean cost, with weight 0 the cost of
    /// their mean pixels; one member is the plain task cost.
    #[test]
    fn the_ensemble_cost_weighs_the_members_spread() {
        use crate::camera::Intrinsics;
        let intr = Intrinsics::new([300.0, 300.0, 160.0, 120.0]).unwrap();
        let camera = Camera::look_at(Vec3::new(0.0, -0.5, 0.5), Vec3::ZERO, Vec3::Z, intr, 320, 240).unwrap();
        let points = square();
        let targets: Vec<Vec2> = (0..points.len()).map(|i| Vec2::new(150.0 + i as f32, 110.0)).collect();
        let weights: Vec<f32> = (0..points.len()).map(|i| 0.5 + (i % 3) as f32).collect();
        let cost =
            TaskCost { points: &points, targets: &targets, weights: &weights, camera: &camera, pivot: Vec3::ZERO };
        let poses = [
            PlanarPose { t: Vec2::new(0.01, -0.02), yaw: 0.1 },
            PlanarPose { t: Vec2::new(-0.03, 0.0), yaw: -0.2 },
            PlanarPose { t: Vec2::new(0.0, 0.04), yaw: 0.3 },
        ];
        let mean_cost = poses.iter().map(|&p| task_cost(&cost, p)).sum::<f32>() / 3.0;
        let got = ensemble_cost(&cost, &poses, 1.0);
        assert!((got - mean_cost).abs() <= 1e-4 * mean_cost, "{got} vs {mean_cost}");
        let of_mean = ensemble_cost(&cost, &poses, 0.0);
        assert!(of_mean < got && ensemble_cost(&cost, &poses, 2.0) > got, "{of_mean} {got}");
        assert_eq!(ensemble_cost(&cost, &poses[..1], 3.0), task_cost(&cost, poses[0]));
    }

    #[test]
    fn a_net_that_predicts_a_constant_shift_translates_the_object() {
        // Zero weights but the last bias: every keypoint moves by (1 cm along, 0.5 cm left).
        let mut w = vec![0.0; crate::kernel::push_net::WEIGHT_COUNT];
        w[crate::kernel::push_net::WEIGHT_COUNT - 2] = 0.01 * crate::kernel::push_net::POSITION_SCALE;
        w[crate::kernel::push_net::WEIGHT_COUNT - 1] = 0.005 * crate::kernel::push_net::POSITION_SCALE;
        let net = crate::kernel::push_net::PushNet::from_flat(w).unwrap();
        let pts: Vec<Vec3> = (0..5).map(|i| Vec3::new(0.3 + 0.01 * i as f32, 0.1, 0.02)).collect();
        let pivot = pts.iter().copied().sum::<Vec3>() / 5.0;
        // Along +y: "along" is +y, "left" is −x.
        let pose = learned_step(&net, 0, &pts, pivot, PlanarPose::default(), &[0.3, 0.0, 0.3, 0.1], 0.2, None);
        assert!((pose.t - Vec2::new(-0.005, 0.01)).length() < 1e-6 && pose.yaw.abs() < 1e-6, "{pose:?}");
        // Too short: nothing.
        assert_eq!(learned_step(&net, 0, &pts, pivot, pose, &[0.3, 0.0, 0.3, 0.0], 0.2, None), pose);
    }

    #[test]
    fn a_correction_to_the_rule_starts_from_the_rules_push() {
        let pts = square();
        let pivot = Vec3::ZERO;
        let rule = PushParams { max_length: 0.2, half_width: 0.015, gyration: gyration(&pts, pivot) };
        let zero =
            crate::kernel::push_net::PushNet::from_flat(vec![0.0; crate::kernel::push_net::WEIGHT_COUNT]).unwrap();
        // Off-centre, so the rule turns the square as well as moving it; then again from there.
        let mut pose = PlanarPose::default();
        for action in [[-0.05, 0.02, 0.08, 0.02], [0.085, -0.08, 0.085, 0.05]] {
            let want = push_step(&pts, pivot, pose, &action, rule);
            let got = learned_step(&zero, 0, &pts, pivot, pose, &action, 0.2, Some((rule, None)));
            assert!(want != pose, "the rule moves the square");
            assert!((got.t - want.t).length() < 1e-6 && (got.yaw - want.yaw).abs() < 1e-5, "{got:?} vs {want:?}");
            pose = want;
        }
        // A constant correction adds its shift to the rule's motion (1 cm along the push, +x).
        let mut w = vec![0.0; crate::kernel::push_net::WEIGHT_COUNT];
        w[crate::kernel::push_net::WEIGHT_COUNT - 2] = 0.01 * crate::kernel::push_net::POSITION_SCALE;
        let shift = crate::kernel::push_net::PushNet::from_flat(w).unwrap();
        let action = [-0.05, 0.0, 0.08, 0.0];
        let want = push_step(&pts, pivot, PlanarPose::default(), &action, rule);
        let got = learned_step(&shift, 0, &pts, pivot, PlanarPose::default(), &action, 0.2, Some((rule, None)));
        assert!((got.t - want.t - Vec2::new(0.01, 0.0)).length() < 1e-6 && (got.yaw - want.yaw).abs() < 1e-5);
        // Only on contact: the same where the rule's pusher meets the square (3 cm ahead of
        // the start), nothing where it meets it less than the clearance ahead.
        let none = PlanarPose::default();
        let contact = push_moves(&pts, pivot, none, &action, rule).map(|m| m.1);
        assert!(contact.is_some_and(|c| (c - 0.03).abs() < 1e-6), "{contact:?}");
        for clearance in [0.0, 0.02] {
            assert_eq!(learned_step(&shift, 0, &pts, pivot, none, &action, 0.2, Some((rule, Some(clearance)))), got);
        }
        assert_eq!(learned_step(&shift, 0, &pts, pivot, none, &action, 0.2, Some((rule, Some(0.035)))), none);
    }

    #[test]
    fn a_correction_only_on_contact_leaves_what_the_rule_misses() {
        let pts = square();
        let pivot = Vec3::ZERO;
        let rule = PushParams { max_length: 0.2, half_width: 0.015, gyration: gyration(&pts, pivot) };
        let mut w = vec![0.0; crate::kernel::push_net::WEIGHT_COUNT];
        w[crate::kernel::push_net::WEIGHT_COUNT - 2] = 0.01 * crate::kernel::push_net::POSITION_SCALE;
        let shift = crate::kernel::push_net::PushNet::from_flat(w).unwrap();
        let pose = PlanarPose { t: Vec2::new(0.01, 0.0), yaw: 0.1 };
        // Passing beside the square, stopping short of it, and starting inside it.
        for action in [[-0.2, 0.3, 0.2, 0.3], [-0.2, 0.0, -0.15, 0.0], [0.0, 0.0, 0.1, 0.0]] {
            assert_eq!(push_moves(&pts, pivot, pose, &action, rule), None, "{action:?}");
            assert_eq!(learned_step(&shift, 0, &pts, pivot, pose, &action, 0.2, Some((rule, Some(0.0)))), pose);
            // Everywhere, the correction still moves it.
            let everywhere = learned_step(&shift, 0, &pts, pivot, pose, &action, 0.2, Some((rule, None)));
            assert!((everywhere.t - pose.t).length() > 0.009, "{action:?}: {everywhere:?}");
        }
    }
}
