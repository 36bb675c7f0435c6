//! Host side of `shaders/mpc.wgsl`: a whole MPC solve (contract: `kernel::mpc`) recorded as one
//! compute pass (per iteration `mpc_sample`, a batch kernel over the batch, `mpc_update`) and
//! submitted once; the best sequence, its cost and the history come back in one readback. The
//! batch kernel is the rollout kernel (`gpu::rollout`) or the pile kernel (`gpu::pile`).

use std::time::Instant;

use super::adapter::ByAdapter;
use super::common::{entry, uniform, GpuContext, PassTimer, Scratch};
use super::layout::MpcParams;
use super::shaders::{BatchDispatch, Pipeline, MPC};
use crate::kernel::mpc::{sample_seed, MpcProblem, MpcSolution, MpcTimings, Optimizer, MAX_ACTION_DIM};
use crate::kernel::{GpuError, RolloutTimings};

/// The constant `Rng::new` folds into a seed (its initial state is `seed ^` this).
const RNG_SEED_XOR: u64 = 0x5DEE_CE66_D1CE_4E5B;

/// Who drives an MPC solve on the GPU backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MpcDriver {
    /// The host: per iteration it samples, submits the rollouts, reads the costs back and
    /// updates (`kernel::mpc::solve`); what a CPU adapter runs fastest (lavapipe runs the
    /// device sampler's emulated 64-bit streams and the update's barriers slowly).
    Host,
    /// The device: every iteration recorded in one submission, one readback (`mpc.wgsl`);
    /// what a hardware GPU wants.
    Device,
}

impl ByAdapter for MpcDriver {
    const HARDWARE: Self = Self::Device;
    const CPU_ADAPTER: Self = Self::Host;
}

/// The sampling and update pipelines and their parameter buffer.
#[derive(Debug)]
pub(crate) struct MpcKernel {
    /// The driver in use.
    pub(crate) driver: MpcDriver,
    sample: Pipeline,
    update: Pipeline,
    params: wgpu::Buffer,
    /// The solve pass's device time.
    timer: Option<PassTimer>,
}

impl MpcKernel {
    /// Builds the pipelines.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [sample, update] = MPC.pipelines(&ctx.device, ["mpc_sample", "mpc_update"])?;
        Ok(Self {
            driver: MpcDriver::for_adapter(&ctx.info),
            sample,
            update,
            params: uniform(ctx, "mpc params", std::mem::size_of::<MpcParams>()),
            timer: PassTimer::new(ctx, "mpc timestamps", 1),
        })
    }

    /// Whether the device can run `problem` in one submission: its batch in one binding and
    /// dispatch, at most [`MAX_ACTION_DIM`] numbers per action, and the update's loops within
    /// the adapter's loop limit ([`super::adapter::loop_limit`]). Otherwise the backend drives
    /// the solve from the host, whose update runs on the CPU.
    pub(crate) fn fits(&self, ctx: &GpuContext, problem: &MpcProblem<'_>) -> bool {
        let batch = (problem.samples * problem.per_sample()) as u64 * 4;
        let seeds = (problem.samples * problem.iterations()) as u64 * 8;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as usize;
        problem.action_dim() <= MAX_ACTION_DIM
            && batch.max(seeds) <= ctx.max_binding()
            && problem.samples.div_ceil(64) <= max_dim
            && problem.samples <= max_dim
            && ctx.loop_limit().is_none_or(|limit| update_loops(problem, self.update.width as u64) <= limit)
    }

    /// Runs a checked problem that [`Self::fits`]; `batch_kernel(batch, costs)` binds the
    /// kernel that costs a batch of `problem.samples` sequences from the first buffer into the
    /// second.
    pub(crate) fn run<'k>(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        problem: &MpcProblem<'_>,
        batch_kernel: impl FnOnce(&wgpu::Buffer, &wgpu::Buffer) -> BatchDispatch<'k>,
    ) -> Result<MpcSolution, GpuError> {
        use wgpu::BufferUsages as U;
        let t0 = Instant::now();
        let (m, per, a, n) = (problem.samples, problem.per_sample(), problem.action_dim(), problem.iterations());
        let (mppi, temperature) = match problem.optimizer {
            Optimizer::Mppi { temperature } => (1, temperature),
            Optimizer::Best => (0, 1.0),
        };
        let beta = problem.smoothing;
        let params = MpcParams {
            samples: m as u32,
            per: per as u32,
            action_dim: a as u32,
            iterations: n as u32,
            smoothing: beta,
            fresh: (1.0 - beta * beta).sqrt(),
            mppi,
            temperature,
        };
        // Every stream's initial state, as `Rng::new(sample_seed(base, m))` sets it.
        let seeds: Vec<[u32; 2]> = problem
            .bases
            .iter()
            .flat_map(|&base| {
                (0..m).map(move |i| {
                    let s = sample_seed(base, i) ^ RNG_SEED_XOR;
                    [s as u32, (s >> 32) as u32]
                })
            })
            .collect();
        let consts: Vec<f32> = [problem.lower, problem.upper, problem.noise, problem.scales]
            .iter()
            .flat_map(|v| v.iter().copied())
            .collect();
        // Iteration 0, no best cost yet (F32_MAX: the kernel's "none"), the history, the best
        // sequence (the start until a finite cost is seen).
        let mut result = vec![0.0f32; 2 + n + per];
        result[1] = f32::MAX;
        result[2 + n..].copy_from_slice(problem.nominal);
        ctx.scoped("an MPC solve", || {
            ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
            let mut upload = |label, contents: &[u8], usage| {
                let b = scratch.get(ctx, label, contents.len() as u64, usage | U::COPY_DST);
                ctx.queue.write_buffer(&b, 0, contents);
                b
            };
            let consts = upload("mpc consts", bytemuck::cast_slice(&consts), U::STORAGE);
            let seeds = upload("mpc seeds", bytemuck::cast_slice(&seeds), U::STORAGE);
            let nominal = upload("mpc nominal", bytemuck::cast_slice(problem.nominal), U::STORAGE);
            let result_buf = upload("mpc result", bytemuck::cast_slice(&result), U::STORAGE | U::COPY_SRC);
            let batch = scratch.get(ctx, "mpc batch", (m * per) as u64 * 4, U::STORAGE);
            let costs = scratch.get(ctx, "mpc costs", m as u64 * 4, U::STORAGE);
            let weights = scratch.get(ctx, "mpc weights", m as u64 * 4, U::STORAGE);
            let result_bytes = result.len() as u64 * 4;
            let staging = scratch.get(ctx, "mpc result staging", result_bytes, U::MAP_READ | U::COPY_DST);
            let sample_bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("mpc sample"),
                layout: &self.sample.get_bind_group_layout(0),
                entries: &[
                    entry(0, &self.params),
                    entry(1, &consts),
                    entry(2, &seeds),
                    entry(3, &nominal),
                    entry(4, &batch),
                    entry(6, &result_buf),
                ],
            });
            let update_bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("mpc update"),
                layout: &self.update.get_bind_group_layout(0),
                entries: &[
                    entry(0, &self.params),
                    entry(1, &consts),
                    entry(3, &nominal),
                    entry(4, &batch),
                    entry(5, &costs),
                    entry(6, &result_buf),
                    entry(7, &weights),
                ],
            });
            let rollouts = batch_kernel(&batch, &costs);
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                // Dispatches in one pass run in order, each seeing the previous one's writes.
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("mpc solve"),
                    timestamp_writes: self.timer.as_ref().map(|t| t.writes(0, true, true)),
                });
                for _ in 0..n {
                    pass.set_pipeline(&self.sample);
                    pass.set_bind_group(0, &sample_bind, &[]);
                    pass.dispatch_workgroups(m.div_ceil(self.sample.width as usize) as u32, 1, 1);
                    rollouts.encode(&mut pass);
                    pass.set_pipeline(&self.update);
                    pass.set_bind_group(0, &update_bind, &[]);
                    pass.dispatch_workgroups(1, 1, 1);
                }
            }
            encoder.copy_buffer_to_buffer(&result_buf, 0, &staging, 0, Some(result_bytes));
            let stamps = self
                .timer
                .as_ref()
                .map(|t| t.resolve(ctx, scratch, &mut encoder, 0, ("pass timestamps", "mpc timestamps staging")));
            let upload_time = t0.elapsed();
            let t1 = Instant::now();
            ctx.queue.submit([encoder.finish()]);
            let mut mapped = vec![(&staging, result_bytes)];
            mapped.extend(stamps.as_ref().map(|b| (b, 16)));
            ctx.map_read(&mapped, "an MPC solve")?;
            let compute = t1.elapsed();
            let t2 = Instant::now();
            let bytes = GpuContext::copy_mapped(&mapped, "an MPC solve")?;
            let kernel = stamps.as_ref().map(|_| PassTimer::elapsed(ctx, &bytes[1]));
            let out: Vec<f32> = bytemuck::pod_collect_to_vec(&bytes[0]);
            let none = |c: f32| if c == f32::MAX { f32::INFINITY } else { c };
            let timings = MpcTimings {
                rollout: RolloutTimings { upload: upload_time, compute, readback: t2.elapsed(), kernel },
                round_trips: 1,
                ..MpcTimings::default()
            };
            Ok(MpcSolution {
                best: out[2 + n..].to_vec(),
                best_cost: none(out[1]),
                history: out[2..2 + n].iter().map(|&c| none(c)).collect(),
                timings,
            })
        })
    }
}

/// The most loop iterations one of `mpc_update`'s `wg` threads runs for `problem`: two walks
/// over the samples' costs, then for each of its numbers of the sequence the MPPI average over
/// every sample, and the workgroup reductions' halvings. `mpc_sample` loops over one sequence,
/// fewer.
fn update_loops(problem: &MpcProblem<'_>, wg: u64) -> u64 {
    let (m, per) = (problem.samples as u64, problem.per_sample() as u64);
    let average = match problem.optimizer {
        Optimizer::Mppi { .. } => per.div_ceil(wg) * m,
        Optimizer::Best => per.div_ceil(wg),
    };
    2 * m.div_ceil(wg) + average + 3 * wg.ilog2() as u64
}
