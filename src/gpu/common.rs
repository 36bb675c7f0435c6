//! Host side of `shaders/common.wgsl` and what every kernel's host code shares: the open device
//! ([`GpuContext`]) with its waits, mappings and error scopes, reusable scratch buffers, bind
//! group and uniform helpers, and dispatch shapes within the adapter's limits.

use super::adapter;
use crate::kernel::{AdapterPreference, GpuError};

/// The least a device must offer the engine's kernels: WebGPU's default limits (16 KiB of
/// workgroup memory, 256 invocations per workgroup, 128 MiB storage bindings) with 11 storage
/// buffers per shader stage instead of 8 (tracking's keypoint-terms kernel binds 11; desktop
/// GPUs offer far more). A test runs the kernels on a device opened with exactly these.
pub fn required_limits() -> wgpu::Limits {
    wgpu::Limits { max_storage_buffers_per_shader_stage: 11, ..wgpu::Limits::default() }
}

/// An open device on a chosen adapter.
#[derive(Debug)]
pub(crate) struct GpuContext {
    /// The device.
    pub(crate) device: wgpu::Device,
    /// Its queue.
    pub(crate) queue: wgpu::Queue,
    /// The adapter's description.
    pub(crate) info: wgpu::AdapterInfo,
    /// The limits the device was opened with (the adapter's own).
    pub(crate) limits: wgpu::Limits,
    /// Whether `unpack2x16float` is available (float16 map storage).
    pub(crate) f16_maps: bool,
    /// A cap on the storage binding size below the adapter's (tests use it to force chunks
    /// and view groups at small sizes).
    pub(crate) binding_cap: Option<u64>,
    /// Why the device was lost, once it was (set by the device-lost callback).
    lost: std::sync::Arc<std::sync::Mutex<Option<String>>>,
    /// Nanoseconds per timestamp tick, when the device has `TIMESTAMP_QUERY`.
    pub(crate) timestamp_period: Option<f32>,
}

impl GpuContext {
    /// Opens a device on the best adapter for `preference`, with the adapter's full limits.
    pub(crate) fn new(preference: AdapterPreference) -> Result<Self, GpuError> {
        let instance = adapter::instance();
        Self::on_adapter(&adapter::choose(&instance, preference)?)
    }

    /// A device of its own on `adapter`, with the adapter's limits and timestamp queries where
    /// it has them.
    pub(crate) fn on_adapter(adapter: &wgpu::Adapter) -> Result<Self, GpuError> {
        let info = adapter.get_info();
        let limits = adapter.limits();
        let f16_maps = adapter.get_downlevel_capabilities().flags.contains(wgpu::DownlevelFlags::SHADER_F16_IN_F32);
        // Timestamp queries where the adapter has them (kernel times in `QueryTimings`).
        let features = adapter.features() & wgpu::Features::TIMESTAMP_QUERY;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("d3fields"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device { adapter: adapter::describe(&info), message: e.to_string() })?;
        let lost = std::sync::Arc::new(std::sync::Mutex::new(None));
        let on_lost = lost.clone();
        device.set_device_lost_callback(move |reason, message| {
            let mut l = on_lost.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            l.get_or_insert(format!("{reason:?}: {message}"));
        });
        // Errors outside an error scope (none are expected: every operation runs in one) are
        // kept for the next check instead of wgpu's default, which panics.
        let on_error = lost.clone();
        device.on_uncaptured_error(std::sync::Arc::new(move |e: wgpu::Error| {
            if matches!(e, wgpu::Error::OutOfMemory { .. }) || e.to_string().contains("lost") {
                let mut l = on_error.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                l.get_or_insert(e.to_string());
            }
        }));
        let timestamp_period =
            device.features().contains(wgpu::Features::TIMESTAMP_QUERY).then(|| queue.get_timestamp_period());
        Ok(Self { device, queue, info, limits, f16_maps, binding_cap: None, lost, timestamp_period })
    }

    /// A caller's device and queue (`GpuBackend::from_device`): checked against
    /// [`required_limits`], listing every limit that falls short; the caller's device-lost
    /// callback and uncaptured-error handler are left as they are (wgpu keeps one of each per
    /// device), so a lost shared device shows as a typed operation error from the call that
    /// meets it rather than through [`Self::check_lost`].
    pub(crate) fn from_device(
        adapter: &wgpu::Adapter,
        device: wgpu::Device,
        queue: wgpu::Queue,
    ) -> Result<Self, GpuError> {
        let info = adapter.get_info();
        let limits = device.limits();
        let mut missing = Vec::new();
        required_limits().check_limits_with_fail_fn(&limits, false, |name, need, have| {
            missing.push(format!("{name} needs {need}, the device has {have}"))
        });
        if !missing.is_empty() {
            return Err(GpuError::Device {
                adapter: adapter::describe(&info),
                message: format!(
                    "the device was opened with limits below what the engine needs (open it with at least d3fields::gpu::required_limits()): {}",
                    missing.join("; ")
                ),
            });
        }
        let f16_maps = adapter.get_downlevel_capabilities().flags.contains(wgpu::DownlevelFlags::SHADER_F16_IN_F32);
        let lost = std::sync::Arc::new(std::sync::Mutex::new(None));
        let timestamp_period =
            device.features().contains(wgpu::Features::TIMESTAMP_QUERY).then(|| queue.get_timestamp_period());
        Ok(Self { device, queue, info, limits, f16_maps, binding_cap: None, lost, timestamp_period })
    }

    /// An error when the device was lost: the waits and error scopes every operation goes
    /// through check it, and the engine checks it before each call.
    pub(crate) fn check_lost(&self) -> Result<(), GpuError> {
        let lost = self.lost.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        match lost.as_ref() {
            Some(reason) => {
                Err(GpuError::DeviceLost { adapter: adapter::describe(&self.info), reason: reason.clone() })
            }
            None => Ok(()),
        }
    }

    /// Destroys the device (what a driver reset or a removed GPU does to it).
    pub(crate) fn destroy(&self) {
        self.device.destroy();
        let _ = self.device.poll(wgpu::PollType::Poll);
        let mut lost = self.lost.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        lost.get_or_insert_with(|| "destroyed".into());
    }

    /// The largest buffer a storage binding may cover: the adapter's limit, or the test cap
    /// below it (`GpuOptions::binding_limit`).
    pub(crate) fn max_binding(&self) -> u64 {
        let limit = self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size);
        self.binding_cap.map_or(limit, |cap| cap.min(limit))
    }

    /// Waits for all submitted work, turning a poll failure into a typed error.
    pub(crate) fn wait(&self, during: &'static str) -> Result<(), GpuError> {
        self.check_lost()?;
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Operation { during, message: e.to_string() })
    }

    /// Waits for one submission (not the ones after it), turning a poll failure into a typed
    /// error.
    pub(crate) fn wait_for(&self, index: wgpu::SubmissionIndex, during: &'static str) -> Result<(), GpuError> {
        self.check_lost()?;
        self.device
            .poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None })
            .map(|_| ())
            .map_err(|e| GpuError::Operation { during, message: e.to_string() })
    }

    /// Maps `buffers` (each with its byte length) for reading after the submitted work, waits
    /// once, and checks every mapping succeeded.
    pub(crate) fn map_read(&self, buffers: &[(&wgpu::Buffer, u64)], during: &'static str) -> Result<(), GpuError> {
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

    /// The most loop iterations one shader invocation may run on this adapter, where it caps
    /// them ([`adapter::loop_limit`]).
    pub(crate) fn loop_limit(&self) -> Option<u64> {
        adapter::loop_limit(&self.info)
    }

    /// An error where invocations of up to `needs` loop iterations would pass the adapter's loop
    /// limit (their results would be wrong): `work` describes the work, `fewer` what to cut.
    pub(crate) fn check_loops(
        &self,
        what: &'static str,
        needs: u64,
        work: impl FnOnce() -> String,
        fewer: &str,
    ) -> Result<(), GpuError> {
        match self.loop_limit() {
            Some(limit) if needs > limit => Err(GpuError::Unsupported {
                what,
                message: format!(
                    "{} need up to {needs} loop iterations in one shader invocation, and this adapter ({}) stops an invocation's loops after {limit} without an error; use the CPU backend, or fewer {fewer}",
                    work(),
                    self.info.name
                ),
            }),
            _ => Ok(()),
        }
    }

    /// Checks that a buffer of `bytes` fits one storage binding.
    pub(crate) fn check_binding(&self, what: &'static str, bytes: u64) -> Result<(), GpuError> {
        let limit = self.max_binding();
        if bytes > limit {
            return Err(GpuError::BufferTooLarge { what, bytes, limit });
        }
        Ok(())
    }

    /// [`Self::map_read`], then the mapped bytes of each buffer copied out; every buffer is
    /// unmapped again, so staging buffers can be reused.
    pub(crate) fn read_back(
        &self,
        buffers: &[(&wgpu::Buffer, u64)],
        during: &'static str,
    ) -> Result<Vec<Vec<u8>>, GpuError> {
        self.map_read(buffers, during)?;
        Self::copy_mapped(buffers, during)
    }

    /// The bytes of buffers mapped by [`Self::map_read`], each unmapped again.
    pub(crate) fn copy_mapped(
        buffers: &[(&wgpu::Buffer, u64)],
        during: &'static str,
    ) -> Result<Vec<Vec<u8>>, GpuError> {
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
    pub(crate) fn scoped<T>(
        &self,
        during: &'static str,
        f: impl FnOnce() -> Result<T, GpuError>,
    ) -> Result<T, GpuError> {
        self.check_lost()?;
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let result = f();
        let v = pollster::block_on(validation.pop());
        let o = pollster::block_on(oom.pop());
        self.check_lost()?;
        match (v.or(o), result) {
            (Some(e), _) => Err(GpuError::Operation { during, message: e.to_string() }),
            (None, r) => r,
        }
    }
}

/// Buffers reused across queries, grown on demand.
#[derive(Debug, Default)]
pub(crate) struct Scratch {
    buffers: Vec<(&'static str, wgpu::Buffer)>,
}

impl Scratch {
    /// Bytes the pool holds.
    pub(crate) fn bytes(&self) -> u64 {
        self.buffers.iter().map(|(_, b)| b.size()).sum()
    }
}

impl Scratch {
    /// A buffer labelled `label` of at least `size` bytes with `usage`, reused when one is
    /// already there.
    pub(crate) fn get(
        &mut self,
        ctx: &GpuContext,
        label: &'static str,
        size: u64,
        usage: wgpu::BufferUsages,
    ) -> wgpu::Buffer {
        let size = size.max(16).next_multiple_of(16);
        if let Some((_, b)) = self.buffers.iter().find(|(l, b)| *l == label && b.size() >= size) {
            return b.clone();
        }
        self.buffers.retain(|(l, _)| *l != label);
        let b = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage,
            mapped_at_creation: false,
        });
        self.buffers.push((label, b.clone()));
        b
    }
}

/// Workgroups `(x, y)` covering `threads` threads in groups of `wg`, with x at most `max_dim`.
pub(crate) fn dispatch_2d(threads: u64, wg: u64, max_dim: u64) -> (u64, u64) {
    let groups = threads.div_ceil(wg).max(1);
    let x = groups.min(max_dim);
    (x, groups.div_ceil(x))
}

/// Two values as a float16 pair in one word, `a` in the low half (what `unpack2x16float`
/// reads as `.x`).
pub(crate) fn f16_pair(a: f32, b: f32) -> u32 {
    half::f16::from_f32(a).to_bits() as u32 | ((half::f16::from_f32(b).to_bits() as u32) << 16)
}

/// A bind group entry covering a whole buffer.
pub(crate) fn entry(binding: u32, buffer: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry { binding, resource: buffer.as_entire_binding() }
}

/// A uniform buffer of `size` bytes, written with `write_buffer`.
pub(crate) fn uniform(ctx: &GpuContext, label: &'static str, size: usize) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: size as u64,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// Device timestamps where the device has `TIMESTAMP_QUERY`: the kernels' own time, apart
/// from uploads, waits and readbacks. A kernel owns one (made with its pipelines) with a pair of
/// slots per submission it keeps in flight; a pair's first slot is written at the start of the
/// first timed pass, its second at the end of the last.
#[derive(Debug)]
pub(crate) struct PassTimer {
    set: wgpu::QuerySet,
}

impl PassTimer {
    /// A timer with `pairs` pairs of slots, `None` without timestamp queries.
    pub(crate) fn new(ctx: &GpuContext, label: &'static str, pairs: u32) -> Option<Self> {
        ctx.timestamp_period?;
        let set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some(label),
            ty: wgpu::QueryType::Timestamp,
            count: 2 * pairs,
        });
        Some(Self { set })
    }

    /// Timestamp writes for a pass: the start of pair `pair` when `start`, its end when `end`.
    pub(crate) fn writes(&self, pair: u32, start: bool, end: bool) -> wgpu::ComputePassTimestampWrites<'_> {
        wgpu::ComputePassTimestampWrites {
            query_set: &self.set,
            beginning_of_pass_write_index: start.then_some(2 * pair),
            end_of_pass_write_index: end.then_some(2 * pair + 1),
        }
    }

    /// Records an empty pass that writes the end of pair `pair` (after passes that wrote none).
    pub(crate) fn end(&self, encoder: &mut wgpu::CommandEncoder, pair: u32) {
        drop(encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("end of timed passes"),
            timestamp_writes: Some(self.writes(pair, false, true)),
        }));
    }

    /// Resolves pair `pair` into the mappable 16-byte `staging` buffer of `scratch` (through the
    /// resolve buffer `resolve`): labels apart for submissions in flight together.
    pub(crate) fn resolve(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        encoder: &mut wgpu::CommandEncoder,
        pair: u32,
        (resolve, staging): (&'static str, &'static str),
    ) -> wgpu::Buffer {
        use wgpu::BufferUsages as U;
        let resolved = scratch.get(ctx, resolve, 16, U::QUERY_RESOLVE | U::COPY_SRC);
        encoder.resolve_query_set(&self.set, 2 * pair..2 * pair + 2, &resolved, 0);
        let staging = scratch.get(ctx, staging, 16, U::MAP_READ | U::COPY_DST);
        encoder.copy_buffer_to_buffer(&resolved, 0, &staging, 0, Some(16));
        staging
    }

    /// The time between the two timestamps of a read-back pair.
    pub(crate) fn elapsed(ctx: &GpuContext, bytes: &[u8]) -> std::time::Duration {
        let ticks: &[u64] = bytemuck::cast_slice(&bytes[..16]);
        let ns = ticks[1].saturating_sub(ticks[0]) as f64 * ctx.timestamp_period.unwrap_or(0.0) as f64;
        std::time::Duration::from_nanos(ns as u64)
    }
}
