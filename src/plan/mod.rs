//! Planning towards a goal image (SPEC §5, supplement §1.4 and Algorithm 2).
//!
//! The state is the tracked keypoints of the objects ([`PlanInstance`]); the goal is a 2D image
//! with its descriptor map and optional instance masks ([`crate::scene::Goal`]), seen by a
//! reference camera. [`goal`] finds each keypoint's goal pixel and which goal instance each
//! object is to become; [`dynamics`] says how an action moves an object; [`mpc`] samples
//! action sequences and keeps the one whose predicted keypoints, projected into the reference
//! camera, land closest to their goal pixels (the task loss: confidence-weighted mean squared
//! pixel distance). Rolling out and costing a whole batch of samples is one backend call
//! ([`Field::rollout`]: `shaders/rollout.wgsl`, CPU twin [`crate::cpu::rollout`]).

pub mod dynamics;
pub mod goal;
pub mod job;
pub mod mpc;

use std::time::{Duration, Instant};

use glam::{Mat4, Vec2, Vec3};

use crate::camera::Camera;
use crate::field::{Field, FieldError};
use crate::scene::{Goal, Workspace};
use dynamics::{Dynamics, PlanarPose, RolloutModel};
use goal::{Correspondences, MatchSettings};
use mpc::{Mpc, MpcSettings, MpcTimings};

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

/// A batch of rollouts for the backend: the cost data, the model and the horizon.
#[derive(Debug, Clone, Copy)]
pub struct RolloutProblem<'a> {
    /// The cost.
    pub cost: TaskCost<'a>,
    /// The dynamics.
    pub model: RolloutModel,
    /// Steps per sequence.
    pub horizon: usize,
}

impl RolloutProblem<'_> {
    /// Checks the problem (not yet a batch: [`Self::check_actions_for`]).
    pub(crate) fn check(&self) -> Result<(), FieldError> {
        let bad = |m: String| Err(FieldError::BadParams(m));
        let c = &self.cost;
        let k = c.points.len();
        if k == 0 || c.targets.len() != k || c.weights.len() != k {
            return bad(format!(
                "{k} keypoints, {} targets and {} weights: a rollout needs keypoints and one target and weight each",
                c.targets.len(),
                c.weights.len()
            ));
        }
        if let Some(i) = c.points.iter().position(|p| !p.is_finite()) {
            return Err(FieldError::BadPoint { index: i, point: c.points[i] });
        }
        let total: f32 = c.weights.iter().sum();
        if c.weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) || !(total > 0.0 && total.is_finite()) {
            return bad("keypoint weights must be finite, non-negative and not all zero".into());
        }
        if c.targets.iter().any(|t| !t.is_finite()) || !c.pivot.is_finite() {
            return bad("goal pixels and the pivot must be finite".into());
        }
        if let RolloutModel::Push { max_length, half_width } = self.model {
            if !(max_length > 0.0 && max_length.is_finite() && half_width > 0.0 && half_width.is_finite()) {
                return bad(format!("push length {max_length} and pusher half-width {half_width} must be positive"));
            }
        }
        if self.horizon == 0 {
            return bad("horizon 0: a rollout needs at least one step".into());
        }
        Ok(())
    }

    /// Checks a batch of actions for a model and horizon; the number of samples.
    pub(crate) fn check_actions_for(model: RolloutModel, horizon: usize, actions: &[f32]) -> Result<usize, FieldError> {
        let bad = |m: String| Err(FieldError::BadParams(m));
        let per = horizon * model.action_dim();
        if !actions.len().is_multiple_of(per) {
            return bad(format!(
                "{} action values for horizon {horizon} × {} per action",
                actions.len(),
                model.action_dim()
            ));
        }
        if actions.iter().any(|a| !a.is_finite()) {
            return bad("actions must be finite".into());
        }
        Ok(actions.len() / per)
    }
}

/// A [`RolloutProblem`] a backend keeps between batches (the CPU backend's copy of it).
#[derive(Debug, Clone)]
pub struct RolloutData {
    points: Vec<Vec3>,
    targets: Vec<Vec2>,
    weights: Vec<f32>,
    camera: Camera,
    pivot: Vec3,
    model: RolloutModel,
    horizon: usize,
}

impl RolloutData {
    /// An owned copy of `problem`.
    pub fn of(problem: &RolloutProblem<'_>) -> Self {
        let c = &problem.cost;
        Self {
            points: c.points.to_vec(),
            targets: c.targets.to_vec(),
            weights: c.weights.to_vec(),
            camera: *c.camera,
            pivot: c.pivot,
            model: problem.model,
            horizon: problem.horizon,
        }
    }

    /// The problem it holds.
    pub fn problem(&self) -> RolloutProblem<'_> {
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
        }
    }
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
}

impl std::ops::AddAssign for RolloutTimings {
    fn add_assign(&mut self, o: Self) {
        self.upload += o.upload;
        self.compute += o.compute;
        self.readback += o.readback;
    }
}

/// An object the planner knows: its keypoints now and their reference descriptors.
#[derive(Debug, Clone)]
pub struct PlanInstance {
    /// Its consistent instance id.
    pub id: usize,
    /// Its label.
    pub label: String,
    /// Its keypoints now.
    pub points: Vec<Vec3>,
    /// Their reference descriptors, `points.len() × channels`.
    pub descriptors: Vec<f32>,
    /// Channels.
    pub channels: usize,
}

/// Why a plan could not be made.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlanError {
    /// The field failed.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// Bad optimiser settings.
    #[error("bad planner settings: {0}")]
    Settings(String),
    /// The object index is out of range or it has no keypoints.
    #[error("{0}")]
    BadObject(String),
    /// An instance's descriptors are not as wide as the goal's.
    #[error("instance {instance} has {got}-channel descriptors, the goal descriptor map {goal}")]
    Widths {
        /// The instance id.
        instance: usize,
        /// Its width.
        got: usize,
        /// The goal's.
        goal: usize,
    },
    /// The goal shows no instance for the object.
    #[error("the goal has no free instance labelled '{label}' for object {id} (its goal instances: {available})")]
    GoalMissing {
        /// The object's id.
        id: usize,
        /// Its label.
        label: String,
        /// What the goal has.
        available: String,
    },
    /// No keypoint of the object matches the goal at all.
    #[error("no keypoint of object {id} matches its goal instance (every confidence is 0)")]
    NoConfidence {
        /// The object's id.
        id: usize,
    },
    /// The reference camera sees none of the object's keypoints.
    #[error(
        "the reference camera sees none of object {id}'s {keypoints} keypoints: the goal cannot be compared with it"
    )]
    Unseen {
        /// The object's id.
        id: usize,
        /// Its keypoints.
        keypoints: usize,
    },
    /// Every sample cost was infinite or NaN.
    #[error("no sampled action had a finite cost")]
    NoFiniteCost,
}

/// Planner settings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlanSettings {
    /// The optimiser.
    pub mpc: MpcSettings,
    /// Goal matching.
    pub matching: MatchSettings,
}

/// Where a plan's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanTimings {
    /// Goal correspondences and assignment.
    pub matching: Duration,
    /// The optimisation.
    pub mpc: MpcTimings,
    /// Everything, end to end.
    pub total: Duration,
}

/// A plan for one object.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The dynamics' name.
    pub task: &'static str,
    /// The object (index into the instances).
    pub object: usize,
    /// The actions, one row of `action_dim` numbers per step.
    pub actions: Vec<Vec<f32>>,
    /// The best cost after each iteration.
    pub cost: Vec<f32>,
    /// The task loss before acting.
    pub initial_cost: f32,
    /// The object's planned planar pose relative to now.
    pub pose: PlanarPose,
    /// The world transform from the current to the planned pose.
    pub transform: Mat4,
    /// The object's keypoints at the planned pose.
    pub predicted: Vec<Vec3>,
    /// Every instance's goal correspondences.
    pub correspondences: Correspondences,
    /// Time.
    pub timings: PlanTimings,
}

/// The centroid of `points`.
pub fn centroid(points: &[Vec3]) -> Vec3 {
    points.iter().copied().sum::<Vec3>() / points.len().max(1) as f32
}

/// One batch's costs and where the backend's time went.
pub type BatchCosts = Result<(Vec<f32>, RolloutTimings), PlanError>;

/// A batch evaluator for `dynamics` (for [`mpc::Mpc::optimize`]): on the backend when the
/// kernel has its model (the problem is prepared on it once, each batch then uploads only its
/// actions), else on the CPU through [`Dynamics::step`].
pub fn evaluator<'a>(
    field: &'a mut Field,
    cost: &'a TaskCost<'a>,
    dynamics: &'a dyn Dynamics,
    horizon: usize,
) -> Result<impl FnMut(&[f32]) -> BatchCosts + 'a, PlanError> {
    let model = dynamics.model();
    if let Some(model) = model {
        field.prepare_rollouts(&RolloutProblem { cost: *cost, model, horizon })?;
    }
    Ok(move |batch: &[f32]| match model {
        Some(_) => Ok(field.rollout_prepared(batch)?),
        None => {
            let t0 = Instant::now();
            let a = dynamics.action_dim();
            let costs = batch
                .chunks_exact(horizon * a)
                .map(|seq| crate::cpu::rollout::task_cost(cost, final_pose(dynamics, cost, seq)))
                .collect();
            Ok((costs, RolloutTimings { compute: t0.elapsed(), ..Default::default() }))
        }
    })
}

/// The pose a sequence of actions leaves the object in.
pub fn final_pose(dynamics: &dyn Dynamics, cost: &TaskCost<'_>, actions: &[f32]) -> PlanarPose {
    actions
        .chunks_exact(dynamics.action_dim())
        .fold(PlanarPose::default(), |pose, a| dynamics.step(cost.points, cost.pivot, pose, a))
}

/// Plans actions that bring `instances[object]` to its goal (module doc). `camera` is the
/// reference camera (usually `goal.camera`); `workspace` bounds the actions.
#[allow(clippy::too_many_arguments, reason = "each is a separate input of the planning problem")]
pub fn plan(
    field: &mut Field,
    goal: &Goal,
    camera: &Camera,
    instances: &[PlanInstance],
    object: usize,
    dynamics: &dyn Dynamics,
    workspace: &Workspace,
    settings: &PlanSettings,
) -> Result<Plan, PlanError> {
    let start = Instant::now();
    check_object(instances, object)?;
    let correspondences = goal::correspond(field, goal, camera, instances, settings.matching)?;
    let matching = start.elapsed();
    let mut plan = plan_matched(field, correspondences, camera, instances, object, dynamics, workspace, settings)?;
    plan.timings.matching = matching;
    plan.timings.total = start.elapsed();
    Ok(plan)
}

fn check_object(instances: &[PlanInstance], object: usize) -> Result<&PlanInstance, PlanError> {
    let inst = instances.get(object).ok_or_else(|| {
        PlanError::BadObject(format!("object index {object}, but there are {} instances", instances.len()))
    })?;
    if inst.points.is_empty() {
        return Err(PlanError::BadObject(format!("object {} has no keypoints", inst.id)));
    }
    Ok(inst)
}

/// [`plan`] from goal correspondences already found for `instances` by [`goal::correspond`]
/// (to plan several objects towards one goal without matching it again).
#[allow(clippy::too_many_arguments, reason = "each is a separate input of the planning problem")]
pub fn plan_matched(
    field: &mut Field,
    correspondences: Correspondences,
    camera: &Camera,
    instances: &[PlanInstance],
    object: usize,
    dynamics: &dyn Dynamics,
    workspace: &Workspace,
    settings: &PlanSettings,
) -> Result<Plan, PlanError> {
    let start = Instant::now();
    let inst = check_object(instances, object)?;
    if correspondences.pixels.len() != instances.len() {
        return Err(PlanError::BadObject(format!(
            "correspondences for {} instances, {} instances given",
            correspondences.pixels.len(),
            instances.len()
        )));
    }
    if correspondences.assignment[object].is_none() {
        let available: Vec<String> = correspondences
            .goal_instances
            .iter()
            .map(|g| format!("{} {}", g.id.map_or("-".into(), |i| i.to_string()), g.label.as_deref().unwrap_or("any")))
            .collect();
        return Err(PlanError::GoalMissing {
            id: inst.id,
            label: inst.label.clone(),
            available: if available.is_empty() { "none".into() } else { available.join(", ") },
        });
    }
    let weights = &correspondences.confidence[object];
    if weights.iter().all(|&w| w <= 0.0) {
        return Err(PlanError::NoConfidence { id: inst.id });
    }
    if goal::visible(camera, &inst.points) == 0 {
        return Err(PlanError::Unseen { id: inst.id, keypoints: inst.points.len() });
    }
    let pivot = centroid(&inst.points);
    let cost = TaskCost { points: &inst.points, targets: &correspondences.pixels[object], weights, camera, pivot };
    let (lower, upper) = dynamics.bounds(workspace, pivot);
    let mut mpc = Mpc::new(settings.mpc.clone(), lower, upper, dynamics.noise(), &dynamics.initial(pivot))?;
    let horizon = settings.mpc.horizon;
    let result = mpc.optimize(evaluator(field, &cost, dynamics, horizon)?)?;
    let pose = final_pose(dynamics, &cost, &result.actions);
    let predicted = inst.points.iter().map(|&p| pose.apply(pivot, p)).collect();
    let initial_cost = crate::cpu::rollout::task_cost(&cost, PlanarPose::default());
    Ok(Plan {
        task: dynamics.name(),
        object,
        actions: result.actions.chunks_exact(dynamics.action_dim()).map(<[f32]>::to_vec).collect(),
        cost: result.history,
        initial_cost,
        pose,
        transform: pose.matrix(pivot),
        predicted,
        correspondences,
        timings: PlanTimings { matching: Duration::ZERO, mpc: result.timings, total: start.elapsed() },
    })
}
