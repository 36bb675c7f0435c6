//! Host side of `shaders/fps.wgsl`: farthest point sampling in one dispatch (contract:
//! `kernel::fps`).

use super::common::{entry, uniform, GpuContext, Scratch};
use super::layout::FpsParams;
use super::shaders::{Pipeline, FPS};
use crate::kernel::fps::FpsProblem;
use crate::kernel::GpuError;

/// The FPS pipeline and its parameter buffer.
#[derive(Debug)]
pub(crate) struct FpsKernel {
    pipeline: Pipeline,
    params: wgpu::Buffer,
}

impl FpsKernel {
    /// Builds the pipeline.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [pipeline] = FPS.pipelines(&ctx.device, ["fps"])?;
        Ok(Self { pipeline, params: uniform(ctx, "fps params", std::mem::size_of::<FpsParams>()) })
    }

    /// Runs a checked problem; the buffers come from `scratch`.
    pub(crate) fn run(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        problem: &FpsProblem<'_>,
    ) -> Result<Vec<usize>, GpuError> {
        use wgpu::BufferUsages as U;
        let (points, k) = (problem.points, problem.picks());
        if k == 0 {
            return Ok(Vec::new());
        }
        ctx.check_binding("FPS candidates", points.len() as u64 * 16)?;
        ctx.scoped("farthest point sampling", || {
            let padded: Vec<[f32; 4]> = points.iter().map(|p| [p.x, p.y, p.z, 0.0]).collect();
            let params = FpsParams { n: points.len() as u32, k: k as u32, start: problem.start as u32, _pad0: 0 };
            ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
            let candidates = scratch.get(ctx, "fps candidates", padded.len() as u64 * 16, U::STORAGE | U::COPY_DST);
            ctx.queue.write_buffer(&candidates, 0, bytemuck::cast_slice(&padded));
            let nearest = scratch.get(ctx, "fps nearest", points.len() as u64 * 4, U::STORAGE);
            let picks = scratch.get(ctx, "fps picks", k as u64 * 4, U::STORAGE | U::COPY_SRC);
            let staging = scratch.get(ctx, "fps staging", k as u64 * 4, U::MAP_READ | U::COPY_DST);
            let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("fps"),
                layout: &self.pipeline.get_bind_group_layout(0),
                entries: &[entry(0, &self.params), entry(1, &candidates), entry(2, &nearest), entry(3, &picks)],
            });
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(1, 1, 1);
            }
            encoder.copy_buffer_to_buffer(&picks, 0, &staging, 0, Some(k as u64 * 4));
            ctx.queue.submit([encoder.finish()]);
            let picks = ctx.read_back(&[(&staging, k as u64 * 4)], "farthest point sampling")?;
            Ok(bytemuck::pod_collect_to_vec::<u8, u32>(&picks[0]).into_iter().map(|i| i as usize).collect())
        })
    }
}
