//! The rearrangement session from Python: `d3fields.Rearranger`, the same `observe`,
//! `next_action` and `report` as `d3fields::rearrange::Rearranger`, numpy in, dicts out.

use std::sync::Mutex;

use d3fields::plan::{PlanSettings, PushModel, Task};
use d3fields::rearrange::grasp::{Grasp, GraspPose, GraspSettings, Reach};
use d3fields::rearrange::{
    Action, Attempt, Decision, ObjectState, Outcome, Policy, RearrangeSettings, Rearranger as RustRearranger,
};
use d3fields::FieldParams;
use glam::{Mat4, Vec3};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::errors::raise;
use crate::planning::{workspace_of, Goal};
use crate::{lock_error, to_numpy, Engine, Frame};

/// A rearrangement session: observe a frame, ask for the next action, execute it, report the
/// outcome, observe again (see `d3fields::rearrange`).
#[pyclass(module = "d3fields")]
pub(crate) struct Rearranger {
    inner: Mutex<RustRearranger>,
}

fn points<'py>(py: Python<'py>, v: &[Vec3]) -> PyResult<Bound<'py, PyAny>> {
    to_numpy(py, v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>(), &[v.len(), 3])
}

fn matrix<'py>(py: Python<'py>, m: Mat4) -> PyResult<Bound<'py, PyAny>> {
    to_numpy(py, m.transpose().to_cols_array().to_vec(), &[4, 4])
}

fn object_dict<'py>(py: Python<'py>, o: &ObjectState) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("id", o.step.instance)?;
    d.set_item("label", &o.label)?;
    d.set_item("points", points(py, &o.step.points)?)?;
    d.set_item("confidence", to_numpy(py, o.step.confidence.clone(), &[o.step.confidence.len()])?)?;
    d.set_item("held", o.step.held)?;
    d.set_item("lost", o.step.lost)?;
    d.set_item("goal_mask_id", o.goal.goal_mask_id)?;
    d.set_item("already_there", o.goal.already_there)?;
    d.set_item("cost", o.goal.cost)?;
    Ok(d)
}

fn action_dict<'py>(py: Python<'py>, id: u64, a: &Action) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("id", id)?;
    d.set_item("kind", a.kind())?;
    d.set_item("object", a.object())?;
    if let Some(t) = a.transform() {
        d.set_item("object_transform", matrix(py, t)?)?;
    }
    match a {
        Action::Push { start, end, .. } => {
            d.set_item("start", to_numpy(py, start.to_array().to_vec(), &[2])?)?;
            d.set_item("end", to_numpy(py, end.to_array().to_vec(), &[2])?)?;
        }
        Action::SetAside { making_room_for, .. } => d.set_item("making_room_for", making_room_for)?,
        _ => {}
    }
    if let Action::PickPlace { grasp: Some(g), .. } | Action::SetAside { grasp: Some(g), .. } = a {
        d.set_item("grasp", grasp_dict(py, g)?)?;
    }
    Ok(d)
}

fn vec3<'py>(py: Python<'py>, v: Vec3) -> PyResult<Bound<'py, PyAny>> {
    to_numpy(py, v.to_array().to_vec(), &[3])
}

fn pose_dict<'py>(py: Python<'py>, p: &GraspPose) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("centre", vec3(py, p.centre)?)?;
    d.set_item("closing", vec3(py, p.closing)?)?;
    d.set_item("approach", vec3(py, p.approach)?)?;
    Ok(d)
}

fn grasp_dict<'py>(py: Python<'py>, g: &Grasp) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("pose", pose_dict(py, &g.pose)?)?;
    d.set_item("place", pose_dict(py, &g.place)?)?;
    d.set_item("pre_grasp", vec3(py, g.pre_grasp())?)?;
    d.set_item("pre_place", vec3(py, g.pre_place())?)?;
    d.set_item("width_m", g.width)?;
    d.set_item("quality", g.quality)?;
    d.set_item("antipodal", g.cosines.to_vec())?;
    d.set_item("clearance_m", g.clearance)?;
    Ok(d)
}

fn decision_dict<'py>(py: Python<'py>, decision: &Decision) -> PyResult<Bound<'py, PyDict>> {
    let d = action_dict(py, decision.id, &decision.action)?;
    d.set_item("reason", &decision.reason)?;
    let list = PyList::empty(py);
    for c in &decision.candidates {
        let e = PyDict::new(py);
        e.set_item("id", c.id)?;
        e.set_item("label", &c.label)?;
        e.set_item("goal_cost", c.goal_cost)?;
        e.set_item("status", c.status.name())?;
        e.set_item("planned_move_m", c.moved_m)?;
        e.set_item("planned_turn_deg", c.turned_deg)?;
        if let d3fields::rearrange::Status::Waiting(b) = &c.status {
            e.set_item("blocked_by", b.clone())?;
        }
        if let d3fields::rearrange::Status::Unplannable(why) = &c.status {
            e.set_item("why", why)?;
        }
        if let Some(p) = &c.plan {
            e.set_item("planned_cost", p.cost.last().copied())?;
            e.set_item("planned_with", p.task)?;
            e.set_item("predicted_keypoints", points(py, &p.predicted)?)?;
            let px = &p.correspondences.pixels[p.object];
            e.set_item("goal_pixels", to_numpy(py, px.iter().flat_map(|v| v.to_array()).collect(), &[px.len(), 2])?)?;
        }
        list.append(e)?;
    }
    d.set_item("candidates", list)?;
    d.set_item("decision_ms", decision.time.as_secs_f64() * 1e3)?;
    Ok(d)
}

fn attempt_dict<'py>(py: Python<'py>, a: &Attempt) -> PyResult<Bound<'py, PyDict>> {
    let d = action_dict(py, a.id, &a.action)?;
    d.set_item("outcome", a.outcome.name())?;
    d.set_item("observed_error_m", a.error.map(|e| e.0))?;
    d.set_item("observed_error_deg", a.error.map(|e| e.1))?;
    d.set_item("observed_move_m", a.moved.map(|e| e.0))?;
    d.set_item("observed_turn_deg", a.moved.map(|e| e.1))?;
    d.set_item("reacquired", a.reacquired)?;
    Ok(d)
}

#[pymethods]
impl Rearranger {
    /// A session towards `goal`: `labels` to find on the first frame (default: the goal's mask
    /// labels); `task` "pick-place" or "push"; `dynamics` "analytic", "learned" or
    /// "learned:PATH" (push); `keypoints` per object; `samples` and `iterations` of the MPC;
    /// `seed` (decision k plans with seed + k); `workspace` ((min), (max)) metres; `mu` the
    /// field's truncation; `placed_m` and `placed_deg`, when an object counts as placed;
    /// `grasps`: plan a grasp for each pick from the field; `reach`: ((x, y, z), radius, wrist):
    /// the arm's shoulder, how far its wrist gets from it and the wrist's distance back along
    /// the approach from the grasp centre, to keep grasps and places within reach; `reacquire`: look for an
    /// object again when tracking loses it; `features` (a `Dinov2`): every observed frame's
    /// descriptor maps are computed from its colour images by that model on the session's
    /// engine (on a GPU they never leave the device; `bgr`: the images are in BGR order), and
    /// the frames' own maps are not used; `confirm_placed` (default: the library's): with a
    /// learned push model that corrects the rule, an object counts as placed only when the
    /// rule's plan would leave it too, and is otherwise pushed as the rule plans;
    /// `reacquire_pushed` (default: the library's): every pushed object is looked for again in
    /// the next frame's masks.
    #[new]
    #[pyo3(signature = (engine, goal, labels = None, task = "pick-place", dynamics = "analytic", keypoints = 40, samples = 1024, iterations = 20, seed = 0, workspace = None, mu = 0.02, placed_m = None, placed_deg = None, grasps = true, reach = None, reacquire = true, association_voxel = None, descriptors = "fused", features = None, bgr = false, confirm_placed = None, reacquire_pushed = None))]
    #[expect(clippy::too_many_arguments, reason = "the Python keyword arguments")]
    fn new(
        py: Python<'_>,
        engine: &Engine,
        goal: &Goal,
        labels: Option<Vec<String>>,
        task: &str,
        dynamics: &str,
        keypoints: usize,
        samples: usize,
        iterations: usize,
        seed: u64,
        workspace: Option<([f32; 3], [f32; 3])>,
        mu: f32,
        placed_m: Option<f32>,
        placed_deg: Option<f32>,
        grasps: bool,
        reach: Option<([f32; 3], f32, f32)>,
        reacquire: bool,
        association_voxel: Option<f32>,
        descriptors: &str,
        features: Option<PyRef<'_, crate::dinov2::Dinov2>>,
        bgr: bool,
        confirm_placed: Option<bool>,
        reacquire_pushed: Option<bool>,
    ) -> PyResult<Self> {
        let task: Task = task.parse().map_err(raise)?;
        let push_model: PushModel = dynamics.parse().map_err(raise)?;
        let workspace = workspace_of(workspace)?;
        let mut plan = PlanSettings::default();
        plan.mpc.samples = samples;
        plan.mpc.iterations = iterations;
        plan.mpc.seed = seed;
        let defaults = Policy::default();
        let policy = Policy {
            placed_m: placed_m.unwrap_or(defaults.placed_m),
            placed_deg: placed_deg.unwrap_or(defaults.placed_deg),
            reacquire,
            confirm_placed: confirm_placed.unwrap_or(defaults.confirm_placed),
            reacquire_pushed: reacquire_pushed.unwrap_or(defaults.reacquire_pushed),
            ..defaults
        };
        let mut settings = RearrangeSettings {
            task,
            push_model,
            labels: labels.unwrap_or_default(),
            workspace,
            field: FieldParams { mu, ..Default::default() },
            plan,
            policy,
            ..Default::default()
        };
        settings.keypoints.count = keypoints;
        settings.goal_descriptors = descriptors.parse().map_err(raise)?;
        if let Some(voxel) = association_voxel {
            settings.association.voxel = voxel;
        }
        settings.grasp = grasps.then(|| GraspSettings {
            reach: reach.map(|(base, radius, wrist)| Reach { base: Vec3::from(base), radius, wrist }),
            ..Default::default()
        });
        let mut inner = RustRearranger::new(&engine.engine, goal.inner.clone(), settings).map_err(raise)?;
        if let Some(model) = features {
            let on = engine.models.get(py, &engine.engine, &model)?;
            inner.set_descriptor_source(Some(on.source(crate::dinov2::order(bgr)))).map_err(raise)?;
        }
        Ok(Self { inner: Mutex::new(inner) })
    }

    /// Takes in a frame from the session's cameras (association on the first, tracking
    /// after, one goal match each): {"objects": [{"id", "label", "points" (K, 3),
    /// "confidence" (K,), "held", "lost", "goal_mask_id", "already_there", "cost"}],
    /// "time_ms"}.
    fn observe<'py>(&self, py: Python<'py>, frame: &Frame) -> PyResult<Bound<'py, PyDict>> {
        let frame = frame.inner.clone();
        let mut session = self.inner.lock().map_err(lock_error)?;
        let s = &mut *session;
        let seen = py.detach(|| s.observe(&frame)).map_err(raise)?;
        let d = PyDict::new(py);
        let list = PyList::empty(py);
        for o in &seen.objects {
            list.append(object_dict(py, o)?)?;
        }
        d.set_item("objects", list)?;
        d.set_item("reacquired", seen.reacquired.clone())?;
        d.set_item("time_ms", seen.time.as_secs_f64() * 1e3)?;
        Ok(d)
    }

    /// The next action from the last observation: {"id", "kind" ("pick-place", "push",
    /// "set-aside" or "done"), "object", "object_transform" (4, 4), "start"/"end" (push),
    /// "making_room_for" (set-aside), "reason", "candidates": [{"id", "label", "goal_cost",
    /// "status", "planned_move_m", "planned_turn_deg", "planned_cost", "predicted_keypoints",
    /// "goal_pixels", "blocked_by", "why"}], "decision_ms"}.
    fn next_action<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let mut session = self.inner.lock().map_err(lock_error)?;
        let s = &mut *session;
        let decision = py.detach(|| s.next_action()).map_err(raise)?;
        decision_dict(py, &decision)
    }

    /// Reports what the robot did with action `id`: "executed" (the object is where the action
    /// puts it) or "failed" (it did not move it).
    fn report(&self, id: u64, outcome: &str) -> PyResult<()> {
        let outcome: Outcome = outcome.parse().map_err(raise)?;
        self.inner.lock().map_err(lock_error)?.report(id, outcome).map_err(raise)
    }

    /// Every reported action: [{"id", "kind", "object", ..., "outcome", "observed_error_m",
    /// "observed_error_deg", "observed_move_m", "observed_turn_deg"}] (the errors: where the
    /// next observation found the object against where the outcome should have left it; the
    /// moves: against where it was; None until observed).
    #[getter]
    fn attempts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let session = self.inner.lock().map_err(lock_error)?;
        let list = PyList::empty(py);
        for a in session.attempts() {
            list.append(attempt_dict(py, a)?)?;
        }
        Ok(list)
    }
}
