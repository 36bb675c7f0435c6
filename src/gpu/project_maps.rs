//! Host side of `shaders/project_maps.wgsl`: projects each view's descriptor map C → k on the
//! device, writing straight into the frame's pair-packed attribute buffer.

use wgpu::util::DeviceExt;

use super::common::{dispatch_2d, entry, GpuContext};
use super::layout::ProjectParams;
use super::shaders::{Pipeline, PROJECT_MAPS};
use crate::kernel::{GpuError, Projection};

/// Where the cells to project are.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Cells<'a> {
    /// On the host, row-major `n × C`.
    Host(&'a [f32]),
    /// On the device: `n` rows of C floats from a byte offset of a buffer (`COPY_SRC` usage).
    Device {
        /// The buffer.
        buffer: &'a wgpu::Buffer,
        /// Byte offset of the first cell.
        offset: u64,
        /// Cells.
        n: usize,
    },
}

impl Cells<'_> {
    fn len(&self, c: usize) -> usize {
        match self {
            Cells::Host(v) => v.len() / c,
            Cells::Device { n, .. } => *n,
        }
    }
}

/// One map to project: its cells, and where its projected cells go (a buffer and a byte
/// offset).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Projected<'a> {
    /// The cells.
    pub(crate) cells: Cells<'a>,
    /// The destination buffer (`COPY_DST` usage).
    pub(crate) dest: &'a wgpu::Buffer,
    /// Byte offset in it.
    pub(crate) offset: u64,
}

/// The projection pipeline.
#[derive(Debug)]
pub(crate) struct ProjectKernel {
    pipeline: Pipeline,
    params: wgpu::Buffer,
}

impl ProjectKernel {
    /// Builds the pipeline.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [pipeline] = PROJECT_MAPS.pipelines(&ctx.device, ["project"])?;
        let params = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("project params"),
            size: std::mem::size_of::<ProjectParams>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(Self { pipeline, params })
    }

    /// Projects each job's cells (`n × C`, on the host or the device) and writes `n × stride`
    /// floats (k rounded up to even, padding zero) into its destination at its byte offset. The
    /// transposed matrix, the chunk buffers and the bind group are made once for all jobs; the
    /// cells are split into chunks that fit one binding and one dispatch, each chunk one
    /// submission (queue order keeps a chunk's writes after the one before), and the host waits
    /// once, at the end.
    pub(crate) fn project(
        &self,
        ctx: &GpuContext,
        jobs: &[Projected<'_>],
        projection: &Projection,
    ) -> Result<(), GpuError> {
        let (c, k) = (projection.in_channels(), projection.out_channels());
        let stride = k.next_multiple_of(2);
        let Some(most) = jobs.iter().map(|j| j.cells.len(c)).max() else { return Ok(()) };
        let wg = self.pipeline.width as u64;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        let binding = ctx.max_binding();
        let per_chunk = (binding / (c.max(stride) as u64 * 4))
            .min(max_dim * max_dim * wg / stride as u64)
            .clamp(1, 1 << 20) as usize;
        // Transposed (C × k): the kernel's threads of one cell then read consecutive weights.
        let m = projection.matrix();
        let transposed: Vec<f32> = (0..c * k).map(|t| m[(t % k) * c + t / k]).collect();
        let matrix = ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("projection matrix (transposed)"),
            contents: bytemuck::cast_slice(&transposed),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let chunk_cells = per_chunk.min(most);
        let input = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("projection input"),
            size: (chunk_cells * c * 4).max(16) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let output = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("projection output"),
            size: (chunk_cells * stride * 4).max(16) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("project"),
            layout: &self.pipeline.get_bind_group_layout(0),
            entries: &[entry(0, &self.params), entry(1, &input), entry(2, &matrix), entry(3, &output)],
        });
        for job in jobs {
            let n = job.cells.len(c);
            let mut start = 0;
            while start < n {
                let m = chunk_cells.min(n - start);
                let threads = (m * stride) as u64;
                let (x, y) = dispatch_2d(threads, wg, max_dim);
                let p = ProjectParams {
                    n_cells: m as u32,
                    in_channels: c as u32,
                    out_channels: k as u32,
                    out_stride: stride as u32,
                    row_threads: (x * wg) as u32,
                    _pad0: 0,
                    _pad1: 0,
                    _pad2: 0,
                };
                ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&p));
                let mut encoder = ctx.device.create_command_encoder(&Default::default());
                match job.cells {
                    Cells::Host(v) => {
                        ctx.queue.write_buffer(&input, 0, bytemuck::cast_slice(&v[start * c..(start + m) * c]))
                    }
                    Cells::Device { buffer, offset, .. } => encoder.copy_buffer_to_buffer(
                        buffer,
                        offset + (start * c * 4) as u64,
                        &input,
                        0,
                        Some((m * c * 4) as u64),
                    ),
                }
                {
                    let mut pass = encoder.begin_compute_pass(&Default::default());
                    pass.set_pipeline(&self.pipeline);
                    pass.set_bind_group(0, &bind, &[]);
                    pass.dispatch_workgroups(x as u32, y as u32, 1);
                }
                encoder.copy_buffer_to_buffer(
                    &output,
                    0,
                    job.dest,
                    job.offset + (start * stride * 4) as u64,
                    Some(threads * 4),
                );
                ctx.queue.submit([encoder.finish()]);
                start += m;
            }
        }
        ctx.wait("projecting descriptor maps")
    }
}
