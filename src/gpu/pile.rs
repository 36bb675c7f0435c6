//! Host side of `shaders/pile.wgsl`: a batch of pile rollouts and their costs in one dispatch,
//! a workgroup per sample, and one readback (contract: `kernel::pile`), for the sweep and the
//! learned model.

use super::common::{entry, uniform, GpuContext, Scratch};
use super::layout::PileParams;
use super::shaders::{BatchDispatch, Pipeline, PILE};
use crate::kernel::pile::PileProblem;
use crate::kernel::GpuError;

/// Most workgroups along a dispatch's x (WebGPU's default limit); more samples take rows.
const MAX_ROW: u32 = 65_535;

/// A problem's particles, goal and weights on the device, and the parameters every batch shares.
pub(crate) struct PileInputs {
    particles: wgpu::Buffer,
    goal: wgpu::Buffer,
    net: wgpu::Buffer,
    params: PileParams,
}

/// The pile pipeline and its parameter buffer.
#[derive(Debug)]
pub(crate) struct PileKernel {
    pipeline: Pipeline,
    params: wgpu::Buffer,
}

/// The most loop iterations one invocation of `pile_rollout` runs on `problem` (every particle
/// near the pusher in every push, for the learned model): its share of the particles loaded,
/// swept, corrected (each scanning the pile) and written back per push, then its particles'
/// scans of the goal, its goal particles' scans of the pile and the two reductions.
/// `wg` is the pipeline's workgroup width.
fn loop_iterations(problem: &PileProblem<'_>, wg: u64) -> u64 {
    let (n, g, t) = (problem.particles.len() as u64, problem.goal.len() as u64, problem.horizon as u64);
    let (mine, goals) = (n.div_ceil(wg), g.div_ceil(wg));
    let push = if problem.model.net().is_some() { mine + mine * (n + 1) + mine } else { mine };
    mine + t * push + mine * (g + 1) + goals * (n + 1) + 2 * wg.ilog2() as u64
}

impl PileKernel {
    /// Builds the pipeline.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [pipeline] = PILE.pipelines(&ctx.device, ["pile_rollout"])?;
        Ok(Self { pipeline, params: uniform(ctx, "pile params", std::mem::size_of::<PileParams>()) })
    }

    /// Uploads a checked problem's particles, goal and weights (buffers from `scratch`), for
    /// any number of batches. Refused where an invocation could run past the adapter's loop
    /// limit ([`super::adapter::loop_limit`]), whose results would be wrong.
    pub(crate) fn inputs(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        problem: &PileProblem<'_>,
    ) -> Result<PileInputs, GpuError> {
        use wgpu::BufferUsages as U;
        ctx.check_loops(
            "pile rollouts",
            loop_iterations(problem, self.pipeline.width as u64),
            || {
                let model = if problem.model.net().is_some() { "the learned model" } else { "the sweep" };
                let (n, g, t) = (problem.particles.len(), problem.goal.len(), problem.horizon);
                format!("{n} particles, {g} goal particles and {t} pushes ({model})")
            },
            "particles or pushes",
        )?;
        let mut upload = |label, bytes: &[u8]| {
            let b = scratch.get(ctx, label, bytes.len() as u64, U::STORAGE | U::COPY_DST);
            ctx.queue.write_buffer(&b, 0, bytes);
            b
        };
        let flat = |v: &[glam::Vec2]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
        let particles = upload("pile particles", bytemuck::cast_slice(&flat(problem.particles)));
        let goal = upload("pile goal", bytemuck::cast_slice(&flat(problem.goal)));
        // The sweep reads no weights; its binding still needs a buffer.
        let weights = problem.model.net().map_or(&[0.0f32][..], |net| net.weights());
        let net = upload("pile net", bytemuck::cast_slice(weights));
        let (max_length, half_width) = problem.model.pusher();
        let params = PileParams {
            n_particles: problem.particles.len() as u32,
            n_goal: problem.goal.len() as u32,
            horizon: problem.horizon as u32,
            n_samples: 0,
            max_length,
            half_width,
            row_groups: 0,
            learned: u32::from(problem.model.net().is_some()),
        };
        Ok(PileInputs { particles, goal, net, params })
    }

    /// The dispatch of one batch of `samples` (at least one) sequences from `actions` into
    /// `costs` (writes the parameter buffer: a pass may record it any number of times for
    /// batches of `samples`).
    pub(crate) fn bind_batch(
        &self,
        ctx: &GpuContext,
        inputs: &PileInputs,
        actions: &wgpu::Buffer,
        costs: &wgpu::Buffer,
        samples: usize,
    ) -> BatchDispatch<'_> {
        let row_groups = (samples as u32).clamp(1, MAX_ROW);
        let rows = (samples as u32).div_ceil(row_groups);
        let params = PileParams { n_samples: samples as u32, row_groups, ..inputs.params };
        ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
        let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("pile"),
            layout: &self.pipeline.get_bind_group_layout(0),
            entries: &[
                entry(0, &self.params),
                entry(1, &inputs.particles),
                entry(2, &inputs.goal),
                entry(3, actions),
                entry(4, costs),
                entry(5, &inputs.net),
            ],
        });
        BatchDispatch { pipeline: &self.pipeline, bind, x: row_groups, y: rows }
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
        if samples == 0 {
            return Ok(Vec::new());
        }
        let inputs = ctx.scoped("pile rollouts", || self.inputs(ctx, scratch, problem))?;
        self.costs(ctx, scratch, &inputs, actions, samples)
    }

    /// [`Self::run`] on inputs already uploaded ([`Self::inputs`]): a host-driven solve costs
    /// every iteration's batch against the same inputs. `samples` is at least one.
    pub(crate) fn costs(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        inputs: &PileInputs,
        actions: &[f32],
        samples: usize,
    ) -> Result<Vec<f32>, GpuError> {
        use wgpu::BufferUsages as U;
        ctx.check_binding("pile actions", actions.len() as u64 * 4)?;
        ctx.scoped("pile rollouts", || {
            let batch = scratch.get(ctx, "pile actions", actions.len() as u64 * 4, U::STORAGE | U::COPY_DST);
            ctx.queue.write_buffer(&batch, 0, bytemuck::cast_slice(actions));
            let size = samples as u64 * 4;
            let costs = scratch.get(ctx, "pile costs", size, U::STORAGE | U::COPY_SRC);
            let staging = scratch.get(ctx, "pile staging", size, U::MAP_READ | U::COPY_DST);
            let dispatch = self.bind_batch(ctx, inputs, &batch, &costs, samples);
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                dispatch.encode(&mut pass);
            }
            encoder.copy_buffer_to_buffer(&costs, 0, &staging, 0, Some(size));
            ctx.queue.submit([encoder.finish()]);
            let out = ctx.read_back(&[(&staging, size)], "pile rollouts")?;
            Ok(bytemuck::pod_collect_to_vec::<u8, f32>(&out[0]))
        })
    }
}
