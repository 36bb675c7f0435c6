//! Planning on a scene folder, end to end: the frame's instances and keypoints, the goal and
//! its reference camera, the plan, and its files (`plan.json`, `plan.png`). The command line's
//! `plan` runs it whole ([`run`], [`write()`]); the demo plans from its tracked keypoints and
//! writes each plan with [`write()`]; the planning benches and tests take their state from
//! [`instances_at`].

use std::path::{Path, PathBuf};

use super::AppError;
use crate::association;
use crate::camera::Camera;
use crate::field::Engine;
use crate::goal::Goal;
use crate::io;
use crate::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use crate::output::{instance_color, Image};
use crate::plan::{self, Plan, PlanInstance, PlanSettings, PushModel, Task};
use crate::scene::Scene;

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

use crate::plan::find_object;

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
    instances_at_with(scene, engine, t, keypoints, None)
}

/// [`instances_at`] with the frame's descriptor maps computed from its colour by `model` (on a
/// GPU engine on the device: [`super::device_field`]).
pub fn instances_at_with(
    scene: &Scene,
    engine: &Engine,
    t: usize,
    keypoints: &KeypointParams,
    model: Option<&crate::dinov2::Dinov2>,
) -> Result<Vec<PlanInstance>, AppError> {
    // On a GPU engine with a model the field computes the frame's maps on the device.
    let mut field = super::device_field(engine, scene.field_params(), model)?;
    let frame = super::field_frame(scene, t, crate::field::Layers::ALL, model, field.descriptor_source().is_some())?;
    let maps = frame.feature_channels().is_some() || field.descriptor_source().is_some();
    if frame.instance_channels().is_none() || !maps {
        return Err(AppError::Missing {
            scene: scene.root().to_path_buf(),
            frame: t,
            problem: "needs instance masks and descriptor maps to plan",
        });
    }
    let a = association::associate_in_scene(scene, &frame)?;
    let frame = a.apply(&frame)?;
    field.upload(&frame)?;
    let ids: Vec<usize> = a.instances.iter().map(|i| i.id as usize).collect();
    let kps = initialize_instances(&field, &frame, CandidateSource::Cloud, &ids, keypoints)?;
    a.instances
        .iter()
        .zip(kps)
        .map(|(i, k)| {
            Ok(PlanInstance::on_field(&field, i.id as usize, i.label.clone(), k.points, k.descriptors, k.channels)?)
        })
        .collect()
}

/// The stages [`run`] reports progress through: the goal, the instances and their keypoints,
/// the object, the plan.
pub const STAGES: usize = 4;

/// Runs a job on a scene, calling `progress(stages done)` after each of the [`STAGES`].
pub fn run(scene: &Scene, engine: &Engine, job: &PlanJob, progress: impl FnMut(usize)) -> Result<ScenePlan, AppError> {
    run_with(scene, engine, job, None, progress)
}

/// [`run`] with the frame's and the goal image's descriptor maps computed by `model` (DINOv2)
/// from their colour images.
pub fn run_with(
    scene: &Scene,
    engine: &Engine,
    job: &PlanJob,
    model: Option<&crate::dinov2::Dinov2>,
    mut progress: impl FnMut(usize),
) -> Result<ScenePlan, AppError> {
    let t = match job.frame {
        Some(t) => t,
        None => scene.last_frame()?,
    };
    let (goal, camera) = goal_and_camera(scene, job)?;
    // The goal image's map on the device on a GPU engine; the frame's field then shares this
    // preparation (`Dinov2::prepare_with`), so the weights are uploaded once.
    let on = super::prepared_on_gpu(engine, model)?;
    let goal = super::goal_with_maps(goal, model, on.as_ref())?;
    progress(1);
    let instances = instances_at_with(scene, engine, t, &job.keypoints, model)?;
    drop(on);
    progress(2);
    let object = find_object(&instances, &job.object).map_err(plan::PlanError::from)?;
    progress(3);
    let dynamics = job.task.dynamics_with(&job.push_model).map_err(AppError::from)?;
    let plan =
        plan::plan(engine, &goal, &camera, &instances, object, dynamics.as_ref(), &scene.workspace(), &job.settings)?;
    progress(STAGES);
    Ok(ScenePlan { frame: t, goal, camera, instances, plan })
}

/// Writes `dir/plan.json` and `dir/plan.png` (the goal image with the object's goal
/// correspondences as discs, brighter the more confident, and its predicted keypoints as
/// crosses in its colour). Returns the files.
pub fn write(result: &ScenePlan, dir: &Path) -> Result<Vec<PathBuf>, AppError> {
    io::create_dir(dir)?;
    let json = plan::PlanReport::new(&result.plan, &result.instances, &result.camera, Some(result.frame)).to_json();
    let image = plan_image(result);
    let json_path = dir.join("plan.json");
    let png_path = dir.join("plan.png");
    io::write_json(&json_path, &json)?;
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
