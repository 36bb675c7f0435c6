//! The GPU backend on wgpu: adapter choice, device and limits, the shader table, and the host
//! side of each kernel (same file names as `shaders/`).
//!
//! Pipelines, uniform buffers and per-frame buffers are created once and reused; each query
//! chunk is one recording (upload of points, dispatches, copies to staging) and one submission.
//! Work larger than the adapter's limits (storage binding size, workgroups per dimension) is
//! split into chunks of points, and descriptor maps larger than one binding into groups of
//! views whose contributions are accumulated.
//!
//! **May import:** `kernel` (the contracts it implements), `frame` and `camera`. Never `cpu`,
//! never a capability. Device internals (kernels, buffers, host mirrors) stay inside this module.

pub mod adapter;
mod chunks;
mod common;
pub(crate) mod fps;
mod frame;
mod fuse;
pub(crate) mod goal_match;
mod grasp;
mod layout;
pub(crate) mod mpc;
mod pile;
mod project_maps;
pub(crate) mod resident;
mod rollout;
mod shaders;
mod track;
mod vit;

use std::collections::BTreeMap;

use glam::Vec3;

pub(crate) use crate::kernel::{AdapterPreference, GpuError};
use adapter::ByAdapter;
pub use fps::FpsLayout;
pub use goal_match::GoalMapLayout;
pub use mpc::MpcDriver;
pub use resident::{DeviceLayout, DeviceQuery, DeviceSlice};
pub use rollout::RolloutLayout;

use crate::frame::Frame;
use crate::kernel::vit::{VitBatch, VitPrecision, VitTimings, VitWeights};
use crate::kernel::{
    Backend, FieldError, FieldParams, FpsProblem, FrameKey, FrameStorage, GoalMatch, GoalMatchProblem, OutputSlices,
    QueryTimings, RolloutKey, RolloutProblem, RolloutTimings, TrackProblem, TrackSolution, Upload, VitKey,
};
pub use common::required_limits;
use common::{GpuContext, Scratch};

/// Tuning knobs of the GPU backend; the defaults are the adapter's own limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GpuOptions {
    /// A cap on the storage binding size below the adapter's: large maps then split into view
    /// groups and queries into more chunks, as on a smaller adapter (bounds the memory one
    /// binding takes; the tests use it to exercise the split paths). Takes effect at the next
    /// upload.
    pub binding_limit: Option<u64>,
    /// A cap on the points per query chunk below what the limits allow.
    pub max_chunk_points: Option<usize>,
    /// How rollouts map onto the device (`None`: by adapter type).
    pub rollout_layout: Option<RolloutLayout>,
    /// How farthest point sampling maps onto the device (`None`: by adapter type).
    pub fps_layout: Option<FpsLayout>,
    /// How goal matching lays out the goal map (`None`: by adapter type).
    pub goal_map_layout: Option<GoalMapLayout>,
    /// Who drives MPC solves: the host (one rollout submission and readback per iteration) or
    /// the device (the whole solve in one submission); `None`: by adapter type.
    pub mpc_driver: Option<MpcDriver>,
    /// Fill the device output buffers with a NaN sentinel before every dispatch, so that an
    /// element a kernel fails to write shows up in the results (a debugging aid: it costs a
    /// write of every output).
    pub sentinel_prefill: bool,
    /// A budget for the engine's device memory (its frames' buffers, its vision transformers'
    /// weights and its scratch pool): an
    /// upload that would take it past the budget frees the new frame's buffers and returns
    /// `GpuError::OverBudget`, leaving the engine usable (the field's previous frame was
    /// released before the upload began, so that field holds no frame). For a GPU shared with
    /// a renderer or a policy network; `None`:
    /// no budget.
    pub memory_budget: Option<u64>,
}

/// The GPU backend.
#[derive(Debug)]
pub struct GpuBackend {
    ctx: GpuContext,
    fuse: fuse::FuseKernel,
    project: project_maps::ProjectKernel,
    fps: fps::FpsKernel,
    pile: pile::PileKernel,
    track: track::TrackKernel,
    goal_match: goal_match::GoalMatchKernel,
    grasp: grasp::GraspKernel,
    rollout: rollout::RolloutKernel,
    mpc: mpc::MpcKernel,
    frames: BTreeMap<FrameKey, frame::GpuFrame>,
    rollouts: BTreeMap<RolloutKey, rollout::Prepared>,
    vit: vit::VitKernel,
    vits: BTreeMap<crate::kernel::VitKey, vit::GpuVit>,
    scratch: Scratch,
    options: GpuOptions,
}

impl GpuBackend {
    /// Opens the best adapter for `preference` and builds every pipeline.
    pub fn new(preference: AdapterPreference) -> Result<Self, GpuError> {
        Self::with_context(GpuContext::new(preference)?)
    }

    /// A backend with a device of its own on `adapter` (one of [`adapter::enumerate`]'s, say, to
    /// run on every adapter a machine has).
    pub fn on_adapter(adapter: &wgpu::Adapter) -> Result<Self, GpuError> {
        Self::with_context(GpuContext::on_adapter(adapter)?)
    }

    /// A backend on the caller's device and queue (a renderer's, a policy network's), so that
    /// fields live on it and the caller's own kernels can share it. `adapter` is the one the
    /// device was opened on (its description and float16 support). The device must have been
    /// opened with at least [`required_limits`] (no optional features are needed); an error
    /// lists every limit that falls short. The engine never assumes it owns the queue: it
    /// submits its own command buffers and waits for their completion with `Device::poll`, so
    /// work the caller submitted before a call completes first (one queue, submission order).
    pub fn from_device(adapter: &wgpu::Adapter, device: wgpu::Device, queue: wgpu::Queue) -> Result<Self, GpuError> {
        Self::with_context(GpuContext::from_device(adapter, device, queue)?)
    }

    fn with_context(ctx: GpuContext) -> Result<Self, GpuError> {
        Ok(Self {
            fuse: fuse::FuseKernel::new(&ctx)?,
            project: project_maps::ProjectKernel::new(&ctx)?,
            fps: fps::FpsKernel::new(&ctx)?,
            pile: pile::PileKernel::new(&ctx)?,
            track: track::TrackKernel::new(&ctx)?,
            goal_match: goal_match::GoalMatchKernel::new(&ctx)?,
            grasp: grasp::GraspKernel::new(&ctx)?,
            rollout: rollout::RolloutKernel::new(&ctx)?,
            mpc: mpc::MpcKernel::new(&ctx)?,
            vit: vit::VitKernel::new(&ctx)?,
            vits: BTreeMap::new(),
            ctx,
            frames: BTreeMap::new(),
            rollouts: BTreeMap::new(),
            scratch: Scratch::default(),
            options: GpuOptions::default(),
        })
    }

    /// The device the engine runs on (the caller's with [`Self::from_device`]).
    pub fn device(&self) -> &wgpu::Device {
        &self.ctx.device
    }

    /// Its queue.
    pub fn queue(&self) -> &wgpu::Queue {
        &self.ctx.queue
    }

    /// The adapter's description.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.ctx.info
    }

    /// The limits the device was opened with (the adapter's own).
    pub fn limits(&self) -> &wgpu::Limits {
        &self.ctx.limits
    }

    /// Whether the device has timestamp queries (then `QueryTimings::kernel` is measured).
    pub fn timestamps(&self) -> bool {
        self.ctx.timestamp_period.is_some()
    }

    /// Whether descriptor maps can be stored as float16 (`unpack2x16float`).
    pub fn f16_maps(&self) -> bool {
        self.ctx.f16_maps
    }

    /// The tuning knobs in use.
    pub fn options(&self) -> GpuOptions {
        self.options
    }

    /// Sets the tuning knobs (the binding limit takes effect at the next upload).
    pub fn set_options(&mut self, options: GpuOptions) {
        self.options = options;
        self.ctx.binding_cap = options.binding_limit;
        self.rollout.layout = options.rollout_layout.unwrap_or(RolloutLayout::for_adapter(&self.ctx.info));
        self.fps.layout = options.fps_layout.unwrap_or(FpsLayout::for_adapter(&self.ctx.info));
        self.goal_match.layout = options.goal_map_layout.unwrap_or(GoalMapLayout::for_adapter(&self.ctx.info));
        self.mpc.driver = options.mpc_driver.unwrap_or(MpcDriver::for_adapter(&self.ctx.info));
    }

    /// The per-query knobs of the options.
    /// The fusion kernels and what a query of the frame under `key` borrows of the backend.
    fn query_context<'a>(
        &'a mut self,
        key: FrameKey,
        params: &'a FieldParams,
    ) -> Result<(&'a fuse::FuseKernel, chunks::QueryContext<'a>), FieldError> {
        let options = self.query_options();
        let frame = self.frames.get(&key).ok_or(FieldError::NoFrame)?;
        Ok((&self.fuse, chunks::QueryContext { ctx: &self.ctx, frame, scratch: &mut self.scratch, params, options }))
    }

    fn query_options(&self) -> chunks::QueryOptions {
        chunks::QueryOptions {
            max_chunk_points: self.options.max_chunk_points,
            sentinel_prefill: self.options.sentinel_prefill,
        }
    }
}

impl Backend for GpuBackend {
    fn kind(&self) -> crate::kernel::BackendKind {
        if adapter::is_cpu_adapter(&self.ctx.info) {
            crate::kernel::BackendKind::SoftwareGpu
        } else {
            crate::kernel::BackendKind::Gpu
        }
    }

    fn as_any_mut(&mut self) -> &mut dyn std::any::Any {
        self
    }

    fn describe(&self) -> String {
        format!("gpu: {}", adapter::describe(&self.ctx.info))
    }

    fn upload(
        &mut self,
        key: FrameKey,
        frame: &Frame,
        upload: &Upload<'_>,
        params: &FieldParams,
    ) -> Result<(), FieldError> {
        // The old frame's memory goes before the new one is allocated.
        self.frames.remove(&key);
        let store_f16 = params.store_f16 && self.ctx.f16_maps;
        let uploaded = frame::upload(&self.ctx, &self.project, frame, upload, store_f16)?;
        self.insert_frame(key, uploaded)
    }

    fn health(&self) -> Result<(), FieldError> {
        Ok(self.ctx.check_lost()?)
    }

    fn destroy_device(&mut self) {
        self.ctx.destroy();
    }

    fn device_objects(&self) -> Option<crate::kernel::DeviceObjects> {
        // wgpu's `counters` feature: live objects and allocated bytes per device.
        let c = self.ctx.device.get_internal_counters().hal;
        let n = |v: isize| v.max(0) as u64;
        Some(crate::kernel::DeviceObjects {
            buffers: n(c.buffers.read()),
            buffer_bytes: n(c.buffer_memory.read()),
            bind_groups: n(c.bind_groups.read()),
            pipelines: n(c.compute_pipelines.read()),
        })
    }

    fn release(&mut self, key: FrameKey) {
        self.frames.remove(&key);
    }

    fn storage(&self, key: FrameKey) -> Option<FrameStorage> {
        let f = self.frames.get(&key)?;
        Some(FrameStorage { bytes: f.bytes(), descriptor_bindings: f.descriptor_bindings() })
    }

    fn pixel_descriptors(
        &mut self,
        key: FrameKey,
        view: usize,
        uvs: &[glam::Vec2],
    ) -> Result<Vec<Vec<f32>>, FieldError> {
        let frame = self.frames.get(&key).ok_or(FieldError::NoFrame)?;
        Ok(frame.pixel_descriptors(&self.ctx, view, uvs)?)
    }

    fn query(
        &mut self,
        key: FrameKey,
        points: &[Vec3],
        params: &FieldParams,
        out: OutputSlices<'_>,
    ) -> Result<QueryTimings, FieldError> {
        let (fuse, q) = self.query_context(key, params)?;
        Ok(fuse.query(q, points, out)?)
    }

    fn query_features_f16(
        &mut self,
        key: FrameKey,
        points: &[Vec3],
        params: &FieldParams,
        channels: usize,
        out: &mut [u16],
    ) -> Result<QueryTimings, FieldError> {
        let (fuse, mut q) = self.query_context(key, params)?;
        if q.frame.descriptor_bindings() != Some(1) {
            // Maps over several bindings accumulate in float32: fused as float32 and converted.
            return crate::kernel::fuse::features_f16_by_slabs(points, channels, out, |pts, slices| {
                fuse.query(q.reborrow(), pts, slices)
            })
            .map_err(Into::into);
        }
        Ok(fuse.query_f16(q, points, out)?)
    }

    fn similarity(
        &mut self,
        key: FrameKey,
        points: &[Vec3],
        references: &crate::kernel::References,
        params: &FieldParams,
        out: &mut [f32],
    ) -> Result<QueryTimings, FieldError> {
        let (fuse, mut q) = self.query_context(key, params)?;
        if q.frame.descriptor_bindings().is_some_and(|b| b > 1) {
            // The similarity kernel reads every view's maps in one binding; maps split over
            // several are fused into descriptors slab by slab and reduced on the host.
            return crate::kernel::fuse::reduce_feature_slabs(
                points,
                references.channels,
                out,
                references.count(),
                |pts, slices| fuse.query(q.reborrow(), pts, slices),
                |row, o| references.cosines(row, o),
            )
            .map_err(Into::into);
        }
        Ok(fuse.similarity(q, points, references, out)?)
    }

    fn track(
        &mut self,
        key: FrameKey,
        problem: &TrackProblem<'_>,
        params: &FieldParams,
    ) -> Result<TrackSolution, FieldError> {
        let frame = self.frames.get(&key).ok_or(FieldError::NoFrame)?;
        Ok(self.track.run(&self.ctx, frame.feature_binding()?, &mut self.scratch, problem, params)?)
    }

    fn score_grasps(
        &mut self,
        key: FrameKey,
        problem: &crate::kernel::grasp::GraspProblem<'_>,
        params: &FieldParams,
    ) -> Result<Vec<crate::kernel::grasp::GraspScore>, FieldError> {
        let frame = self.frames.get(&key).ok_or(FieldError::NoFrame)?;
        Ok(self.grasp.run(&self.ctx, frame, &mut self.scratch, problem, params)?)
    }

    fn goal_match(&mut self, problem: &GoalMatchProblem<'_>) -> Result<Vec<GoalMatch>, FieldError> {
        Ok(self.goal_match.run(&self.ctx, &mut self.scratch, problem)?)
    }

    fn prepare_rollouts(&mut self, key: RolloutKey, problem: &RolloutProblem<'_>) -> Result<(), FieldError> {
        let old = self.rollouts.remove(&key);
        let prepared = self.rollout.prepare(&self.ctx, problem, old)?;
        self.rollouts.insert(key, prepared);
        Ok(())
    }

    fn rollout(
        &mut self,
        key: RolloutKey,
        actions: &[f32],
        samples: usize,
    ) -> Result<(Vec<f32>, RolloutTimings), FieldError> {
        let prepared = self.rollouts.get(&key).ok_or(FieldError::NoRollouts)?;
        Ok(self.rollout.run(&self.ctx, &mut self.scratch, prepared, actions, samples)?)
    }

    fn solve_mpc(
        &mut self,
        key: RolloutKey,
        problem: &crate::kernel::mpc::MpcProblem<'_>,
    ) -> Result<crate::kernel::mpc::MpcSolution, FieldError> {
        let prepared = self.rollouts.get(&key).ok_or(FieldError::NoRollouts)?;
        let (ctx, scratch, rollout) = (&self.ctx, &mut self.scratch, &self.rollout);
        if self.mpc.driver == MpcDriver::Device && self.mpc.fits(ctx, problem) {
            let m = problem.samples;
            return Ok(self
                .mpc
                .run(ctx, scratch, problem, |batch, costs| rollout.bind_batch(ctx, prepared, batch, costs, m))?);
        }
        // A batch over one binding (or actions too wide for the kernel): the host drives the
        // loop, one rollout submission per iteration.
        crate::kernel::mpc::solve(problem, |batch| {
            Ok::<_, FieldError>(rollout.run(ctx, scratch, prepared, batch, problem.samples)?)
        })
    }

    fn release_rollouts(&mut self, key: RolloutKey) {
        self.rollouts.remove(&key);
    }

    fn farthest_point_sampling(&mut self, problem: &FpsProblem<'_>) -> Result<Vec<usize>, FieldError> {
        problem.check()?;
        Ok(self.fps.run(&self.ctx, &mut self.scratch, problem)?)
    }

    fn pile_costs(
        &mut self,
        problem: &crate::kernel::pile::PileProblem<'_>,
        actions: &[f32],
        samples: usize,
    ) -> Result<Vec<f32>, FieldError> {
        Ok(self.pile.run(&self.ctx, &mut self.scratch, problem, actions, samples)?)
    }

    fn solve_pile(
        &mut self,
        problem: &crate::kernel::pile::PileProblem<'_>,
        mpc: &crate::kernel::mpc::MpcProblem<'_>,
    ) -> Result<crate::kernel::mpc::MpcSolution, FieldError> {
        let (ctx, scratch, pile) = (&self.ctx, &mut self.scratch, &self.pile);
        let m = mpc.samples;
        // The particles, goal and weights uploaded once, whoever drives the iterations.
        let inputs = ctx.scoped("pile rollouts", || pile.inputs(ctx, scratch, problem))?;
        if self.mpc.driver == MpcDriver::Device && self.mpc.fits(ctx, mpc) {
            return Ok(self
                .mpc
                .run(ctx, scratch, mpc, |batch, costs| pile.bind_batch(ctx, &inputs, batch, costs, m))?);
        }
        // The host drives the loop, one pile submission per iteration (CPU adapters, or a batch
        // over one binding).
        crate::kernel::mpc::solve_timed(mpc, |batch| Ok::<_, FieldError>(pile.costs(ctx, scratch, &inputs, batch, m)?))
    }

    fn prepare_vit(&mut self, key: VitKey, weights: &VitWeights, precision: VitPrecision) -> Result<(), FieldError> {
        self.vits.remove(&key);
        let model = self.vit.prepare(&self.ctx, weights, precision)?;
        self.vits.insert(key, model);
        Ok(())
    }

    fn vit_tokens(&mut self, key: VitKey, batch: &VitBatch) -> Result<(Vec<Vec<f32>>, VitTimings), FieldError> {
        let start = std::time::Instant::now();
        let model = self.vits.get(&key).ok_or(FieldError::NoVit)?;
        let (ctx, scratch) = (&self.ctx, &mut self.scratch);
        let per_view = batch.patches() * model.shape().width;
        let bytes = (batch.views * per_view * 4) as u64;
        use wgpu::BufferUsages as U;
        let out = scratch.get(ctx, "vit out", bytes, U::STORAGE | U::COPY_SRC);
        let dests: Vec<vit::Destination<'_>> = (0..batch.views)
            .map(|v| vit::Destination { buffer: &out, offset: (v * per_view) as u64, half: false })
            .collect();
        self.vit.run(ctx, scratch, model, batch, &dests)?;
        let staging = scratch.get(ctx, "vit staging", bytes, U::MAP_READ | U::COPY_DST);
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(&out, 0, &staging, 0, Some(bytes));
        ctx.queue.submit([encoder.finish()]);
        let data = ctx.read_back(&[(&staging, bytes)], "reading the vision transformer's tokens")?;
        let values: &[f32] = bytemuck::cast_slice(&data[0]);
        let tokens = values.chunks_exact(per_view).map(<[f32]>::to_vec).collect();
        Ok((tokens, VitTimings { total: start.elapsed(), ..Default::default() }))
    }

    fn upload_vit(
        &mut self,
        key: FrameKey,
        frame: &Frame,
        upload: &Upload<'_>,
        params: &FieldParams,
        vit: VitKey,
        batches: &[(Vec<usize>, VitBatch)],
    ) -> Result<(), FieldError> {
        self.frames.remove(&key);
        let model = self.vits.get(&vit).ok_or(FieldError::NoVit)?;
        // The façade checked the batches and the projection's width (`Field::upload_vit`).
        let c = model.shape().width;
        let store_f16 = params.store_f16 && self.ctx.f16_maps;
        let rest =
            Upload { projection: None, layers: crate::kernel::fuse::Layers { features: false, ..upload.layers } };
        let mut uploaded = frame::upload(&self.ctx, &self.project, frame, &rest, store_f16)?;
        if upload.layers.features {
            let (ctx, scratch) = (&self.ctx, &mut self.scratch);
            let mut dims = vec![(0, 0); frame.views().len()];
            for (views, b) in batches {
                for &v in views {
                    dims[v] = (b.cols as u32, b.rows as u32);
                }
            }
            let channels = upload.projection.map_or(c, |p| p.out_channels());
            if upload.projection.is_none() && !c.is_multiple_of(2) {
                return Err(GpuError::Unsupported {
                    what: "descriptor maps computed on the device",
                    message: format!("an odd width ({c}) does not fill the maps' channel pairs; project it"),
                }
                .into());
            }
            // Unprojected maps are float16 pairs where the field stores maps so: the final norm
            // rounds them as it writes (a projection writes float32 maps).
            let half = store_f16 && upload.projection.is_none();
            let (set, places) =
                frame::allocate_features(ctx, "descriptor maps (computed on the device)", &dims, channels, half)?;
            for (views, batch) in batches {
                let maps = |v: usize| &set.groups[places[v].0].maps;
                match upload.projection {
                    None => {
                        let dests: Vec<vit::Destination<'_>> = views
                            .iter()
                            .map(|&v| vit::Destination {
                                buffer: maps(v),
                                offset: places[v].1 / if half { 2 } else { 4 },
                                half,
                            })
                            .collect();
                        self.vit.run(ctx, scratch, model, batch, &dests)?;
                    }
                    Some(p) => {
                        use wgpu::BufferUsages as U;
                        let per_view = batch.patches() * c;
                        let out =
                            scratch.get(ctx, "vit out", (batch.views * per_view * 4) as u64, U::STORAGE | U::COPY_SRC);
                        let dests: Vec<vit::Destination<'_>> = (0..batch.views)
                            .map(|v| vit::Destination { buffer: &out, offset: (v * per_view) as u64, half: false })
                            .collect();
                        self.vit.run(ctx, scratch, model, batch, &dests)?;
                        let jobs: Vec<project_maps::Projected<'_>> = views
                            .iter()
                            .enumerate()
                            .map(|(i, &v)| project_maps::Projected {
                                cells: project_maps::Cells::Device {
                                    buffer: &out,
                                    offset: (i * per_view * 4) as u64,
                                    n: batch.patches(),
                                },
                                dest: maps(v),
                                offset: places[v].1,
                            })
                            .collect();
                        self.project.project(ctx, &jobs, p)?;
                    }
                }
            }
            ctx.wait("computing descriptor maps on the device")?;
            uploaded.sets.insert(0, set);
            uploaded.info.feature_channels = Some(channels);
        }
        self.insert_frame(key, uploaded)
    }

    fn release_vit(&mut self, key: VitKey) {
        self.vits.remove(&key);
    }
}

impl GpuBackend {
    /// Keeps an uploaded frame under `key`, unless it takes the engine past its memory budget.
    fn insert_frame(&mut self, key: FrameKey, uploaded: frame::GpuFrame) -> Result<(), FieldError> {
        if let Some(budget) = self.options.memory_budget {
            // The engine's own buffers: its frames, its models and its scratch pool.
            let live = self.frames.values().map(|f| f.bytes()).sum::<u64>()
                + self.vits.values().map(|v| v.bytes()).sum::<u64>()
                + self.scratch.bytes();
            let bytes = uploaded.bytes();
            if live + bytes > budget {
                return Err(GpuError::OverBudget { bytes, live, budget }.into());
            }
        }
        self.frames.insert(key, uploaded);
        Ok(())
    }
}

impl GpuBackend {
    /// A device-resident query against the frame under `key` (see `resident`: layout and
    /// ordering): submitted, not waited for; the last submission's index.
    pub(crate) fn query_resident(
        &mut self,
        key: FrameKey,
        query: &DeviceQuery<'_>,
        params: &FieldParams,
    ) -> Result<wgpu::SubmissionIndex, FieldError> {
        let (fuse, q) = self.query_context(key, params)?;
        Ok(fuse.query_resident(q, query)?)
    }
}
