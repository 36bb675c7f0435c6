//! Tracking and planning from Python: an online `Tracker`, goals held in memory (`Goal`), goal
//! matching (`match_goal`) and sampling-MPC plans (`plan`), the same library calls the
//! command line's `track` and `plan` make.

use std::sync::Mutex;

use d3fields::field::{Field as RustField, FieldParams};
use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use d3fields::plan::dynamics::{Dynamics, PlanarPose};
use d3fields::plan::goal::correspond;
use d3fields::plan::{self as planner, PlanInstance, PlanSettings, TaskCost};
use d3fields::scene::Workspace;
use d3fields::tracking::{InstanceStep, Pivot, TrackParams, Tracker as RustTracker};
use d3fields::{AttributeMap, Camera, Goal as RustGoal};
use glam::{Mat4, Vec3};
use numpy::{PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::{contiguous, features_of, intrinsics_of, mask_of, matrix4_of, runtime_error, to_numpy, value_error};
use crate::{Engine, Frame};

/// A goal image held in memory or read from a goal folder: the reference camera, the image
/// as it sees it, its descriptor map and optional instance masks.
#[pyclass(module = "d3fields")]
#[derive(Clone)]
pub(crate) struct Goal {
    inner: RustGoal,
}

#[pymethods]
impl Goal {
    /// A goal from arrays: color (H, W, 3) uint8, features (h, w, C) float16/float32, the
    /// reference camera's K (3, 3) or [fx, fy, cx, cy] and world_to_camera (4, 4); optional
    /// masks (H, W) uint8 with instances [{"id", "label", "confidence"}].
    #[staticmethod]
    #[pyo3(signature = (color, features, K, world_to_camera, masks = None, instances = None))]
    #[expect(non_snake_case, reason = "K is the intrinsic matrix's usual name, as in Frame.from_arrays")]
    fn from_arrays(
        color: PyReadonlyArray3<'_, u8>,
        features: &Bound<'_, PyAny>,
        K: &Bound<'_, PyAny>,
        world_to_camera: &Bound<'_, PyAny>,
        masks: Option<PyReadonlyArray2<'_, u8>>,
        instances: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let (h, w) = (color.shape()[0] as u32, color.shape()[1] as u32);
        let camera = Camera::new(intrinsics_of(K)?, matrix4_of(world_to_camera)?, w, h)
            .map_err(|e| PyValueError::new_err(format!("goal camera: {e}")))?;
        let color = AttributeMap::new(
            w,
            h,
            color.shape()[2],
            contiguous(&color, "color")?.iter().map(|&v| v as f32 / 255.0).collect(),
        );
        let features = features_of(features)?;
        let mask = masks.map(|m| mask_of(&m, instances)).transpose()?;
        Ok(Self { inner: RustGoal::new(camera, color, features, mask).map_err(value_error)? })
    }

    /// Reads a goal folder (`camera_params.npy`, `camera_extrinsics.npy`, `color/0.png`,
    /// `features/0.npy`, optional `masks/0.png` + `0.json`).
    #[staticmethod]
    fn load(path: std::path::PathBuf) -> PyResult<Self> {
        Ok(Self { inner: RustGoal::open(&path).map_err(value_error)? })
    }

    /// The goal image's (width, height).
    #[getter]
    fn size(&self) -> (u32, u32) {
        (self.inner.camera.width(), self.inner.camera.height())
    }
}

/// What the tracker keeps between calls.
struct TrackerState {
    field: RustField,
    tracker: RustTracker,
    labels: Vec<String>,
    last: Vec<InstanceStep>,
    /// The keypoints' surface normals in the field's frame, computed once per keypoint state
    /// (a loop matches the goal and plans several objects between two steps); cleared when the
    /// keypoints move.
    normals: Option<Vec<Vec<Vec3>>>,
}

/// Keypoints of a frame's instances followed online, frame after frame (SPEC §4).
#[pyclass(module = "d3fields")]
pub(crate) struct Tracker {
    state: Mutex<TrackerState>,
}

fn pivot_of(name: &str) -> PyResult<Pivot> {
    match name {
        "centroid" => Ok(Pivot::Centroid),
        "origin" => Ok(Pivot::Origin),
        other => Err(PyValueError::new_err(format!("unknown pivot '{other}', expected 'centroid' or 'origin'"))),
    }
}

fn step_dict<'py>(py: Python<'py>, label: &str, s: &InstanceStep) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("id", s.instance)?;
    d.set_item("label", label)?;
    let k = s.points.len();
    d.set_item("points", to_numpy(py, s.points.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>(), &[k, 3])?)?;
    d.set_item("confidence", to_numpy(py, s.confidence.clone(), &[k])?)?;
    d.set_item("held", s.held)?;
    d.set_item("lost", s.lost)?;
    Ok(d)
}

fn steps_list<'py>(py: Python<'py>, state: &TrackerState) -> PyResult<Bound<'py, PyList>> {
    let list = PyList::empty(py);
    for (label, s) in state.labels.iter().zip(&state.last) {
        list.append(step_dict(py, label, s)?)?;
    }
    Ok(list)
}

#[pymethods]
impl Tracker {
    /// Starts tracking `instances` (dicts with "id" and "label", as `associate` returns them)
    /// on `frame`, the frame with consistent instance ids that `associate` returned:
    /// `keypoints` per instance from its observed cloud by farthest point sampling, their fused
    /// descriptors as references (fused with `mu`). `iterations` of Adam per frame; `pivot`
    /// "centroid" or "origin"; `warm_start` starts each frame from the last motion.
    #[new]
    #[pyo3(signature = (engine, frame, instances, keypoints = 100, mu = 0.02, iterations = 100, pivot = "centroid", warm_start = false))]
    #[expect(clippy::too_many_arguments, reason = "the Python keyword arguments")]
    fn new(
        py: Python<'_>,
        engine: &Engine,
        frame: &Frame,
        instances: &Bound<'_, PyList>,
        keypoints: usize,
        mu: f32,
        iterations: u32,
        pivot: &str,
        warm_start: bool,
    ) -> PyResult<Self> {
        let mut chosen = Vec::new();
        for (i, inst) in instances.iter().enumerate() {
            let d = inst.cast::<PyDict>().map_err(|_| PyTypeError::new_err(format!("instance {i} must be a dict")))?;
            let id: usize = d
                .get_item("id")?
                .ok_or_else(|| PyValueError::new_err(format!("instance {i} needs 'id'")))?
                .extract()?;
            let label: String = match d.get_item("label")? {
                Some(l) => l.extract()?,
                None => String::new(),
            };
            chosen.push((id, label));
        }
        if chosen.is_empty() {
            return Err(PyValueError::new_err("no instances to track"));
        }
        let mut params = TrackParams { pivot: pivot_of(pivot)?, warm_start, ..Default::default() };
        params.settings.iterations = iterations;
        let kp = KeypointParams { count: keypoints, ..Default::default() };
        let rust_engine = engine.engine.clone();
        let frame = frame.inner.clone();
        let ids: Vec<usize> = chosen.iter().map(|c| c.0).collect();
        let (field, tracker, last) = py
            .detach(move || -> Result<_, String> {
                let field = RustField::fuse(&rust_engine, &frame, FieldParams { mu, ..Default::default() })
                    .map_err(|e| e.to_string())?;
                let kps = initialize_instances(&field, &frame, CandidateSource::Cloud, &ids, &kp)
                    .map_err(|e| e.to_string())?;
                let tracker = RustTracker::new(&frame, kps, params).map_err(|e| e.to_string())?;
                let last = tracker.evaluate(&field).map_err(|e| e.to_string())?;
                Ok((field, tracker, last))
            })
            .map_err(value_error)?;
        let labels = chosen.into_iter().map(|c| c.1).collect();
        Ok(Self { state: Mutex::new(TrackerState { field, tracker, labels, last, normals: None }) })
    }

    /// Tracks into `frame` (the same cameras): a list per instance of {"id", "label", "points"
    /// (K, 3), "confidence" (K,), "held", "lost"}.
    fn step<'py>(&self, py: Python<'py>, frame: &Frame) -> PyResult<Bound<'py, PyList>> {
        let frame = frame.inner.clone();
        let mut state = self.state.lock().map_err(runtime_error)?;
        let s = &mut *state;
        let steps = py.detach(|| s.tracker.step(&mut s.field, &frame)).map_err(value_error)?;
        s.last = steps;
        s.normals = None;
        steps_list(py, s)
    }

    /// The last result (the initialisation frame's before any step), as `step` returns it.
    #[getter]
    fn keypoints<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let state = self.state.lock().map_err(runtime_error)?;
        steps_list(py, &state)
    }

    /// Moves instance `id`'s keypoints by a known rigid world motion (4, 4), what the robot
    /// did to it (a pick-and-place's "object_transform"), so the next `step` starts there.
    fn apply_motion(&self, id: usize, transform: &Bound<'_, PyAny>) -> PyResult<()> {
        let m = matrix4_of(transform)?;
        let t = Mat4::from_cols_array_2d(&m.map(|r| r.map(|v| v as f32))).transpose();
        let mut state = self.state.lock().map_err(runtime_error)?;
        let index = state
            .tracker
            .instances()
            .iter()
            .position(|k| k.instance == id)
            .ok_or_else(|| PyValueError::new_err(format!("instance {id} is not tracked")))?;
        state.tracker.apply_motion(index, t).map_err(value_error)?;
        let positions = state.tracker.positions()[index].clone();
        state.last[index].points = positions;
        state.normals = None;
        Ok(())
    }

    /// The tracked instances: [{"id", "label"}].
    #[getter]
    fn instances<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let state = self.state.lock().map_err(runtime_error)?;
        let list = PyList::empty(py);
        for (k, label) in state.tracker.instances().iter().zip(&state.labels) {
            let d = PyDict::new(py);
            d.set_item("id", k.instance)?;
            d.set_item("label", label)?;
            list.append(d)?;
        }
        Ok(list)
    }
}

impl Tracker {
    /// The planner's view of the tracked objects: current keypoints and their references.
    fn plan_instances(&self) -> PyResult<Vec<PlanInstance>> {
        let mut guard = self.state.lock().map_err(runtime_error)?;
        let state = &mut *guard;
        if state.normals.is_none() {
            // The tracker's field holds its last frame: the normals where the keypoints are now.
            let normals = state
                .tracker
                .positions()
                .iter()
                .map(|points| state.field.normals(points, planner::NORMAL_STEP).map_err(runtime_error))
                .collect::<PyResult<Vec<_>>>()?;
            state.normals = Some(normals);
        }
        let normals = state.normals.as_deref().unwrap_or_default();
        Ok(state
            .tracker
            .instances()
            .iter()
            .zip(state.tracker.positions())
            .zip(&state.labels)
            .zip(normals)
            .map(|(((k, points), label), normals)| PlanInstance {
                id: k.instance,
                label: label.clone(),
                normals: normals.clone(),
                points: points.clone(),
                descriptors: k.descriptors.clone(),
                channels: k.channels,
            })
            .collect())
    }
}

fn workspace_of(workspace: Option<([f32; 3], [f32; 3])>) -> PyResult<Workspace> {
    match workspace {
        None => Ok(d3fields::scene::DEFAULT_WORKSPACE),
        Some((lo, hi)) => {
            let (min, max) = (Vec3::from(lo), Vec3::from(hi));
            if !(min.is_finite() && max.is_finite() && min.cmplt(max).all()) {
                return Err(PyValueError::new_err(format!(
                    "workspace min {min} must be below max {max} on every axis"
                )));
            }
            Ok(Workspace { min, max })
        }
    }
}

/// The task loss (mean confidence-weighted squared pixel distance) of every instance at its
/// current keypoints.
fn current_costs(corr: &planner::goal::Correspondences, camera: &Camera, instances: &[PlanInstance]) -> Vec<f32> {
    instances
        .iter()
        .enumerate()
        .map(|(i, inst)| {
            let cost = TaskCost {
                points: &inst.points,
                targets: &corr.pixels[i],
                weights: &corr.confidence[i],
                camera,
                pivot: planner::centroid(&inst.points),
            };
            d3fields::kernel::rollout::task_cost(&cost, PlanarPose::default())
        })
        .collect()
}

fn goal_instances<'py>(
    py: Python<'py>,
    corr: &planner::goal::Correspondences,
    camera: &Camera,
    instances: &[PlanInstance],
) -> PyResult<Bound<'py, PyList>> {
    let costs = current_costs(corr, camera, instances);
    let list = PyList::empty(py);
    for (i, inst) in instances.iter().enumerate() {
        let d = PyDict::new(py);
        d.set_item("id", inst.id)?;
        d.set_item("label", &inst.label)?;
        d.set_item("goal_mask_id", corr.assignment[i].and_then(|g| corr.goal_instances[g].id))?;
        d.set_item("already_there", corr.already_there[i])?;
        d.set_item("cost", costs[i])?;
        let c = &corr.confidence[i];
        d.set_item("confidence", c.iter().sum::<f32>() / c.len().max(1) as f32)?;
        list.append(d)?;
    }
    Ok(list)
}

/// Matches the tracked objects' keypoints in the goal image and assigns goal instances: per
/// instance {"id", "label", "goal_mask_id" (None when no goal instance was free),
/// "already_there", "cost" (the task loss at its current pose, pixels²), "confidence" (mean)}.
#[pyfunction]
pub(crate) fn match_goal<'py>(
    py: Python<'py>,
    engine: &Engine,
    tracker: &Tracker,
    goal: &Goal,
) -> PyResult<Bound<'py, PyList>> {
    let instances = tracker.plan_instances()?;
    let camera = goal.inner.camera;
    let corr = py
        .detach(|| correspond(&engine.engine, &goal.inner, &camera, &instances, Default::default()))
        .map_err(value_error)?;
    goal_instances(py, &corr, &camera, &instances)
}

/// Plans with sampling MPC (SPEC §5) how to bring tracked instance `object` (its id) to its
/// goal: `task` "pick-place" (an action is a place [x, y, yaw]) or "push" ([x0, y0, x1, y1]);
/// `dynamics` "analytic", "learned" (the shipped push model) or "learned:PATH" for pushes.
/// Returns {"task", "object", "actions", "cost" (best per iteration), "initial_cost",
/// "object_transform" (4, 4) world transform from the current to the planned pose,
/// "keypoints", "predicted_keypoints", "goal_pixels", "confidence", "goal_instances" (as
/// `match_goal`), "timings_ms"}, as `d3fields plan` writes plan.json.
#[pyfunction]
#[pyo3(signature = (engine, tracker, goal, object, task = "pick-place", samples = 1024, horizon = None, iterations = 20, seed = 0, workspace = None, dynamics = "analytic"))]
#[expect(clippy::too_many_arguments, reason = "the Python keyword arguments")]
pub(crate) fn plan<'py>(
    py: Python<'py>,
    engine: &Engine,
    tracker: &Tracker,
    goal: &Goal,
    object: usize,
    task: &str,
    samples: usize,
    horizon: Option<usize>,
    iterations: usize,
    seed: u64,
    workspace: Option<([f32; 3], [f32; 3])>,
    dynamics: &str,
) -> PyResult<Bound<'py, PyDict>> {
    use d3fields::app::scene_plan::{PushModel, Task};
    let model: PushModel = dynamics.parse().map_err(PyValueError::new_err)?;
    let kind = match task {
        "pick-place" => Task::PickPlace,
        "push" => Task::Push,
        other => return Err(PyValueError::new_err(format!("unknown task '{other}', expected 'pick-place' or 'push'"))),
    };
    let dynamics: Box<dyn Dynamics> = kind.dynamics_with(&model).map_err(value_error)?;
    let horizon = horizon.unwrap_or(if task == "push" { 3 } else { 1 });
    let workspace = workspace_of(workspace)?;
    let instances = tracker.plan_instances()?;
    let index = instances
        .iter()
        .position(|i| i.id == object)
        .ok_or_else(|| PyValueError::new_err(format!("instance {object} is not tracked")))?;
    let mut settings = PlanSettings::default();
    settings.mpc.samples = samples;
    settings.mpc.horizon = horizon;
    settings.mpc.iterations = iterations;
    settings.mpc.seed = seed;
    let camera = goal.inner.camera;
    let p = py
        .detach(|| {
            planner::plan(
                &engine.engine,
                &goal.inner,
                &camera,
                &instances,
                index,
                dynamics.as_ref(),
                &workspace,
                &settings,
            )
        })
        .map_err(value_error)?;
    let d = PyDict::new(py);
    d.set_item("task", p.task)?;
    d.set_item("object", object)?;
    let dim = dynamics.action_dim();
    d.set_item(
        "actions",
        to_numpy(py, p.actions.iter().flatten().copied().collect::<Vec<f32>>(), &[p.actions.len(), dim])?,
    )?;
    d.set_item("cost", to_numpy(py, p.cost.clone(), &[p.cost.len()])?)?;
    d.set_item("initial_cost", p.initial_cost)?;
    d.set_item("object_transform", to_numpy(py, p.transform.transpose().to_cols_array().to_vec(), &[4, 4])?)?;
    let pts = |v: &[Vec3]| to_numpy(py, v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>(), &[v.len(), 3]);
    d.set_item("keypoints", pts(&instances[index].points)?)?;
    d.set_item("predicted_keypoints", pts(&p.predicted)?)?;
    let px = &p.correspondences.pixels[index];
    d.set_item(
        "goal_pixels",
        to_numpy(py, px.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>(), &[px.len(), 2])?,
    )?;
    let c = &p.correspondences.confidence[index];
    d.set_item("confidence", to_numpy(py, c.clone(), &[c.len()])?)?;
    d.set_item("goal_instances", goal_instances(py, &p.correspondences, &camera, &instances)?)?;
    let t = PyDict::new(py);
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    t.set_item("matching", ms(p.timings.matching))?;
    t.set_item("sampling", ms(p.timings.mpc.sampling))?;
    t.set_item("rollout", ms(p.timings.mpc.rollout.compute))?;
    t.set_item("update", ms(p.timings.mpc.update))?;
    t.set_item("kernel", p.timings.mpc.rollout.kernel.map(ms))?;
    t.set_item("round_trips", p.timings.mpc.round_trips)?;
    t.set_item("total", ms(p.timings.total))?;
    d.set_item("timings_ms", t)?;
    Ok(d)
}
