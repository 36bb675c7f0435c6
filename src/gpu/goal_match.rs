//! Host side of `shaders/goal_match.wgsl`: every keypoint against every goal instance's cells
//! in one dispatch (one workgroup per keypoint and goal instance).

use glam::Vec2;

use super::fuse::{entry, uniform, Scratch};
use super::layout::{GpuMatch, MatchParams};
use super::shaders::GOAL_MATCH;
use super::{GpuContext, GpuError};
use crate::cpu::goal_match::inverse_norms;
use crate::plan::goal::{GoalMatch, GoalMatchProblem};

/// The matching pipeline and its parameter buffer.
#[derive(Debug)]
pub struct GoalMatchKernel {
    pipeline: wgpu::ComputePipeline,
    params: wgpu::Buffer,
}

impl GoalMatchKernel {
    /// Builds the pipeline.
    pub fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        Ok(Self {
            pipeline: GOAL_MATCH.pipelines(&ctx.device, &["goal_match"])?.remove(0),
            params: uniform(ctx, "goal match params", std::mem::size_of::<MatchParams>()),
        })
    }

    /// Runs a checked problem with at least one keypoint.
    pub fn run(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        problem: &GoalMatchProblem<'_>,
    ) -> Result<Vec<GoalMatch>, GpuError> {
        use wgpu::BufferUsages as U;
        let c = problem.channels;
        let k = problem.queries.len() / c;
        let g = problem.groups as usize;
        let map = problem.map;
        let out_bytes = (k * g * std::mem::size_of::<GpuMatch>()) as u64;
        ctx.check_binding("goal descriptor map", map.data.len() as u64 * 4)?;
        ctx.check_binding("keypoint descriptors", problem.queries.len() as u64 * 4)?;
        ctx.check_binding("goal matches", out_bytes)?;
        if g == 0 {
            return Ok(Vec::new());
        }
        ctx.scoped("goal matching", || {
            let max_dim = ctx.limits.max_compute_workgroups_per_dimension as usize;
            let row_groups = k.clamp(1, max_dim);
            let params = MatchParams {
                n_queries: k as u32,
                n_groups: g as u32,
                channels: c as u32,
                n_cells: map.width * map.height,
                map_width: map.width,
                map_height: map.height,
                image_width: problem.image.0,
                image_height: problem.image.1,
                radius: problem.settings.radius,
                temperature: problem.settings.temperature,
                row_groups: row_groups as u32,
                pad: 0,
            };
            ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
            let mut upload = |label, contents: &[u8]| {
                let b = scratch.get(ctx, label, contents.len() as u64, U::STORAGE | U::COPY_DST);
                ctx.queue.write_buffer(&b, 0, contents);
                b
            };
            let map_buf = upload("goal map", bytemuck::cast_slice(&map.data));
            let cell_inv = upload("goal cell norms", bytemuck::cast_slice(&inverse_norms(&map.data, c)));
            let groups = upload("goal cell groups", bytemuck::cast_slice(problem.cell_groups));
            let queries = upload("goal queries", bytemuck::cast_slice(problem.queries));
            let query_inv = upload("goal query norms", bytemuck::cast_slice(&inverse_norms(problem.queries, c)));
            let matches = scratch.get(ctx, "goal matches", out_bytes, U::STORAGE | U::COPY_SRC);
            let staging = scratch.get(ctx, "goal matches staging", out_bytes, U::MAP_READ | U::COPY_DST);
            let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("goal match"),
                layout: &self.pipeline.get_bind_group_layout(0),
                entries: &[
                    entry(0, &self.params),
                    entry(1, &map_buf),
                    entry(2, &cell_inv),
                    entry(3, &groups),
                    entry(4, &queries),
                    entry(5, &query_inv),
                    entry(6, &matches),
                ],
            });
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(row_groups as u32, g as u32, k.div_ceil(row_groups) as u32);
            }
            encoder.copy_buffer_to_buffer(&matches, 0, &staging, 0, Some(out_bytes));
            ctx.queue.submit([encoder.finish()]);
            let bytes = ctx.read_back(&[(&staging, out_bytes)], "goal matching")?;
            Ok(bytemuck::pod_collect_to_vec::<u8, GpuMatch>(&bytes[0])
                .into_iter()
                .map(|m| GoalMatch { cosine: m.cosine, cell: m.cell, pixel: Vec2::from(m.pixel) })
                .collect())
        })
    }
}
