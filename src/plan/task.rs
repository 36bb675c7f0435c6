//! The built-in tasks and push models a caller names (`--task`, `--dynamics`, Python's `task=`
//! and `dynamics=`): one parser and one set of defaults for the command line, the bindings, the
//! demo and the benches.

use std::path::PathBuf;

use super::dynamics::{Dynamics, LearnedPush, PickPlace, Push};
use super::PlanError;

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
    /// Its name as the command line and Python spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::PickPlace => "pick-place",
            Self::Push => "push",
        }
    }

    /// The default horizon: 1 for pick-and-place (each action is a complete place), 3 for
    /// pushing (an object usually needs a few pushes to reach its goal).
    pub fn default_horizon(self) -> usize {
        match self {
            Self::PickPlace => 1,
            Self::Push => 3,
        }
    }

    /// Its dynamics (pushing by the closed-form rule).
    pub fn dynamics(self) -> Box<dyn Dynamics> {
        match self {
            Self::PickPlace => Box::new(PickPlace),
            Self::Push => Box::new(Push::default()),
        }
    }

    /// Its dynamics with the push model `push` (pick-and-place has one model only).
    pub fn dynamics_with(self, push: &PushModel) -> Result<Box<dyn Dynamics>, PlanError> {
        match (self, push) {
            (_, PushModel::Analytic) => Ok(self.dynamics()),
            (Self::PickPlace, PushModel::Learned(_)) => Err(PlanError::Settings(
                "the learned dynamics is a push model: use it with the push task (--task push)".into(),
            )),
            (Self::Push, PushModel::Learned(None)) => Ok(Box::new(LearnedPush::shipped()?)),
            (Self::Push, PushModel::Learned(Some(path))) => Ok(Box::new(LearnedPush::open(path)?)),
        }
    }
}

impl std::str::FromStr for Task {
    type Err = PlanError;
    /// `pick-place` or `push`.
    fn from_str(s: &str) -> Result<Self, PlanError> {
        match s {
            "pick-place" => Ok(Self::PickPlace),
            "push" => Ok(Self::Push),
            other => Err(PlanError::Settings(format!("unknown task '{other}', expected 'pick-place' or 'push'"))),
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
    type Err = PlanError;
    /// `analytic`, `learned` (the shipped model) or `learned:PATH`.
    fn from_str(s: &str) -> Result<Self, PlanError> {
        match s {
            "analytic" => Ok(Self::Analytic),
            "learned" => Ok(Self::Learned(None)),
            _ => match s.strip_prefix("learned:") {
                Some(path) if !path.is_empty() => Ok(Self::Learned(Some(PathBuf::from(path)))),
                _ => Err(PlanError::Settings(format!(
                    "unknown dynamics '{s}', expected analytic, learned or learned:PATH"
                ))),
            },
        }
    }
}
