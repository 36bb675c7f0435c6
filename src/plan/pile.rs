//! Planning pushes for a pile of small pieces (issue 27's Collect Debris): the pile as particles
//! on the table plane, the goal as the particles of the pile where it should end up, and an MPC
//! solve over push sequences whose rollouts and Chamfer costs run on the engine's backend
//! (`shaders/pile.wgsl` and its CPU twin; the model and cost in [`PileModel`] and
//! [`chamfer`]).
//!
//! Two models: the closed-form sweep, and the learned one, the sweep corrected by a network
//! trained on simulated pile pushes ([`PileModel::Learned`]; [`learned_model`] reads its file, and
//! [`SHIPPED_PILE_MODEL`] is the one trained for Collect Debris). The pile's particles come
//! from the caller (the simulator's pieces, or points of the fused field above the table).

use std::path::Path;
use std::sync::Arc;

use glam::{Vec2, Vec3};

use super::dynamics::{Dynamics, ModelError, Push};
use super::mpc::{Mpc, MpcSettings, MpcTimings};
use super::PlanError;
use crate::engine::Engine;
use crate::workspace::Workspace;

pub use crate::kernel::pile::{
    chamfer, learned_step, roll_out, sweep_step, PileError, PileModel, PileNet, PileNetError, PileProblem, PileWork,
    MAX_GOAL, MAX_PARTICLES,
};

/// A pile plan's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PileSettings {
    /// The solve (its horizon is the pushes planned).
    pub mpc: MpcSettings,
    /// The pile's dynamics.
    pub model: PileModel,
}

impl Default for PileSettings {
    /// One push, M = 1024, N = 20; the sweep with the push task's pusher (20 cm pushes,
    /// 1.5 cm half width) widened to 3 cm, a spatula's width for gathering pieces. One push
    /// ahead, because a loop that executes a plan's first push and plans again gathers better
    /// that way than with three ahead: in the simulator's Collect Debris, 15/20 seeds against
    /// 12/20 with the sweep and 19/20 against 8/20 with the learned model (README).
    fn default() -> Self {
        Self {
            mpc: MpcSettings { horizon: 1, ..MpcSettings::default() },
            model: PileModel::Sweep { max_length: 0.2, half_width: 0.03 },
        }
    }
}

/// The learned pile model shipped with the crate (`data/dynamics/pile.safetensors`, trained by
/// `python -m d3fields.sim learn-pile` on recorded Collect Debris pushes).
pub const SHIPPED_PILE_MODEL: &[u8] = include_bytes!("../../data/dynamics/pile.safetensors");

/// The learned pile model in `bytes` (a safetensors file's content, tensors as
/// [`PileModel::Learned`] documents them; `source` names it in errors) with the pusher of
/// [`PileSettings::default`].
pub fn learned_model(bytes: &[u8], source: &str) -> Result<PileModel, ModelError> {
    Ok(with_default_pusher(net_of(bytes, source)?))
}

/// The learned model of `net` with the pusher of [`PileSettings::default`].
fn with_default_pusher(net: Arc<PileNet>) -> PileModel {
    let (max_length, half_width) = PileSettings::default().model.pusher();
    PileModel::Learned { max_length, half_width, net }
}

fn net_of(bytes: &[u8], source: &str) -> Result<Arc<PileNet>, ModelError> {
    let tensors = crate::io::safetensors::read(bytes, source)?;
    let net = PileNet::from_tensors(|name| tensors.get(name).map(|t| (t.shape.as_slice(), t.values.as_slice())))
        .map_err(|error| ModelError::PileNet { file: source.to_string(), error })?;
    Ok(Arc::new(net))
}

const SHIPPED_NAME: &str = "data/dynamics/pile.safetensors (built in)";

/// The shipped learned pile model ([`SHIPPED_PILE_MODEL`]).
pub fn shipped_model() -> Result<PileModel, ModelError> {
    learned_model(SHIPPED_PILE_MODEL, SHIPPED_NAME)
}

/// The learned pile model in a safetensors file.
pub fn open_model(path: &Path) -> Result<PileModel, ModelError> {
    Ok(with_default_pusher(net_at(path)?))
}

fn net_at(path: &Path) -> Result<Arc<PileNet>, ModelError> {
    net_of(&crate::io::read(path)?, &path.display().to_string())
}

/// The pile model `spec` names, `sweep`, `learned` (the shipped model) or `learned:PATH`, with
/// the pusher `max_length`, `half_width` (metres; checked with the problem).
pub fn model_named(spec: &str, max_length: f32, half_width: f32) -> Result<PileModel, PlanError> {
    let net = match spec {
        "sweep" => return Ok(PileModel::Sweep { max_length, half_width }),
        "learned" => net_of(SHIPPED_PILE_MODEL, SHIPPED_NAME)?,
        _ => match spec.strip_prefix("learned:") {
            Some(path) if !path.is_empty() => net_at(Path::new(path))?,
            _ => {
                return Err(PlanError::Settings(format!(
                    "unknown pile model '{spec}', expected sweep, learned or learned:PATH"
                )))
            }
        },
    };
    Ok(PileModel::Learned { max_length, half_width, net })
}

/// A planned push sequence for a pile.
#[derive(Debug, Clone, PartialEq)]
pub struct PilePlan {
    /// `horizon × 4` numbers: each push's start and end on the table.
    pub actions: Vec<f32>,
    /// The Chamfer cost the model predicts after them (m²).
    pub cost: f32,
    /// The cost of doing nothing.
    pub start_cost: f32,
    /// Where the model puts the particles after them.
    pub predicted: Vec<Vec2>,
    /// The best cost after each iteration.
    pub history: Vec<f32>,
    /// The solve's time.
    pub timings: MpcTimings,
}

/// Plans `settings.mpc.horizon` pushes moving `particles` towards `goal` inside `workspace`
/// (push starts and ends within its table rectangle) on `engine`'s backend. The first push
/// tried runs from behind the pile's centroid through it towards the goal's.
pub fn plan_pile(
    engine: &Engine,
    particles: &[Vec2],
    goal: &[Vec2],
    workspace: &Workspace,
    settings: &PileSettings,
) -> Result<PilePlan, PlanError> {
    let problem = PileProblem { particles, goal, model: &settings.model, horizon: settings.mpc.horizon };
    problem.check().map_err(crate::kernel::FieldError::from)?;
    let mean = |v: &[Vec2]| v.iter().copied().sum::<Vec2>() / v.len() as f32;
    let (from, to) = (mean(particles), mean(goal));
    let dir = (to - from).try_normalize().unwrap_or(Vec2::X);
    let back = from - dir * 0.05;
    // A pile's pushes have the push task's actions: the same bounds and noise.
    let push = Push::default();
    let (lower, upper) = push.bounds(workspace, Vec3::ZERO);
    let mut mpc = Mpc::new(settings.mpc.clone(), lower, upper, push.noise(), &[back.x, back.y, to.x, to.y])?;
    let result = mpc.optimize_pile(engine, &problem)?;
    Ok(PilePlan {
        predicted: roll_out(&problem, &result.actions),
        start_cost: chamfer(particles, goal),
        actions: result.actions,
        cost: result.cost,
        history: result.history,
        timings: result.timings,
    })
}

/// The fraction of `particles` within `radius` of some goal particle: the share of pieces
/// inside the goal region, the region being the goal pile's particles grown by `radius`.
pub fn fraction_inside(particles: &[Vec2], goal: &[Vec2], radius: f32) -> f32 {
    if particles.is_empty() {
        return 0.0;
    }
    let r2 = radius * radius;
    let inside = particles.iter().filter(|p| goal.iter().any(|g| (**p - *g).length_squared() <= r2)).count();
    inside as f32 / particles.len() as f32
}
