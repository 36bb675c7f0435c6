//! A plan as its callers see it: the one record `plan.json` encodes and Python's `plan(...)`
//! returns, with the per-instance goal summary `match_goal` returns, so the command line and
//! the bindings give the same keys and the same timing names.

use glam::Vec3;

use super::dynamics::PlanarPose;
use super::goal::Correspondences;
use super::{centroid, Plan, PlanInstance, PlanTimings, TaskCost};
use crate::camera::Camera;
use crate::kernel::rollout::task_cost;

/// Each instance's goal assignment and how far it is from its goal now.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalInstanceReport {
    /// The instance's consistent id.
    pub id: usize,
    /// Its label.
    pub label: String,
    /// The goal mask id it is to become (`None`: no goal instance was free, or the goal's has
    /// no id).
    pub goal_mask_id: Option<u8>,
    /// Whether it kept a goal instance it already lies on.
    pub already_there: bool,
    /// The task loss at its current keypoints, pixels² ([`current_costs`]).
    pub cost: f32,
    /// Its keypoints' mean goal confidence.
    pub confidence: f32,
}

/// The task loss (confidence-weighted mean squared pixel distance of its keypoints, projected
/// by `camera`, to their goal pixels) of every instance at its current keypoints.
pub fn current_costs(corr: &Correspondences, camera: &Camera, instances: &[PlanInstance]) -> Vec<f32> {
    instances
        .iter()
        .enumerate()
        .map(|(i, inst)| {
            let cost = TaskCost {
                points: &inst.points,
                targets: &corr.pixels[i],
                weights: &corr.confidence[i],
                camera,
                pivot: centroid(&inst.points),
            };
            task_cost(&cost, PlanarPose::default())
        })
        .collect()
}

/// Every instance's [`GoalInstanceReport`] (instances in the order the correspondences were
/// found for).
pub fn goal_instances(corr: &Correspondences, camera: &Camera, instances: &[PlanInstance]) -> Vec<GoalInstanceReport> {
    let costs = current_costs(corr, camera, instances);
    instances
        .iter()
        .enumerate()
        .map(|(i, inst)| {
            let c = &corr.confidence[i];
            GoalInstanceReport {
                id: inst.id,
                label: inst.label.clone(),
                goal_mask_id: corr.assignment[i].and_then(|g| corr.goal_instances[g].id),
                already_there: corr.already_there[i],
                cost: costs[i],
                confidence: c.iter().sum::<f32>() / c.len().max(1) as f32,
            }
        })
        .collect()
}

/// One plan for one object, with what it was planned from.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanReport {
    /// The dynamics' name.
    pub task: &'static str,
    /// The object's id.
    pub object_id: usize,
    /// Its label.
    pub object_label: String,
    /// The frame planned from, when the state came from a recording.
    pub frame: Option<usize>,
    /// The actions, one row per step.
    pub actions: Vec<Vec<f32>>,
    /// The best cost after each iteration.
    pub cost: Vec<f32>,
    /// The task loss before acting.
    pub initial_cost: f32,
    /// The world transform from the object's current to its planned pose, row-major.
    pub object_transform: [[f32; 4]; 4],
    /// The object's keypoints now.
    pub keypoints: Vec<Vec3>,
    /// Its keypoints at the planned pose.
    pub predicted_keypoints: Vec<Vec3>,
    /// Its keypoints' goal pixels.
    pub goal_pixels: Vec<[f32; 2]>,
    /// Their confidences.
    pub confidence: Vec<f32>,
    /// Every instance's goal summary.
    pub goal_instances: Vec<GoalInstanceReport>,
    /// Where the time went.
    pub timings: PlanTimings,
}

impl PlanReport {
    /// The report of `plan`, made for `instances` seen by the reference `camera`.
    pub fn new(plan: &Plan, instances: &[PlanInstance], camera: &Camera, frame: Option<usize>) -> Self {
        let inst = &instances[plan.object];
        let corr = &plan.correspondences;
        Self {
            task: plan.task,
            object_id: inst.id,
            object_label: inst.label.clone(),
            frame,
            actions: plan.actions.clone(),
            cost: plan.cost.clone(),
            initial_cost: plan.initial_cost,
            object_transform: plan.transform.transpose().to_cols_array_2d(),
            keypoints: inst.points.clone(),
            predicted_keypoints: plan.predicted.clone(),
            goal_pixels: corr.pixels[plan.object].iter().map(|p| p.to_array()).collect(),
            confidence: corr.confidence[plan.object].clone(),
            goal_instances: goal_instances(corr, camera, instances),
            timings: plan.timings,
        }
    }

    /// The durations in milliseconds by name, as `plan.json`'s `timings_ms` and Python's
    /// `timings_ms` give them beside `round_trips` (the host round trips,
    /// `timings.mpc.round_trips`): matching, sampling, upload, rollout, readback, update, kernel
    /// (`None` without device timestamps) and total.
    pub fn timings_ms(&self) -> [(&'static str, Option<f64>); 8] {
        let t = &self.timings;
        let ms = |d: std::time::Duration| Some(d.as_secs_f64() * 1e3);
        [
            ("matching", ms(t.matching)),
            ("sampling", ms(t.mpc.sampling)),
            ("upload", ms(t.mpc.rollout.upload)),
            ("rollout", ms(t.mpc.rollout.compute)),
            ("readback", ms(t.mpc.rollout.readback)),
            ("update", ms(t.mpc.update)),
            ("kernel", t.mpc.rollout.kernel.and_then(ms)),
            ("total", ms(t.total)),
        ]
    }

    /// `plan.json`: every number rounded to 6 decimals (timings as they are).
    pub fn to_json(&self) -> serde_json::Value {
        let round = |v: f32| (v as f64 * 1e6).round() / 1e6;
        let v3 = |p: &Vec3| [round(p.x), round(p.y), round(p.z)];
        let mut timings: serde_json::Map<String, serde_json::Value> =
            self.timings_ms().into_iter().map(|(name, v)| (name.to_string(), serde_json::json!(v))).collect();
        timings.insert("round_trips".into(), serde_json::json!(self.timings.mpc.round_trips));
        serde_json::json!({
            "task": self.task,
            "object": { "id": self.object_id, "label": self.object_label },
            "frame": self.frame,
            "actions": self.actions.iter().map(|a| a.iter().map(|&v| round(v)).collect::<Vec<_>>()).collect::<Vec<_>>(),
            "cost": self.cost.iter().map(|&c| round(c)).collect::<Vec<_>>(),
            "initial_cost": round(self.initial_cost),
            "object_transform": self.object_transform.iter().map(|r| r.iter().map(|&v| round(v)).collect::<Vec<_>>()).collect::<Vec<_>>(),
            "keypoints": self.keypoints.iter().map(v3).collect::<Vec<_>>(),
            "predicted_keypoints": self.predicted_keypoints.iter().map(v3).collect::<Vec<_>>(),
            "goal_pixels": self.goal_pixels.iter().map(|p| [round(p[0]), round(p[1])]).collect::<Vec<_>>(),
            "confidence": self.confidence.iter().map(|&c| round(c)).collect::<Vec<_>>(),
            "goal_instances": self.goal_instances.iter().map(|g| serde_json::json!({
                "id": g.id,
                "label": g.label,
                "goal_mask_id": g.goal_mask_id,
                "already_there": g.already_there,
                "cost": round(g.cost),
                "confidence": round(g.confidence),
            })).collect::<Vec<_>>(),
            "timings_ms": timings,
        })
    }
}
