//! Planning on a scene folder, end to end: the frame's instances and keypoints, the goal and
//! its reference camera, the plan, and its files (`plan.json`, `plan.png`). The command line's
//! `plan` and the demo call this.

use std::path::{Path, PathBuf};

use glam::Vec3;

use super::AppError;
use crate::association;
use crate::camera::Camera;
use crate::field::{Engine, Field};
use crate::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use crate::output::{self, instance_color, Image};
use crate::plan::dynamics::{Dynamics, LearnedPush, PickPlace, Push};
use crate::plan::{self, Plan, PlanInstance, PlanSettings};
use crate::scene::{Goal, Scene};

/// The built-in tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Task {
    /// [`PickPlace`].
    #[default]
    PickPlace,
    /// [`Push`] with its defaults.
    Push,
}

impl Task {
    /// Its dynamics (pushing by the closed-form rule).
    pub fn dynamics(self) -> Box<dyn Dynamics> {
        match self {
            Self::PickPlace => Box::new(PickPlace),
            Self::Push => Box::new(Push::default()),
        }
    }

    /// Its dynamics with the push model `push` (pick-and-place has one model only).
    pub fn dynamics_with(self, push: &PushModel) -> Result<Box<dyn Dynamics>, AppError> {
        match (self, push) {
            (_, PushModel::Analytic) => Ok(self.dynamics()),
            (Self::PickPlace, PushModel::Learned(_)) => Err(AppError::Usage(
                "the learned dynamics is a push model: use it with the push task (--task push)".into(),
            )),
            (Self::Push, PushModel::Learned(None)) => Ok(Box::new(LearnedPush::shipped()?)),
            (Self::Push, PushModel::Learned(Some(path))) => Ok(Box::new(LearnedPush::open(path)?)),
        }
    }
}

/// Which push dynamics plans a push: the closed-form rule ([`Push`]) or the learned particle
/// model ([`LearnedPush`]: the shipped one, or one from a safetensors file).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum PushModel {
    /// [`Push`].
    #[default]
    Analytic,
    /// [`LearnedPush`] from this file, or the shipped model.
    Learned(Option<PathBuf>),
}

impl std::str::FromStr for PushModel {
    type Err = String;
    /// `analytic`, `learned` (the shipped model) or `learned:PATH`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "analytic" => Ok(Self::Analytic),
            "learned" => Ok(Self::Learned(None)),
            _ => match s.strip_prefix("learned:") {
                Some(path) if !path.is_empty() => Ok(Self::Learned(Some(PathBuf::from(path)))),
                _ => Err(format!("unknown dynamics '{s}', expected analytic, learned or learned:PATH")),
            },
        }
    }
}

/// What to plan.
#[derive(Debug, Clone)]
pub struct PlanJob {
    /// The frame whose state to plan from (`None`: the last).
    pub frame: Option<usize>,
    /// The goal folder (`None`: `SCENE/goal`).
    pub goal: Option<PathBuf>,
    /// A folder with the reference camera (`camera_params.npy`, `camera_extrinsics.npy`) to use
    /// instead of the goal's (the goal image is then taken as seen by it).
    pub reference: Option<PathBuf>,
    /// The object: a consistent instance id or a label naming one instance.
    pub object: String,
    /// The task.
    pub task: Task,
    /// The push model (for [`Task::Push`]).
    pub push_model: PushModel,
    /// Keypoints per instance.
    pub keypoints: KeypointParams,
    /// Planner settings.
    pub settings: PlanSettings,
}

/// A finished job.
#[derive(Debug, Clone)]
pub struct ScenePlan {
    /// The frame planned from.
    pub frame: usize,
    /// The goal.
    pub goal: Goal,
    /// The reference camera.
    pub camera: Camera,
    /// The instances (state).
    pub instances: Vec<PlanInstance>,
    /// The plan.
    pub plan: Plan,
}

pub use crate::plan::find_object;

/// Loads the goal and the reference camera of a job.
pub fn goal_and_camera(scene: &Scene, job: &PlanJob) -> Result<(Goal, Camera), AppError> {
    let goal = match &job.goal {
        Some(dir) => Goal::open(dir)?,
        None => scene.require_goal()?,
    };
    let camera = match &job.reference {
        Some(dir) => crate::scene::read_reference_camera(dir, (goal.camera.width(), goal.camera.height()))?,
        None => goal.camera,
    };
    Ok((goal, camera))
}

/// The instances of frame `t` with keypoints initialised on a field of `engine` (association,
/// observed cloud candidates, farthest point sampling; SPEC §3–4).
pub fn instances_at(
    scene: &Scene,
    engine: &Engine,
    t: usize,
    keypoints: &KeypointParams,
) -> Result<Vec<PlanInstance>, AppError> {
    let frame = scene.frame(t)?;
    if frame.instance_channels().is_none() || frame.feature_channels().is_none() {
        return Err(AppError::Missing {
            scene: scene.root().to_path_buf(),
            frame: t,
            problem: "needs instance masks and descriptor maps to plan",
        });
    }
    let a = association::associate_in_scene(scene, &frame)?;
    let frame = a.apply(&frame)?;
    let field = Field::fuse(engine, &frame, scene.field_params())?;
    let ids: Vec<usize> = a.instances.iter().map(|i| i.id as usize).collect();
    let kps = initialize_instances(&field, &frame, CandidateSource::Cloud, &ids, keypoints)?;
    a.instances
        .iter()
        .zip(kps)
        .map(|(i, k)| {
            Ok(PlanInstance {
                id: i.id as usize,
                label: i.label.clone(),
                normals: field.normals(&k.points, plan::NORMAL_STEP)?,
                points: k.points,
                descriptors: k.descriptors,
                channels: k.channels,
            })
        })
        .collect()
}

/// The stages [`run`] reports progress through: the goal, the instances and their keypoints,
/// the object, the plan.
pub const STAGES: usize = 4;

/// Runs a job on a scene, calling `progress(stages done)` after each of the [`STAGES`].
pub fn run(
    scene: &Scene,
    engine: &Engine,
    job: &PlanJob,
    mut progress: impl FnMut(usize),
) -> Result<ScenePlan, AppError> {
    let t = match job.frame {
        Some(t) => t,
        None => scene.last_frame()?,
    };
    let (goal, camera) = goal_and_camera(scene, job)?;
    progress(1);
    let instances = instances_at(scene, engine, t, &job.keypoints)?;
    progress(2);
    let object = find_object(&instances, &job.object).map_err(plan::PlanError::from)?;
    progress(3);
    let dynamics = job.task.dynamics_with(&job.push_model)?;
    let plan =
        plan::plan(engine, &goal, &camera, &instances, object, dynamics.as_ref(), &scene.workspace(), &job.settings)?;
    progress(STAGES);
    Ok(ScenePlan { frame: t, goal, camera, instances, plan })
}

/// Writes `dir/plan.json` and `dir/plan.png` (the goal image with the object's goal
/// correspondences as discs, brighter the more confident, and its predicted keypoints as
/// crosses in its colour). Returns the files.
pub fn write(result: &ScenePlan, dir: &Path) -> Result<Vec<PathBuf>, AppError> {
    output::create_dir(dir)?;
    let plan = &result.plan;
    let inst = &result.instances[plan.object];
    let round = |v: f32| (v as f64 * 1e6).round() / 1e6;
    let v3 = |p: &Vec3| [round(p.x), round(p.y), round(p.z)];
    let m = plan.transform.transpose().to_cols_array_2d(); // rows
    let corr = &plan.correspondences;
    let json = serde_json::json!({
        "task": plan.task,
        "object": { "id": inst.id, "label": inst.label },
        "frame": result.frame,
        "actions": plan.actions.iter().map(|a| a.iter().map(|&v| round(v)).collect::<Vec<_>>()).collect::<Vec<_>>(),
        "cost": plan.cost.iter().map(|&c| round(c)).collect::<Vec<_>>(),
        "initial_cost": round(plan.initial_cost),
        "object_transform": m.iter().map(|r| r.iter().map(|&v| round(v)).collect::<Vec<_>>()).collect::<Vec<_>>(),
        "keypoints": inst.points.iter().map(v3).collect::<Vec<_>>(),
        "predicted_keypoints": plan.predicted.iter().map(v3).collect::<Vec<_>>(),
        "goal_pixels": corr.pixels[plan.object].iter().map(|p| [round(p.x), round(p.y)]).collect::<Vec<_>>(),
        "confidence": corr.confidence[plan.object].iter().map(|&c| round(c)).collect::<Vec<_>>(),
        "goal_instances": result.instances.iter().zip(&corr.assignment).zip(&corr.already_there).map(|((i, g), there)| {
            serde_json::json!({
                "id": i.id,
                "label": i.label,
                "goal_mask_id": g.and_then(|g| corr.goal_instances[g].id),
                "already_there": there,
            })
        }).collect::<Vec<_>>(),
        "timings_ms": {
            "matching": plan.timings.matching.as_secs_f64() * 1e3,
            "sampling": plan.timings.mpc.sampling.as_secs_f64() * 1e3,
            "upload": plan.timings.mpc.rollout.upload.as_secs_f64() * 1e3,
            "rollout": plan.timings.mpc.rollout.compute.as_secs_f64() * 1e3,
            "readback": plan.timings.mpc.rollout.readback.as_secs_f64() * 1e3,
            "update": plan.timings.mpc.update.as_secs_f64() * 1e3,
            "kernel": plan.timings.mpc.rollout.kernel.map(|k| k.as_secs_f64() * 1e3),
            "round_trips": plan.timings.mpc.round_trips,
            "total": plan.timings.total.as_secs_f64() * 1e3,
        },
    });
    let image = plan_image(result);
    let json_path = dir.join("plan.json");
    let png_path = dir.join("plan.png");
    output::write_json(&json_path, &json)?;
    image.write_png(&png_path)?;
    Ok(vec![json_path, png_path])
}

/// The goal image with the planned object's goal correspondences and predicted keypoints.
pub fn plan_image(result: &ScenePlan) -> Image {
    let goal = &result.goal;
    let (w, h) = (goal.camera.width(), goal.camera.height());
    let mut image = Image::from_unit_rgb(w, h, &goal.color.data);
    let plan = &result.plan;
    let corr = &plan.correspondences;
    for (p, &c) in corr.pixels[plan.object].iter().zip(&corr.confidence[plan.object]) {
        if c > 0.0 {
            let v = (64.0 + 191.0 * c) as u8;
            image.disc(*p, 3.0, [0, 0, 0]);
            image.disc(*p, 2.0, [v, v, 0]);
        }
    }
    let color = instance_color(result.instances[plan.object].id);
    for x in &plan.predicted {
        if let Some((uv, _)) = result.camera.project(*x) {
            image.cross(uv, 3.0, color);
        }
    }
    image
}
