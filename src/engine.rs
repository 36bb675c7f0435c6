//! The engine: a backend (the CPU pool, or a GPU device with its pipelines and scratch memory)
//! shared by every field made on it, and the kernels that need no frame: goal matching,
//! rollouts (a prepared problem is a [`Rollouts`] handle), farthest point sampling.
//!
//! An [`Engine`] is a cheap handle (clone it freely); calls from several threads on one engine
//! are serialised (one device queue, one CPU pool), separate engines run in parallel. A call
//! that panicked inside the backend leaves the engine unusable ([`FieldError::Unusable`]); a new
//! one can be made.
//!
//! **May import:** `kernel`, `cpu`, `gpu`, `frame`. Capabilities reach a backend only through
//! this façade and `field`.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use glam::Vec3;

use crate::cpu::CpuBackend;
use crate::gpu::GpuBackend;
pub(crate) use crate::gpu::{DeviceLayout, DeviceQuery};
pub use crate::kernel::fps::FpsError;
use crate::kernel::pile::PileProblem;
use crate::kernel::rollout::check_actions;
pub use crate::kernel::vit::{VitBatch, VitBlock, VitPrecision, VitShape, VitTimings, VitWeights};
pub use crate::kernel::DeviceObjects;
use crate::kernel::{
    AdapterPreference, Backend, BackendChoice, BackendKind, FieldError, FpsProblem, FrameKey, GoalMatch,
    GoalMatchProblem, RolloutKey, RolloutModel, RolloutProblem, RolloutTimings, VitKey,
};

struct Inner {
    backend: Mutex<Box<dyn Backend>>,
    describe: String,
    kind: BackendKind,
    note: Option<String>,
    next_key: AtomicU64,
}

/// A backend and the frame-free kernels; fields are made on it (`Field::new`).
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine").field("backend", &self.inner.describe).finish()
    }
}

impl Engine {
    /// An engine on the chosen backend. With [`BackendChoice::Auto`] a missing hardware GPU is
    /// not an error: the CPU backend is used and [`Engine::note`] says why. An unknown
    /// `D3F_ADAPTER` value is an error for [`BackendChoice::Gpu`].
    pub fn new(choice: BackendChoice) -> Result<Self, FieldError> {
        let (backend, note): (Box<dyn Backend>, Option<String>) = match choice {
            BackendChoice::Cpu => (Box::new(CpuBackend::new()), None),
            BackendChoice::Gpu => (Box::new(GpuBackend::new(AdapterPreference::from_env()?)?), None),
            BackendChoice::Auto => match GpuBackend::new(AdapterPreference::Hardware) {
                Ok(gpu) => (Box::new(gpu), None),
                Err(e) => (Box::new(CpuBackend::new()), Some(format!("no hardware GPU ({e}); using the CPU backend"))),
            },
        };
        Ok(Self::build(backend, note))
    }

    /// An engine on the CPU reference backend.
    pub fn cpu() -> Self {
        Self::build(Box::new(CpuBackend::new()), None)
    }

    /// An engine on a configured GPU backend (its options or adapter chosen by the caller).
    pub fn from_gpu(gpu: GpuBackend) -> Self {
        Self::build(Box::new(gpu), None)
    }

    /// An engine on any backend: the parity tests' configured CPU backends and probes.
    #[cfg(feature = "internals")]
    pub fn with_backend(backend: Box<dyn Backend>) -> Self {
        Self::build(backend, None)
    }

    /// An engine on the caller's wgpu device and queue (see [`GpuBackend::from_device`]: the
    /// limits it needs, the ordering contract). `wgpu` is re-exported as `d3fields::wgpu`.
    pub fn from_wgpu(adapter: &wgpu::Adapter, device: wgpu::Device, queue: wgpu::Queue) -> Result<Self, FieldError> {
        Ok(Self::build(Box::new(GpuBackend::from_device(adapter, device, queue)?), None))
    }

    fn build(backend: Box<dyn Backend>, note: Option<String>) -> Self {
        let (describe, kind) = (backend.describe(), backend.kind());
        let inner = Inner { backend: Mutex::new(backend), describe, kind, note, next_key: AtomicU64::new(1) };
        Self { inner: Arc::new(inner) }
    }

    /// Why the backend is not the one asked for, if it is not.
    pub fn note(&self) -> Option<&str> {
        self.inner.note.as_deref()
    }

    /// `Ok` while the engine can work; once its GPU device is lost, the typed error
    /// ([`crate::kernel::GpuError::DeviceLost`]) every call now gives: make a new engine.
    pub fn health(&self) -> Result<(), FieldError> {
        self.backend().map(drop)
    }

    /// Loses the GPU device on purpose, as a driver reset or a removed GPU would (fault
    /// injection for tests, or giving the GPU back before the engine is dropped). Every later
    /// call gives [`crate::kernel::GpuError::DeviceLost`]. Nothing on the CPU backend.
    pub fn destroy_device(&self) -> Result<(), FieldError> {
        self.backend()?.destroy_device();
        Ok(())
    }

    /// Live GPU device objects (buffers, their bytes, bind groups, pipelines); `None` on the CPU
    /// backend. Flat over a long run means nothing leaks.
    pub fn device_objects(&self) -> Result<Option<crate::kernel::DeviceObjects>, FieldError> {
        Ok(self.backend()?.device_objects())
    }

    /// The backend and adapter, one line.
    pub fn describe(&self) -> &str {
        &self.inner.describe
    }

    /// Which backend it runs on.
    pub fn kind(&self) -> BackendKind {
        self.inner.kind
    }

    /// Whether the backend is the GPU one (on any adapter).
    pub fn is_gpu(&self) -> bool {
        self.kind() != BackendKind::Cpu
    }

    /// The backend, locked for one call; an error instead when it can no longer work (a lost
    /// device), so every call through the engine meets the fault before doing anything.
    pub(crate) fn backend(&self) -> Result<MutexGuard<'_, Box<dyn Backend>>, FieldError> {
        let backend =
            self.inner.backend.lock().map_err(|_| FieldError::Unusable("a call on this engine panicked".into()))?;
        backend.health()?;
        Ok(backend)
    }

    /// A device-resident query of the frame under `key` (GPU backend only; see
    /// [`crate::gpu::resident`]).
    pub(crate) fn query_resident(
        &self,
        key: FrameKey,
        query: &DeviceQuery<'_>,
        params: &crate::kernel::FieldParams,
    ) -> Result<wgpu::SubmissionIndex, FieldError> {
        let mut backend = self.backend()?;
        let Some(gpu) = backend.as_any_mut().downcast_mut::<GpuBackend>() else {
            return Err(FieldError::Gpu(crate::kernel::GpuError::Unsupported {
                what: "a device-resident query",
                message: format!("the engine runs on {}, not a GPU", self.describe()),
            }));
        };
        gpu.query_resident(key, query, params)
    }

    /// A fresh frame key.
    pub(crate) fn frame_key(&self) -> FrameKey {
        FrameKey(self.inner.next_key.fetch_add(1, Ordering::Relaxed))
    }

    /// Frees a frame (from a field's drop: a poisoned engine has nothing left to free).
    pub(crate) fn release(&self, key: FrameKey) {
        if let Ok(mut b) = self.inner.backend.lock() {
            b.release(key);
        }
    }

    /// Goal correspondences (SPEC §5): each keypoint descriptor's best match per goal instance,
    /// `matches[k * groups + g]`, on the backend in one batch.
    pub fn goal_match(&self, problem: &GoalMatchProblem<'_>) -> Result<Vec<GoalMatch>, FieldError> {
        problem.check()?;
        if problem.queries.is_empty() || problem.groups == 0 {
            return Ok(Vec::new());
        }
        self.backend()?.goal_match(problem)
    }

    /// Checks `problem` and keeps it on the backend for the batches of [`Rollouts::costs`]:
    /// an MPC solve prepares once and costs a batch per iteration.
    pub fn prepare_rollouts(&self, problem: &RolloutProblem<'_>) -> Result<Rollouts, FieldError> {
        problem.check()?;
        let key = RolloutKey(self.inner.next_key.fetch_add(1, Ordering::Relaxed));
        self.backend()?.prepare_rollouts(key, problem)?;
        Ok(Rollouts { engine: self.clone(), key, model: problem.model, horizon: problem.horizon })
    }

    /// Rolls out and costs one batch of MPC action sequences (`samples × horizon × action_dim`
    /// numbers): [`Self::prepare_rollouts`] then [`Rollouts::costs`].
    pub fn rollout(
        &self,
        problem: &RolloutProblem<'_>,
        actions: &[f32],
    ) -> Result<(Vec<f32>, RolloutTimings), FieldError> {
        self.prepare_rollouts(problem)?.costs(actions)
    }

    /// Rolls out and costs a batch of push sequences on a pile (`kernel::pile`: the sweep rule,
    /// the Chamfer cost against the goal particles): `actions` holds `samples × horizon × 4`
    /// numbers, one cost per sample comes back.
    pub fn pile_costs(&self, problem: &PileProblem<'_>, actions: &[f32]) -> Result<Vec<f32>, FieldError> {
        problem.check()?;
        let samples = problem.samples(actions)?;
        if samples == 0 {
            return Ok(Vec::new());
        }
        self.backend()?.pile_costs(problem, actions, samples)
    }

    /// A whole MPC solve of push sequences on a pile (`kernel::mpc` over `kernel::pile`): on a
    /// hardware GPU every iteration's sampling, rollouts, costs and update in one submission;
    /// elsewhere the host loop, one batch of [`Self::pile_costs`] per iteration.
    pub fn solve_pile(
        &self,
        problem: &PileProblem<'_>,
        mpc: &crate::kernel::mpc::MpcProblem<'_>,
    ) -> Result<crate::kernel::mpc::MpcSolution, FieldError> {
        problem.check()?;
        mpc.check()?;
        if mpc.horizon != problem.horizon || mpc.action_dim() != 4 {
            return Err(FieldError::Rollout(crate::kernel::rollout::RolloutError::Solve(format!(
                "a solve of {} steps × {} numbers on a pile of {}-push sequences (4 numbers each)",
                mpc.horizon,
                mpc.action_dim(),
                problem.horizon
            ))));
        }
        self.backend()?.solve_pile(problem, mpc)
    }

    /// Farthest point sampling (SPEC §4) of `k` of `points` from index `start` on the backend:
    /// the picked indices in order (`k` clamped to the point count).
    pub fn farthest_point_sampling(&self, points: &[Vec3], k: usize, start: usize) -> Result<Vec<usize>, FieldError> {
        let problem = FpsProblem { points, k, start };
        problem.check()?;
        if problem.picks() == 0 {
            return Ok(Vec::new());
        }
        self.backend()?.farthest_point_sampling(&problem)
    }
}

/// A vision transformer prepared on an engine's backend (`kernel::vit`): its weights packed
/// (CPU) or uploaded (GPU) once, kept until the handle is dropped; each batch brings only its
/// views. `dinov2` builds on it.
#[derive(Debug)]
pub struct Vit {
    engine: Engine,
    key: VitKey,
    shape: VitShape,
}

impl Engine {
    /// Checks `weights` and keeps them on the backend (float32) for the batches that follow.
    pub fn prepare_vit(&self, weights: &VitWeights) -> Result<Vit, FieldError> {
        self.prepare_vit_with(weights, VitPrecision::F32)
    }

    /// [`Self::prepare_vit`] at a precision (float16 matrices halve the weights' memory).
    pub fn prepare_vit_with(&self, weights: &VitWeights, precision: VitPrecision) -> Result<Vit, FieldError> {
        weights.check()?;
        let key = VitKey(self.inner.next_key.fetch_add(1, Ordering::Relaxed));
        self.backend()?.prepare_vit(key, weights, precision)?;
        Ok(Vit { engine: self.clone(), key, shape: weights.shape })
    }
}

impl Vit {
    /// The engine it runs on.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// The model's shape.
    pub fn shape(&self) -> &VitShape {
        &self.shape
    }

    /// The patch tokens after the final norm of each view of `batch` (`patches × C` each), on
    /// the host.
    pub fn tokens(&self, batch: &VitBatch) -> Result<(Vec<Vec<f32>>, VitTimings), FieldError> {
        batch.check(&self.shape)?;
        self.engine.backend()?.vit_tokens(self.key, batch)
    }

    /// `Ok` when the model was prepared on `engine` (or a clone of it).
    pub(crate) fn check_engine(&self, engine: &Engine) -> Result<(), FieldError> {
        if !Arc::ptr_eq(&self.engine.inner, &engine.inner) {
            return Err(FieldError::BadVit("the model was prepared on another engine".into()));
        }
        Ok(())
    }

    /// Checks batches for a frame of `views` views (each view in one batch): the key to run
    /// them under (`Field::upload_vit`).
    pub(crate) fn checked(&self, batches: &[(Vec<usize>, VitBatch)], views: usize) -> Result<VitKey, FieldError> {
        let mut seen = vec![false; views];
        for (vs, b) in batches {
            b.check(&self.shape)?;
            if vs.len() != b.views {
                return Err(FieldError::BadVit(format!("a batch of {} views names {}", b.views, vs.len())));
            }
            for &v in vs {
                if v >= views || std::mem::replace(&mut seen[v], true) {
                    return Err(FieldError::BadVit(format!("view {v} is out of range or in two batches")));
                }
            }
        }
        if let Some(v) = seen.iter().position(|s| !s) {
            return Err(FieldError::BadVit(format!("no batch holds view {v}")));
        }
        Ok(self.key)
    }
}

impl Drop for Vit {
    fn drop(&mut self) {
        if let Ok(mut b) = self.engine.inner.backend.lock() {
            b.release_vit(self.key);
        }
    }
}

/// A rollout problem prepared on an engine's backend: its keypoints, goal pixels and weights
/// stay there until the handle is dropped; each batch uploads only its actions.
#[derive(Debug)]
pub struct Rollouts {
    engine: Engine,
    key: RolloutKey,
    model: RolloutModel,
    horizon: usize,
}

impl Rollouts {
    /// The model.
    pub fn model(&self) -> RolloutModel {
        self.model
    }

    /// Steps per sequence.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Costs a batch (`samples × horizon × action_dim` numbers): one cost per sample and where
    /// the backend's time went.
    pub fn costs(&self, actions: &[f32]) -> Result<(Vec<f32>, RolloutTimings), FieldError> {
        let samples = check_actions(self.model, self.horizon, actions)?;
        if samples == 0 {
            return Ok((Vec::new(), RolloutTimings::default()));
        }
        self.engine.backend()?.rollout(self.key, actions, samples)
    }

    /// A whole MPC solve over this problem on the backend (`kernel::mpc`): on the GPU every
    /// iteration's sampling, rollouts, costs and update in one submission.
    pub fn solve(
        &self,
        problem: &crate::kernel::mpc::MpcProblem<'_>,
    ) -> Result<crate::kernel::mpc::MpcSolution, FieldError> {
        problem.check()?;
        if problem.horizon != self.horizon || problem.action_dim() != self.model.action_dim() {
            return Err(FieldError::Rollout(crate::kernel::rollout::RolloutError::Solve(format!(
                "a solve of {} steps × {} numbers on rollouts prepared for {} × {}",
                problem.horizon,
                problem.action_dim(),
                self.horizon,
                self.model.action_dim()
            ))));
        }
        self.engine.backend()?.solve_mpc(self.key, problem)
    }
}

impl Drop for Rollouts {
    fn drop(&mut self) {
        if let Ok(mut b) = self.engine.inner.backend.lock() {
            b.release_rollouts(self.key);
        }
    }
}

/// What `d3fields info` prints: the adapters found and what the GPU backend would open.
#[derive(Debug, Clone)]
pub struct DeviceReport {
    /// Every adapter found, described.
    pub adapters: Vec<String>,
    /// The GPU backend under `D3F_ADAPTER`'s preference, or why there is none.
    pub gpu: Result<GpuSummary, crate::kernel::GpuError>,
}

/// The GPU backend's adapter and the limits that bound fields on it.
#[derive(Debug, Clone)]
pub struct GpuSummary {
    /// The adapter, described.
    pub adapter: String,
    /// Largest storage buffer binding, bytes.
    pub max_storage_buffer_binding_size: u64,
    /// Largest buffer, bytes.
    pub max_buffer_size: u64,
    /// Workgroups per dispatch dimension.
    pub max_compute_workgroups_per_dimension: u32,
    /// Invocations per workgroup.
    pub max_compute_invocations_per_workgroup: u32,
    /// Whether maps can be stored as float16.
    pub f16_maps: bool,
}

/// The adapters present and the GPU backend that `D3F_ADAPTER` (else any adapter) would give.
pub fn device_report() -> DeviceReport {
    let instance = crate::gpu::adapter::instance();
    let adapters = crate::gpu::adapter::enumerate(&instance)
        .iter()
        .map(|a| crate::gpu::adapter::describe(&a.get_info()))
        .collect();
    let gpu = AdapterPreference::from_env().and_then(GpuBackend::new).map(|gpu| {
        let l = gpu.limits();
        GpuSummary {
            adapter: crate::gpu::adapter::describe(gpu.adapter_info()),
            max_storage_buffer_binding_size: l.max_storage_buffer_binding_size,
            max_buffer_size: l.max_buffer_size,
            max_compute_workgroups_per_dimension: l.max_compute_workgroups_per_dimension,
            max_compute_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
            f16_maps: gpu.f16_maps(),
        }
    });
    DeviceReport { adapters, gpu }
}
