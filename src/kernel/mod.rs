//! Kernel contracts: the bottom layer. One file per compute kernel, named after its shader
//! (`shaders/X.wgsl` ↔ `kernel/X.rs` ↔ `cpu/X.rs` ↔ `gpu/X.rs`), each holding what the kernel
//! takes and gives (problem, settings, solution), how a problem is checked, and the pure
//! per-element math both backends share (camera-to-pixel conventions, map coordinates, rigid
//! motions, pick and push steps, gyration, inverse norms); and here the [`Backend`] trait the
//! CPU and GPU backends implement.
//!
//! **May import:** `camera` and `frame` (host data) only. Backends import this layer (and host
//! data), never each other and never a capability; everything above reaches a backend through
//! the engine and field façade (`engine`, `field`).

pub(crate) mod common;
pub(crate) mod error;
pub(crate) mod fps;
pub(crate) mod fuse;
pub(crate) mod goal_match;
pub(crate) mod grasp;
pub(crate) mod mpc;
pub(crate) mod pile;
pub(crate) mod project_maps;
pub(crate) mod push_net;
pub(crate) mod rollout;
pub(crate) mod track;
pub(crate) mod vit;
pub(crate) mod weights;

use glam::Vec3;

pub(crate) use error::{ErrorKind, FieldError, GpuError, ParseError};
pub(crate) use fps::FpsProblem;
pub(crate) use fuse::{
    FieldOutput, FieldParams, FrameInfo, Normalization, OutputSlices, Outputs, QueryTimings, References, Upload, EPS,
};
pub(crate) use goal_match::{GoalMatch, GoalMatchProblem};
pub(crate) use project_maps::Projection;
pub(crate) use rollout::{RolloutModel, RolloutProblem, RolloutTimings};
pub(crate) use track::{TrackProblem, TrackSolution};

use crate::frame::Frame;
pub(crate) use vit::VitKey;

/// Which frame on a backend a call is about: a backend holds any number of uploaded frames,
/// one per field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct FrameKey(pub u64);

/// Which prepared rollout problem a batch is costed against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct RolloutKey(pub u64);

/// Live objects on a GPU device (wgpu's internal counters).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DeviceObjects {
    /// Buffers.
    pub buffers: u64,
    /// Bytes of buffer memory wgpu allocated.
    pub buffer_bytes: u64,
    /// Bind groups.
    pub bind_groups: u64,
    /// Compute pipelines.
    pub pipelines: u64,
}

/// How an uploaded frame is stored on a backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameStorage {
    /// Bytes the frame occupies (depth, maps, one-hot masks, colour).
    pub bytes: u64,
    /// Storage bindings (groups of views) the descriptor maps span; `None` without maps.
    pub descriptor_bindings: Option<usize>,
}

/// Which backend an engine runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum BackendKind {
    /// The CPU reference backend.
    Cpu,
    /// The GPU backend on a hardware adapter.
    Gpu,
    /// The GPU backend on a CPU adapter (a software rasteriser such as lavapipe): correct, but
    /// its "device" is the host's cores.
    SoftwareGpu,
}

/// The contract both backends implement. Every problem passed in has been checked by the
/// façade (its kernel file's `check`); a backend still answers a bad key with an error.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub trait Backend: Send + 'static {
    /// Which backend this is.
    fn kind(&self) -> BackendKind;
    /// The backend as `Any`, so the façade can reach the one thing only the GPU backend offers
    /// and whose types the contract cannot name (device-resident queries on wgpu buffers).
    fn as_any_mut(&mut self) -> &mut dyn std::any::Any;
    /// A one-line description (backend and adapter).
    fn describe(&self) -> String;
    /// Takes the layers of a frame that `upload` names under `key` (its descriptors projected on
    /// this backend when `upload` has a projection), replacing what `key` held.
    fn upload(
        &mut self,
        key: FrameKey,
        frame: &Frame,
        upload: &Upload<'_>,
        params: &FieldParams,
    ) -> Result<(), FieldError>;
    /// Frees the frame under `key` (nothing when there is none).
    fn release(&mut self, key: FrameKey);
    /// `Ok` while the backend can still work; the error every call now gives once it cannot (a
    /// lost GPU device).
    fn health(&self) -> Result<(), FieldError> {
        Ok(())
    }
    /// Loses the backend's device on purpose, as a driver reset or a removed GPU would (fault
    /// injection, or giving the GPU back early); nothing on a backend without one.
    fn destroy_device(&mut self) {}
    /// Live device objects (GPU backends; `None` on the CPU), to show that long runs do not
    /// leak them.
    fn device_objects(&self) -> Option<DeviceObjects> {
        None
    }
    /// How the frame under `key` is stored.
    fn storage(&self, key: FrameKey) -> Option<FrameStorage>;
    /// The descriptors at image pixels `uvs` of view `view`'s map, as the frame under `key` holds
    /// it (projected when it was uploaded projected): each the taps of [`common::pixel_taps`]
    /// summed in order, the fusion's own sampling. Reads at most four cells a pixel, so a GPU
    /// whose maps a model computed sends back only those, for all the pixels at once (the
    /// façade checks the view; a pixel outside the image samples the zero padding).
    fn pixel_descriptors(
        &mut self,
        key: FrameKey,
        view: usize,
        uvs: &[glam::Vec2],
    ) -> Result<Vec<Vec<f32>>, FieldError>;
    /// Fuses `points` against the frame under `key` into the given slices (sized for `points`).
    fn query(
        &mut self,
        key: FrameKey,
        points: &[Vec3],
        params: &FieldParams,
        out: OutputSlices<'_>,
    ) -> Result<QueryTimings, FieldError>;
    /// The fused descriptors as float16 (IEEE binary16 bits, `points × channels`): half the
    /// output memory and, on a GPU, half the device-to-host traffic. By default float32 queries
    /// slab by slab, converted (`fuse::features_f16_by_slabs`).
    fn query_features_f16(
        &mut self,
        key: FrameKey,
        points: &[Vec3],
        params: &FieldParams,
        channels: usize,
        out: &mut [u16],
    ) -> Result<QueryTimings, FieldError> {
        fuse::features_f16_by_slabs(points, channels, out, |pts, slices| self.query(key, pts, params, slices))
    }
    /// Per point the cosine similarity of the fused descriptor with each reference, written to
    /// `out` (`points × K`), without writing the descriptors anywhere.
    fn similarity(
        &mut self,
        key: FrameKey,
        points: &[Vec3],
        references: &fuse::References,
        params: &FieldParams,
        out: &mut [f32],
    ) -> Result<QueryTimings, FieldError>;
    /// Runs one frame's tracking optimisation against the frame under `key` (SPEC §4).
    fn track(
        &mut self,
        key: FrameKey,
        problem: &TrackProblem<'_>,
        params: &FieldParams,
    ) -> Result<TrackSolution, FieldError>;
    /// Matches keypoint descriptors against a goal descriptor map, per goal instance (SPEC §5;
    /// the problem has keypoints and groups). Needs no frame.
    fn goal_match(&mut self, problem: &GoalMatchProblem<'_>) -> Result<Vec<GoalMatch>, FieldError>;
    /// Keeps a rollout problem under `key` for the batches that follow: its keypoints, goal
    /// pixels and weights are uploaded once. Needs no frame.
    fn prepare_rollouts(&mut self, key: RolloutKey, problem: &RolloutProblem<'_>) -> Result<(), FieldError>;
    /// Rolls out and costs a batch of `samples` action sequences against the problem under
    /// `key` (SPEC §5): one cost per sample.
    fn rollout(
        &mut self,
        key: RolloutKey,
        actions: &[f32],
        samples: usize,
    ) -> Result<(Vec<f32>, RolloutTimings), FieldError>;
    /// A whole MPC solve (`kernel::mpc`) over the rollout problem under `key`: every iteration's
    /// sampling, rollouts, costs and update (the problem is checked and its sequences have the
    /// prepared problem's horizon and action size).
    fn solve_mpc(&mut self, key: RolloutKey, problem: &mpc::MpcProblem<'_>) -> Result<mpc::MpcSolution, FieldError>;
    /// Frees the rollout problem under `key`.
    fn release_rollouts(&mut self, key: RolloutKey);
    /// Scores grasp candidates against the frame under `key`'s fused distance (`kernel::grasp`;
    /// the problem is checked and has at least one candidate).
    fn score_grasps(
        &mut self,
        key: FrameKey,
        problem: &grasp::GraspProblem<'_>,
        params: &FieldParams,
    ) -> Result<Vec<grasp::GraspScore>, FieldError>;
    /// Farthest point sampling (SPEC §4): the picked indices in order (the problem has at least
    /// one pick).
    fn farthest_point_sampling(&mut self, problem: &FpsProblem<'_>) -> Result<Vec<usize>, FieldError>;
    /// Rolls out and costs a batch of `samples` push sequences on a pile (`kernel::pile`; the
    /// problem and batch are checked): one cost per sample.
    fn pile_costs(
        &mut self,
        problem: &pile::PileProblem<'_>,
        actions: &[f32],
        samples: usize,
    ) -> Result<Vec<f32>, FieldError>;
    /// A whole MPC solve (`kernel::mpc`) over pile rollouts (`kernel::pile`): every iteration's
    /// sampling, rollouts, Chamfer costs and update (both problems are checked, with the same
    /// horizon and pushes of 4 numbers).
    fn solve_pile(
        &mut self,
        problem: &pile::PileProblem<'_>,
        mpc: &mpc::MpcProblem<'_>,
    ) -> Result<mpc::MpcSolution, FieldError>;
    /// Keeps a vision transformer's checked weights under `key` for the batches that follow
    /// (`kernel::vit`) at `precision`: the CPU packs them for its matrix kernel, a GPU uploads
    /// them once.
    fn prepare_vit(
        &mut self,
        key: VitKey,
        weights: &vit::VitWeights,
        precision: vit::VitPrecision,
    ) -> Result<(), FieldError>;
    /// The patch tokens after the final norm of each view of a checked batch (`patches × C`
    /// each), run by the model under `key`, on the host.
    fn vit_tokens(
        &mut self,
        key: VitKey,
        batch: &vit::VitBatch,
    ) -> Result<(Vec<Vec<f32>>, vit::VitTimings), FieldError>;
    /// [`Backend::upload`] of `frame` with its descriptor maps computed by the model under
    /// `vit`: `batches` pairs each checked batch with the frame's views it holds, in order,
    /// covering every view once (any maps the frame holds are replaced). On a GPU the maps are
    /// written into the frame's device buffers and never reach the host; by default they are
    /// computed with [`Backend::vit_tokens`] and uploaded as recorded maps are.
    fn upload_vit(
        &mut self,
        key: FrameKey,
        frame: &Frame,
        upload: &Upload<'_>,
        params: &FieldParams,
        vit: VitKey,
        batches: &[(Vec<usize>, vit::VitBatch)],
    ) -> Result<(), FieldError> {
        if !upload.layers.features {
            return self.upload(key, frame, upload, params);
        }
        let frame = vit::frame_from_tokens(frame, batches, |batch| Ok(self.vit_tokens(vit, batch)?.0))?;
        self.upload(key, &frame, upload, params)
    }
    /// Frees the model under `key`.
    fn release_vit(&mut self, key: VitKey);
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
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Self, ParseError> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "gpu" => Ok(Self::Gpu),
            "cpu" => Ok(Self::Cpu),
            other => Err(ParseError { what: "backend", value: other.to_string(), expected: "auto, gpu or cpu" }),
        }
    }
}

impl BackendChoice {
    /// The `D3F_BACKEND` environment variable, when set.
    pub fn from_env() -> Result<Option<Self>, ParseError> {
        match std::env::var("D3F_BACKEND") {
            Ok(v) if !v.is_empty() => {
                v.parse().map(Some).map_err(|e: ParseError| ParseError { what: "D3F_BACKEND", ..e })
            }
            _ => Ok(None),
        }
    }
}

/// Which adapters the GPU backend accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AdapterPreference {
    /// A discrete or integrated GPU only.
    Hardware,
    /// A software (CPU) adapter only, such as Mesa's lavapipe.
    Software,
    /// A hardware GPU when present, else a software adapter.
    #[default]
    Any,
}

impl std::str::FromStr for AdapterPreference {
    type Err = GpuError;
    fn from_str(s: &str) -> Result<Self, GpuError> {
        match s.to_ascii_lowercase().as_str() {
            "hardware" | "gpu" => Ok(Self::Hardware),
            "software" | "cpu" => Ok(Self::Software),
            "any" => Ok(Self::Any),
            _ => Err(GpuError::BadPreference(s.to_string())),
        }
    }
}

impl AdapterPreference {
    /// `D3F_ADAPTER` (`hardware`, `software` or `any`), `Any` when unset or empty; an unknown
    /// value is an error.
    pub fn from_env() -> Result<Self, GpuError> {
        match std::env::var("D3F_ADAPTER") {
            Ok(v) if !v.is_empty() => v.parse(),
            _ => Ok(Self::Any),
        }
    }
}
