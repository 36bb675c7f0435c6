//! Host side of `shaders/fps.wgsl`: farthest point sampling in one submission, in one
//! workgroup or across many (contract: `kernel::fps`).

use super::adapter::ByAdapter;
use super::common::{entry, uniform, GpuContext, Scratch};
use super::layout::FpsParams;
use super::shaders::{Pipeline, FPS};
use crate::kernel::fps::FpsProblem;
use crate::kernel::GpuError;

/// Most workgroups of the update pass: the select pass's single workgroup reduces this many
/// partials (four per thread); more candidates than 256 × this loop inside each thread.
const MAX_GROUPS: u32 = 1024;

/// Candidates one thread of the one-workgroup kernel walks per dispatch, at most: the picks of
/// a dispatch are this over the candidates per thread. Lavapipe returned wrong picks once one
/// invocation had walked about 65 000 (46 301 candidates, from pick 342), so half that; a
/// dispatch then still runs thousands of picks for small sets and one extra dispatch costs a
/// CPU adapter ~0.1 ms.
const WALK_PER_DISPATCH: u64 = 32_768;

/// How farthest point sampling maps onto the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FpsLayout {
    /// One workgroup loops over the picks (`fps`, one dispatch): what a CPU adapter runs
    /// fastest (lavapipe pays milliseconds per dispatch).
    Workgroup,
    /// Each pick over as many workgroups as the candidates fill, then a one-workgroup select
    /// (`fps_update`, `fps_select`; 2 k − 1 dispatches in one pass): what a hardware GPU wants.
    Workgroups,
}

impl ByAdapter for FpsLayout {
    const HARDWARE: Self = Self::Workgroups;
    const CPU_ADAPTER: Self = Self::Workgroup;
}

/// The FPS pipelines and their parameter buffer.
#[derive(Debug)]
pub(crate) struct FpsKernel {
    /// The layout in use.
    pub(crate) layout: FpsLayout,
    single: Pipeline,
    init: Pipeline,
    update: Pipeline,
    select: Pipeline,
    params: wgpu::Buffer,
}

impl FpsKernel {
    /// Builds the pipelines.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [single, init, update, select] =
            FPS.pipelines(&ctx.device, ["fps", "fps_init", "fps_update", "fps_select"])?;
        Ok(Self {
            layout: FpsLayout::for_adapter(&ctx.info),
            single,
            init,
            update,
            select,
            params: uniform(ctx, "fps params", std::mem::size_of::<FpsParams>()),
        })
    }

    /// Runs a checked problem; the buffers come from `scratch`. One compute pass: `fps` alone,
    /// or `fps_init` then per pick after the first an update over every candidate and a select.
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
        let wg = self.update.width as u64;
        let groups = match self.layout {
            FpsLayout::Workgroup => 1,
            FpsLayout::Workgroups => (points.len() as u64).div_ceil(wg).clamp(1, MAX_GROUPS as u64) as u32,
        };
        ctx.scoped("farthest point sampling", || {
            let padded: Vec<[f32; 4]> = points.iter().map(|p| [p.x, p.y, p.z, 0.0]).collect();
            let per_thread = (points.len() as u64).div_ceil(wg).max(1);
            let per_dispatch = (WALK_PER_DISPATCH / per_thread).clamp(1, k as u64) as u32;
            let params = FpsParams {
                n: points.len() as u32,
                k: k as u32,
                start: problem.start as u32,
                groups,
                per_dispatch,
                _pad0: 0,
                _pad1: 0,
                _pad2: 0,
            };
            ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
            let candidates = scratch.get(ctx, "fps candidates", padded.len() as u64 * 16, U::STORAGE | U::COPY_DST);
            ctx.queue.write_buffer(&candidates, 0, bytemuck::cast_slice(&padded));
            let nearest = scratch.get(ctx, "fps nearest", points.len() as u64 * 4, U::STORAGE);
            let picks = scratch.get(ctx, "fps picks", k as u64 * 4, U::STORAGE | U::COPY_SRC);
            let staging = scratch.get(ctx, "fps staging", k as u64 * 4, U::MAP_READ | U::COPY_DST);
            let bind = |pipeline: &Pipeline, bindings: &[(u32, &wgpu::Buffer)]| {
                ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("fps"),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &bindings.iter().map(|&(i, b)| entry(i, b)).collect::<Vec<_>>(),
                })
            };
            let p = &self.params;
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                // Dispatches in one pass run in order, each seeing the previous one's writes.
                let mut pass = encoder.begin_compute_pass(&Default::default());
                match self.layout {
                    FpsLayout::Workgroup => {
                        let state = scratch.get(ctx, "fps state", 8, U::STORAGE);
                        let init = bind(&self.init, &[(0, p), (2, &nearest), (3, &picks), (6, &state)]);
                        let single =
                            bind(&self.single, &[(0, p), (1, &candidates), (2, &nearest), (3, &picks), (6, &state)]);
                        pass.set_pipeline(&self.init);
                        pass.set_bind_group(0, &init, &[]);
                        pass.dispatch_workgroups(1, 1, 1);
                        pass.set_pipeline(&self.single);
                        pass.set_bind_group(0, &single, &[]);
                        for _ in 0..(k as u32 - 1).div_ceil(per_dispatch) {
                            pass.dispatch_workgroups(1, 1, 1);
                        }
                    }
                    FpsLayout::Workgroups => {
                        let partial_d = scratch.get(ctx, "fps partial distances", groups as u64 * 4, U::STORAGE);
                        let partial_i = scratch.get(ctx, "fps partial indices", groups as u64 * 4, U::STORAGE);
                        let state = scratch.get(ctx, "fps state", 8, U::STORAGE);
                        let init = bind(&self.init, &[(0, p), (2, &nearest), (3, &picks), (6, &state)]);
                        let partials = [(4, &partial_d), (5, &partial_i), (6, &state)];
                        let update =
                            bind(&self.update, &[&[(0, p), (1, &candidates), (2, &nearest)][..], &partials].concat());
                        let select = bind(&self.select, &[&[(0, p), (3, &picks)][..], &partials].concat());
                        pass.set_pipeline(&self.init);
                        pass.set_bind_group(0, &init, &[]);
                        pass.dispatch_workgroups(groups, 1, 1);
                        for _ in 1..k {
                            pass.set_pipeline(&self.update);
                            pass.set_bind_group(0, &update, &[]);
                            pass.dispatch_workgroups(groups, 1, 1);
                            pass.set_pipeline(&self.select);
                            pass.set_bind_group(0, &select, &[]);
                            pass.dispatch_workgroups(1, 1, 1);
                        }
                    }
                }
            }
            encoder.copy_buffer_to_buffer(&picks, 0, &staging, 0, Some(k as u64 * 4));
            ctx.queue.submit([encoder.finish()]);
            let picks = ctx.read_back(&[(&staging, k as u64 * 4)], "farthest point sampling")?;
            Ok(bytemuck::pod_collect_to_vec::<u8, u32>(&picks[0]).into_iter().map(|i| i as usize).collect())
        })
    }
}
