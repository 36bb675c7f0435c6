//! Host side of `shaders/pile.wgsl`: a batch of pile rollouts and their costs in one dispatch,
//! a workgroup per sample, and one readback (contract: `kernel::pile`), for the sweep and the
//! learned model.

use super::common::{entry, uniform, GpuContext, Scratch};
use super::layout::PileParams;
use super::shaders::{Pipeline, PILE};
use crate::kernel::pile::PileProblem;
use crate::kernel::GpuError;

/// Most workgroups along a dispatch's x (WebGPU's default limit); more samples take rows.
const MAX_ROW: u32 = 65_535;

/// The pile pipeline and its parameter buffer.
#[derive(Debug)]
pub(crate) struct PileKernel {
    pipeline: Pipeline,
    params: wgpu::Buffer,
}

impl PileKernel {
    /// Builds the pipeline.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [pipeline] = PILE.pipelines(&ctx.device, ["pile_rollout"])?;
        Ok(Self { pipeline, params: uniform(ctx, "pile params", std::mem::size_of::<PileParams>()) })
    }

    /// Costs `samples` sequences of a checked problem (`actions` whole sequences); the buffers
    /// come from `scratch`. One submission: the particles, goal and actions written, one
    /// dispatch, the costs copied to a staging buffer and read back.
    pub(crate) fn run(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        problem: &PileProblem<'_>,
        actions: &[f32],
        samples: usize,
    ) -> Result<Vec<f32>, GpuError> {
        use wgpu::BufferUsages as U;
        if samples == 0 {
            return Ok(Vec::new());
        }
        ctx.check_binding("pile actions", actions.len() as u64 * 4)?;
        let (max_length, half_width) = problem.model.pusher();
        let row_groups = (samples as u32).min(MAX_ROW);
        let rows = (samples as u32).div_ceil(row_groups);
        ctx.scoped("pile rollouts", || {
            let params = PileParams {
                n_particles: problem.particles.len() as u32,
                n_goal: problem.goal.len() as u32,
                horizon: problem.horizon as u32,
                n_samples: samples as u32,
                max_length,
                half_width,
                row_groups,
                learned: u32::from(problem.model.net().is_some()),
            };
            ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
            let upload = |scratch: &mut Scratch, label, bytes: &[u8]| {
                let b = scratch.get(ctx, label, bytes.len() as u64, U::STORAGE | U::COPY_DST);
                ctx.queue.write_buffer(&b, 0, bytes);
                b
            };
            let flat = |v: &[glam::Vec2]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
            let particles = upload(scratch, "pile particles", bytemuck::cast_slice(&flat(problem.particles)));
            let goal = upload(scratch, "pile goal", bytemuck::cast_slice(&flat(problem.goal)));
            let batch = upload(scratch, "pile actions", bytemuck::cast_slice(actions));
            // The sweep reads no weights; its binding still needs a buffer.
            let weights = problem.model.net().map_or(&[0.0f32][..], |net| net.weights());
            let net = upload(scratch, "pile net", bytemuck::cast_slice(weights));
            let size = samples as u64 * 4;
            let costs = scratch.get(ctx, "pile costs", size, U::STORAGE | U::COPY_SRC);
            let staging = scratch.get(ctx, "pile staging", size, U::MAP_READ | U::COPY_DST);
            let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("pile"),
                layout: &self.pipeline.get_bind_group_layout(0),
                entries: &[
                    entry(0, &self.params),
                    entry(1, &particles),
                    entry(2, &goal),
                    entry(3, &batch),
                    entry(4, &costs),
                    entry(5, &net),
                ],
            });
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(row_groups, rows, 1);
            }
            encoder.copy_buffer_to_buffer(&costs, 0, &staging, 0, Some(size));
            ctx.queue.submit([encoder.finish()]);
            let out = ctx.read_back(&[(&staging, size)], "pile rollouts")?;
            Ok(bytemuck::pod_collect_to_vec::<u8, f32>(&out[0]))
        })
    }
}
