//! Device-resident queries: points read from a caller's buffer, outputs written to the
//! caller's buffers, on the engine's device (the caller's own with `Engine::from_wgpu`), with
//! no host round trip. The query is recorded and submitted; the call returns without waiting.
//!
//! **Layout.** Point `i` is `vec4<f32>` at byte `points.offset + 16 i` (x, y, z in metres, world
//! frame; w ignored). Output `o` of point `i` starts at byte `o.offset + i * stride(o)`, with
//! ([`DeviceLayout`]):
//!
//! | output   | element | stride (bytes)                              | value                                  |
//! |----------|---------|---------------------------------------------|----------------------------------------|
//! | dist     | f32     | 4                                           | truncated distance (SPEC §2)           |
//! | valid    | u32     | 4                                           | 1 when some view saw the point, else 0 |
//! | features | f32     | 4 × channels rounded up to even             | fused descriptor, then one 0 pad column when odd |
//! | instance | f32     | 4 × instance channels rounded up to even    | instance probabilities, then 0 pad     |
//! | color    | f32     | 16                                          | r, g, b, then 0                        |
//!
//! Rows are padded to whole channel pairs because the kernels work on pairs; the pad column is 0.
//!
//! **Ordering.** Everything runs on the engine's queue in submission order: the caller's work
//! submitted before the call (writing the points, say) completes before the query reads them,
//! and work submitted after the call sees the outputs. The caller may overwrite the points or
//! reuse the output buffers in any later submission, and may wait for the returned
//! [`wgpu::SubmissionIndex`] when the host needs the results. The buffers must belong to the
//! engine's device; the points buffer needs `COPY_SRC` usage, each output buffer `COPY_DST`
//! (the kernels write the engine's scratch buffers, which are copied into the caller's on the
//! device: one extra pass over the outputs, far cheaper than any trip to the host).
//!
//! Points are not checked for finiteness here (that would need a read back): a non-finite point
//! gives valid 0 or unspecified values, never an out-of-bounds access.

use super::chunks::QueryContext;
use super::frame::{GpuAttrSet, SetKind};
use super::fuse::{FuseKernel, Geometry, Points};
use crate::kernel::{FrameInfo, GpuError};

/// A place in a caller's buffer.
#[derive(Debug, Clone, Copy)]
pub struct DeviceSlice<'a> {
    /// The buffer (of the engine's device).
    pub buffer: &'a wgpu::Buffer,
    /// Byte offset of the first point's element (a multiple of 4).
    pub offset: u64,
}

impl<'a> DeviceSlice<'a> {
    /// The buffer from its start.
    pub fn new(buffer: &'a wgpu::Buffer) -> Self {
        Self { buffer, offset: 0 }
    }
}

/// A device-resident query: where the points are and where each wanted output goes (an
/// output left `None` is not computed).
#[derive(Debug, Clone, Copy)]
pub struct DeviceQuery<'a> {
    /// The points (`vec4<f32>` each, w ignored).
    pub points: DeviceSlice<'a>,
    /// How many points.
    pub count: usize,
    /// Truncated distances (f32).
    pub dist: Option<DeviceSlice<'a>>,
    /// Validity (u32 0 or 1).
    pub valid: Option<DeviceSlice<'a>>,
    /// Fused descriptors (f32 rows, [`DeviceLayout::features`] stride).
    pub features: Option<DeviceSlice<'a>>,
    /// Instance probabilities (f32 rows, [`DeviceLayout::instance`] stride).
    pub instance: Option<DeviceSlice<'a>>,
    /// Colour (f32 rows of 4).
    pub color: Option<DeviceSlice<'a>>,
}

impl<'a> DeviceQuery<'a> {
    /// A query of `count` points from `points`, no outputs yet.
    pub fn new(points: &'a wgpu::Buffer, count: usize) -> Self {
        Self {
            points: DeviceSlice::new(points),
            count,
            dist: None,
            valid: None,
            features: None,
            instance: None,
            color: None,
        }
    }
}

/// Bytes per point of each output of a device-resident query on a frame; `None` for outputs the
/// frame does not have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceLayout {
    /// Distance: 4.
    pub dist: u64,
    /// Validity: 4.
    pub valid: u64,
    /// Descriptor rows: 4 × channels rounded up to even.
    pub features: Option<u64>,
    /// Instance rows: 4 × instance channels rounded up to even.
    pub instance: Option<u64>,
    /// Colour rows: 16.
    pub color: Option<u64>,
}

impl DeviceLayout {
    /// The layout for a frame that offers `info`.
    pub fn of(info: &FrameInfo) -> Self {
        let row = |c: usize| c.div_ceil(2) as u64 * 8;
        Self {
            dist: 4,
            valid: 4,
            features: info.feature_channels.map(row),
            instance: info.instance_channels.map(row),
            color: info.has_color.then_some(16),
        }
    }
}

/// Checks a caller's buffer for `bytes` at its offset with `usage`.
pub(crate) fn check(
    what: &'static str,
    slice: &DeviceSlice<'_>,
    bytes: u64,
    usage: wgpu::BufferUsages,
) -> Result<(), GpuError> {
    let bad = |message: String| Err(GpuError::CallerBuffer { what, message });
    if !slice.buffer.usage().contains(usage) {
        return bad(format!("needs {usage:?} usage; it has {:?}", slice.buffer.usage()));
    }
    if !slice.offset.is_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT) {
        return bad(format!("offset {} is not a multiple of {}", slice.offset, wgpu::COPY_BUFFER_ALIGNMENT));
    }
    let end = slice.offset.checked_add(bytes);
    if end.is_none_or(|e| e > slice.buffer.size()) {
        return bad(format!(
            "{} bytes from offset {} do not fit its {} bytes",
            bytes,
            slice.offset,
            slice.buffer.size()
        ));
    }
    Ok(())
}

impl FuseKernel {
    /// A device-resident query (see `resident`): chunk by chunk, the caller's points are copied
    /// into the engine's points buffer, fused, and the outputs copied into the caller's buffers,
    /// one submission per chunk and no wait; the last submission's index.
    pub(crate) fn query_resident(
        &self,
        mut qc: QueryContext<'_>,
        q: &DeviceQuery<'_>,
    ) -> Result<wgpu::SubmissionIndex, GpuError> {
        use wgpu::BufferUsages as U;
        let (ctx, frame) = (qc.ctx, qc.frame);
        let n = q.count as u64;
        let layout = DeviceLayout::of(&frame.info);
        check("points", &q.points, n * 16, U::COPY_SRC)?;
        // Each wanted attribute output: its set, the caller's slice and the row stride (the
        // layout's, which is the set's pair-packed row).
        let mut outputs: Vec<(&GpuAttrSet, DeviceSlice<'_>, u64)> = Vec::new();
        for (what, slice, kind, stride) in [
            ("features", q.features, SetKind::Features, layout.features),
            ("instance", q.instance, SetKind::Instance, layout.instance),
            ("color", q.color, SetKind::Color, layout.color),
        ] {
            let Some(slice) = slice else { continue };
            let (Some(stride), Some(set)) = (stride, frame.sets.iter().find(|s| s.kind == kind)) else {
                return Err(GpuError::CallerBuffer { what, message: format!("the frame has no {what} to write") });
            };
            check(what, &slice, n * stride, U::COPY_DST)?;
            outputs.push((set, slice, stride));
        }
        for (what, slice, stride) in [("dist", q.dist, layout.dist), ("valid", q.valid, layout.valid)] {
            if let Some(slice) = slice {
                check(what, &slice, n * stride, U::COPY_DST)?;
            }
        }
        let wanted: Vec<&GpuAttrSet> = outputs.iter().map(|(set, _, _)| *set).collect();
        let max_pairs = wanted.iter().map(|s| s.pairs).max().unwrap_or(1);
        let chunk = qc.chunk(max_pairs, self.geometry.width) as u64;
        if n == 0 {
            return Ok(ctx.queue.submit([]));
        }
        ctx.scoped("a device-resident query", || {
            let mut start = 0u64;
            let mut last = None;
            while start < n {
                let m = chunk.min(n - start);
                let source = Points::Device { buffer: q.points.buffer, offset: q.points.offset + start * 16, count: m };
                let mut g = self.encode_geometry(&mut qc, source, None);
                let outs = self.encode_attributes(&mut qc, &mut g, &wanted, m);
                let Geometry { mut encoder, dist, valid, .. } = g;
                let mut copy = |src: &wgpu::Buffer, dst: &DeviceSlice<'_>, stride: u64| {
                    encoder.copy_buffer_to_buffer(src, 0, dst.buffer, dst.offset + start * stride, Some(m * stride));
                };
                if let Some(d) = &q.dist {
                    copy(&dist, d, layout.dist);
                }
                if let Some(v) = &q.valid {
                    copy(&valid, v, layout.valid);
                }
                for ((_, dst, stride), src) in outputs.iter().zip(&outs) {
                    copy(src, dst, *stride);
                }
                last = Some(ctx.queue.submit([encoder.finish()]));
                start += m;
            }
            Ok(last.expect("one submission at least"))
        })
    }
}
