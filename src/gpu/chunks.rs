//! The one chunk driver every query over a frame runs through (the host query, similarity,
//! float16 descriptors; the device-resident query shares its chunking): points are split into
//! chunks that fit the adapter's bindings and dispatch limits, and chunks pipeline, so chunk
//! k + 1 is submitted before chunk k's results are mapped and copied out. Two sets of staging
//! buffers alternate (memory stays bounded at two chunks' outputs), each wait is for one
//! submission, and each chunk's kernels are timed by a pair of timestamps where the device has
//! them (the two pairs alternate with the staging sets).

use std::ops::Range;
use std::time::Instant;

use super::common::{GpuContext, PassTimer, Scratch};
use super::frame::GpuFrame;
use super::layout::TapSet;
use crate::kernel::{FieldParams, GpuError, QueryTimings};

/// Most points in one chunk whatever the limits allow: bounds staging memory per submission.
const MAX_CHUNK_POINTS: usize = 1 << 20;

/// Bytes per parallel copy task when results are copied into the caller's slices.
pub(crate) const COPY_BLOCK: usize = 1 << 18;

/// Per-query options.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct QueryOptions {
    /// Cap on points per chunk.
    pub(crate) max_chunk_points: Option<usize>,
    /// Fill device outputs with NaN before each chunk.
    pub(crate) sentinel_prefill: bool,
}

/// Points per chunk so that every binding fits `binding` bytes (the adapter's largest storage
/// binding) and every dispatch the adapter's workgroup limits.
pub(crate) fn chunk_points(
    binding: u64,
    limits: &wgpu::Limits,
    n_views: u32,
    max_pairs: u32,
    wg: u32,
    cap: Option<usize>,
) -> usize {
    let per_point = (n_views as u64 * std::mem::size_of::<TapSet>() as u64).max(max_pairs as u64 * 8).max(16);
    let max_dim = limits.max_compute_workgroups_per_dimension as u64;
    let by_binding = binding / per_point;
    let by_geometry = max_dim * wg as u64;
    let by_attributes = max_dim * max_dim * wg as u64 / max_pairs.max(1) as u64;
    let m = by_binding.min(by_geometry).min(by_attributes).min(MAX_CHUNK_POINTS as u64) as usize;
    m.min(cap.unwrap_or(usize::MAX)).max(1)
}

/// What a query over a frame borrows of the backend, and its settings: the device, the frame,
/// the scratch pool, the fusion parameters and the query options.
pub(crate) struct QueryContext<'a> {
    /// The device.
    pub(crate) ctx: &'a GpuContext,
    /// The frame queried.
    pub(crate) frame: &'a GpuFrame,
    /// Scratch buffers, reused across queries.
    pub(crate) scratch: &'a mut Scratch,
    /// Fusion parameters.
    pub(crate) params: &'a FieldParams,
    /// Chunking and debugging options.
    pub(crate) options: QueryOptions,
}

impl QueryContext<'_> {
    /// The same context for one more query (a fallback running several).
    pub(crate) fn reborrow(&mut self) -> QueryContext<'_> {
        QueryContext {
            ctx: self.ctx,
            frame: self.frame,
            scratch: self.scratch,
            params: self.params,
            options: self.options,
        }
    }

    /// Points per chunk for kernels of `wg` threads reading up to `max_pairs` channel pairs a
    /// point ([`chunk_points`] under the device's limits and the options' cap).
    pub(crate) fn chunk(&self, max_pairs: u32, wg: u32) -> usize {
        chunk_points(
            self.ctx.max_binding(),
            &self.ctx.limits,
            self.frame.n_views,
            max_pairs,
            wg,
            self.options.max_chunk_points,
        )
    }

    /// A kernel output buffer of `bytes` from the scratch pool, NaN-filled when the options ask.
    pub(crate) fn output_buffer(&mut self, label: &'static str, bytes: u64) -> wgpu::Buffer {
        use wgpu::BufferUsages as U;
        let buffer = self.scratch.get(self.ctx, label, bytes, U::STORAGE | U::COPY_SRC | U::COPY_DST);
        self.sentinel(&buffer, bytes);
        buffer
    }

    /// Fills `buffer`'s first `bytes` with NaN when the options ask (an element a kernel fails
    /// to write then shows up in the results).
    pub(crate) fn sentinel(&self, buffer: &wgpu::Buffer, bytes: u64) {
        if self.options.sentinel_prefill {
            self.ctx.queue.write_buffer(buffer, 0, &vec![0xFFu8; bytes as usize]);
        }
    }
}

/// The first `n` values of `rest`, which keeps the others: how a single-output query hands each
/// chunk its rows of the caller's slice.
pub(crate) fn take_front<'a, T>(rest: &mut &'a mut [T], n: usize) -> &'a mut [T] {
    let whole = std::mem::take(rest);
    let (head, tail) = whole.split_at_mut(n.min(whole.len()));
    *rest = tail;
    head
}

/// Which result a staging buffer holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Read {
    /// Distances.
    Dist,
    /// Validity flags.
    Valid,
    /// Attribute set `i` of the query's wanted sets.
    Set(usize),
    /// The one output of a single-output kernel (similarities, float16 descriptors).
    Rows,
    /// The chunk's two kernel timestamps.
    Timestamps,
}

/// The staging reads of one chunk being recorded: each result copied from its device buffer
/// into a staging buffer of the chunk's set (`parity`), the timestamps resolved last.
pub(crate) struct Readback {
    reads: Vec<(Read, wgpu::Buffer, u64)>,
    parity: usize,
}

impl Readback {
    /// Readbacks into staging set `parity` (0 or 1).
    pub(crate) fn new(parity: usize) -> Self {
        Self { reads: Vec::new(), parity }
    }

    /// Copies `bytes` of `src` into a staging buffer labelled `labels.0` (`labels.1` for the
    /// second set) and reads it back as `what`.
    pub(crate) fn copy(
        &mut self,
        q: &mut QueryContext<'_>,
        encoder: &mut wgpu::CommandEncoder,
        what: Read,
        labels: (&'static str, &'static str),
        src: &wgpu::Buffer,
        bytes: u64,
    ) {
        let label = if self.parity == 1 { labels.1 } else { labels.0 };
        let staging = q.scratch.get(q.ctx, label, bytes, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST);
        encoder.copy_buffer_to_buffer(src, 0, &staging, 0, Some(bytes));
        self.reads.push((what, staging, bytes));
    }

    /// Ends the chunk's timed span (an empty pass after its last kernel writes the end
    /// timestamp of pair `parity`, the first kernel having written the start) and reads both
    /// timestamps back with the results; nothing where the device has no timestamps.
    pub(crate) fn timestamps(
        &mut self,
        q: &mut QueryContext<'_>,
        encoder: &mut wgpu::CommandEncoder,
        timer: Option<&PassTimer>,
    ) {
        if let Some(timer) = timer {
            let pair = self.parity as u32;
            timer.end(encoder, pair);
            let labels = if self.parity == 1 {
                ("timestamps b", "timestamps staging b")
            } else {
                ("timestamps", "timestamps staging")
            };
            let staging = timer.resolve(q.ctx, q.scratch, encoder, pair, labels);
            self.reads.push((Read::Timestamps, staging, 16));
        }
    }

    /// Submits `encoder` and requests every staging buffer's mapping; `start` is when the
    /// chunk's recording began.
    pub(crate) fn submit(self, ctx: &GpuContext, encoder: wgpu::CommandEncoder, start: Instant) -> Pending {
        let index = ctx.queue.submit([encoder.finish()]);
        let (tx, mapped) = std::sync::mpsc::channel();
        for (_, buffer, bytes) in &self.reads {
            let tx = tx.clone();
            buffer.map_async(wgpu::MapMode::Read, 0..*bytes, move |r| {
                let _ = tx.send(r);
            });
        }
        Pending { reads: self.reads, mapped, index, start }
    }
}

/// A submitted chunk whose results are still on the device: its staging buffers (mapping
/// requested), the submission to wait for, and when it started.
pub(crate) struct Pending {
    reads: Vec<(Read, wgpu::Buffer, u64)>,
    mapped: std::sync::mpsc::Receiver<Result<(), wgpu::BufferAsyncError>>,
    index: wgpu::SubmissionIndex,
    start: Instant,
}

/// A query's three steps for the driver: the caller's outputs for the next `m` points
/// (`split`), a chunk recorded and submitted into staging set `parity` (`submit`), and one
/// staging buffer's bytes copied into the chunk's outputs (`copy`).
pub(crate) struct Steps<Split, Submit, Copy> {
    /// The caller's outputs of the next `m` points.
    pub(crate) split: Split,
    /// Records and submits the chunk of these points into staging set `parity`.
    pub(crate) submit: Submit,
    /// Copies one result into the chunk's outputs.
    pub(crate) copy: Copy,
}

/// Runs a query of `n` points in chunks of `chunk` points, pipelined (module doc); `during`
/// names the submitting and the reading in errors. The fusion time is the query's wall time
/// less the host's copying (chunks overlap, so per-chunk times would count the overlap twice).
pub(crate) fn pipelined<O, Split, Submit, Copy>(
    q: &mut QueryContext<'_>,
    n: usize,
    chunk: usize,
    during: (&'static str, &'static str),
    mut steps: Steps<Split, Submit, Copy>,
) -> Result<QueryTimings, GpuError>
where
    Split: FnMut(usize) -> O,
    Submit: FnMut(&mut QueryContext<'_>, Range<usize>, usize) -> Result<Pending, GpuError>,
    Copy: FnMut(Read, &[u8], &mut O) -> Result<(), GpuError>,
{
    let ctx = q.ctx;
    let mut timings = QueryTimings::default();
    let wall = Instant::now();
    let mut in_flight: Option<(Pending, O)> = None;
    let (mut start, mut k) = (0, 0);
    while start < n {
        let m = chunk.min(n - start);
        let out = (steps.split)(m);
        let pending = ctx.scoped(during.0, || (steps.submit)(q, start..start + m, k % 2))?;
        if let Some((prev, mut prev_out)) = in_flight.take() {
            timings += ctx.scoped(during.1, || finish(ctx, prev, |r, b| (steps.copy)(r, b, &mut prev_out)))?;
        }
        in_flight = Some((pending, out));
        start += m;
        k += 1;
    }
    if let Some((prev, mut prev_out)) = in_flight {
        timings += ctx.scoped(during.1, || finish(ctx, prev, |r, b| (steps.copy)(r, b, &mut prev_out)))?;
    }
    timings.fuse = wall.elapsed().saturating_sub(timings.readback);
    Ok(timings)
}

/// Waits for a submitted chunk and hands each result's bytes to `copy`; the kernels' device
/// time from the timestamps where they were read.
fn finish(
    ctx: &GpuContext,
    pending: Pending,
    mut copy: impl FnMut(Read, &[u8]) -> Result<(), GpuError>,
) -> Result<QueryTimings, GpuError> {
    let Pending { reads, mapped, index, start } = pending;
    let during = "waiting for the fusion kernels";
    ctx.wait_for(index, during)?;
    for _ in &reads {
        let r = mapped.recv().map_err(|e| GpuError::Operation { during, message: e.to_string() })?;
        r.map_err(|e| GpuError::Operation { during, message: e.to_string() })?;
    }
    let fused = start.elapsed();
    let readback_start = Instant::now();
    let mut kernel = None;
    for (what, staging, bytes) in &reads {
        let view = staging
            .get_mapped_range(0..*bytes)
            .map_err(|e| GpuError::Operation { during: "reading results", message: e.to_string() })?;
        match what {
            Read::Timestamps => kernel = Some(PassTimer::elapsed(ctx, &view)),
            &r => copy(r, &view)?,
        }
        drop(view);
        staging.unmap();
    }
    Ok(QueryTimings { fuse: fused, readback: readback_start.elapsed(), kernel })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::common::dispatch_2d;

    #[test]
    fn chunks_respect_binding_and_dispatch_limits() {
        let limits = wgpu::Limits::downlevel_defaults();
        let binding = 128 << 20;
        // 1024 channels = 512 pairs = 4 KiB per point: 32768 points per 128 MiB binding.
        assert_eq!(chunk_points(binding, &limits, 4, 512, 64, None), 32768);
        // Few channels: the geometry dispatch (65535 workgroups of 64) binds first.
        let l = wgpu::Limits { max_compute_workgroups_per_dimension: 1000, ..limits.clone() };
        assert_eq!(chunk_points(binding, &l, 4, 2, 64, None), 64_000);
        assert_eq!(chunk_points(binding, &limits, 4, 2, 64, Some(500)), 500);
        assert_eq!(chunk_points(16, &limits, 4, 512, 64, None), 1);
        let (x, y) = dispatch_2d(10_000_000, 64, 65535);
        assert!(x <= 65535 && x * y * 64 >= 10_000_000);
    }
}
