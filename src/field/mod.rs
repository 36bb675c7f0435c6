//! The field: what a query is, its parameters and outputs, and the contract both backends
//! implement (SPEC §2).
//!
//! A [`Field`] takes a frame once ([`Field::upload`]) and then answers many queries against it
//! ([`Field::query`] at arbitrary points, [`Field::query_grid`] on a voxel grid), computing and
//! reading back only the outputs the caller asks for.

pub mod grid;
pub mod projection;

use std::time::{Duration, Instant};

use glam::Vec3;

use crate::cpu::CpuBackend;
use crate::frame::Frame;
use crate::gpu::{GpuBackend, GpuError};
use crate::plan::goal::{GoalMatch, GoalMatchProblem};
use crate::plan::{RolloutProblem, RolloutTimings};
use crate::tracking::{TrackProblem, TrackSolution};
pub use grid::VoxelGrid;
pub use projection::Projection;

/// Distance reported for a point no view sees (SPEC §2, step 9).
pub const FAR: f32 = 1000.0;
/// Default truncation distance in metres.
pub const DEFAULT_MU: f32 = 0.02;
/// The `eps` of the fusion denominators.
pub const EPS: f32 = 1e-6;
/// Points per backend call when a grid is evaluated in slabs (bounds host scratch memory and
/// paces the progress callback).
pub const GRID_SLAB_POINTS: usize = 1 << 18;

/// Why a query could not be answered.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FieldError {
    /// A query before any frame was uploaded.
    #[error("no frame uploaded: call upload first")]
    NoFrame,
    /// An output the frame cannot give.
    #[error("output '{0}' is unavailable: {1}")]
    Unavailable(&'static str, &'static str),
    /// Descriptors were needed but the frame has none.
    #[error("the frame has no descriptor maps")]
    NoFeatures,
    /// A bad grid description.
    #[error("bad grid: {0}")]
    BadGrid(String),
    /// A bad projection.
    #[error("bad projection: {0}")]
    BadProjection(String),
    /// A bad query point.
    #[error("query point {index} is {point}: points must be finite")]
    BadPoint {
        /// Its index.
        index: usize,
        /// Its value.
        point: Vec3,
    },
    /// A bad parameter.
    #[error("bad parameter: {0}")]
    BadParams(String),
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
    /// The GPU backend failed.
    #[error(transparent)]
    Gpu(#[from] GpuError),
}

/// The denominator of the attribute average (SPEC §2, step 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Normalization {
    /// `Σ v_i` (the default): attributes of points well in front of a surface shrink to zero.
    #[default]
    Visible,
    /// `Σ v_i w_i`: a weighted mean.
    Weighted,
}

/// Fusion parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldParams {
    /// Truncation distance `mu` in metres.
    pub mu: f32,
    /// Distance of unseen points.
    pub far: f32,
    /// The attribute denominator.
    pub normalization: Normalization,
    /// Store descriptor maps as float16 on the GPU (halves memory and bandwidth; results within
    /// `F16_TOLERANCE` of the float32 path). Ignored by the CPU backend.
    pub store_f16: bool,
    /// Largest total size of the outputs of one query; `None` takes half the memory the OS
    /// reports available (or 4 GiB where it reports nothing).
    pub max_output_bytes: Option<u64>,
}

impl Default for FieldParams {
    fn default() -> Self {
        Self {
            mu: DEFAULT_MU,
            far: FAR,
            normalization: Normalization::Visible,
            store_f16: false,
            max_output_bytes: None,
        }
    }
}

impl FieldParams {
    fn check(&self) -> Result<(), FieldError> {
        if !(self.mu.is_finite() && self.mu > 0.0) {
            return Err(FieldError::BadParams(format!("mu = {} must be positive", self.mu)));
        }
        if !self.far.is_finite() {
            return Err(FieldError::BadParams(format!("far = {} must be finite", self.far)));
        }
        Ok(())
    }
}

/// Which outputs a query computes and reads back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Outputs {
    /// Truncated distance.
    pub dist: bool,
    /// Seen by at least one view.
    pub valid: bool,
    /// Fused descriptors.
    pub features: bool,
    /// Instance probabilities.
    pub instance: bool,
    /// RGB colour.
    pub color: bool,
}

impl Outputs {
    /// Every output.
    pub const ALL: Self = Self { dist: true, valid: true, features: true, instance: true, color: true };
    /// Distance and validity only.
    pub const GEOMETRY: Self = Self { dist: true, valid: true, features: false, instance: false, color: false };

    /// These outputs, without those the frame cannot give.
    pub fn available_in(self, info: &FrameInfo) -> Self {
        Self {
            features: self.features && info.feature_channels.is_some(),
            instance: self.instance && info.instance_channels.is_some(),
            color: self.color && info.has_color,
            ..self
        }
    }
}

/// What the uploaded frame offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameInfo {
    /// Number of views.
    pub views: usize,
    /// Descriptor channels as fused (after any projection).
    pub feature_channels: Option<usize>,
    /// Instance channels, background included.
    pub instance_channels: Option<usize>,
    /// Whether colour is available.
    pub has_color: bool,
}

impl FrameInfo {
    /// The info of a frame fused with an optional projection.
    pub fn of(frame: &Frame, projection: Option<&Projection>) -> Self {
        Self {
            views: frame.views().len(),
            feature_channels: frame.feature_channels().map(|c| projection.map_or(c, |p| p.out_channels())),
            instance_channels: frame.instance_channels(),
            has_color: frame.has_color(),
        }
    }
}

/// Where a backend writes one query's outputs: one slice per requested output, `None` for the
/// others; row-major `points × channels`.
#[derive(Debug, Default)]
pub struct OutputSlices<'a> {
    /// `points` distances.
    pub dist: Option<&'a mut [f32]>,
    /// `points` flags.
    pub valid: Option<&'a mut [bool]>,
    /// `points × feature_channels`.
    pub features: Option<&'a mut [f32]>,
    /// `points × instance_channels`.
    pub instance: Option<&'a mut [f32]>,
    /// `points × 3`.
    pub color: Option<&'a mut [f32]>,
}

impl<'a> OutputSlices<'a> {
    /// Splits off the first `points` rows, leaving the rest in `self`.
    pub fn split_rows(&mut self, points: usize, info: &FrameInfo) -> OutputSlices<'a> {
        fn cut<'a, T>(s: &mut Option<&'a mut [T]>, n: usize) -> Option<&'a mut [T]> {
            let whole = s.take()?;
            let (head, tail) = whole.split_at_mut(n.min(whole.len()));
            *s = Some(tail);
            Some(head)
        }
        OutputSlices {
            dist: cut(&mut self.dist, points),
            valid: cut(&mut self.valid, points),
            features: cut(&mut self.features, points * info.feature_channels.unwrap_or(0)),
            instance: cut(&mut self.instance, points * info.instance_channels.unwrap_or(0)),
            color: cut(&mut self.color, points * 3),
        }
    }
}

/// Time spent answering a query.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct QueryTimings {
    /// Fusing: the kernels (or the CPU loops), including the wait for the device.
    pub fuse: Duration,
    /// Copying results into host memory.
    pub readback: Duration,
}

impl std::ops::AddAssign for QueryTimings {
    fn add_assign(&mut self, o: Self) {
        self.fuse += o.fuse;
        self.readback += o.readback;
    }
}

/// The contract both backends implement.
pub trait Backend: Send {
    /// A one-line description (backend and adapter).
    fn describe(&self) -> String;
    /// Takes a frame (and an optional descriptor projection, applied on this backend).
    fn upload(
        &mut self,
        frame: &Frame,
        projection: Option<&Projection>,
        params: &FieldParams,
    ) -> Result<(), FieldError>;
    /// Fuses `points` into the given slices (sized for `points`).
    fn query(
        &mut self,
        points: &[Vec3],
        params: &FieldParams,
        out: OutputSlices<'_>,
    ) -> Result<QueryTimings, FieldError>;
    /// Runs one frame's tracking optimisation against the uploaded frame (SPEC §4; the problem
    /// has been checked against the frame).
    fn track(&mut self, problem: &TrackProblem<'_>, params: &FieldParams) -> Result<TrackSolution, FieldError>;
    /// Matches keypoint descriptors against a goal descriptor map, per goal instance (SPEC §5;
    /// the problem is checked and has keypoints). Needs no uploaded frame.
    fn goal_match(&mut self, problem: &GoalMatchProblem<'_>) -> Result<Vec<GoalMatch>, FieldError>;
    /// Keeps a (checked) rollout problem for the batches that follow: its keypoints, goal
    /// pixels and weights are uploaded once. Needs no uploaded frame.
    fn prepare_rollouts(&mut self, problem: &RolloutProblem<'_>) -> Result<(), FieldError>;
    /// Rolls out and costs a batch of `samples` action sequences against the prepared problem
    /// (SPEC §5; checked).
    fn rollout(&mut self, actions: &[f32], samples: usize) -> Result<(Vec<f32>, RolloutTimings), FieldError>;
}

/// Which backend to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendChoice {
    /// A hardware GPU when one is found, else the CPU backend (faster than a software
    /// rasteriser on the same cores).
    #[default]
    Auto,
    /// The GPU backend on a hardware GPU, else on the software adapter; an error when there is
    /// no adapter at all.
    Gpu,
    /// The CPU reference backend.
    Cpu,
}

impl std::str::FromStr for BackendChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "gpu" => Ok(Self::Gpu),
            "cpu" => Ok(Self::Cpu),
            other => Err(format!("unknown backend '{other}' (expected auto, gpu or cpu)")),
        }
    }
}

impl BackendChoice {
    /// The `D3F_BACKEND` environment variable, when set.
    pub fn from_env() -> Result<Option<Self>, String> {
        match std::env::var("D3F_BACKEND") {
            Ok(v) if !v.is_empty() => v.parse().map(Some),
            _ => Ok(None),
        }
    }
}

/// Time spent taking a frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UploadTimings {
    /// Upload (and projection) of the frame.
    pub upload: Duration,
}

/// A fused field over one frame at a time.
pub struct Field {
    backend: Box<dyn Backend>,
    params: FieldParams,
    info: Option<FrameInfo>,
    note: Option<String>,
    /// The prepared rollout problem's model and horizon (its data is on the backend).
    rollout_shape: Option<(crate::plan::dynamics::RolloutModel, usize)>,
}

impl std::fmt::Debug for Field {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Field")
            .field("backend", &self.backend.describe())
            .field("params", &self.params)
            .field("info", &self.info)
            .finish()
    }
}

impl Field {
    /// A field on the chosen backend. With [`BackendChoice::Auto`] a missing hardware GPU is not
    /// an error: the CPU backend is used and [`Field::note`] says why.
    pub fn new(choice: BackendChoice, params: FieldParams) -> Result<Self, FieldError> {
        params.check()?;
        let (backend, note): (Box<dyn Backend>, Option<String>) = match choice {
            BackendChoice::Cpu => (Box::new(CpuBackend::new()), None),
            BackendChoice::Gpu => {
                (Box::new(GpuBackend::new(crate::gpu::AdapterPreference::from_env_or_default())?), None)
            }
            BackendChoice::Auto => match GpuBackend::new(crate::gpu::AdapterPreference::Hardware) {
                Ok(gpu) => (Box::new(gpu), None),
                Err(e) => (Box::new(CpuBackend::new()), Some(format!("no hardware GPU ({e}); using the CPU backend"))),
            },
        };
        Ok(Self { backend, params, info: None, note, rollout_shape: None })
    }

    /// A field on a given backend.
    pub fn with_backend(backend: Box<dyn Backend>, params: FieldParams) -> Result<Self, FieldError> {
        params.check()?;
        Ok(Self { backend, params, info: None, note: None, rollout_shape: None })
    }

    /// Why the backend is not the one asked for, if it is not.
    pub fn note(&self) -> Option<&str> {
        self.note.as_deref()
    }

    /// The backend and adapter.
    pub fn describe(&self) -> String {
        self.backend.describe()
    }

    /// The parameters.
    pub fn params(&self) -> &FieldParams {
        &self.params
    }

    /// Changes the parameters; `store_f16` takes effect at the next upload.
    pub fn set_params(&mut self, params: FieldParams) -> Result<(), FieldError> {
        params.check()?;
        self.params = params;
        Ok(())
    }

    /// What the uploaded frame offers.
    pub fn info(&self) -> Option<&FrameInfo> {
        self.info.as_ref()
    }

    /// Takes a frame, replacing the previous one.
    pub fn upload(&mut self, frame: &Frame) -> Result<UploadTimings, FieldError> {
        self.upload_projected(frame, None)
    }

    /// Takes a frame whose descriptor maps are projected by `projection` (C → k) before fusion.
    pub fn upload_projected(
        &mut self,
        frame: &Frame,
        projection: Option<&Projection>,
    ) -> Result<UploadTimings, FieldError> {
        if let Some(p) = projection {
            let c = frame.feature_channels().ok_or(FieldError::NoFeatures)?;
            if p.in_channels() != c {
                return Err(FieldError::BadProjection(format!(
                    "projection takes {} channels, the frame has {c}",
                    p.in_channels()
                )));
            }
        }
        let start = Instant::now();
        self.info = None;
        self.backend.upload(frame, projection, &self.params)?;
        self.info = Some(FrameInfo::of(frame, projection));
        Ok(UploadTimings { upload: start.elapsed() })
    }

    /// Fuses the field at `points`.
    pub fn query(&mut self, points: &[Vec3], want: Outputs) -> Result<FieldOutput, FieldError> {
        if let Some(index) = points.iter().position(|p| !p.is_finite()) {
            return Err(FieldError::BadPoint { index, point: points[index] });
        }
        let mut output = FieldOutput::default();
        self.query_into(points, want, &mut output)?;
        Ok(output)
    }

    /// Fuses the field at `points` into `output`, reusing its buffers: a caller that queries
    /// every frame allocates (and page-faults) its outputs once.
    pub fn query_into(&mut self, points: &[Vec3], want: Outputs, output: &mut FieldOutput) -> Result<(), FieldError> {
        if let Some(index) = points.iter().position(|p| !p.is_finite()) {
            return Err(FieldError::BadPoint { index, point: points[index] });
        }
        let info = self.checked(want, points.len())?;
        output.reshape(points.len(), want, &info);
        output.timings = self.backend.query(points, &self.params, output.slices())?;
        Ok(())
    }

    /// Runs one frame's keypoint tracking optimisation (SPEC §4) against the uploaded frame:
    /// all iterations for all instances, on the backend.
    pub fn track(&mut self, problem: &TrackProblem<'_>) -> Result<TrackSolution, FieldError> {
        let info = self.info.ok_or(FieldError::NoFrame)?;
        crate::tracking::check_problem(problem, info.feature_channels, info.views)?;
        if problem.points.is_empty() {
            return Ok(TrackSolution::default());
        }
        self.backend.track(problem, &self.params)
    }

    /// Goal correspondences (SPEC §5): each keypoint descriptor's best match per goal instance,
    /// `matches[k * groups + g]`, on the backend in one batch.
    pub fn goal_match(&mut self, problem: &GoalMatchProblem<'_>) -> Result<Vec<GoalMatch>, FieldError> {
        problem.check()?;
        if problem.queries.is_empty() || problem.groups == 0 {
            return Ok(Vec::new());
        }
        self.backend.goal_match(problem)
    }

    /// Rolls out and costs a batch of MPC action sequences (`samples × horizon × action_dim`
    /// numbers) on the backend: one cost per sample and where the time went.
    /// [`Self::prepare_rollouts`] then [`Self::rollout_prepared`].
    pub fn rollout(
        &mut self,
        problem: &RolloutProblem<'_>,
        actions: &[f32],
    ) -> Result<(Vec<f32>, RolloutTimings), FieldError> {
        self.prepare_rollouts(problem)?;
        self.rollout_prepared(actions)
    }

    /// Checks `problem` and keeps it on the backend for the batches of
    /// [`Self::rollout_prepared`] (an MPC solve prepares once and costs a batch per iteration).
    pub fn prepare_rollouts(&mut self, problem: &RolloutProblem<'_>) -> Result<(), FieldError> {
        self.rollout_shape = None;
        problem.check()?;
        self.backend.prepare_rollouts(problem)?;
        self.rollout_shape = Some((problem.model, problem.horizon));
        Ok(())
    }

    /// Costs a batch against the prepared problem.
    pub fn rollout_prepared(&mut self, actions: &[f32]) -> Result<(Vec<f32>, RolloutTimings), FieldError> {
        let (model, horizon) = self
            .rollout_shape
            .ok_or_else(|| FieldError::BadParams("no rollout problem prepared: call prepare_rollouts first".into()))?;
        let samples = RolloutProblem::check_actions_for(model, horizon, actions)?;
        if samples == 0 {
            return Ok((Vec::new(), RolloutTimings::default()));
        }
        self.backend.rollout(actions, samples)
    }

    /// Fuses the field at the cell centres of `grid`, in slabs of `GRID_SLAB_POINTS`, calling
    /// `progress(done, total)` after each.
    pub fn query_grid(
        &mut self,
        grid: &VoxelGrid,
        want: Outputs,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<FieldOutput, FieldError> {
        let total = grid.len();
        let info = self.checked(want, total)?;
        let mut output = FieldOutput::allocate(total, want, &info);
        let mut timings = QueryTimings::default();
        {
            let mut rest = output.slices();
            let mut done = 0;
            while done < total {
                let n = GRID_SLAB_POINTS.min(total - done);
                let points = grid.points(done..done + n);
                timings += self.backend.query(&points, &self.params, rest.split_rows(n, &info))?;
                done += n;
                progress(done, total);
            }
        }
        output.timings = timings;
        Ok(output)
    }

    fn checked(&self, want: Outputs, points: usize) -> Result<FrameInfo, FieldError> {
        let info = self.info.ok_or(FieldError::NoFrame)?;
        if want.features && info.feature_channels.is_none() {
            return Err(FieldError::Unavailable("features", "the frame has no descriptor maps"));
        }
        if want.instance && info.instance_channels.is_none() {
            return Err(FieldError::Unavailable("instance", "the frame has no instance masks"));
        }
        if want.color && !info.has_color {
            return Err(FieldError::Unavailable("color", "the frame has no colour images"));
        }
        let per_point = 4 * want.dist as u64
            + want.valid as u64
            + 4 * (want.features as u64 * info.feature_channels.unwrap_or(0) as u64
                + want.instance as u64 * info.instance_channels.unwrap_or(0) as u64
                + want.color as u64 * 3);
        let bytes = per_point * points as u64;
        let limit = self.params.max_output_bytes.unwrap_or_else(default_output_limit);
        if bytes > limit {
            return Err(FieldError::OutputTooLarge { points, bytes, limit });
        }
        Ok(info)
    }
}

/// Half the memory the OS reports available, or 4 GiB where it reports nothing.
fn default_output_limit() -> u64 {
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
        let line = s.lines().find(|l| l.starts_with("MemAvailable:"))?;
        line.split_whitespace().nth(1)?.parse::<u64>().ok()
    });
    available.map_or(4 << 30, |kib| kib * 1024 / 2)
}

/// The outputs of one query, row-major `len × channels`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FieldOutput {
    /// Number of query points.
    pub len: usize,
    /// Truncated distance, `FAR` where unseen.
    pub dist: Option<Vec<f32>>,
    /// Seen by at least one view.
    pub valid: Option<Vec<bool>>,
    /// Fused descriptors, `len × feature_channels`.
    pub features: Option<Vec<f32>>,
    /// Descriptor width.
    pub feature_channels: usize,
    /// Instance probabilities (channel 0 background), `len × instance_channels`; rows are not
    /// renormalised.
    pub instance: Option<Vec<f32>>,
    /// Instance channels.
    pub instance_channels: usize,
    /// RGB in [0, 1], `len × 3`.
    pub color: Option<Vec<f32>>,
    /// Time spent.
    pub timings: QueryTimings,
}

impl FieldOutput {
    fn allocate(len: usize, want: Outputs, info: &FrameInfo) -> Self {
        let mut out = Self::default();
        out.reshape(len, want, info);
        out
    }

    /// Sizes each output for `len` points (keeping existing capacity), dropping those not wanted.
    fn reshape(&mut self, len: usize, want: Outputs, info: &FrameInfo) {
        fn fit<T: Clone + Default>(v: &mut Option<Vec<T>>, wanted: bool, n: usize) {
            match (wanted, v.as_mut()) {
                (false, _) => *v = None,
                (true, Some(v)) => v.resize(n, T::default()),
                (true, None) => *v = Some(vec![T::default(); n]),
            }
        }
        self.len = len;
        self.feature_channels = info.feature_channels.unwrap_or(0);
        self.instance_channels = info.instance_channels.unwrap_or(0);
        fit(&mut self.dist, want.dist, len);
        fit(&mut self.valid, want.valid, len);
        fit(&mut self.features, want.features, len * self.feature_channels);
        fit(&mut self.instance, want.instance, len * self.instance_channels);
        fit(&mut self.color, want.color, len * 3);
        self.timings = QueryTimings::default();
    }

    /// Mutable slices over every output present.
    pub fn slices(&mut self) -> OutputSlices<'_> {
        OutputSlices {
            dist: self.dist.as_deref_mut(),
            valid: self.valid.as_deref_mut(),
            features: self.features.as_deref_mut(),
            instance: self.instance.as_deref_mut(),
            color: self.color.as_deref_mut(),
        }
    }

    /// Per point, the most probable instance and its probability normalised by the row sum
    /// (0 with probability 0 where the row is all zero).
    pub fn instance_argmax(&self) -> Option<Vec<(usize, f32)>> {
        let m = self.instance_channels;
        let probs = self.instance.as_ref()?;
        Some(
            probs
                .chunks_exact(m.max(1))
                .map(|row| {
                    let sum: f32 = row.iter().sum();
                    let (best, p) =
                        row.iter().enumerate().fold((0, f32::MIN), |a, (i, &p)| if p > a.1 { (i, p) } else { a });
                    if sum > 0.0 {
                        (best, p / sum)
                    } else {
                        (0, 0.0)
                    }
                })
                .collect(),
        )
    }
}
