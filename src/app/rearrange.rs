//! One decision of a rearrangement session on a recording (`d3fields rearrange`): the session
//! observes the scene's frames in order (association on the first, tracking after), decides the
//! next action towards the goal, and writes `action.json` ([`Decision::to_json`]) and
//! `action.png`: the goal image with every object's keypoints where they are now, the chosen
//! object's goal pixels (yellow) and planned keypoints (crosses), the grasp's fingers where it
//! grasps (green) and where it places (magenta), and a push's path (white).

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::AppError;
use crate::engine::Engine;
use crate::goal::Goal;
use crate::io;
use crate::output::{instance_color, Image};
use crate::rearrange::{Action, Decision, Observation, RearrangeSettings, Rearranger};
use crate::scene::Scene;

/// What a run produced.
#[derive(Debug, Clone)]
pub struct RearrangeRun {
    /// The frames observed.
    pub frames: Vec<usize>,
    /// The last observation.
    pub observation: Observation,
    /// The decision.
    pub decision: Decision,
    /// Time of each observation.
    pub observe_times: Vec<Duration>,
    /// The goal decided towards.
    pub goal: Goal,
}

/// Observes `frames` of `scene` with a session towards `goal` and decides once; `progress(k)`
/// after each frame.
pub fn run(
    scene: &Scene,
    engine: &Engine,
    goal: Goal,
    frames: &[usize],
    settings: RearrangeSettings,
    progress: impl FnMut(usize),
) -> Result<RearrangeRun, AppError> {
    run_with(scene, engine, goal, frames, settings, None, progress)
}

/// [`run`] with the frames' and the goal image's descriptor maps computed by `model` (DINOv2)
/// from their colour images (the frames' on the device on a GPU engine).
pub fn run_with(
    scene: &Scene,
    engine: &Engine,
    goal: Goal,
    frames: &[usize],
    settings: RearrangeSettings,
    model: Option<&crate::dinov2::Dinov2>,
    mut progress: impl FnMut(usize),
) -> Result<RearrangeRun, AppError> {
    let order = crate::dinov2::ChannelOrder::Rgb;
    // On a GPU engine the model is prepared there once: the goal image's map and (through the
    // session) every frame's are computed on the device.
    let on = super::prepared_on_gpu(engine, model)?;
    let goal = super::goal_with_maps(goal, model, on.as_ref())?;
    let mut session = Rearranger::new(engine, goal, settings)?;
    let on_device = on.is_some();
    if let Some(on) = &on {
        session.set_descriptor_source(Some(on.source(order)))?;
    }
    let mut observation = None;
    let mut observe_times = Vec::with_capacity(frames.len());
    for (k, &t) in frames.iter().enumerate() {
        let frame = super::field_frame(scene, t, crate::field::Layers::ALL, model, on_device)?;
        let seen = session.observe(&frame).map_err(|e| AppError::AtFrame { frame: t, source: Box::new(e.into()) })?;
        observe_times.push(seen.time);
        observation = Some(seen);
        progress(k + 1);
    }
    let observation = observation.ok_or_else(|| AppError::Usage("no frames to observe".into()))?;
    let decision = session.next_action()?;
    let goal = session.goal().clone();
    Ok(RearrangeRun { frames: frames.to_vec(), observation, decision, observe_times, goal })
}

/// Writes `dir/action.json` and `dir/action.png`; returns their paths.
pub fn write(run: &RearrangeRun, dir: &Path) -> Result<Vec<PathBuf>, AppError> {
    io::create_dir(dir)?;
    let mut json = run.decision.to_json();
    json["frames"] = serde_json::json!(run.frames);
    json["observe_ms"] = serde_json::json!(run.observe_times.iter().map(|t| t.as_secs_f64() * 1e3).collect::<Vec<_>>());
    let json_path = dir.join("action.json");
    let png_path = dir.join("action.png");
    io::write_json(&json_path, &json)?;
    action_image(run).write_png(&png_path)?;
    Ok(vec![json_path, png_path])
}

/// The picture of a decision (module doc).
pub fn action_image(run: &RearrangeRun) -> Image {
    let goal = &run.goal;
    let camera = &goal.camera;
    let mut image = Image::from_unit_rgb(camera.width(), camera.height(), &goal.color.data);
    for o in &run.observation.objects {
        for p in &o.step.points {
            if let Some((uv, _)) = camera.project(*p) {
                image.disc(uv, 3.0, [0, 0, 0]);
                image.disc(uv, 2.0, instance_color(o.step.instance));
            }
        }
    }
    if let Some(c) = run.decision.chosen() {
        if let Some(p) = &c.plan {
            let corr = &p.correspondences;
            for (px, &w) in corr.pixels[p.object].iter().zip(&corr.confidence[p.object]) {
                if w > 0.0 {
                    image.disc(*px, 2.0, [255, 255, 0]);
                }
            }
        }
    }
    let moved =
        run.decision.action.object().and_then(|id| run.observation.objects.iter().find(|o| o.step.instance == id));
    if let (Some(o), Some(t)) = (moved, run.decision.action.transform()) {
        for p in &o.step.points {
            if let Some((uv, _)) = camera.project(t.transform_point3(*p)) {
                image.cross(uv, 3.0, [255, 255, 255]);
            }
        }
    }
    // The grasp's closing segment, where it grasps (green) and where it places (magenta).
    if let Action::PickPlace { grasp: Some(g), .. } | Action::SetAside { grasp: Some(g), .. } = &run.decision.action {
        for (pose, color) in [(&g.pose, [0, 255, 0]), (&g.place, [255, 0, 255])] {
            let half = pose.closing * (g.width / 2.0 + 0.01);
            let ends = (camera.project(pose.centre - half), camera.project(pose.centre + half));
            if let (Some((a, _)), Some((b, _))) = ends {
                image.line(a, b, color);
                image.disc(a, 3.0, color);
                image.disc(b, 3.0, color);
            }
        }
    }
    if let Action::Push { start, end, .. } = run.decision.action {
        let z = moved.map_or(0.0, |o| crate::plan::centroid(&o.step.points).z);
        let at = |v: glam::Vec2| camera.project(v.extend(z)).map(|(uv, _)| uv);
        if let (Some(a), Some(b)) = (at(start), at(end)) {
            image.line(a, b, [255, 255, 255]);
            image.disc(a, 3.0, [255, 255, 255]);
        }
    }
    image
}
