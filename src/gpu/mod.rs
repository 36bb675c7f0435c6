//! The GPU backend on wgpu: adapter choice, device and limits, the shader table, and the host
//! side of each kernel (same file names as `shaders/`).
//!
//! Pipelines, uniform buffers and per-frame buffers are created once and reused; each query
//! chunk is one recording (upload of points, dispatches, copies to staging) and one submission.
//! Work larger than the adapter's limits (storage binding size, workgroups per dimension) is
//! split into chunks of points, and descriptor maps larger than one binding into groups of
//! views whose contributions are accumulated.

pub mod adapter;
pub mod fps;
pub mod fuse;
pub mod goal_match;
pub mod layout;
pub mod project_maps;
pub mod rollout;
pub mod shaders;
pub mod track;

use glam::Vec3;

pub use adapter::AdapterPreference;

use crate::field::{Backend, FieldError, FieldParams, OutputSlices, Projection, QueryTimings};
use crate::frame::Frame;
use crate::plan::goal::{GoalMatch, GoalMatchProblem};
use crate::plan::{RolloutProblem, RolloutTimings};
use crate::tracking::{TrackProblem, TrackSolution};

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
    /// The adapter refused a device.
    #[error("could not open a device on {adapter}: {message}")]
    Device {
        /// The adapter.
        adapter: String,
        /// The driver's message.
        message: String,
    },
    /// A shader or pipeline was rejected.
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

/// An open device on a chosen adapter.
#[derive(Debug)]
pub struct GpuContext {
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// The adapter's description.
    pub info: wgpu::AdapterInfo,
    /// The limits the device was opened with (the adapter's own).
    pub limits: wgpu::Limits,
    /// Whether `unpack2x16float` is available (float16 map storage).
    pub f16_maps: bool,
    /// A cap on the storage binding size below the adapter's (tests use it to force chunks
    /// and view groups at small sizes).
    pub binding_cap: Option<u64>,
}

impl GpuContext {
    /// Opens a device on the best adapter for `preference`, with the adapter's full limits.
    pub fn new(preference: AdapterPreference) -> Result<Self, GpuError> {
        let instance = adapter::instance();
        let adapter = adapter::choose(&instance, preference)?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let f16_maps = adapter.get_downlevel_capabilities().flags.contains(wgpu::DownlevelFlags::SHADER_F16_IN_F32);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("d3fields"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device { adapter: adapter::describe(&info), message: e.to_string() })?;
        Ok(Self { device, queue, info, limits, f16_maps, binding_cap: None })
    }

    /// The largest buffer a storage binding may cover: the adapter's limit, or the test cap
    /// below it ([`GpuBackend::set_binding_limit`]).
    pub fn max_binding(&self) -> u64 {
        let limit = self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size);
        self.binding_cap.map_or(limit, |cap| cap.min(limit))
    }

    /// Waits for all submitted work, turning a poll failure into a typed error.
    pub fn wait(&self, during: &'static str) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Operation { during, message: e.to_string() })
    }

    /// Maps `buffers` (each with its byte length) for reading after the submitted work, waits
    /// once, and checks every mapping succeeded.
    pub fn map_read(&self, buffers: &[(&wgpu::Buffer, u64)], during: &'static str) -> Result<(), GpuError> {
        let (tx, rx) = std::sync::mpsc::channel();
        for (buffer, bytes) in buffers {
            let tx = tx.clone();
            buffer.map_async(wgpu::MapMode::Read, 0..*bytes, move |r| {
                let _ = tx.send(r);
            });
        }
        self.wait(during)?;
        for _ in buffers {
            let r = rx.recv().map_err(|e| GpuError::Operation { during, message: e.to_string() })?;
            r.map_err(|e| GpuError::Operation { during, message: e.to_string() })?;
        }
        Ok(())
    }

    /// Checks that a buffer of `bytes` fits one storage binding.
    pub fn check_binding(&self, what: &'static str, bytes: u64) -> Result<(), GpuError> {
        let limit = self.max_binding();
        if bytes > limit {
            return Err(GpuError::BufferTooLarge { what, bytes, limit });
        }
        Ok(())
    }

    /// [`Self::map_read`], then the mapped bytes of each buffer copied out; every buffer is
    /// unmapped again, so staging buffers can be reused.
    pub fn read_back(&self, buffers: &[(&wgpu::Buffer, u64)], during: &'static str) -> Result<Vec<Vec<u8>>, GpuError> {
        self.map_read(buffers, during)?;
        let out: Vec<Result<Vec<u8>, GpuError>> = buffers
            .iter()
            .map(|(buffer, bytes)| {
                let bytes = buffer
                    .get_mapped_range(0..*bytes)
                    .map(|view| view.to_vec())
                    .map_err(|e| GpuError::Operation { during, message: e.to_string() });
                buffer.unmap();
                bytes
            })
            .collect();
        out.into_iter().collect()
    }

    /// Runs `f` inside out-of-memory and validation error scopes.
    pub fn scoped<T>(&self, during: &'static str, f: impl FnOnce() -> Result<T, GpuError>) -> Result<T, GpuError> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let result = f();
        let v = pollster::block_on(validation.pop());
        let o = pollster::block_on(oom.pop());
        match (v.or(o), result) {
            (Some(e), _) => Err(GpuError::Operation { during, message: e.to_string() }),
            (None, r) => r,
        }
    }
}

/// The GPU backend.
#[derive(Debug)]
pub struct GpuBackend {
    ctx: GpuContext,
    fuse: fuse::FuseKernel,
    project: project_maps::ProjectKernel,
    fps: fps::FpsKernel,
    track: track::TrackKernel,
    goal_match: goal_match::GoalMatchKernel,
    rollout: rollout::RolloutKernel,
    frame: Option<fuse::GpuFrame>,
    scratch: fuse::Scratch,
    max_chunk_points: Option<usize>,
    sentinel_prefill: bool,
}

impl GpuBackend {
    /// Opens the best adapter for `preference` and builds every pipeline.
    pub fn new(preference: AdapterPreference) -> Result<Self, GpuError> {
        let ctx = GpuContext::new(preference)?;
        let fuse = fuse::FuseKernel::new(&ctx)?;
        let project = project_maps::ProjectKernel::new(&ctx)?;
        let fps = fps::FpsKernel::new(&ctx)?;
        let track = track::TrackKernel::new(&ctx)?;
        let goal_match = goal_match::GoalMatchKernel::new(&ctx)?;
        let rollout = rollout::RolloutKernel::new(&ctx)?;
        Ok(Self {
            ctx,
            fuse,
            project,
            fps,
            track,
            goal_match,
            rollout,
            frame: None,
            scratch: fuse::Scratch::default(),
            max_chunk_points: None,
            sentinel_prefill: false,
        })
    }

    /// The device.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Farthest point sampling of `k` of `points` from `start`, in one dispatch
    /// (`shaders/fps.wgsl`; CPU twin `cpu::fps::farthest_point_sampling`).
    pub fn farthest_point_sampling(&self, points: &[Vec3], k: usize, start: usize) -> Result<Vec<usize>, GpuError> {
        self.fps.run(&self.ctx, points, k, start)
    }

    /// Caps the points per chunk below what the limits allow (tests use it to span chunks).
    pub fn set_max_chunk_points(&mut self, cap: Option<usize>) {
        self.max_chunk_points = cap;
    }

    /// Caps the storage binding size below the adapter's limit, as if the adapter were
    /// smaller: large maps then split into view groups and queries into more chunks. Takes
    /// effect at the next upload.
    pub fn set_binding_limit(&mut self, cap: Option<u64>) {
        self.ctx.binding_cap = cap;
    }

    /// Overrides how rollouts map onto the device (`None`: by adapter type). Tests run both.
    pub fn set_rollout_layout(&mut self, layout: Option<rollout::RolloutLayout>) {
        self.rollout.layout = layout.unwrap_or(rollout::RolloutLayout::for_adapter(&self.ctx.info));
    }

    /// How many storage bindings the uploaded frame's descriptor maps span (tests check that a
    /// binding cap splits them).
    pub fn descriptor_bindings(&self) -> Option<usize> {
        self.frame.as_ref()?.descriptor_bindings()
    }

    /// Fills the device output buffers with a NaN sentinel before every dispatch, so that an
    /// element a kernel fails to write shows up in the results (tests only: it costs a write).
    pub fn set_sentinel_prefill(&mut self, on: bool) {
        self.sentinel_prefill = on;
    }
}

impl Backend for GpuBackend {
    fn describe(&self) -> String {
        format!("gpu: {}", adapter::describe(&self.ctx.info))
    }

    fn upload(
        &mut self,
        frame: &Frame,
        projection: Option<&Projection>,
        params: &FieldParams,
    ) -> Result<(), FieldError> {
        self.frame = None;
        let store_f16 = params.store_f16 && self.ctx.f16_maps;
        self.frame = Some(self.fuse.upload(&self.ctx, &self.project, frame, projection, store_f16)?);
        Ok(())
    }

    fn query(
        &mut self,
        points: &[Vec3],
        params: &FieldParams,
        out: OutputSlices<'_>,
    ) -> Result<QueryTimings, FieldError> {
        let frame = self.frame.as_ref().ok_or(FieldError::NoFrame)?;
        let options =
            fuse::QueryOptions { max_chunk_points: self.max_chunk_points, sentinel_prefill: self.sentinel_prefill };
        Ok(self.fuse.query(&self.ctx, frame, &mut self.scratch, points, params, out, options)?)
    }

    fn track(&mut self, problem: &TrackProblem<'_>, params: &FieldParams) -> Result<TrackSolution, FieldError> {
        let frame = self.frame.as_ref().ok_or(FieldError::NoFrame)?;
        Ok(self.track.run(&self.ctx, frame.feature_binding()?, &mut self.scratch, problem, params)?)
    }

    fn goal_match(&mut self, problem: &GoalMatchProblem<'_>) -> Result<Vec<GoalMatch>, FieldError> {
        Ok(self.goal_match.run(&self.ctx, &mut self.scratch, problem)?)
    }

    fn prepare_rollouts(&mut self, problem: &RolloutProblem<'_>) -> Result<(), FieldError> {
        Ok(self.rollout.prepare(&self.ctx, problem)?)
    }

    fn rollout(&mut self, actions: &[f32], samples: usize) -> Result<(Vec<f32>, RolloutTimings), FieldError> {
        Ok(self.rollout.run(&self.ctx, &mut self.scratch, actions, samples)?)
    }
}
