//! Rearrangement as a session a robot program drives (supplement §1.4, the closed loop):
//! observe, ask for the next action, execute it, report what happened, observe again.
//!
//! ```text
//! let mut session = Rearranger::new(&engine, goal, RearrangeSettings::default())?;
//! session.observe(&frame)?;                 // association on the first frame, tracking after
//! loop {
//!     let decision = session.next_action()?; // one goal match per observation
//!     if decision.action == Action::Done { break }
//!     let outcome = robot.execute(&decision.action);
//!     session.report(decision.id, outcome)?;
//!     session.observe(&camera.capture())?;
//! }
//! ```
//!
//! **The policy** ([`Rearranger::next_action`]). Every tracked object the goal has an instance
//! for is planned towards it ([`crate::plan::plan_matched`], one goal match shared by all). An
//! object whose plan barely moves it is placed ([`Policy::placed_m`], [`Policy::placed_deg`]).
//! The others go by decreasing goal cost (the task loss where they are now). For
//! pick-and-place, one whose planned spot another unplaced object occupies waits
//! ([`Policy::clearance_m`]; a placed object never blocks, it sits on its own goal); when every
//! remaining object waits, the first one's blocker is set aside to a free spot
//! ([`Policy::aside_clearance_m`]). A push is executed as the push model predicts it
//! ([`crate::plan::dynamics::Dynamics::executable`]). With a learned push model that corrects
//! the analytic rule and [`Policy::confirm_placed`], an object counts as placed only when the
//! rule's plan would leave it too; otherwise the rule's plan is taken. With nothing left to
//! move the session answers [`Action::Done`].
//!
//! **Recovery.** Each observation after a report checks the action: where tracking finds the
//! object against where the reported outcome should have left it ([`Attempt::error`]). An
//! object tracking lost, or found off by more than [`Policy::lost_m`] or [`Policy::lost_deg`]
//! (an object thrown or knocked away, a track caught on another object), is
//! looked for again in the frame's masks and tracked afresh from there
//! ([`Observation::reacquired`]); the next decision plans from where it really is. With
//! [`Policy::reacquire_pushed`] every pushed object is.
//!
//! **Bad input** (a goal without an instance of a tracked label, a frame from other cameras,
//! an outcome for an action the session did not issue) is a typed [`RearrangeError`] and
//! leaves the session as it was.
//!
//! **May import:** `association`, `keypoints`, `tracking`, `plan` (the capabilities it
//! composes), `field`, `engine`, `kernel` (error kinds), host data.

pub mod grasp;

use std::time::{Duration, Instant};

use glam::{Mat4, Vec2, Vec3};

use crate::association::{self, Association, AssociationError, AssociationParams};
use crate::engine::Engine;
use crate::field::Field;
use crate::frame::Frame;
use crate::goal::Goal;
use crate::kernel::{ErrorKind, FieldError, FieldParams};
use crate::keypoints::{initialize_instances, CandidateSource, KeypointError, KeypointParams, Keypoints};
use crate::plan::dynamics::{Dynamics, PlanarPose};
use crate::plan::goal::{self as goal_match, Correspondences};
use crate::plan::{self, centroid, GoalInstanceReport, Plan, PlanError, PlanInstance, PlanSettings, PushModel, Task};
use crate::rng::Rng;
use crate::tracking::{InstanceStep, TrackError, TrackParams, Tracker};
use crate::workspace::Workspace;
use grasp::{Grasp, GraspChoice, GraspPose, GraspSettings};

/// When an object counts as placed, when a spot counts as taken, and how a blocker is set
/// aside. The defaults are the ones the simulator's closed loop was measured with
/// (docs/simulator.md).
#[derive(Debug, Clone, PartialEq)]
pub struct Policy {
    /// An object counts as placed when its plan moves its keypoints' centroid less than this
    /// on the table (metres)...
    pub placed_m: f32,
    /// ...and turns it less than this (degrees). Both are half the simulator's success
    /// tolerances (2 cm, 15°): the goal pixels pin a pose only to about a centimetre and
    /// several degrees (4-pixel descriptor cells, soft-argmax refined), and every re-place
    /// risks knocking the object.
    pub placed_deg: f32,
    /// A pick-and-place waits when another unplaced object's keypoints come within this of its
    /// planned keypoints on the table (metres; neighbours in a tidy row are closer than 2 cm).
    pub clearance_m: f32,
    /// A set-aside spot keeps every keypoint this far from every other object's and from the
    /// waiting object's planned keypoints (metres): room for the fingers on both sides.
    pub aside_clearance_m: f32,
    /// ...and its centroid this far inside the workspace's sides (metres): the object's
    /// footprint stays on the table and in the cameras' view.
    pub aside_margin_m: f32,
    /// Random spots tried for a set-aside before giving up.
    pub aside_tries: usize,
    /// An object is looked for again when tracking loses it (its held fraction falls below
    /// the tracker's `min_held`) or finds it farther than this from where a reported action
    /// should have left it (metres)...
    pub lost_m: f32,
    /// ...or turned by more than this from it (degrees). Only a lost track or a gross miss
    /// re-chooses keypoints: smaller misses are left to tracking, which keeps the references
    /// the first frame gave the goal match. Not tuned: the simulator's figures
    /// (docs/simulator.md) are measured with these.
    pub lost_deg: f32,
    /// ...or when fewer than this fraction of its keypoints, seen from the cameras, fall on a
    /// mask of its label (a knocked or thrown object whose keypoints stayed behind on the
    /// table: tracking cannot tell, as the empty table still fits them).
    pub min_on_masks: f32,
    /// Whether objects are looked for again at all (module doc, "Recovery").
    pub reacquire: bool,
    /// Whether an object just pushed is looked for again in the next frame whatever tracking
    /// finds, its keypoints chosen afresh on its masks (module doc, "Recovery"; needs
    /// [`Self::reacquire`]). Tracking starts at the push model's prediction; a prediction
    /// centimetres off can leave the track settled there, off the object, and every push after
    /// planned from it (docs/simulator.md, "Learned push dynamics").
    pub reacquire_pushed: bool,
    /// A mask instance whose keypoints' centroid comes within this of another tracked object's
    /// is that object, not the one looked for (metres; two objects' centres are farther apart).
    pub reacquire_clear_m: f32,
    /// With a learned push model that corrects the analytic rule ([`Dynamics::prior`]): an
    /// object whose learned plan would leave it placed is planned again with the rule, and
    /// pushed as the rule plans when that plan would not leave it (module doc, "The policy").
    /// The ensemble's disagreement charge can make no push pay for itself 20° short of the
    /// goal (docs/simulator.md, "Learned push dynamics").
    pub confirm_placed: bool,
}

impl Default for Policy {
    fn default() -> Self {
        Self {
            placed_m: 0.01,
            placed_deg: 7.5,
            clearance_m: 0.01,
            aside_clearance_m: 0.04,
            aside_margin_m: 0.06,
            aside_tries: 500,
            lost_m: 0.12,
            lost_deg: 90.0,
            reacquire: true,
            reacquire_pushed: false,
            min_on_masks: 0.3,
            reacquire_clear_m: 0.03,
            confirm_placed: false,
        }
    }
}

/// Everything a session is set up with.
#[derive(Debug, Clone)]
pub struct RearrangeSettings {
    /// The skill: pick-and-place or pushing.
    pub task: Task,
    /// The push model, for [`Task::Push`].
    pub push_model: PushModel,
    /// The labels of the objects to rearrange, found on the first frame (others are left
    /// alone); empty: the goal's mask labels.
    pub labels: Vec<String>,
    /// The task area: association ignores points outside it, actions stay inside it.
    pub workspace: Workspace,
    /// Association on the first frame (its workspace is replaced by [`Self::workspace`]).
    pub association: AssociationParams,
    /// The field every observation is fused with.
    pub field: FieldParams,
    /// Keypoints per object (default 40, the simulator's: enough for the goal match, and a
    /// decision stays well under a second on two cores).
    pub keypoints: KeypointParams,
    /// Tracking between observations.
    pub track: TrackParams,
    /// Grasp planning for pick-and-place (`None`: the robot grasps by itself, as the
    /// simulator's ideal executor does).
    pub grasp: Option<GraspSettings>,
    /// The planner. Its horizon is 1 by default for both skills: the session executes one
    /// action per decision and plans again from the next observation. Its seed is the
    /// session's: decision `k` plans with seed `seed + k`.
    pub plan: PlanSettings,
    /// When objects are placed, waiting, or in the way.
    pub policy: Policy,
    /// Where the goal match's keypoint descriptors come from: the fused field (default), or
    /// the RGBD+DINOv2 ablation's raw views ([`goal_match::raw_descriptors`]).
    pub goal_descriptors: goal_match::DescriptorSource,
}

impl Default for RearrangeSettings {
    fn default() -> Self {
        Self {
            task: Task::PickPlace,
            push_model: PushModel::Analytic,
            labels: Vec::new(),
            workspace: crate::workspace::DEFAULT_WORKSPACE,
            association: AssociationParams::default(),
            field: FieldParams::default(),
            keypoints: KeypointParams { count: 40, ..Default::default() },
            track: TrackParams::default(),
            grasp: Some(GraspSettings::default()),
            plan: PlanSettings::default(),
            policy: Policy::default(),
            goal_descriptors: goal_match::DescriptorSource::Field,
        }
    }
}

/// An action's number within its session.
pub type ActionId = u64;

/// What the robot is to do next.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Grasp object `object` and place it so that it moves by `transform` (a world rigid
    /// motion, SE(2) on the table).
    PickPlace {
        /// The object's consistent instance id.
        object: usize,
        /// From its pose now to its planned pose.
        transform: Mat4,
        /// How to grasp it, and where the grasp goes (`None` when the session plans no grasps).
        grasp: Option<Grasp>,
    },
    /// Push object `object` with the closed fingers along the table from `start` to `end`
    /// (world x, y; metres); the model predicts it moves by `transform`.
    Push {
        /// The object's consistent instance id.
        object: usize,
        /// Where the push starts.
        start: Vec2,
        /// Where it ends (at most the push model's longest push from `start`).
        end: Vec2,
        /// The predicted motion of the object.
        transform: Mat4,
    },
    /// Move object `object` out of the way by `transform` (a translation on the table), to
    /// free `making_room_for`'s planned spot.
    SetAside {
        /// The blocker's consistent instance id.
        object: usize,
        /// From its pose now to the free spot.
        transform: Mat4,
        /// The object waiting for the spot.
        making_room_for: usize,
        /// How to grasp it (`None` when the session plans no grasps).
        grasp: Option<Grasp>,
    },
    /// Every object with a goal instance is placed (an object that cannot be planned or
    /// grasped makes [`Rearranger::next_action`] fail with [`RearrangeError::Stuck`] instead).
    Done,
}

impl Action {
    /// "pick-place", "push", "set-aside" or "done".
    pub fn kind(&self) -> &'static str {
        match self {
            Self::PickPlace { .. } => "pick-place",
            Self::Push { .. } => "push",
            Self::SetAside { .. } => "set-aside",
            Self::Done => "done",
        }
    }

    /// The object acted on.
    pub fn object(&self) -> Option<usize> {
        match self {
            Self::PickPlace { object, .. } | Self::Push { object, .. } | Self::SetAside { object, .. } => Some(*object),
            Self::Done => None,
        }
    }

    /// The object's planned motion.
    pub fn transform(&self) -> Option<Mat4> {
        match self {
            Self::PickPlace { transform, .. } | Self::Push { transform, .. } | Self::SetAside { transform, .. } => {
                Some(*transform)
            }
            Self::Done => None,
        }
    }
}

/// What the policy made of one object at a decision.
#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    /// The goal has no instance for it: it is left where it is.
    NoGoal,
    /// No plan could be made for it (the reason); it is left for now.
    Unplannable(String),
    /// Its plan barely moves it.
    Placed,
    /// Its planned spot is taken by these unplaced objects.
    Waiting(Vec<usize>),
    /// It is the one acted on.
    Chosen,
    /// It comes after the chosen one.
    Later,
}

impl Status {
    /// "no-goal", "unplannable", "placed", "waiting", "chosen" or "later".
    pub fn name(&self) -> &'static str {
        match self {
            Self::NoGoal => "no-goal",
            Self::Unplannable(_) => "unplannable",
            Self::Placed => "placed",
            Self::Waiting(_) => "waiting",
            Self::Chosen => "chosen",
            Self::Later => "later",
        }
    }
}

/// One object at a decision: its goal cost, its plan, and what the policy made of it.
#[derive(Debug, Clone)]
pub struct Candidate {
    /// Consistent instance id.
    pub id: usize,
    /// Label.
    pub label: String,
    /// The task loss where it is now (pixels²).
    pub goal_cost: f32,
    /// Its plan, when one was made.
    pub plan: Option<Plan>,
    /// The grasp chosen for it (the chosen object, when grasps are planned).
    pub grasp: Option<Grasp>,
    /// Its motion over the plan's first action, what one decision executes (identity without a
    /// plan).
    pub motion: Mat4,
    /// How far the plan moves its keypoints' centroid on the table (metres; 0 without a plan).
    pub moved_m: f32,
    /// How far the plan turns it (degrees, absolute; 0 without a plan).
    pub turned_deg: f32,
    /// What the policy made of it.
    pub status: Status,
}

/// The answer to [`Rearranger::next_action`].
#[derive(Debug, Clone)]
pub struct Decision {
    /// The action's number, for [`Rearranger::report`].
    pub id: ActionId,
    /// What to do.
    pub action: Action,
    /// Why, in a sentence.
    pub reason: String,
    /// Every tracked object, by decreasing goal cost.
    pub candidates: Vec<Candidate>,
    /// Time to decide (planning every candidate and the policy).
    pub time: Duration,
}

impl Decision {
    /// The chosen object's candidate (for a set-aside, the object it makes room for).
    pub fn chosen(&self) -> Option<&Candidate> {
        let want = match &self.action {
            Action::SetAside { making_room_for, .. } => *making_room_for,
            other => other.object()?,
        };
        self.candidates.iter().find(|c| c.id == want)
    }

    /// `action.json`: the action, the reason, each candidate and the time.
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::json;
        let matrix = |m: Mat4| -> Vec<Vec<f32>> { (0..4).map(|r| m.row(r).to_array().to_vec()).collect() };
        let mut action = json!({ "kind": self.action.kind() });
        if let Some(o) = self.action.object() {
            action["object"] = json!(o);
        }
        if let Some(t) = self.action.transform() {
            action["object_transform"] = json!(matrix(t));
        }
        match &self.action {
            Action::Push { start, end, .. } => {
                action["start"] = json!([start.x, start.y]);
                action["end"] = json!([end.x, end.y]);
            }
            Action::SetAside { making_room_for, .. } => action["making_room_for"] = json!(making_room_for),
            _ => {}
        }
        if let Action::PickPlace { grasp: Some(g), .. } | Action::SetAside { grasp: Some(g), .. } = &self.action {
            let pose = |p: &crate::kernel::grasp::GraspPose| json!({ "centre": p.centre.to_array(), "closing": p.closing.to_array(), "approach": p.approach.to_array() });
            action["grasp"] = json!({
                "pose": pose(&g.pose),
                "place": pose(&g.place),
                "pre_grasp": g.pre_grasp().to_array(),
                "pre_place": g.pre_place().to_array(),
                "width_m": g.width,
                "quality": g.quality,
                "antipodal": g.cosines,
                "clearance_m": g.clearance,
            });
        }
        let candidates: Vec<serde_json::Value> = self
            .candidates
            .iter()
            .map(|c| {
                let mut v = json!({
                    "id": c.id,
                    "label": c.label,
                    "goal_cost": finite(c.goal_cost),
                    "status": c.status.name(),
                    "planned_move_m": c.moved_m,
                    "planned_turn_deg": c.turned_deg,
                });
                if let Some(p) = &c.plan {
                    v["planned_cost"] = json!(finite(p.cost.last().copied().unwrap_or(f32::NAN)));
                    v["planned_with"] = json!(p.task);
                }
                match &c.status {
                    Status::Waiting(b) => v["blocked_by"] = json!(b),
                    Status::Unplannable(why) => v["why"] = json!(why),
                    _ => {}
                }
                v
            })
            .collect();
        json!({
            "id": self.id,
            "action": action,
            "reason": self.reason,
            "candidates": candidates,
            "decision_ms": self.time.as_secs_f64() * 1e3,
        })
    }
}

/// JSON has no NaN or infinity: such a number is written as null.
fn finite(v: f32) -> Option<f32> {
    v.is_finite().then_some(v)
}

/// What the robot reports it did with an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// It executed the action to the end (the grasp held, the push was made): the session
    /// expects the object where the action puts it and tracks it from there.
    Executed,
    /// It did not move the object (a missed grasp, an unreachable pose): the session expects
    /// it where it was.
    Failed,
}

impl Outcome {
    /// "executed" or "failed".
    pub fn name(self) -> &'static str {
        match self {
            Self::Executed => "executed",
            Self::Failed => "failed",
        }
    }
}

impl std::str::FromStr for Outcome {
    type Err = RearrangeError;
    fn from_str(s: &str) -> Result<Self, RearrangeError> {
        match s {
            "executed" => Ok(Self::Executed),
            "failed" => Ok(Self::Failed),
            other => Err(RearrangeError::Outcome(other.to_string())),
        }
    }
}

/// One reported action and what the next observation found.
#[derive(Debug, Clone, PartialEq)]
pub struct Attempt {
    /// The action's number.
    pub id: ActionId,
    /// The action.
    pub action: Action,
    /// What the robot reported.
    pub outcome: Outcome,
    /// Where the next observation tracked the object against where the outcome should have
    /// left it: (centroid distance on the table in metres, yaw in degrees); `None` until then.
    pub error: Option<(f32, f32)>,
    /// How far the object moved: where the next observation tracked it against where it was
    /// when the action was reported (the same measures); `None` until then.
    pub moved: Option<(f32, f32)>,
    /// Whether that observation found the object again ([`Policy::lost_m`]).
    pub reacquired: bool,
}

/// One tracked object after an observation.
#[derive(Debug, Clone)]
pub struct ObjectState {
    /// Its tracking result (keypoints, confidences, held fraction, lost).
    pub step: InstanceStep,
    /// Its label.
    pub label: String,
    /// Its goal instance and goal cost.
    pub goal: GoalInstanceReport,
}

/// The answer to [`Rearranger::observe`].
#[derive(Debug, Clone)]
pub struct Observation {
    /// Every tracked object.
    pub objects: Vec<ObjectState>,
    /// The objects found again in this frame (ids; module doc, "Recovery").
    pub reacquired: Vec<usize>,
    /// Time to perceive (association or tracking, and the goal match).
    pub time: Duration,
}

/// Why a session call failed; the session is as it was before the call.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RearrangeError {
    /// No labels to look for.
    #[error("no labels to look for: the goal has no instance masks, so name the labels (RearrangeSettings::labels)")]
    NoLabels,
    /// The first frame has no descriptor maps.
    #[error("the frame has no descriptor maps: rearranging matches descriptors against the goal's")]
    NoDescriptors,
    /// Association found nothing.
    #[error("no object labelled {labels} was found in the first frame")]
    NothingFound {
        /// The labels looked for.
        labels: String,
    },
    /// A tracked label has no goal instance.
    #[error("the goal has no instance labelled '{label}' (its instances: {goal_labels}); a session rearranges the objects the goal shows")]
    GoalLacksLabel {
        /// The label.
        label: String,
        /// The goal's labels.
        goal_labels: String,
    },
    /// `next_action` before the first observation.
    #[error("nothing observed yet: call observe with a frame first")]
    NotObserved,
    /// `next_action` after a report, before observing what the action did.
    #[error("action {id} was reported but not observed: call observe before the next action")]
    Unobserved {
        /// The reported action.
        id: ActionId,
    },
    /// `report` for an action the session is not waiting on.
    #[error("action {id} is not awaiting a report ({})", match .pending { Some(p) => format!("action {p} is"), None => "none is".into() })]
    NotIssued {
        /// The reported id.
        id: ActionId,
        /// The action awaiting a report, if any.
        pending: Option<ActionId>,
    },
    /// An outcome name that is not one.
    #[error("unknown outcome '{0}', expected 'executed' or 'failed'")]
    Outcome(String),
    /// Nothing is left to do but objects that cannot be planned or grasped remain.
    #[error("the other objects are placed, but these cannot be moved: {objects}")]
    Stuck {
        /// Per object, why.
        objects: String,
    },
    /// No blocker in the way can be grasped.
    #[error("every unplaced object waits for its spot, and no blocker can be grasped: {objects}")]
    NoGrasp {
        /// Per blocker tried, why.
        objects: String,
    },
    /// No free spot for a set-aside.
    #[error("no free spot in the workspace to set object {object} aside in {tries} tries")]
    NoFreeSpot {
        /// The blocker.
        object: usize,
        /// Spots tried.
        tries: usize,
    },
    /// Association failed.
    #[error(transparent)]
    Association(#[from] AssociationError),
    /// Keypoints could not be chosen.
    #[error(transparent)]
    Keypoints(#[from] KeypointError),
    /// Tracking failed (a frame from other cameras among others).
    #[error(transparent)]
    Track(#[from] TrackError),
    /// Planning failed for a reason that is not the object's.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The field failed.
    #[error(transparent)]
    Field(#[from] FieldError),
}

impl RearrangeError {
    /// The kind of failure.
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Keypoints(e) => e.kind(),
            Self::Track(e) => e.kind(),
            Self::Plan(e) => e.kind(),
            Self::Field(e) => e.kind(),
            _ => ErrorKind::Input,
        }
    }
}

/// What the session keeps between observations.
struct Tracked {
    field: Field,
    tracker: Tracker,
    labels: Vec<String>,
    steps: Vec<InstanceStep>,
    instances: Vec<PlanInstance>,
    correspondences: Correspondences,
    goals: Vec<GoalInstanceReport>,
}

/// An action waiting for its report.
struct Issued {
    id: ActionId,
    action: Action,
}

/// The check of the last reported action by the next frame's tracking, each (metres, degrees):
/// [`Attempt::error`] and [`Attempt::moved`].
#[derive(Clone, Copy)]
struct Check {
    error: (f32, f32),
    moved: (f32, f32),
}

/// What tracking a later frame found: the last reported action's check and the ids of the
/// objects found again.
type Tracking = (Option<Check>, Vec<usize>);

/// One observation's goal match: the planner's view of the objects, their goal
/// correspondences, and each object's goal instance and cost.
type Matched = (Vec<PlanInstance>, Correspondences, Vec<GoalInstanceReport>);

/// One object's plan in a decision: its first action's motion, how far that moves the
/// keypoints' centroid (metres) and turns them (degrees), and whether that leaves the object
/// placed ([`Policy::placed_m`], [`Policy::placed_deg`]).
struct Planned {
    plan: Plan,
    motion: Mat4,
    moved_m: f32,
    turned_deg: f32,
    stays: bool,
}

/// Where a reported action should have left its object: its index, the keypoints there, and
/// its keypoints when the action was reported.
type Expected = (usize, Vec<Vec3>, Vec<Vec3>);

/// A rearrangement session (module doc).
pub struct Rearranger {
    engine: Engine,
    goal: Goal,
    settings: RearrangeSettings,
    dynamics: Box<dyn Dynamics>,
    /// The rule that confirms a learned model's "placed" ([`Policy::confirm_placed`]).
    prior: Option<Box<dyn Dynamics>>,
    state: Option<Tracked>,
    issued: Option<Issued>,
    /// The last reported action until an observation follows it: its id, and the index of
    /// the object it acted on with the keypoints its outcome should have left.
    unchecked: Option<(ActionId, Option<Expected>)>,
    decisions: u64,
    attempts: Vec<Attempt>,
    /// Where the frames' descriptor maps come from when the session computes them (on a GPU
    /// engine, on the device): [`Rearranger::set_descriptor_source`].
    descriptors: Option<crate::field::DescriptorSource>,
}

impl Rearranger {
    /// A session rearranging towards `goal` on `engine`. Fails on settings that cannot plan
    /// (a learned push model that does not load, a pick-and-place with a push model).
    pub fn new(engine: &Engine, goal: Goal, settings: RearrangeSettings) -> Result<Self, RearrangeError> {
        let dynamics = settings.task.dynamics_with(&settings.push_model)?;
        let prior = if settings.policy.confirm_placed { dynamics.prior() } else { None };
        Ok(Self {
            engine: engine.clone(),
            goal,
            settings,
            dynamics,
            prior,
            state: None,
            issued: None,
            unchecked: None,
            decisions: 0,
            attempts: Vec::new(),
            descriptors: None,
        })
    }

    /// Computes every observed frame's descriptor maps with `source` (a vision transformer on
    /// this session's engine, `dinov2::OnEngine::source`) instead of taking the frames': on a GPU
    /// they never reach the host. Set it before the first observation. The ablation's
    /// view-pixel goal descriptors read the frames' maps on the host, so that setting is refused
    /// with a source.
    pub fn set_descriptor_source(
        &mut self,
        source: Option<crate::field::DescriptorSource>,
    ) -> Result<(), RearrangeError> {
        if source.is_some() && self.settings.goal_descriptors == goal_match::DescriptorSource::Views {
            return Err(RearrangeError::Field(crate::kernel::FieldError::BadVit(
                "the view-pixel goal descriptors (the RGBD+DINOv2 ablation) read the frames' maps on the host".into(),
            )));
        }
        self.descriptors = source;
        Ok(())
    }

    /// The settings.
    pub fn settings(&self) -> &RearrangeSettings {
        &self.settings
    }

    /// The goal.
    pub fn goal(&self) -> &Goal {
        &self.goal
    }

    /// Every reported action, oldest first.
    pub fn attempts(&self) -> &[Attempt] {
        &self.attempts
    }

    /// The labels the first observation looks for.
    fn labels(&self) -> Result<Vec<String>, RearrangeError> {
        let mut labels = if self.settings.labels.is_empty() {
            self.goal.mask.as_ref().map(|m| m.instances.iter().map(|i| i.label.clone()).collect()).unwrap_or_default()
        } else {
            self.settings.labels.clone()
        };
        labels.sort();
        labels.dedup();
        if labels.is_empty() {
            return Err(RearrangeError::NoLabels);
        }
        Ok(labels)
    }

    /// Takes in a frame from the session's cameras: the first is associated (consistent
    /// instance ids across views) and its objects' keypoints chosen; each later one is tracked
    /// from the last. Either way the goal is matched once. An action issued and not reported
    /// is forgotten (it can no longer be reported).
    pub fn observe(&mut self, frame: &Frame) -> Result<Observation, RearrangeError> {
        let start = Instant::now();
        let mut reacquired = Vec::new();
        let mut checked = None;
        match self.state.take() {
            None => {
                let tracked = self.first(frame)?;
                self.state = Some(tracked);
            }
            Some(mut tracked) => {
                let result = self.track(&mut tracked, frame);
                self.state = Some(tracked);
                (checked, reacquired) = result?;
            }
        }
        self.issued = None;
        let state = self.state.as_ref().ok_or(RearrangeError::NotObserved)?;
        if self.unchecked.take().is_some_and(|(_, e)| e.is_some()) {
            if let Some(last) = self.attempts.last_mut() {
                (last.error, last.moved) = (checked.map(|c| c.error), checked.map(|c| c.moved));
                last.reacquired = reacquired.contains(&last.action.object().unwrap_or(usize::MAX));
            }
        }
        let objects = state
            .steps
            .iter()
            .zip(&state.labels)
            .zip(&state.goals)
            .map(|((step, label), goal)| ObjectState { step: step.clone(), label: label.clone(), goal: goal.clone() })
            .collect();
        Ok(Observation { objects, reacquired, time: start.elapsed() })
    }

    /// The frame's masks associated across views (the session's workspace), the frame with
    /// consistent ids, and its field: where keypoints are chosen, on the first frame and when an
    /// object is looked for again.
    fn detect(&self, frame: &Frame, labels: &[String]) -> Result<(Association, Frame, Field), RearrangeError> {
        let params = AssociationParams { workspace: self.settings.workspace, ..self.settings.association.clone() };
        let a = association::associate(frame, labels, &params)?;
        let consistent = a.apply(frame)?;
        let mut field = Field::new(&self.engine, self.settings.field)?;
        field.set_descriptor_source(self.descriptors.clone())?;
        field.upload(&consistent)?;
        Ok((a, consistent, field))
    }

    /// The first frame: association, keypoints, the tracker, the goal match.
    fn first(&self, frame: &Frame) -> Result<Tracked, RearrangeError> {
        let labels = self.labels()?;
        if frame.feature_channels().is_none() && self.descriptors.is_none() {
            return Err(RearrangeError::NoDescriptors);
        }
        let (a, consistent, field) = self.detect(frame, &labels)?;
        // Association gives every masked object; the session tracks those of its labels.
        let wanted: Vec<_> = a.instances.iter().filter(|i| labels.contains(&i.label)).collect();
        if wanted.is_empty() {
            return Err(RearrangeError::NothingFound { labels: labels.join(", ") });
        }
        if let Some(mask) = &self.goal.mask {
            let goal_labels: Vec<&str> = mask.instances.iter().map(|i| i.label.as_str()).collect();
            if let Some(i) = wanted.iter().find(|i| !goal_labels.contains(&i.label.as_str())) {
                return Err(RearrangeError::GoalLacksLabel {
                    label: i.label.clone(),
                    goal_labels: goal_labels.join(", "),
                });
            }
        }
        let ids: Vec<usize> = wanted.iter().map(|i| i.id as usize).collect();
        let kps = initialize_instances(&field, &consistent, CandidateSource::Cloud, &ids, &self.settings.keypoints)?;
        let tracker = Tracker::new(&consistent, kps, self.settings.track)?;
        let steps = tracker.evaluate(&field)?;
        let labels: Vec<String> = wanted.iter().map(|i| i.label.clone()).collect();
        let (instances, correspondences, goals) = self.match_goal(&field, frame, &tracker, &steps, &labels)?;
        Ok(Tracked { field, tracker, labels, steps, instances, correspondences, goals })
    }

    /// A later frame: tracking from the last pose (or the reported motion), the check of the
    /// last reported action (tracked against expected), re-acquisition of the objects tracking
    /// lost or that are not where the action should have left them, then the goal match.
    /// Returns the check and the re-acquired objects' ids.
    fn track(&self, tracked: &mut Tracked, frame: &Frame) -> Result<Tracking, RearrangeError> {
        tracked.tracker.check_frame(frame)?;
        tracked.steps = tracked.tracker.step(&mut tracked.field, frame)?;
        let policy = &self.settings.policy;
        let mut suspects: Vec<usize> = (0..tracked.steps.len())
            .filter(|&i| {
                tracked.steps[i].lost
                    || on_masks(frame, &tracked.steps[i].points, &tracked.labels[i])
                        .is_some_and(|f| f < policy.min_on_masks)
            })
            .collect();
        let mut checked = None;
        if let Some((_, Some((index, expected, before)))) = &self.unchecked {
            let (dp, da) = pose_error(expected, &tracked.steps[*index].points);
            checked = Some(Check { error: (dp, da), moved: pose_error(before, &tracked.steps[*index].points) });
            let pushed = matches!(self.attempts.last().map(|a| &a.action), Some(Action::Push { .. }));
            let far = dp > policy.lost_m || da > policy.lost_deg;
            if (far || (pushed && policy.reacquire_pushed)) && !suspects.contains(index) {
                suspects.push(*index);
            }
        }
        let reacquired = if !policy.reacquire || suspects.is_empty() || frame.instance_channels().is_none() {
            Vec::new()
        } else {
            self.reacquire(tracked, frame, &suspects)?
        };
        (tracked.instances, tracked.correspondences, tracked.goals) =
            self.match_goal(&tracked.field, frame, &tracked.tracker, &tracked.steps, &tracked.labels)?;
        Ok((checked, reacquired))
    }

    /// Finds the objects at `suspects` (indices) again in `frame`: the frame's masks are
    /// associated, and each suspect takes the instance of its label nearest to where it was
    /// tracked that no other tracked object occupies ([`Policy::reacquire_clear_m`]); its
    /// keypoints and their descriptors are chosen afresh there, as on the first frame, and
    /// tracking restarts from the new keypoints. Returns the ids found again.
    fn reacquire(
        &self,
        tracked: &mut Tracked,
        frame: &Frame,
        suspects: &[usize],
    ) -> Result<Vec<usize>, RearrangeError> {
        let (a, consistent, field) = self.detect(frame, &self.labels()?)?;
        let positions = tracked.tracker.positions();
        let others: Vec<Vec3> =
            (0..positions.len()).filter(|i| !suspects.contains(i)).map(|i| centroid(&positions[i])).collect();
        let clear = self.settings.policy.reacquire_clear_m;
        let mut taken = Vec::new();
        let mut fresh = Vec::new();
        for &s in suspects {
            let was = centroid(&tracked.steps[s].points);
            let mut best: Option<(f32, u8, Keypoints)> = None;
            for inst in a.instances.iter().filter(|i| i.label == tracked.labels[s] && !taken.contains(&i.id)) {
                let Ok(mut kps) = initialize_instances(
                    &field,
                    &consistent,
                    CandidateSource::Cloud,
                    &[inst.id as usize],
                    &self.settings.keypoints,
                ) else {
                    continue;
                };
                let Some(k) = kps.pop() else { continue };
                let c = centroid(&k.points);
                if others.iter().any(|o| (*o - c).truncate().length() < clear) {
                    continue;
                }
                let d = (c - was).truncate().length();
                if best.as_ref().is_none_or(|b| d < b.0) {
                    best = Some((d, inst.id, k));
                }
            }
            if let Some((_, id, k)) = best {
                taken.push(id);
                fresh.push((s, k));
            }
        }
        let mut found = Vec::with_capacity(fresh.len());
        for (s, k) in fresh {
            tracked.tracker.reinitialize(s, k)?;
            found.push(tracked.tracker.instances()[s].instance);
        }
        if !found.is_empty() {
            tracked.steps = tracked.tracker.evaluate(&tracked.field)?;
        }
        Ok(found)
    }

    /// The planner's state and the one goal match of this observation (`frame`'s views give
    /// the descriptors when [`RearrangeSettings::goal_descriptors`] is the raw ablation).
    fn match_goal(
        &self,
        field: &Field,
        frame: &Frame,
        tracker: &Tracker,
        steps: &[InstanceStep],
        labels: &[String],
    ) -> Result<Matched, RearrangeError> {
        let instances = tracker
            .instances()
            .iter()
            .zip(steps)
            .zip(labels)
            .map(|((k, step), label)| {
                let descriptors = match self.settings.goal_descriptors {
                    goal_match::DescriptorSource::Field => k.descriptors.clone(),
                    goal_match::DescriptorSource::Views => goal_match::raw_descriptors(frame, &step.points),
                };
                PlanInstance::on_field(field, k.instance, label.clone(), step.points.clone(), descriptors, k.channels)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let camera = self.goal.camera;
        let correspondences =
            goal_match::correspond(&self.engine, &self.goal, &camera, &instances, self.settings.plan.matching)?;
        let goals = plan::report::goal_instances(&correspondences, &camera, &instances);
        Ok((instances, correspondences, goals))
    }

    /// Decides what the robot does next from the last observation (module doc, "The
    /// policy"). Issues a new action id each call; only the latest can be reported.
    pub fn next_action(&mut self) -> Result<Decision, RearrangeError> {
        let start = Instant::now();
        if let Some((id, _)) = self.unchecked {
            return Err(RearrangeError::Unobserved { id });
        }
        let state = self.state.as_ref().ok_or(RearrangeError::NotObserved)?;
        let mut order: Vec<usize> = (0..state.instances.len()).collect();
        order.sort_by(|&a, &b| state.goals[b].cost.total_cmp(&state.goals[a].cost));
        let mut settings = self.settings.plan.clone();
        settings.mpc.seed = self.settings.plan.mpc.seed.wrapping_add(self.decisions);
        let camera = self.goal.camera;
        let policy = &self.settings.policy;
        let mut candidates = Vec::with_capacity(order.len());
        for &i in &order {
            let inst = &state.instances[i];
            let mut c = Candidate {
                id: inst.id,
                label: inst.label.clone(),
                goal_cost: state.goals[i].cost,
                plan: None,
                grasp: None,
                motion: Mat4::IDENTITY,
                moved_m: 0.0,
                turned_deg: 0.0,
                status: Status::NoGoal,
            };
            if state.correspondences.assignment[i].is_none() {
                candidates.push(c);
                continue;
            }
            let plan_with = |dynamics: &dyn Dynamics| {
                plan::plan_matched(
                    &self.engine,
                    state.correspondences.clone(),
                    &camera,
                    &state.instances,
                    i,
                    dynamics,
                    &self.settings.workspace,
                    &settings,
                )
                .map(|plan| {
                    let motion = first_motion(dynamics, &plan, inst);
                    let (moved_m, turned_deg) = motion_of(motion, &inst.points);
                    let stays = moved_m < policy.placed_m && turned_deg < policy.placed_deg;
                    Planned { plan, motion, moved_m, turned_deg, stays }
                })
            };
            let mut planned = plan_with(self.dynamics.as_ref());
            // A learned model's "placed" confirmed by the rule it corrects (`Policy::confirm_placed`).
            let stopped = matches!(planned, Ok(Planned { stays: true, .. }));
            if let (true, Some(prior)) = (stopped, self.prior.as_deref()) {
                match plan_with(prior) {
                    Ok(r) if !r.stays => planned = Ok(r),
                    Ok(_) => {}
                    Err(e) if object_problem(&e) => {}
                    Err(e) => return Err(e.into()),
                }
            }
            match planned {
                Ok(p) => {
                    c.status = if p.stays { Status::Placed } else { Status::Later };
                    (c.motion, c.moved_m, c.turned_deg, c.plan) = (p.motion, p.moved_m, p.turned_deg, Some(p.plan));
                }
                Err(e) if object_problem(&e) => c.status = Status::Unplannable(e.to_string()),
                Err(e) => return Err(e.into()),
            }
            candidates.push(c);
        }
        // The first unplaced object whose spot is free (and, picked, that has a feasible grasp)
        // is chosen; the others wait or come later.
        let unplaced: Vec<usize> = candidates.iter().filter(|c| c.status == Status::Later).map(|c| c.id).collect();
        let mut chosen = None;
        for (k, c) in candidates.iter_mut().enumerate() {
            if c.status != Status::Later || chosen.is_some() {
                continue;
            }
            let Some(p) = &c.plan else { continue };
            let inst = &state.instances[p.object];
            if self.settings.task == Task::PickPlace {
                let blockers: Vec<usize> = state
                    .instances
                    .iter()
                    .filter(|o| o.id != c.id && unplaced.contains(&o.id))
                    .filter(|o| closest_on_table(&p.predicted, &o.points) < policy.clearance_m)
                    .map(|o| o.id)
                    .collect();
                if !blockers.is_empty() {
                    c.status = Status::Waiting(blockers);
                    continue;
                }
                match self.grasp(state, inst, c.motion)? {
                    Ok(g) => c.grasp = g,
                    Err(why) => {
                        c.status = Status::Unplannable(why);
                        continue;
                    }
                }
            }
            c.status = Status::Chosen;
            chosen = Some(k);
        }
        let chosen = chosen.and_then(|k| Some((&candidates[k], candidates[k].plan.as_ref()?)));
        let (action, reason) = match chosen {
            Some((c, p)) => {
                let transform = c.motion;
                let action = match self.settings.task {
                    Task::PickPlace => Action::PickPlace { object: c.id, transform, grasp: c.grasp },
                    Task::Push => {
                        let a = self.dynamics.executable(&p.actions[0]);
                        Action::Push {
                            object: c.id,
                            start: Vec2::new(a[0], a[1]),
                            end: Vec2::new(a[2], a[3]),
                            transform,
                        }
                    }
                };
                let by = if p.task == self.dynamics.name() {
                    ""
                } else {
                    " (the rule's: the learned model's would leave it)"
                };
                let reason = format!(
                    "{} {} has the highest goal cost of the unplaced objects with a free spot ({:.1} px²); the plan{by} moves it {:.1} cm and turns it {:.0}° for a cost of {:.1} px²",
                    c.label,
                    c.id,
                    c.goal_cost,
                    c.moved_m * 100.0,
                    c.turned_deg,
                    p.cost.last().copied().unwrap_or(f32::NAN)
                );
                (action, reason)
            }
            None => self.set_aside(state, &candidates)?,
        };
        self.decisions += 1;
        let id = self.decisions;
        self.issued = Some(Issued { id, action: action.clone() });
        Ok(Decision { id, action, reason, candidates, time: start.elapsed() })
    }

    /// With no object free to move: the first waiting object's first blocker whose free spot
    /// and grasp are found is set aside; with none waiting, done.
    fn set_aside(&self, state: &Tracked, candidates: &[Candidate]) -> Result<(Action, String), RearrangeError> {
        let mut tried = Vec::new();
        for c in candidates {
            let Status::Waiting(blockers) = &c.status else { continue };
            let blocker = blockers[0];
            let keep_clear = c.plan.as_ref().map(|p| p.predicted.clone()).unwrap_or_default();
            let transform = self.free_spot(state, blocker, &keep_clear)?;
            let Some(inst) = state.instances.iter().find(|i| i.id == blocker) else { continue };
            match self.grasp(state, inst, transform)? {
                Ok(grasp) => {
                    let reason = format!(
                        "every unplaced object waits for its spot; {} {}'s is taken by object {blocker}, which is set aside",
                        c.label, c.id
                    );
                    return Ok((Action::SetAside { object: blocker, transform, making_room_for: c.id, grasp }, reason));
                }
                Err(why) => tried.push(format!("object {blocker}: {why}")),
            }
        }
        if !tried.is_empty() {
            return Err(RearrangeError::NoGrasp { objects: tried.join("; ") });
        }
        // Not done while an object the goal has a place for cannot be planned or grasped.
        let stuck: Vec<String> = candidates
            .iter()
            .filter_map(|c| match &c.status {
                Status::Unplannable(why) => Some(format!("{} {}: {why}", c.label, c.id)),
                _ => None,
            })
            .collect();
        if !stuck.is_empty() {
            return Err(RearrangeError::Stuck { objects: stuck.join("; ") });
        }
        let placed = candidates.iter().filter(|c| c.status == Status::Placed).count();
        Ok((Action::Done, format!("{placed} of {} objects placed; none can be moved closer", candidates.len())))
    }

    /// A grasp of `inst` whose place is `transform` away: `Ok(None)` when grasps are not
    /// planned, `Err(why)` when none is feasible.
    fn grasp(
        &self,
        state: &Tracked,
        inst: &PlanInstance,
        transform: Mat4,
    ) -> Result<Result<Option<Grasp>, String>, RearrangeError> {
        let Some(settings) = &self.settings.grasp else { return Ok(Ok(None)) };
        // The grasps of this object the robot reported failed are not proposed again.
        let avoid: Vec<GraspPose> = self
            .attempts
            .iter()
            .filter(|a| a.outcome == Outcome::Failed)
            .filter_map(|a| match &a.action {
                Action::PickPlace { object, grasp: Some(g), .. } | Action::SetAside { object, grasp: Some(g), .. }
                    if *object == inst.id =>
                {
                    Some(g.pose)
                }
                _ => None,
            })
            .collect();
        Ok(match grasp::choose(&state.field, &inst.points, transform, settings, &avoid)? {
            GraspChoice::Found(g) => Ok(Some(g)),
            GraspChoice::None(failures) => {
                let n: usize = failures.iter().map(|f| f.1).sum();
                let list: Vec<String> = failures.iter().map(|(why, k)| format!("{k} {why}")).collect();
                Err(format!("no feasible grasp among {n} candidates ({})", list.join(", ")))
            }
        })
    }

    /// A translation taking object `id` to a spot clear of every other object and of
    /// `keep_clear`, inside the workspace (module doc).
    fn free_spot(&self, state: &Tracked, id: usize, keep_clear: &[Vec3]) -> Result<Mat4, RearrangeError> {
        let policy = &self.settings.policy;
        let points = state.instances.iter().find(|i| i.id == id).map(|i| i.points.as_slice()).unwrap_or_default();
        let c = centroid(points);
        let ws = &self.settings.workspace;
        let mut rng = Rng::new(self.settings.plan.mpc.seed ^ (self.decisions << 32) ^ id as u64);
        for _ in 0..policy.aside_tries {
            let x = rng.range(ws.min.x + policy.aside_margin_m, ws.max.x - policy.aside_margin_m);
            let y = rng.range(ws.min.y + policy.aside_margin_m, ws.max.y - policy.aside_margin_m);
            let shift = Vec3::new(x - c.x, y - c.y, 0.0);
            let moved: Vec<Vec3> = points.iter().map(|&p| p + shift).collect();
            let clear = state
                .instances
                .iter()
                .filter(|o| o.id != id)
                .map(|o| o.points.as_slice())
                .chain(std::iter::once(keep_clear))
                .all(|o| closest_on_table(&moved, o) >= policy.aside_clearance_m);
            if clear {
                return Ok(Mat4::from_translation(shift));
            }
        }
        Err(RearrangeError::NoFreeSpot { object: id, tries: policy.aside_tries })
    }

    /// Tells the session what the robot did with action `id` (the latest
    /// [`Self::next_action`] issued). Executed: the object's keypoints move by the action's
    /// transform and tracking starts there. The next call must be [`Self::observe`].
    pub fn report(&mut self, id: ActionId, outcome: Outcome) -> Result<(), RearrangeError> {
        let pending = self.issued.as_ref().map(|i| i.id);
        if pending != Some(id) {
            return Err(RearrangeError::NotIssued { id, pending });
        }
        let state = self.state.as_mut().ok_or(RearrangeError::NotObserved)?;
        let action = self.issued.as_ref().map(|i| i.action.clone()).unwrap_or(Action::Done);
        let mut expected = None;
        if let (Some(object), Some(transform)) = (action.object(), action.transform()) {
            let index = state
                .tracker
                .instances()
                .iter()
                .position(|k| k.instance == object)
                .ok_or(TrackError::NoInstance { index: object, count: state.tracker.instances().len() })?;
            let before = state.tracker.positions()[index].clone();
            if outcome == Outcome::Executed {
                state.tracker.apply_motion(index, transform)?;
                state.steps[index].points = state.tracker.positions()[index].clone();
            }
            expected = Some((index, state.tracker.positions()[index].clone(), before));
        }
        self.unchecked = Some((id, expected));
        self.issued = None;
        self.attempts.push(Attempt { id, action, outcome, error: None, moved: None, reacquired: false });
        Ok(())
    }
}

/// Whether a planning failure is the object's own (it is skipped) rather than the engine's
/// or the settings' (the decision fails).
fn object_problem(e: &PlanError) -> bool {
    !matches!(e, PlanError::Field(_) | PlanError::Settings(_)) && e.kind() == ErrorKind::Input
}

/// The object's motion over `p`'s first action under `dynamics`, the model that planned it
/// (what one decision executes).
fn first_motion(dynamics: &dyn Dynamics, p: &Plan, inst: &PlanInstance) -> Mat4 {
    let pivot = centroid(&inst.points);
    match p.actions.first() {
        Some(a) => dynamics.step(&inst.points, pivot, PlanarPose::default(), a).matrix(pivot),
        None => Mat4::IDENTITY,
    }
}

/// (how far `transform` moves the centroid of `points` on the table in metres, |its yaw| in
/// degrees).
pub fn motion_of(transform: Mat4, points: &[Vec3]) -> (f32, f32) {
    let c = centroid(points);
    let moved = transform.transform_point3(c) - c;
    let yaw = transform.x_axis.y.atan2(transform.x_axis.x);
    (moved.truncate().length(), yaw.to_degrees().abs())
}

/// The smallest distance on the table between a point of `a` and one of `b` (infinite when
/// either is empty).
pub fn closest_on_table(a: &[Vec3], b: &[Vec3]) -> f32 {
    a.iter().flat_map(|p| b.iter().map(move |q| (p.truncate() - q.truncate()).length())).fold(f32::INFINITY, f32::min)
}

/// The fraction of `points`' projections into `frame`'s views (those inside an image) that land
/// on a mask pixel of an instance labelled `label`; `None` without masks or projections.
pub fn on_masks(frame: &Frame, points: &[Vec3], label: &str) -> Option<f32> {
    let (mut inside, mut hits) = (0usize, 0usize);
    for view in frame.views() {
        let mask = view.mask.as_ref()?;
        let ids: Vec<u8> = mask.instances.iter().filter(|i| i.label == label).map(|i| i.id).collect();
        for p in points {
            let Some((uv, _)) = view.camera.project(*p) else { continue };
            let Some(k) = crate::kernel::common::nearest_index(uv, mask.width, mask.height) else { continue };
            inside += 1;
            hits += usize::from(ids.contains(&mask.labels[k]));
        }
    }
    (inside > 0).then(|| hits as f32 / inside as f32)
}

/// How far `observed` keypoints are from `expected` ones (the same keypoints): (centroid
/// distance on the table in metres, the planar rotation between them in degrees).
pub fn pose_error(expected: &[Vec3], observed: &[Vec3]) -> (f32, f32) {
    let (ce, co) = (centroid(expected), centroid(observed));
    let (mut dot, mut cross) = (0.0f32, 0.0f32);
    for (e, o) in expected.iter().zip(observed) {
        let (a, b) = ((*e - ce).truncate(), (*o - co).truncate());
        dot += a.dot(b);
        cross += a.perp_dot(b);
    }
    ((co - ce).truncate().length(), cross.atan2(dot).to_degrees().abs())
}
