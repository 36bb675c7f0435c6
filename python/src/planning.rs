//! Tracking and planning from Python: an online `Tracker`, goals held in memory (`Goal`), goal
//! matching (`match_goal`) and sampling-MPC plans (`plan`), the same library calls the
//! command line's `track` and `plan` make.

use std::sync::Mutex;

use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use d3fields::plan::dynamics::Dynamics;
use d3fields::plan::goal::correspond;
use d3fields::plan::{self as planner, GoalInstanceReport, PlanInstance, PlanReport, PlanSettings, PushModel, Task};
use d3fields::tracking::{InstanceStep, Pivot, TrackParams, Tracker as RustTracker};
use d3fields::Workspace;
use d3fields::{AttributeMap, Camera, Goal as RustGoal};
use d3fields::{Field as RustField, FieldParams};
use glam::{Mat4, Vec3};
use numpy::{PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::errors::{raise, Failure};
use crate::{contiguous, features_of, intrinsics_of, lock_error, mask_of, matrix4_of, to_numpy};
use crate::{Engine, Frame};

/// A goal image held in memory or read from a goal folder: the reference camera, the image
/// as it sees it, its descriptor map and optional instance masks.
#[pyclass(module = "d3fields")]
#[derive(Clone)]
pub(crate) struct Goal {
    pub(crate) inner: RustGoal,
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
        Ok(Self { inner: RustGoal::new(camera, color, features, mask).map_err(raise)? })
    }

    /// Reads a goal folder (`camera_params.npy`, `camera_extrinsics.npy`, `color/0.png`,
    /// `features/0.npy`, optional `masks/0.png` + `0.json`).
    #[staticmethod]
    fn load(path: std::path::PathBuf) -> PyResult<Self> {
        Ok(Self { inner: RustGoal::open(&path).map_err(raise)? })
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
    /// The planner's view of the tracked objects (their normals from the field's frame),
    /// built once per keypoint state (a loop matches the goal and plans several objects
    /// between two steps); cleared when the keypoints move.
    planned: Option<Vec<PlanInstance>>,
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
            .detach(move || -> Result<_, Failure> {
                let field = RustField::fuse(&rust_engine, &frame, FieldParams { mu, ..Default::default() })
                    .map_err(Failure::from)?;
                let kps =
                    initialize_instances(&field, &frame, CandidateSource::Cloud, &ids, &kp).map_err(Failure::from)?;
                let tracker = RustTracker::new(&frame, kps, params).map_err(Failure::from)?;
                let last = tracker.evaluate(&field).map_err(Failure::from)?;
                Ok((field, tracker, last))
            })
            .map_err(PyErr::from)?;
        let labels = chosen.into_iter().map(|c| c.1).collect();
        Ok(Self { state: Mutex::new(TrackerState { field, tracker, labels, last, planned: None }) })
    }

    /// Tracks into `frame` (the same cameras): a list per instance of {"id", "label", "points"
    /// (K, 3), "confidence" (K,), "held", "lost"}.
    fn step<'py>(&self, py: Python<'py>, frame: &Frame) -> PyResult<Bound<'py, PyList>> {
        let frame = frame.inner.clone();
        let mut state = self.state.lock().map_err(lock_error)?;
        let s = &mut *state;
        let steps = py.detach(|| s.tracker.step(&mut s.field, &frame)).map_err(raise)?;
        s.last = steps;
        s.planned = None;
        steps_list(py, s)
    }

    /// The last result (the initialisation frame's before any step), as `step` returns it.
    #[getter]
    fn keypoints<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let state = self.state.lock().map_err(lock_error)?;
        steps_list(py, &state)
    }

    /// Moves instance `id`'s keypoints by a known rigid world motion (4, 4), what the robot
    /// did to it (a pick-and-place's "object_transform"), so the next `step` starts there.
    fn apply_motion(&self, id: usize, transform: &Bound<'_, PyAny>) -> PyResult<()> {
        let m = matrix4_of(transform)?;
        let t = Mat4::from_cols_array_2d(&m.map(|r| r.map(|v| v as f32))).transpose();
        let mut state = self.state.lock().map_err(lock_error)?;
        let index = state
            .tracker
            .instances()
            .iter()
            .position(|k| k.instance == id)
            .ok_or_else(|| PyValueError::new_err(format!("instance {id} is not tracked")))?;
        state.tracker.apply_motion(index, t).map_err(raise)?;
        let positions = state.tracker.positions()[index].clone();
        state.last[index].points = positions;
        state.planned = None;
        Ok(())
    }

    /// The tracked instances: [{"id", "label"}].
    #[getter]
    fn instances<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let state = self.state.lock().map_err(lock_error)?;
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
        let mut guard = self.state.lock().map_err(lock_error)?;
        let state = &mut *guard;
        if state.planned.is_none() {
            // The tracker's field holds its last frame: the normals where the keypoints are now.
            let planned = state
                .tracker
                .instances()
                .iter()
                .zip(state.tracker.positions())
                .zip(&state.labels)
                .map(|((k, points), label)| {
                    PlanInstance::on_field(
                        &state.field,
                        k.instance,
                        label.clone(),
                        points.clone(),
                        k.descriptors.clone(),
                        k.channels,
                    )
                    .map_err(raise)
                })
                .collect::<PyResult<Vec<_>>>()?;
            state.planned = Some(planned);
        }
        Ok(state.planned.clone().unwrap_or_default())
    }
}

pub(crate) fn workspace_of(workspace: Option<([f32; 3], [f32; 3])>) -> PyResult<Workspace> {
    match workspace {
        None => Ok(d3fields::DEFAULT_WORKSPACE),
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

fn goal_instances<'py>(py: Python<'py>, reports: &[GoalInstanceReport]) -> PyResult<Bound<'py, PyList>> {
    let list = PyList::empty(py);
    for g in reports {
        let d = PyDict::new(py);
        d.set_item("id", g.id)?;
        d.set_item("label", &g.label)?;
        d.set_item("goal_mask_id", g.goal_mask_id)?;
        d.set_item("already_there", g.already_there)?;
        d.set_item("cost", g.cost)?;
        d.set_item("confidence", g.confidence)?;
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
        .map_err(raise)?;
    goal_instances(py, &planner::goal_instances(&corr, &camera, &instances))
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
    let model: PushModel = dynamics.parse().map_err(raise)?;
    let kind: Task = task.parse().map_err(raise)?;
    let dynamics: Box<dyn Dynamics> = kind.dynamics_with(&model).map_err(raise)?;
    let horizon = horizon.unwrap_or(kind.default_horizon());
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
        .map_err(raise)?;
    let r = PlanReport::new(&p, &instances, &camera, None);
    let d = PyDict::new(py);
    d.set_item("task", r.task)?;
    d.set_item("object", object)?;
    let dim = dynamics.action_dim();
    d.set_item(
        "actions",
        to_numpy(py, r.actions.iter().flatten().copied().collect::<Vec<f32>>(), &[r.actions.len(), dim])?,
    )?;
    d.set_item("cost", to_numpy(py, r.cost.clone(), &[r.cost.len()])?)?;
    d.set_item("initial_cost", r.initial_cost)?;
    d.set_item(
        "object_transform",
        to_numpy(py, r.object_transform.iter().flatten().copied().collect::<Vec<f32>>(), &[4, 4])?,
    )?;
    let pts = |v: &[Vec3]| to_numpy(py, v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>(), &[v.len(), 3]);
    d.set_item("keypoints", pts(&r.keypoints)?)?;
    d.set_item("predicted_keypoints", pts(&r.predicted_keypoints)?)?;
    let px = &r.goal_pixels;
    d.set_item("goal_pixels", to_numpy(py, px.iter().flatten().copied().collect::<Vec<f32>>(), &[px.len(), 2])?)?;
    d.set_item("confidence", to_numpy(py, r.confidence.clone(), &[r.confidence.len()])?)?;
    d.set_item("goal_instances", goal_instances(py, &r.goal_instances)?)?;
    let t = PyDict::new(py);
    for (name, v) in r.timings_ms() {
        t.set_item(name, v)?;
    }
    t.set_item("round_trips", r.timings.mpc.round_trips)?;
    d.set_item("timings_ms", t)?;
    Ok(d)
}

fn table_points_of(points: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<glam::Vec2>> {
    Ok(crate::rows_of::<2>(points, what)?.into_iter().map(glam::Vec2::from).collect())
}

/// Plans `horizon` pushes (default: the library's, one, for a loop that plans again after each)
/// gathering a pile (`particles`, (N, 2) float32 table-plane points) into
/// the goal pile (`goal`, (G, 2)) with the Chamfer cost (`plan::pile`); `model` "sweep" (the
/// closed form), "learned" (the shipped pile model) or "learned:PATH", with the pusher
/// `max_length`, `half_width`. Returns {"actions" (horizon, 4) float32: each push's start and
/// end, "cost" (m², predicted after them), "start_cost", "history" (best cost per iteration),
/// "predicted" (N, 2)}.
#[pyfunction]
#[pyo3(signature = (engine, particles, goal, samples = 1024, horizon = None, iterations = 20, seed = 0, workspace = None, max_length = 0.2, half_width = 0.03, model = "sweep"))]
#[expect(clippy::too_many_arguments, reason = "the Python keyword arguments")]
pub(crate) fn plan_pile<'py>(
    py: Python<'py>,
    engine: &Engine,
    particles: &Bound<'py, PyAny>,
    goal: &Bound<'py, PyAny>,
    samples: usize,
    horizon: Option<usize>,
    iterations: usize,
    seed: u64,
    workspace: Option<([f32; 3], [f32; 3])>,
    max_length: f32,
    half_width: f32,
    model: &str,
) -> PyResult<Bound<'py, PyDict>> {
    use d3fields::plan::pile::{self, PileSettings};
    let (particles, goal) = (table_points_of(particles, "particles")?, table_points_of(goal, "goal")?);
    let workspace = workspace_of(workspace)?;
    let model = pile::model_named(model, max_length, half_width).map_err(raise)?;
    let mut settings = PileSettings { model, ..PileSettings::default() };
    settings.mpc.samples = samples;
    settings.mpc.horizon = horizon.unwrap_or(settings.mpc.horizon);
    settings.mpc.iterations = iterations;
    settings.mpc.seed = seed;
    let p = py.detach(|| pile::plan_pile(&engine.engine, &particles, &goal, &workspace, &settings)).map_err(raise)?;
    let d = PyDict::new(py);
    d.set_item("actions", to_numpy(py, p.actions.clone(), &[p.actions.len() / 4, 4])?)?;
    d.set_item("cost", p.cost)?;
    d.set_item("start_cost", p.start_cost)?;
    d.set_item("history", to_numpy(py, p.history.clone(), &[p.history.len()])?)?;
    let flat: Vec<f32> = p.predicted.iter().flat_map(|q| q.to_array()).collect();
    d.set_item("predicted", to_numpy(py, flat, &[p.predicted.len(), 2])?)?;
    Ok(d)
}
