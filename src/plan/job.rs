//! Planning on a scene folder, end to end: the frame's instances and keypoints, the goal and
//! its reference camera, the plan, and its files (`plan.json`, `plan.png`). The command line's
//! `plan` and the demo call this.

use std::path::{Path, PathBuf};

use glam::Vec3;

use super::dynamics::{Dynamics, PickPlace, Push};
use super::{Plan, PlanInstance, PlanSettings};
use crate::association;
use crate::camera::Camera;
use crate::field::Field;
use crate::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use crate::mesh::render::Image;
use crate::output::{instance_color, to_rgb8};
use crate::scene::{Goal, Scene, SceneError};

/// Errors of a planning job (each names its file or input).
pub type JobError = Box<dyn std::error::Error + Send + Sync>;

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
    /// Its dynamics.
    pub fn dynamics(self) -> Box<dyn Dynamics> {
        match self {
            Self::PickPlace => Box::new(PickPlace),
            Self::Push => Box::new(Push::default()),
        }
    }
}

impl std::str::FromStr for Task {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "pick-place" => Ok(Self::PickPlace),
            "push" => Ok(Self::Push),
            _ => Err(format!("unknown task '{s}': use pick-place or push")),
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

/// Picks the instance `want` names (an id, or a label only one instance has).
pub fn find_object(instances: &[PlanInstance], want: &str) -> Result<usize, JobError> {
    let listing = || instances.iter().map(|i| format!("{} {}", i.id, i.label)).collect::<Vec<_>>().join(", ");
    if let Ok(id) = want.parse::<usize>() {
        return instances
            .iter()
            .position(|i| i.id == id)
            .ok_or_else(|| format!("no instance {id}; the instances are: {}", listing()).into());
    }
    let hits: Vec<usize> = (0..instances.len()).filter(|&i| instances[i].label == want).collect();
    match hits.as_slice() {
        [i] => Ok(*i),
        [] => Err(format!("no instance labelled '{want}'; the instances are: {}", listing()).into()),
        _ => Err(format!("{} instances are labelled '{want}'; name one by id: {}", hits.len(), listing()).into()),
    }
}

/// Loads the goal and the reference camera of a job.
pub fn goal_and_camera(scene: &Scene, job: &PlanJob) -> Result<(Goal, Camera), JobError> {
    let goal = match &job.goal {
        Some(dir) => Goal::open(dir)?,
        None => scene.goal()?.ok_or_else(|| {
            SceneError::io(
                &scene.root().join("goal"),
                std::io::Error::new(std::io::ErrorKind::NotFound, "the scene has no goal folder; pass --goal"),
            )
        })?,
    };
    let camera = match &job.reference {
        Some(dir) => crate::scene::read_reference_camera(dir, (goal.camera.width(), goal.camera.height()))?,
        None => goal.camera,
    };
    Ok((goal, camera))
}

/// The instances of frame `t` with keypoints initialised on `field` (association, observed
/// cloud candidates, farthest point sampling; SPEC §3–4).
pub fn instances_at(
    scene: &Scene,
    field: &mut Field,
    t: usize,
    keypoints: &KeypointParams,
) -> Result<Vec<PlanInstance>, JobError> {
    let frame = scene.frame(t)?;
    if frame.instance_channels().is_none() || frame.feature_channels().is_none() {
        return Err(format!(
            "frame {t} of {} needs instance masks and descriptor maps to plan",
            scene.root().display()
        )
        .into());
    }
    let a = association::associate_in_scene(scene, &frame)?;
    let frame = a.apply(&frame);
    field.upload(&frame)?;
    let ids: Vec<usize> = a.instances.iter().map(|i| i.id as usize).collect();
    let kps = initialize_instances(field, &frame, CandidateSource::Cloud, &ids, keypoints)?;
    Ok(a.instances
        .iter()
        .zip(kps)
        .map(|(i, k)| PlanInstance {
            id: i.id as usize,
            label: i.label.clone(),
            points: k.points,
            descriptors: k.descriptors,
            channels: k.channels,
        })
        .collect())
}

/// Runs a job on a scene.
pub fn run(scene: &Scene, field: &mut Field, job: &PlanJob) -> Result<ScenePlan, JobError> {
    let t = match job.frame {
        Some(t) => t,
        None => *scene.frames().last().ok_or_else(|| format!("{} has no frames", scene.root().display()))?,
    };
    let (goal, camera) = goal_and_camera(scene, job)?;
    let instances = instances_at(scene, field, t, &job.keypoints)?;
    let object = find_object(&instances, &job.object)?;
    let dynamics = job.task.dynamics();
    let plan =
        super::plan(field, &goal, &camera, &instances, object, dynamics.as_ref(), &scene.workspace(), &job.settings)?;
    Ok(ScenePlan { frame: t, goal, camera, instances, plan })
}

/// Writes `dir/plan.json` and `dir/plan.png` (the goal image with the object's goal
/// correspondences as discs, brighter the more confident, and its predicted keypoints as
/// crosses in its colour). Returns the files.
pub fn write(result: &ScenePlan, dir: &Path) -> Result<Vec<PathBuf>, JobError> {
    std::fs::create_dir_all(dir).map_err(|e| SceneError::io(dir, e))?;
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
            "total": plan.timings.total.as_secs_f64() * 1e3,
        },
    });
    let image = plan_image(result);
    let json_path = dir.join("plan.json");
    let png_path = dir.join("plan.png");
    crate::scene::npy::write_atomic(&json_path, serde_json::to_string_pretty(&json)?.as_bytes())?;
    crate::mesh::write_png(&png_path, &image)?;
    Ok(vec![json_path, png_path])
}

/// The goal image with the planned object's goal correspondences and predicted keypoints.
pub fn plan_image(result: &ScenePlan) -> Image {
    let goal = &result.goal;
    let (w, h) = (goal.camera.width(), goal.camera.height());
    let mut image = if goal.color.width == w && goal.color.height == h {
        Image { width: w, height: h, rgb: goal.color.data.chunks_exact(3).flat_map(to_rgb8).collect() }
    } else {
        Image::filled(w, h, [128, 128, 128])
    };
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
            for d in [glam::Vec2::new(3.0, 3.0), glam::Vec2::new(3.0, -3.0)] {
                image.line(uv - d, uv + d, color);
            }
        }
    }
    image
}
