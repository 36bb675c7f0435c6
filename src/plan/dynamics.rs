//! Dynamics models for planning (SPEC §5): how an action moves the grasped or pushed object's
//! keypoints. Both built-in models keep the object rigid and on the table, so a rollout's state
//! is one planar pose per step ([`PlanarPose`]) applied to the keypoints at the start of the
//! plan; the batched kernel (`shaders/rollout.wgsl`, CPU twin `cpu::rollout`) knows
//! them by [`RolloutModel`]. A new model implements [`Dynamics`]; one without a kernel model
//! ([`Dynamics::model`] = `None`) is rolled out on the CPU through [`Dynamics::step`]. The
//! steps themselves are the kernel contract's (`kernel::rollout`), which both backends share.

use glam::Vec3;

pub use crate::kernel::push_net::{PushNet, PushNetError};
use crate::kernel::rollout::{gyration, learned_step, pick_place_step, push_step, then_fitted, then_rigid, PushParams};
pub use crate::kernel::rollout::{PlanarPose, RolloutModel, RuleBase, DEFAULT_CONTACT_CLEARANCE};
use crate::workspace::Workspace;

/// A dynamics model `s_{t+1} = f(s_t, a_t)` over planar object poses.
pub trait Dynamics: Send + Sync {
    /// A short name (`plan.json`'s `task`).
    fn name(&self) -> &'static str;
    /// Numbers per action.
    fn action_dim(&self) -> usize;
    /// Lower and upper bound of each action dimension in `workspace`, for an object whose
    /// keypoints' centroid is `pivot`.
    fn bounds(&self, workspace: &Workspace, pivot: Vec3) -> (Vec<f32>, Vec<f32>);
    /// The sampling noise (standard deviation) of each action dimension.
    fn noise(&self) -> Vec<f32>;
    /// The action the optimiser starts from, for an object at rest at `pivot`.
    fn initial(&self, pivot: Vec3) -> Vec<f32>;
    /// The next pose after `action`, from `pose`; `points` are the keypoints at the start.
    fn step(&self, points: &[Vec3], pivot: Vec3, pose: PlanarPose, action: &[f32]) -> PlanarPose;
    /// The pose after the actions `actions` (whole actions, one after another) from the start:
    /// [`Self::step`] applied in turn, unless the model predicts whole sequences otherwise (an
    /// ensemble's members each roll them out, [`LearnedPush`]).
    fn final_pose(&self, points: &[Vec3], pivot: Vec3, actions: &[f32]) -> PlanarPose {
        actions
            .chunks_exact(self.action_dim().max(1))
            .fold(PlanarPose::default(), |pose, a| self.step(points, pivot, pose, a))
    }
    /// The batched kernel's model for this dynamics, `None` to roll out on the CPU.
    fn model(&self) -> Option<RolloutModel>;
    /// The learned push model's weights, for [`RolloutModel::Learned`].
    fn net(&self) -> Option<&PushNet> {
        None
    }
    /// `action` as a robot should execute it: what the model predicts from is what is done
    /// (a push longer than the model's longest is shortened to it, as the model does). The
    /// one source of the execution limits.
    fn executable(&self, action: &[f32]) -> Vec<f32> {
        action.to_vec()
    }
    /// The closed-form model this one corrects (a learned push model trained as a correction to
    /// the rule: [`LearnedPush::on_rule`]), `None` for the closed forms themselves and for
    /// models that predict the whole motion.
    fn prior(&self) -> Option<Box<dyn Dynamics>> {
        None
    }
}

/// A push `[x0, y0, x1, y1]` shortened to `max_length` from its start.
fn capped_push(action: &[f32], max_length: f32) -> Vec<f32> {
    let (start, end) = (glam::Vec2::new(action[0], action[1]), glam::Vec2::new(action[2], action[3]));
    let d = end - start;
    let end = if d.length() > max_length { start + d * (max_length / d.length()) } else { end };
    vec![start.x, start.y, end.x, end.y]
}

/// Pick-and-place: the object is grasped and moves rigidly with the end-effector, which places
/// it at a target planar pose. An action `[x, y, yaw]` puts the keypoints' centroid at (x, y)
/// on the table and turns the object by `yaw` from its orientation when the plan starts.
/// Assumptions: the grasp does not slip, the object is set down at its current height and
/// stays upright (SE(2); lifting and tilting are not modelled), and each action is a complete
/// place, so a sequence's outcome is its last action's pose (a horizon of 1 is enough).
#[derive(Debug, Clone, Copy, Default)]
pub struct PickPlace;

impl Dynamics for PickPlace {
    fn name(&self) -> &'static str {
        "pick-place"
    }
    fn action_dim(&self) -> usize {
        3
    }
    fn bounds(&self, workspace: &Workspace, _pivot: Vec3) -> (Vec<f32>, Vec<f32>) {
        let pi = std::f32::consts::PI;
        (vec![workspace.min.x, workspace.min.y, -pi], vec![workspace.max.x, workspace.max.y, pi])
    }
    fn noise(&self) -> Vec<f32> {
        vec![0.05, 0.05, 0.5]
    }
    fn initial(&self, pivot: Vec3) -> Vec<f32> {
        vec![pivot.x, pivot.y, 0.0]
    }
    fn step(&self, _points: &[Vec3], pivot: Vec3, pose: PlanarPose, action: &[f32]) -> PlanarPose {
        pick_place_step(pivot, pose, action)
    }
    fn model(&self) -> Option<RolloutModel> {
        Some(RolloutModel::PickPlace)
    }
}

/// Pushing with a flat pusher swept over the table, a kinematic particle model. An action
/// `[x_start, y_start, x_end, y_end]` moves the pusher in a straight line from start to end,
/// shortened to `max_length`. The pusher is lowered at the start point and is
/// `2 · half_width` wide across the push direction. The keypoints it sweeps are those within
/// `half_width` of the push line and ahead of the start point; the first of them it meets (the
/// nearest along the push) is the contact, and `δ` is the push length left after it. The object
/// moves rigidly, as a quasi-static push through one contact moves a body whose limit surface is
/// an ellipse (the usual approximation of Lynch and Mason's pushing mechanics): with `b` the
/// contact's offset across the push from the object's centroid and `ρ` the keypoints' radius
/// of gyration about it on the table, the object translates by `δ·ρ²/(ρ² + b²)` along the push
/// and turns by `δ·b/(ρ² + b²)` about its centroid, so a centred push translates it by `δ` and
/// an off-centre one also turns it, the pushed side leading.
/// Assumptions: the contact found at the start of a push holds for the whole push (large turns
/// within one push are approximated), the pusher slides along the object without friction,
/// the object's mass is spread like its keypoints, it does not topple, a push whose band holds a
/// keypoint behind the start point does not move the object (the pusher is lowered onto it, or
/// the object is behind the pusher), and other objects are not in the way.
#[derive(Debug, Clone, Copy)]
pub struct Push {
    /// Longest push, metres (default 0.2).
    pub max_length: f32,
    /// Half the pusher's width, metres (default 0.015).
    pub half_width: f32,
}

impl Default for Push {
    fn default() -> Self {
        Self { max_length: 0.2, half_width: 0.015 }
    }
}

impl Dynamics for Push {
    fn name(&self) -> &'static str {
        "push"
    }
    fn action_dim(&self) -> usize {
        4
    }
    fn bounds(&self, workspace: &Workspace, _pivot: Vec3) -> (Vec<f32>, Vec<f32>) {
        let (lo, hi) = (workspace.min, workspace.max);
        (vec![lo.x, lo.y, lo.x, lo.y], vec![hi.x, hi.y, hi.x, hi.y])
    }
    fn noise(&self) -> Vec<f32> {
        vec![0.04; 4]
    }
    fn initial(&self, pivot: Vec3) -> Vec<f32> {
        vec![pivot.x, pivot.y, pivot.x, pivot.y]
    }
    fn step(&self, points: &[Vec3], pivot: Vec3, pose: PlanarPose, action: &[f32]) -> PlanarPose {
        let params =
            PushParams { max_length: self.max_length, half_width: self.half_width, gyration: gyration(points, pivot) };
        push_step(points, pivot, pose, action, params)
    }
    fn model(&self) -> Option<RolloutModel> {
        Some(RolloutModel::Push { max_length: self.max_length, half_width: self.half_width })
    }
    fn executable(&self, action: &[f32]) -> Vec<f32> {
        capped_push(action, self.max_length)
    }
}

/// Pushing through the learned particle model (`crate::kernel::push_net`: a graph network over
/// the keypoints and the pusher, trained on simulated push episodes by
/// `python -m d3fields.sim learn-push`), with the same actions, bounds and noise as [`Push`].
/// Its prediction is projected onto a planar rigid motion per push. An ensemble's members each
/// roll a plan out; the planner's cost charges their disagreement ([`Self::disagreement`]), and
/// the prediction ([`Dynamics::final_pose`]) is the rigid motion nearest their mean keypoints.
#[derive(Debug, Clone)]
pub struct LearnedPush {
    /// The weights.
    pub net: std::sync::Arc<PushNet>,
    /// Longest push, metres (default 0.2, as [`Push`]).
    pub max_length: f32,
    /// The weight of the members' disagreement in the task cost
    /// (`kernel::rollout::ensemble_cost`; default 1: the members' mean cost).
    pub disagreement: f32,
    /// `Some`: the networks correct the analytic rule's push ([`Push`] with the rule's pusher
    /// half width) instead of predicting the whole motion (file metadata `base = rule`, or
    /// `base = rule-contact` for a correction only where the rule's pusher meets the object).
    pub on_rule: Option<RuleBase>,
}

/// The trained push model shipped with the crate (`data/dynamics/push.safetensors`).
pub const SHIPPED_PUSH_MODEL: &[u8] = include_bytes!("../../data/dynamics/push.safetensors");

impl LearnedPush {
    /// The model in `bytes` (a safetensors file's content, tensors as `crate::kernel::push_net`
    /// lists them); `source` names it in errors.
    /// The file's string metadata may set the disagreement weight (`disagreement`, default 1),
    /// as the training that made the ensemble chose it, and what the networks predict (`base`:
    /// `none`, the default, for the whole motion; `rule` for a correction to [`Push`]'s, with
    /// its default pusher; `rule-contact` for that correction only on pushes the rule says
    /// meet the object from at least the file's `clearance` (metres, default
    /// [`DEFAULT_CONTACT_CLEARANCE`]) ahead of their start, [`RuleBase::contact_clearance`]).
    pub fn from_safetensors(bytes: &[u8], source: &str) -> Result<Self, ModelError> {
        let (tensors, metadata) = crate::io::safetensors::read_with_metadata(bytes, source)?;
        let net = PushNet::from_tensors(|name| tensors.get(name).map(|t| (t.shape.as_slice(), t.values.as_slice())))
            .map_err(|error| ModelError::Net { file: source.to_string(), error })?;
        // A finite, non-negative number under `key`, `default` without it.
        let non_negative = |key: &str, default: f32, error: fn(String, String) -> ModelError| match metadata.get(key) {
            None => Ok(default),
            Some(v) => v
                .trim()
                .parse::<f32>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0)
                .ok_or_else(|| error(source.to_string(), v.clone())),
        };
        let disagreement = non_negative("disagreement", 1.0, |file, value| ModelError::Disagreement { file, value })?;
        let on_rule = match metadata.get("base").map(|v| v.trim()) {
            None | Some("none") => None,
            Some("rule") => Some(RuleBase::everywhere(Push::default().half_width)),
            Some("rule-contact") => {
                let clearance = non_negative("clearance", DEFAULT_CONTACT_CLEARANCE, |file, value| {
                    ModelError::Clearance { file, value }
                })?;
                Some(RuleBase::on_contact(Push::default().half_width, clearance))
            }
            Some(other) => return Err(ModelError::Base { file: source.to_string(), value: other.to_string() }),
        };
        Ok(Self { net: std::sync::Arc::new(net), max_length: Push::default().max_length, disagreement, on_rule })
    }

    /// The shipped model ([`SHIPPED_PUSH_MODEL`]).
    pub fn shipped() -> Result<Self, ModelError> {
        Self::from_safetensors(SHIPPED_PUSH_MODEL, "data/dynamics/push.safetensors (built in)")
    }

    /// The model in a safetensors file.
    pub fn open(path: &std::path::Path) -> Result<Self, ModelError> {
        let bytes = crate::io::read(path)?;
        Self::from_safetensors(&bytes, &path.display().to_string())
    }

    /// The analytic step the networks correct, for the object with keypoints `points`, and
    /// the clearance its correction needs ([`RuleBase::contact_clearance`]).
    fn rule(&self, points: &[Vec3], pivot: Vec3) -> Option<(PushParams, Option<f32>)> {
        self.on_rule.map(|r| r.step(self.max_length, gyration(points, pivot)))
    }

    /// The members' poses `member(m)` combined: the one member's itself, else the planar rigid
    /// motion nearest the mean of the keypoints they put.
    fn combine(&self, points: &[Vec3], pivot: Vec3, member: impl Fn(usize) -> PlanarPose) -> PlanarPose {
        let members = self.net.members();
        if members == 1 {
            return member(0);
        }
        let mut mean = vec![glam::Vec2::ZERO; points.len()];
        for m in 0..members {
            let map = member(m).mapping(pivot);
            mean.iter_mut().zip(points).for_each(|(q, &p)| *q += map(p).truncate());
        }
        mean.iter_mut().for_each(|q| *q /= members as f32);
        let start: Vec<glam::Vec2> = points.iter().map(|p| p.truncate()).collect();
        then_fitted(PlanarPose::default(), pivot, &start, &mean)
    }
}

/// Why a learned push or pile model could not be had.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// The file could not be read, or is no safetensors file.
    #[error(transparent)]
    File(#[from] crate::io::FileError),
    /// The file's tensors are not a push model's.
    #[error("{file}: {error}")]
    Net {
        /// The file (or the built-in model's name).
        file: String,
        /// What is wrong with its tensors.
        #[source]
        error: PushNetError,
    },
    /// The file's tensors are not a pile model's (`plan::pile`).
    #[error("{file}: {error}")]
    PileNet {
        /// The file (or the built-in model's name).
        file: String,
        /// What is wrong with its tensors.
        #[source]
        error: crate::kernel::pile::PileNetError,
    },
    /// The file's `base` metadata is none of `none`, `rule` and `rule-contact`.
    #[error("{file}: metadata base = '{value}': expected 'none' (the network predicts the motion), 'rule' (a correction to the analytic push) or 'rule-contact' (that correction only where the rule's pusher meets the object)")]
    Base {
        /// The file.
        file: String,
        /// The value found.
        value: String,
    },
    /// The file's `clearance` metadata is no finite non-negative number of metres.
    #[error("{file}: metadata clearance = '{value}': expected a finite, non-negative number of metres")]
    Clearance {
        /// The file.
        file: String,
        /// The value found.
        value: String,
    },
    /// The file's `disagreement` metadata is no finite non-negative number.
    #[error("{file}: metadata disagreement = '{value}': expected a finite, non-negative number")]
    Disagreement {
        /// The file.
        file: String,
        /// The value found.
        value: String,
    },
}

impl Dynamics for LearnedPush {
    fn name(&self) -> &'static str {
        "push-learned"
    }
    fn action_dim(&self) -> usize {
        4
    }
    fn bounds(&self, workspace: &Workspace, pivot: Vec3) -> (Vec<f32>, Vec<f32>) {
        Push::default().bounds(workspace, pivot)
    }
    fn noise(&self) -> Vec<f32> {
        Push::default().noise()
    }
    fn initial(&self, pivot: Vec3) -> Vec<f32> {
        Push::default().initial(pivot)
    }
    /// One push from `pose`: every member's step, combined as [`Dynamics::final_pose`].
    fn step(&self, points: &[Vec3], pivot: Vec3, pose: PlanarPose, action: &[f32]) -> PlanarPose {
        let rule = self.rule(points, pivot);
        self.combine(points, pivot, |m| learned_step(&self.net, m, points, pivot, pose, action, self.max_length, rule))
    }
    /// Every member's rollout; with more than one, the planar rigid motion nearest the mean of
    /// their final keypoints (2D Procrustes from the start).
    fn final_pose(&self, points: &[Vec3], pivot: Vec3, actions: &[f32]) -> PlanarPose {
        let rule = self.rule(points, pivot);
        self.combine(points, pivot, |m| {
            actions.chunks_exact(self.action_dim()).fold(PlanarPose::default(), |pose, a| {
                learned_step(&self.net, m, points, pivot, pose, a, self.max_length, rule)
            })
        })
    }
    fn model(&self) -> Option<RolloutModel> {
        Some(RolloutModel::Learned {
            max_length: self.max_length,
            disagreement: self.disagreement,
            on_rule: self.on_rule,
        })
    }
    fn net(&self) -> Option<&PushNet> {
        Some(&self.net)
    }
    fn executable(&self, action: &[f32]) -> Vec<f32> {
        capped_push(action, self.max_length)
    }
    fn prior(&self) -> Option<Box<dyn Dynamics>> {
        self.on_rule
            .map(|r| Box::new(Push { max_length: self.max_length, half_width: r.half_width }) as Box<dyn Dynamics>)
    }
}

/// Prediction errors of a dynamics model on recorded pushes: mean per-keypoint distance between
/// the predicted and the recorded keypoints, one push ahead and `horizon` pushes ahead (from
/// each recorded state, applying the recorded pushes in turn). Pushes whose start or end state
/// was lost by tracking are left out.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PredictionError {
    /// One-push mean keypoint error, metres.
    pub one_step: f64,
    /// One-push predictions counted.
    pub steps: usize,
    /// `horizon`-push mean keypoint error, metres.
    pub multi_step: f64,
    /// `horizon`-push windows counted.
    pub windows: usize,
    /// The recorded keypoints' own planar rigid motion (2D Procrustes from each window's start
    /// to its recorded end) scored the same way, one push ahead, metres: the reference no
    /// model reaches, since every model is scored by the planar pose it predicts, and this is
    /// the least-squares best such pose (the mean distance's own optimum can lie a little
    /// lower). What remains is the recorded keypoints' non-rigid part: tracking noise and
    /// drift, and the keypoints' height changes.
    pub fit_one_step: f64,
    /// The same, `horizon` pushes ahead.
    pub fit_multi_step: f64,
    /// One-push predictions whose episode recorded the object's true poses.
    pub truth_steps: usize,
    /// Of those, the mean distance between the predicted keypoints and the start keypoints
    /// moved by the object's true motion, metres: the prediction against the physics, with
    /// tracking's errors in the end state taken out.
    pub truth_one_step: f64,
    /// Of those, the mean distance between the recorded end keypoints and the start keypoints
    /// moved by the true motion, metres: what tracking itself got wrong (the same for every
    /// model).
    pub tracking_one_step: f64,
}

/// The planar pose about `pivot` of an object's true motion from pose `a` to pose `b` (each
/// `[x, y, yaw]`).
fn true_motion(a: [f32; 3], b: [f32; 3], pivot: Vec3) -> PlanarPose {
    let (from, to) = (glam::Vec2::new(a[0], a[1]), glam::Vec2::new(b[0], b[1]));
    then_rigid(PlanarPose::default(), pivot, b[2] - a[2], from, to)
}

/// [`prediction_error`] over every episode, then per object label (labels in order, each
/// over the episodes of that object): what `d3fields dynamics eval` reports.
pub fn prediction_errors_by_object(
    dynamics: &dyn Dynamics,
    episodes: &[crate::scene::episodes::PushEpisode],
    horizon: usize,
) -> (PredictionError, Vec<(String, PredictionError)>) {
    let mut labels: Vec<&str> = episodes.iter().map(|e| e.object.as_str()).collect();
    labels.sort_unstable();
    labels.dedup();
    let by_object = labels
        .into_iter()
        .map(|label| {
            let mine: Vec<_> = episodes.iter().filter(|e| e.object == label).cloned().collect();
            (label.to_string(), prediction_error(dynamics, &mine, horizon))
        })
        .collect();
    (prediction_error(dynamics, episodes, horizon), by_object)
}

/// [`PredictionError`] of `dynamics` on `episodes` (rotation about each state's centroid).
pub fn prediction_error(
    dynamics: &dyn Dynamics,
    episodes: &[crate::scene::episodes::PushEpisode],
    horizon: usize,
) -> PredictionError {
    let mut e = PredictionError::default();
    let (mut one, mut multi, mut fit_one, mut fit_multi) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut truth_one, mut tracking_one) = (0.0f64, 0.0f64);
    let mean_error = |start: &[Vec3], end: &[Vec3], pivot: Vec3, pose: PlanarPose| {
        start.iter().zip(end).map(|(&x, &y)| (pose.apply(pivot, x) - y).length() as f64).sum::<f64>()
            / start.len() as f64
    };
    let lens: &[usize] = if horizon > 1 { &[1, horizon] } else { &[1] };
    for ep in episodes {
        let p = ep.actions.len();
        for first in 0..p {
            for &len in lens {
                let last = first + len;
                if last > p || (first..=last).any(|i| ep.lost[i]) {
                    continue;
                }
                let start = &ep.keypoints[first];
                let pivot = super::centroid(start);
                let actions: Vec<f32> = ep.actions[first..last].iter().flatten().copied().collect();
                let end = &ep.keypoints[last];
                let predicted = dynamics.final_pose(start, pivot, &actions);
                let err = mean_error(start, end, pivot, predicted);
                let flat = |k: &[Vec3]| k.iter().map(|x| x.truncate()).collect::<Vec<_>>();
                let fitted = then_fitted(PlanarPose::default(), pivot, &flat(start), &flat(end));
                let fit = mean_error(start, end, pivot, fitted);
                if len == 1 {
                    one += err;
                    fit_one += fit;
                    e.steps += 1;
                    if let Some(poses) = &ep.poses {
                        let truth = true_motion(poses[first], poses[last], pivot);
                        let moved: Vec<Vec3> = start.iter().map(|&x| truth.apply(pivot, x)).collect();
                        truth_one += mean_error(start, &moved, pivot, predicted);
                        tracking_one += mean_error(&moved, end, pivot, PlanarPose::default());
                        e.truth_steps += 1;
                    }
                }
                if len == horizon {
                    multi += err;
                    fit_multi += fit;
                    e.windows += 1;
                }
            }
        }
    }
    e.one_step = one / e.steps.max(1) as f64;
    e.multi_step = multi / e.windows.max(1) as f64;
    e.fit_one_step = fit_one / e.steps.max(1) as f64;
    e.fit_multi_step = fit_multi / e.windows.max(1) as f64;
    e.truth_one_step = truth_one / e.truth_steps.max(1) as f64;
    e.tracking_one_step = tracking_one / e.truth_steps.max(1) as f64;
    e
}

#[cfg(test)]
mod tests {
    use glam::Vec2;

    use super::*;
    use crate::scene::episodes::PushEpisode;

    /// An episode of one recorded push from `before` to `after`.
    fn episode(before: Vec<Vec3>, after: Vec<Vec3>) -> PushEpisode {
        PushEpisode {
            path: "memory".into(),
            object: "box".into(),
            keypoints: vec![before, after],
            actions: vec![[-0.2, 0.0, 0.0, 0.0]],
            lost: vec![false, false],
            poses: None,
        }
    }

    #[test]
    fn the_rigid_fit_is_exact_on_a_rigid_motion_and_keeps_what_is_not() {
        let before: Vec<Vec3> =
            (0..12).map(|i| Vec3::new(0.01 * (i % 4) as f32 - 0.02, 0.015 * (i / 4) as f32, 0.03)).collect();
        let pivot = crate::plan::centroid(&before);
        let motion = PlanarPose { t: Vec2::new(0.031, -0.012), yaw: 0.4 };
        let after: Vec<Vec3> = before.iter().map(|&x| motion.apply(pivot, x)).collect();
        let e = prediction_error(&Push::default(), &[episode(before.clone(), after.clone())], 1);
        assert_eq!(e.steps, 1);
        assert!(e.fit_one_step < 1e-6, "{e:?}");
        assert!(e.one_step > 1e-3, "the rule does not turn a box pushed at its middle by 0.4 rad: {e:?}");
        // One keypoint recorded 12 mm higher: no planar motion accounts for it, and it is
        // 1 mm of the mean over 12 keypoints.
        let mut raised = after;
        raised[5].z += 0.012;
        let e = prediction_error(&Push::default(), &[episode(before, raised)], 1);
        assert!((e.fit_one_step - 0.001).abs() < 1e-5, "{e:?}");
    }

    #[test]
    fn the_truth_scores_the_prediction_and_the_tracking_apart() {
        let before: Vec<Vec3> = (0..8).map(|i| Vec3::new(0.01 * i as f32, 0.02 * (i % 2) as f32, 0.03)).collect();
        // The object at (0.05, 0.01), turned 0.3 rad; it moves to (0.09, 0.0), turned 0.5.
        let (a, b) = ([0.05, 0.01, 0.3], [0.09, 0.0, 0.5]);
        let truth = |x: Vec3| {
            let r = glam::Vec2::from_angle(b[2] - a[2]).rotate(x.truncate() - glam::Vec2::new(a[0], a[1]));
            (r + glam::Vec2::new(b[0], b[1])).extend(x.z)
        };
        // Tracking recorded the end 4 mm off along y.
        let after: Vec<Vec3> = before.iter().map(|&x| truth(x) + Vec3::new(0.0, 0.004, 0.0)).collect();
        let mut ep = episode(before.clone(), after);
        ep.poses = Some(vec![a, b]);
        let e = prediction_error(&Push::default(), &[ep], 1);
        assert_eq!(e.truth_steps, 1);
        assert!((e.tracking_one_step - 0.004).abs() < 1e-5, "{e:?}");
        // The truth itself, as a model, scores zero against the truth.
        let pivot = crate::plan::centroid(&before);
        let t = true_motion(a, b, pivot);
        for &x in &before {
            assert!((t.apply(pivot, x) - truth(x)).length() < 1e-6);
        }
    }
}
