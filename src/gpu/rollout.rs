//! Host side of `shaders/rollout.wgsl`: one batch of MPC rollouts and their costs in one
//! dispatch (a workgroup per sample, or a thread per sample on CPU adapters for the analytic
//! models), one readback of the costs; a batch larger than one storage binding runs in chunks
//! of samples.

use std::time::Instant;

use super::adapter::ByAdapter;
use super::common::{entry, uniform, GpuContext, PassTimer, Scratch};
use super::layout::{GpuCamera, RolloutParams};
use super::shaders::{BatchDispatch, Pipeline, ROLLOUT};
use crate::kernel::rollout::{gyration, RolloutModel, RolloutProblem, RolloutTimings};
use crate::kernel::GpuError;

/// How samples map onto the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RolloutLayout {
    /// A workgroup per sample, keypoints over its threads, reductions in workgroup memory
    /// (`rollout`): what a hardware GPU wants.
    Workgroup,
    /// A thread per sample, no barriers (`rollout_per_thread`): what a CPU adapter runs fastest.
    Thread,
}

impl ByAdapter for RolloutLayout {
    const HARDWARE: Self = Self::Workgroup;
    const CPU_ADAPTER: Self = Self::Thread;
}

/// A prepared problem on the device.
#[derive(Debug)]
pub(crate) struct Prepared {
    points: wgpu::Buffer,
    targets: wgpu::Buffer,
    /// The learned push model's weights (a placeholder of 16 bytes for the other models).
    net: wgpu::Buffer,
    /// Whether the model is the learned one, which runs a workgroup per sample (a thread per
    /// keypoint, their states in workgroup memory) whatever the layout.
    learned: bool,
    /// Whether a thread walking a whole sample (`rollout_per_thread`) stays within the
    /// adapter's loop limit ([`super::adapter::loop_limit`]); where it does not, the batch runs
    /// the workgroup layout, whose threads each walk a 64th of the keypoints.
    thread_fits: bool,
    /// Everything but the batch's sample count and dispatch shape.
    params: RolloutParams,
}

/// The rollout pipelines and their parameter buffer.
#[derive(Debug)]
pub(crate) struct RolloutKernel {
    workgroup: Pipeline,
    thread: Pipeline,
    params: wgpu::Buffer,
    /// The layout in use: by adapter type unless set.
    pub(crate) layout: RolloutLayout,
    /// A batch pass's device time.
    timer: Option<PassTimer>,
}

impl RolloutKernel {
    /// Builds the pipelines; CPU adapters get [`RolloutLayout::Thread`].
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [workgroup, thread] = ROLLOUT.pipelines(&ctx.device, ["rollout", "rollout_per_thread"])?;
        Ok(Self {
            workgroup,
            thread,
            params: uniform(ctx, "rollout params", std::mem::size_of::<RolloutParams>()),
            timer: PassTimer::new(ctx, "rollout timestamps", 1),
            layout: RolloutLayout::for_adapter(&ctx.info),
        })
    }

    /// Uploads a checked problem's keypoints (with their weights) and goal pixels for the
    /// batches that follow, reusing `old`'s buffers when they are large enough. Refused where
    /// even the workgroup layout's invocations could loop past the adapter's limit.
    pub(crate) fn prepare(
        &self,
        ctx: &GpuContext,
        problem: &RolloutProblem<'_>,
        old: Option<Prepared>,
    ) -> Result<Prepared, GpuError> {
        use wgpu::BufferUsages as U;
        let c = &problem.cost;
        let k = c.points.len();
        ctx.check_binding("rollout keypoints", k as u64 * 16)?;
        // Loop iterations of one invocation with loop bounds from the problem (the network's
        // fixed-size loops are unrolled by the compiler): per step a contact search over the
        // thread's keypoints (and a 64-thread reduction in the workgroup layout), then the
        // cost's sum over them.
        let (t, k64, wg) = (problem.horizon as u64, k as u64, self.workgroup.width as u64);
        let per_thread = t * (k64 + 1) + k64;
        let (mine, halvings) = (k64.div_ceil(wg), wg.ilog2() as u64);
        let per_group = t * (mine + halvings + 1) + mine + halvings;
        let work = || format!("{k} keypoints over {} steps", problem.horizon);
        ctx.check_loops("rollouts", per_group, work, "keypoints or steps")?;
        let thread_fits = ctx.loop_limit().is_none_or(|l| per_thread <= l);
        ctx.scoped("preparing rollouts", || {
            let buffer = |old: Option<wgpu::Buffer>, label, contents: &[u8]| {
                let b = match old {
                    Some(b) if b.size() >= contents.len() as u64 => b,
                    _ => ctx.device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some(label),
                        size: (contents.len() as u64).next_multiple_of(16),
                        usage: U::STORAGE | U::COPY_DST,
                        mapped_at_creation: false,
                    }),
                };
                ctx.queue.write_buffer(&b, 0, contents);
                b
            };
            let (old_points, old_targets, old_net) =
                old.map_or((None, None, None), |p| (Some(p.points), Some(p.targets), Some(p.net)));
            let points: Vec<[f32; 4]> = c.points.iter().zip(c.weights).map(|(p, &w)| [p.x, p.y, p.z, w]).collect();
            let targets: Vec<[f32; 2]> = c.targets.iter().map(|t| t.to_array()).collect();
            // The shader's `on_rule`: 0 no rule, 1 a correction everywhere, 2 only on contact
            // (from `clearance` ahead).
            let (model, max_length, half_width, disagreement, on_rule, clearance) = match problem.model {
                RolloutModel::PickPlace => (0, 0.0, 0.0, 0.0, 0, 0.0),
                RolloutModel::Push { max_length, half_width } => (1, max_length, half_width, 0.0, 0, 0.0),
                RolloutModel::Learned { max_length, disagreement, on_rule: None } => {
                    (2, max_length, 0.0, disagreement, 0, 0.0)
                }
                RolloutModel::Learned { max_length, disagreement, on_rule: Some(r) } => match r.contact_clearance {
                    None => (2, max_length, r.half_width, disagreement, 1, 0.0),
                    Some(c) => (2, max_length, r.half_width, disagreement, 2, c),
                },
            };
            let placeholder = [0.0f32; 4];
            let weights = problem.net.map_or(&placeholder[..], |n| n.weights());
            let total: f32 = c.weights.iter().sum();
            Ok(Prepared {
                points: buffer(old_points, "rollout keypoints", bytemuck::cast_slice(&points)),
                targets: buffer(old_targets, "rollout targets", bytemuck::cast_slice(&targets)),
                net: buffer(old_net, "rollout push model", bytemuck::cast_slice(weights)),
                learned: model == 2,
                thread_fits,
                params: RolloutParams {
                    n_points: k as u32,
                    n_samples: 0,
                    horizon: problem.horizon as u32,
                    action_dim: problem.model.action_dim() as u32,
                    model,
                    row_groups: 0,
                    max_length,
                    half_width,
                    gyration: gyration(c.points, c.pivot),
                    members: problem.net.map_or(1, |n| n.members() as u32),
                    disagreement,
                    on_rule,
                    clearance,
                    _pad0: 0,
                    _pad1: 0,
                    _pad2: 0,
                    pivot: [c.pivot.x, c.pivot.y, c.pivot.z, 1.0 / total],
                    camera: GpuCamera::new(c.camera, 0),
                },
            })
        })
    }

    /// The dispatch of one batch of `n` samples from `actions` into `costs` (writes the
    /// parameter buffer: a pass may record it any number of times for batches of `n`).
    pub(crate) fn bind_batch(
        &self,
        ctx: &GpuContext,
        prepared: &Prepared,
        actions: &wgpu::Buffer,
        costs: &wgpu::Buffer,
        n: usize,
    ) -> BatchDispatch<'_> {
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as usize;
        // (pipeline, workgroups, bindings): the per-thread entry point has no learned model, so
        // its layout lacks binding 5.
        let thread = self.layout == RolloutLayout::Thread && !prepared.learned && prepared.thread_fits;
        let (pipeline, groups, bindings) = match thread {
            false => (&self.workgroup, n, 6),
            true => (&self.thread, n.div_ceil(self.thread.width as usize), 5),
        };
        let row_groups = groups.clamp(1, max_dim);
        let params = RolloutParams { n_samples: n as u32, row_groups: row_groups as u32, ..prepared.params };
        ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
        let entries = [
            entry(0, &self.params),
            entry(1, &prepared.points),
            entry(2, &prepared.targets),
            entry(3, actions),
            entry(4, costs),
            entry(5, &prepared.net),
        ];
        let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("rollout"),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries[..bindings],
        });
        BatchDispatch { pipeline, bind, x: row_groups as u32, y: groups.div_ceil(row_groups) as u32 }
    }

    /// Costs `samples` action sequences (checked by the caller) against the prepared problem;
    /// the batch's buffers come from `scratch`. A batch whose actions exceed one storage
    /// binding runs in chunks of samples, one dispatch each (normally there is one).
    pub(crate) fn run(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        prepared: &Prepared,
        actions: &[f32],
        samples: usize,
    ) -> Result<(Vec<f32>, RolloutTimings), GpuError> {
        use wgpu::BufferUsages as U;
        let per_sample = actions.len() / samples;
        ctx.check_binding("rollout actions", per_sample as u64 * 4)?;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        let chunk = (ctx.max_binding() / (per_sample as u64 * 4)).min(max_dim * max_dim).max(1) as usize;
        ctx.scoped("planning rollouts", || {
            let mut timings = RolloutTimings::default();
            let mut costs_out = Vec::with_capacity(samples);
            for first in (0..samples).step_by(chunk) {
                let t0 = Instant::now();
                let n = chunk.min(samples - first);
                let slice = &actions[first * per_sample..(first + n) * per_sample];
                let actions = scratch.get(ctx, "rollout actions", slice.len() as u64 * 4, U::STORAGE | U::COPY_DST);
                ctx.queue.write_buffer(&actions, 0, bytemuck::cast_slice(slice));
                let cost_bytes = n as u64 * 4;
                let costs = scratch.get(ctx, "rollout costs", cost_bytes, U::STORAGE | U::COPY_SRC);
                let staging = scratch.get(ctx, "rollout costs staging", cost_bytes, U::MAP_READ | U::COPY_DST);
                let batch = self.bind_batch(ctx, prepared, &actions, &costs, n);
                let mut encoder = ctx.device.create_command_encoder(&Default::default());
                {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some("rollouts"),
                        timestamp_writes: self.timer.as_ref().map(|t| t.writes(0, true, true)),
                    });
                    batch.encode(&mut pass);
                }
                encoder.copy_buffer_to_buffer(&costs, 0, &staging, 0, Some(cost_bytes));
                let stamps = self.timer.as_ref().map(|t| {
                    t.resolve(ctx, scratch, &mut encoder, 0, ("pass timestamps", "rollout timestamps staging"))
                });
                timings.upload += t0.elapsed();
                let t1 = Instant::now();
                ctx.queue.submit([encoder.finish()]);
                ctx.wait("planning rollouts")?;
                timings.compute += t1.elapsed();
                let t2 = Instant::now();
                let mut reads = vec![(&staging, cost_bytes)];
                reads.extend(stamps.as_ref().map(|b| (b, 16)));
                let bytes = ctx.read_back(&reads, "planning rollouts")?;
                costs_out.extend(bytemuck::pod_collect_to_vec::<u8, f32>(&bytes[0]));
                timings.readback += t2.elapsed();
                timings += RolloutTimings {
                    kernel: stamps.as_ref().map(|_| PassTimer::elapsed(ctx, &bytes[1])),
                    ..Default::default()
                };
            }
            Ok((costs_out, timings))
        })
    }
}
