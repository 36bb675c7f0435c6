//! The errors of the kernel contracts: [`FieldError`], what a field query or any backend call
//! can fail with, and [`GpuError`], what the GPU backend's device can fail with.

use glam::Vec3;

use super::fps::FpsError;
use super::goal_match::GoalMatchError;
use super::grasp::GraspError;
use super::pile::PileError;
use super::rollout::RolloutError;
use super::track::TrackProblemError;
use super::AdapterPreference;

/// Why a query or a backend call could not be answered.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FieldError {
    /// A query before any frame was uploaded.
    #[error("no frame uploaded: call upload first")]
    NoFrame,
    /// An output the frame cannot give.
    #[error("output '{0}' is unavailable: {1}")]
    Unavailable(&'static str, &'static str),
    /// A batch of rollouts with no problem prepared under its key.
    #[error("no rollout problem prepared: call prepare_rollouts first")]
    NoRollouts,
    /// Descriptors were needed but the frame has none.
    #[error("the frame has no descriptor maps")]
    NoFeatures,
    /// A bad grid description.
    #[error("bad grid: {0}")]
    BadGrid(String),
    /// A bad projection.
    #[error("bad projection: {0}")]
    BadProjection(String),
    /// Vision-transformer weights or a batch that do not agree with the model's shape.
    #[error("vision transformer: {0}")]
    BadVit(String),
    /// A vision-transformer batch with no model prepared under its key.
    #[error("no vision transformer prepared under this key")]
    NoVit,
    /// A caller's output slice of the wrong length.
    #[error("output '{name}' has {len} values, the query needs {expected}")]
    OutputSize {
        /// The output.
        name: &'static str,
        /// Its length.
        len: usize,
        /// The length needed.
        expected: usize,
    },
    /// Similarity references that are not `K × C` finite numbers with `1 ≤ K ≤ MAX_REFERENCES`.
    #[error("similarity references: {0}")]
    BadReferences(String),
    /// A bad query point.
    #[error("query point {index} is {point}: points must be finite")]
    BadPoint {
        /// Its index.
        index: usize,
        /// Its value.
        point: Vec3,
    },
    /// A fusion parameter out of range.
    #[error("bad parameter {name} = {value}: it {requirement}")]
    BadParameter {
        /// The parameter.
        name: &'static str,
        /// Its value.
        value: f32,
        /// What it must be.
        requirement: &'static str,
    },
    /// The outputs would not fit in memory.
    #[error("{points} points with the requested outputs need {bytes} bytes, more than the {limit} bytes allowed (FieldParams::max_output_bytes); ask for fewer outputs or a coarser grid, or project the descriptors")]
    OutputTooLarge {
        /// Query points.
        points: usize,
        /// Bytes the outputs need.
        bytes: u64,
        /// The limit.
        limit: u64,
    },
    /// A tracking problem the kernel rejects.
    #[error(transparent)]
    Track(#[from] TrackProblemError),
    /// A goal-matching problem the kernel rejects.
    #[error(transparent)]
    GoalMatch(#[from] GoalMatchError),
    /// A rollout problem or batch the kernel rejects.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// A grasp problem the kernel rejects.
    #[error(transparent)]
    Grasp(#[from] GraspError),
    /// A sampling problem the kernel rejects.
    #[error(transparent)]
    Fps(#[from] FpsError),
    /// A pile rollout problem or batch the kernel rejects.
    #[error(transparent)]
    Pile(#[from] PileError),
    /// The GPU backend failed.
    #[error(transparent)]
    Gpu(#[from] GpuError),
    /// The engine cannot be used any more (a call panicked while holding it).
    #[error("the engine is unusable: {0}; make a new one")]
    Unusable(String),
}

/// Why the GPU backend failed.
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum GpuError {
    /// No adapter matched the preference.
    #[error("no {preference:?} GPU adapter found; adapters present: {}", if found.is_empty() { "none (install a Vulkan driver, e.g. Debian's mesa-vulkan-drivers for the software adapter)".to_string() } else { found.join("; ") })]
    NoAdapter {
        /// What was asked for.
        preference: AdapterPreference,
        /// Every adapter found.
        found: Vec<String>,
    },
    /// An unknown `D3F_ADAPTER` value.
    #[error("D3F_ADAPTER = '{0}': expected hardware, software or any")]
    BadPreference(String),
    /// The device was lost (destroyed, a driver reset, a removed GPU): every later call on this
    /// backend gives this error; a new engine opens a new device.
    #[error("the GPU device on {adapter} was lost ({reason}); this engine cannot be used any more: create a new one")]
    DeviceLost {
        /// The adapter.
        adapter: String,
        /// What the driver said.
        reason: String,
    },
    /// The adapter refused a device.
    #[error("could not open a device on {adapter}: {message}")]
    Device {
        /// The adapter.
        adapter: String,
        /// The driver's message.
        message: String,
    },
    /// A shader or pipeline was rejected, or an entry point does not exist.
    #[error("shader {shader} rejected by the device: {message}")]
    Shader {
        /// File stem.
        shader: &'static str,
        /// The message.
        message: String,
    },
    /// A single view's map does not fit one storage binding.
    #[error("view {view}'s {what} needs {bytes} bytes, more than the adapter's largest storage binding ({limit} bytes); project the descriptors to fewer channels or store them as float16")]
    MapTooLarge {
        /// View index.
        view: usize,
        /// Which map.
        what: &'static str,
        /// Bytes needed.
        bytes: u64,
        /// The binding limit.
        limit: u64,
    },
    /// An upload would take the engine's device memory past its budget
    /// (`GpuOptions::memory_budget`): the new frame's buffers are freed. The field's previous
    /// frame was released before the upload began, so the field holds no frame afterwards; the
    /// engine and its other fields go on.
    #[error("the frame needs {bytes} bytes of device memory; with the engine's {live} bytes of other frames and scratch buffers that is over its budget of {budget} bytes (GpuOptions::memory_budget)")]
    OverBudget {
        /// The frame's bytes.
        bytes: u64,
        /// The engine's other frames and scratch buffers.
        live: u64,
        /// The budget.
        budget: u64,
    },
    /// A buffer other than one view's map does not fit one storage binding.
    #[error("the {what} need {bytes} bytes, more than the adapter's largest storage binding ({limit} bytes)")]
    BufferTooLarge {
        /// Which buffer.
        what: &'static str,
        /// Bytes needed.
        bytes: u64,
        /// The binding limit.
        limit: u64,
    },
    /// A caller's buffer handed to a device-resident query does not suit it (usage, size,
    /// alignment).
    #[error("the caller's {what} buffer: {message}")]
    CallerBuffer {
        /// Which buffer (points, dist, valid, features, instance, color).
        what: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// Work this backend cannot do with the uploaded data.
    #[error("{what} on the GPU: {message}")]
    Unsupported {
        /// What was asked.
        what: &'static str,
        /// Why not.
        message: String,
    },
    /// A device operation failed (out of memory, validation, lost device, mapping).
    #[error("GPU operation failed while {during}: {message}")]
    Operation {
        /// What was being done.
        during: &'static str,
        /// The error.
        message: String,
    },
}

/// A name that is not one of those a setting takes (a backend, a colour mode, an image source).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} '{value}' (expected {expected})")]
pub struct ParseError {
    /// What was being named ("backend", "colour mode", "D3F_BACKEND", …).
    pub what: &'static str,
    /// The name given.
    pub value: String,
    /// The names it takes, as a phrase ("auto, gpu or cpu").
    pub expected: &'static str,
}

impl ParseError {
    /// Its [`ErrorKind`]: always the caller's input.
    pub fn kind(&self) -> ErrorKind {
        ErrorKind::Input
    }
}

/// What kind of failure an error is, for callers that branch on it rather than on its text
/// (Python raises a `d3fields.Error` subclass per kind). Every error type of the crate has a
/// `kind()`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ErrorKind {
    /// The caller's input: arguments, arrays, files, parameters, options that do not go
    /// together. Mend the input and call again.
    Input,
    /// A request this backend or adapter cannot serve (the message says what would).
    Unsupported,
    /// The GPU device was lost: the engine cannot be used any more; a new one opens a new
    /// device.
    DeviceLost,
    /// Over a memory budget (the engine's device budget, or the field's output limit): nothing
    /// was kept of the call (a field whose upload failed holds no frame), and the engine goes on.
    OverBudget,
    /// The device or the engine failed otherwise: no adapter, a device refused, a shader
    /// rejected, a failed device operation, an engine left unusable by a panic.
    Device,
}

impl GpuError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::BadPreference(_) | Self::CallerBuffer { .. } => ErrorKind::Input,
            Self::MapTooLarge { .. } | Self::BufferTooLarge { .. } | Self::Unsupported { .. } => ErrorKind::Unsupported,
            Self::DeviceLost { .. } => ErrorKind::DeviceLost,
            Self::OverBudget { .. } => ErrorKind::OverBudget,
            Self::NoAdapter { .. } | Self::Device { .. } | Self::Shader { .. } | Self::Operation { .. } => {
                ErrorKind::Device
            }
        }
    }
}

impl FieldError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Gpu(e) => e.kind(),
            Self::OutputTooLarge { .. } => ErrorKind::OverBudget,
            Self::Unusable(_) => ErrorKind::Device,
            Self::NoFrame
            | Self::Unavailable(..)
            | Self::NoRollouts
            | Self::NoFeatures
            | Self::BadGrid(_)
            | Self::BadProjection(_)
            | Self::BadVit(_)
            | Self::NoVit
            | Self::OutputSize { .. }
            | Self::BadReferences(_)
            | Self::BadPoint { .. }
            | Self::BadParameter { .. }
            | Self::Track(_)
            | Self::GoalMatch(_)
            | Self::Rollout(_)
            | Self::Grasp(_)
            | Self::Fps(_)
            | Self::Pile(_) => ErrorKind::Input,
        }
    }
}
