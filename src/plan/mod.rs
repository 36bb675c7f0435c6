//! Planning towards a goal image (SPEC §5, supplement §1.4 and Algorithm 2).
//!
//! The state is the tracked keypoints of the objects ([`PlanInstance`]); the goal is a 2D image
//! with its descriptor map and optional instance masks ([`crate::Goal`]), seen by a
//! reference camera. [`goal`] finds each keypoint's goal pixel and which goal instance each
//! object is to become; [`dynamics`] says how an action moves an object; [`mpc`] samples
//! action sequences and keeps the one whose predicted keypoints, projected into the reference
//! camera, land closest to their goal pixels (the task loss: confidence-weighted mean squared
//! pixel distance). Rolling out and costing a whole batch of samples is one backend call
//! ([`Engine::prepare_rollouts`], then [`Rollouts::costs`]: `shaders/rollout.wgsl`, CPU twin
//! `cpu::rollout`).

//!
//! **May import:** `engine` (goal matching and rollouts on the backend), `kernel` (the rollout
//! and matching contracts, re-exported here), `scene` (goals, workspaces), `camera`, `rng`.

pub mod dynamics;
pub mod goal;
pub mod mpc;
pub mod pile;
pub(crate) mod report;
pub(crate) mod task;

use std::time::{Duration, Instant};

use glam::{Mat4, Vec3};

use crate::camera::Camera;
use crate::engine::{Engine, Rollouts};
use crate::field::Field;
use crate::goal::Goal;
use crate::kernel::rollout::task_cost;
pub use crate::kernel::rollout::{RolloutError, RolloutProblem, RolloutTimings, TaskCost};
use crate::kernel::{ErrorKind, FieldError};
use crate::workspace::Workspace;
use dynamics::{Dynamics, PlanarPose};
use goal::{Correspondences, MatchSettings};
use mpc::{Mpc, MpcSettings, MpcTimings};
pub use report::{current_costs, goal_instances, GoalInstanceReport, PlanReport};
pub use task::{PushModel, Task};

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
    /// Their unit surface normals now ([`crate::field::Field::normals`]), to leave out of the
    /// task loss the keypoints the reference camera cannot see; empty (or a zero normal) when
    /// unknown, which counts as seen.
    pub normals: Vec<Vec3>,
}

impl PlanInstance {
    /// An object whose keypoints are at `points` in the frame `field` holds, with their
    /// reference `descriptors` (`points.len() × channels`): the normals come from the field
    /// ([`Field::normals`] at [`NORMAL_STEP`]). The one way the command line, the demo and the
    /// bindings build the planner's state.
    pub fn on_field(
        field: &Field,
        id: usize,
        label: String,
        points: Vec<Vec3>,
        descriptors: Vec<f32>,
        channels: usize,
    ) -> Result<Self, FieldError> {
        Ok(Self { id, label, normals: field.normals(&points, NORMAL_STEP)?, points, descriptors, channels })
    }
}

/// The central-difference step of the keypoint normals the planner uses (metres): a few
/// millimetres, well inside the truncation band (`mu`, 2 cm by default) and above depth noise.
pub const NORMAL_STEP: f32 = 0.004;

/// Smallest cosine between a keypoint's surface normal and its direction to the reference
/// camera for the keypoint to count in the task loss (cos 75°). A goal image shows no surface
/// that faces away from its camera or is seen at a grazing angle (the side walls of a box seen
/// from above), so such a keypoint's goal match is another part's pixel: on the simulator's
/// push task those keypoints carried most of the loss at the goal pose (README, closed loop).
pub const MIN_FACING: f32 = 0.26;

/// Per keypoint 1 when the reference `camera` can see its surface (its normal within 75° of
/// the direction to the camera, [`MIN_FACING`]) or its normal is unknown, else 0.
pub fn facing(camera: &Camera, instance: &PlanInstance) -> Vec<f32> {
    let eye = camera.center();
    (0..instance.points.len())
        .map(|k| match instance.normals.get(k) {
            Some(n) if *n != Vec3::ZERO => {
                let to_eye = (eye - instance.points[k]).normalize_or_zero();
                if n.dot(to_eye) >= MIN_FACING {
                    1.0
                } else {
                    0.0
                }
            }
            _ => 1.0,
        })
        .collect()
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
    /// The object index is past the instances.
    #[error("object index {index}, but there are {count} instances")]
    ObjectIndex {
        /// The index.
        index: usize,
        /// Instances.
        count: usize,
    },
    /// The object has no keypoints.
    #[error("object {id} has no keypoints")]
    NoKeypoints {
        /// The object's id.
        id: usize,
    },
    /// Correspondences found for another set of instances.
    #[error("correspondences for {found} instances, {instances} instances given")]
    Correspondences {
        /// Instances the correspondences cover.
        found: usize,
        /// Instances given.
        instances: usize,
    },
    /// No instance is the object named (by id, or by a label only one instance has).
    #[error("{0}")]
    NoSuchObject(#[from] ObjectError),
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
    /// The learned push model could not be loaded.
    #[error(transparent)]
    Model(#[from] dynamics::ModelError),
}

impl PlanError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Field(e) => e.kind(),
            _ => ErrorKind::Input,
        }
    }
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
    engine: &Engine,
    cost: &'a TaskCost<'a>,
    dynamics: &'a dyn Dynamics,
    horizon: usize,
) -> Result<impl FnMut(&[f32]) -> BatchCosts + 'a, PlanError> {
    let prepared: Option<Rollouts> = match dynamics.model() {
        Some(model) => {
            Some(engine.prepare_rollouts(&RolloutProblem { cost: *cost, model, horizon, net: dynamics.net() })?)
        }
        None => None,
    };
    Ok(move |batch: &[f32]| match &prepared {
        Some(rollouts) => Ok(rollouts.costs(batch)?),
        None => {
            let t0 = Instant::now();
            let per = horizon * dynamics.action_dim();
            if per == 0 || !batch.len().is_multiple_of(per) {
                return Err(FieldError::from(crate::kernel::rollout::RolloutError::Actions {
                    values: batch.len(),
                    horizon,
                    per_action: dynamics.action_dim(),
                })
                .into());
            }
            let costs = batch.chunks_exact(per).map(|seq| task_cost(cost, final_pose(dynamics, cost, seq))).collect();
            Ok((costs, RolloutTimings { compute: t0.elapsed(), ..Default::default() }))
        }
    })
}

/// The pose a sequence of actions leaves the object in.
pub fn final_pose(dynamics: &dyn Dynamics, cost: &TaskCost<'_>, actions: &[f32]) -> PlanarPose {
    dynamics.final_pose(cost.points, cost.pivot, actions)
}

/// Plans actions that bring `instances[object]` to its goal (module doc). `camera` is the
/// reference camera (usually `goal.camera`); `workspace` bounds the actions.
#[expect(clippy::too_many_arguments, reason = "each is a separate input of the planning problem")]
pub fn plan(
    engine: &Engine,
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
    let correspondences = goal::correspond(engine, goal, camera, instances, settings.matching)?;
    let matching = start.elapsed();
    let mut plan = plan_matched(engine, correspondences, camera, instances, object, dynamics, workspace, settings)?;
    plan.timings.matching = matching;
    plan.timings.total = start.elapsed();
    Ok(plan)
}

fn check_object(instances: &[PlanInstance], object: usize) -> Result<&PlanInstance, PlanError> {
    let inst = instances.get(object).ok_or(PlanError::ObjectIndex { index: object, count: instances.len() })?;
    if inst.points.is_empty() {
        return Err(PlanError::NoKeypoints { id: inst.id });
    }
    Ok(inst)
}

/// Why a name picks no single object.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ObjectError {
    /// No instance has that id.
    #[error("no instance {id}; the instances are: {listing}")]
    NoId {
        /// The id.
        id: usize,
        /// "id label" of each instance.
        listing: String,
    },
    /// No instance has that label.
    #[error("no instance labelled '{label}'; the instances are: {listing}")]
    NoLabel {
        /// The label.
        label: String,
        /// "id label" of each instance.
        listing: String,
    },
    /// Several instances have that label.
    #[error("{count} instances are labelled '{label}'; name one by id: {listing}")]
    Ambiguous {
        /// The label.
        label: String,
        /// How many have it.
        count: usize,
        /// "id label" of each instance.
        listing: String,
    },
}

/// The index of the instance `want` names: a consistent id, or a label only one instance has.
pub fn find_object(instances: &[PlanInstance], want: &str) -> Result<usize, ObjectError> {
    let listing = || instances.iter().map(|i| format!("{} {}", i.id, i.label)).collect::<Vec<_>>().join(", ");
    if let Ok(id) = want.parse::<usize>() {
        return instances.iter().position(|i| i.id == id).ok_or_else(|| ObjectError::NoId { id, listing: listing() });
    }
    let hits: Vec<usize> = (0..instances.len()).filter(|&i| instances[i].label == want).collect();
    match hits.as_slice() {
        [i] => Ok(*i),
        [] => Err(ObjectError::NoLabel { label: want.to_string(), listing: listing() }),
        _ => Err(ObjectError::Ambiguous { label: want.to_string(), count: hits.len(), listing: listing() }),
    }
}

/// [`plan`] from goal correspondences already found for `instances` by [`goal::correspond`]
/// (to plan several objects towards one goal without matching it again).
#[expect(clippy::too_many_arguments, reason = "each is a separate input of the planning problem")]
pub fn plan_matched(
    engine: &Engine,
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
        return Err(PlanError::Correspondences { found: correspondences.pixels.len(), instances: instances.len() });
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
    let weights: Vec<f32> =
        correspondences.confidence[object].iter().zip(facing(camera, inst)).map(|(&c, f)| c * f).collect();
    if weights.iter().all(|&w| w <= 0.0) {
        return Err(PlanError::NoConfidence { id: inst.id });
    }
    let weights = &weights;
    if goal::visible(camera, &inst.points) == 0 {
        return Err(PlanError::Unseen { id: inst.id, keypoints: inst.points.len() });
    }
    let pivot = centroid(&inst.points);
    let cost = TaskCost { points: &inst.points, targets: &correspondences.pixels[object], weights, camera, pivot };
    let (lower, upper) = dynamics.bounds(workspace, pivot);
    let mut mpc = Mpc::new(settings.mpc.clone(), lower, upper, dynamics.noise(), &dynamics.initial(pivot))?;
    let horizon = settings.mpc.horizon;
    let result = match dynamics.model() {
        // The kernels know the model: the whole solve runs on the backend.
        Some(model) => {
            let rollouts = engine.prepare_rollouts(&RolloutProblem { cost, model, horizon, net: dynamics.net() })?;
            mpc.optimize_prepared(&rollouts)?
        }
        None => mpc.optimize(evaluator(engine, &cost, dynamics, horizon)?)?,
    };
    let pose = final_pose(dynamics, &cost, &result.actions);
    let predicted = inst.points.iter().map(|&p| pose.apply(pivot, p)).collect();
    let initial_cost = task_cost(&cost, PlanarPose::default());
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
