//! Host side of `shaders/track.wgsl`: one frame's tracking optimisation for every instance,
//! recorded as one compute pass (per iteration one `keypoint_terms` dispatch over all
//! keypoints and one `adam_step` dispatch, a workgroup per instance) and submitted once; the best
//! motions, their terms and the loss history come back in one readback.

use glam::Vec3;

use super::common::{entry, uniform, GpuContext, PassTimer, Scratch};
use super::frame::FeatureBinding;
use super::layout::{GpuMotion, GpuSpan, GpuTerm, TrackParams};
use super::shaders::{Pipeline, TRACK};
use crate::kernel::fuse::{FieldParams, Normalization, EPS};
use crate::kernel::track::{KeypointTerm, Motion, TrackProblem, TrackSolution};
use crate::kernel::GpuError;

/// The tracking pipelines, their parameter buffer and the stand-in for the maps binding a run
/// does not read.
#[derive(Debug)]
pub(crate) struct TrackKernel {
    terms: Pipeline,
    adam: Pipeline,
    final_loss: Pipeline,
    params: wgpu::Buffer,
    unused_maps: wgpu::Buffer,
    /// The solve pass's device time.
    timer: Option<PassTimer>,
}

fn vec4(v: Vec3) -> [f32; 4] {
    [v.x, v.y, v.z, 0.0]
}

impl TrackKernel {
    /// Builds the pipelines.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [terms, adam, final_loss] = TRACK.pipelines(&ctx.device, ["keypoint_terms", "adam_step", "final_loss"])?;
        Ok(Self {
            terms,
            adam,
            final_loss,
            params: uniform(ctx, "track params", std::mem::size_of::<TrackParams>()),
            timer: PassTimer::new(ctx, "tracking timestamps", 1),
            unused_maps: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("unused maps"),
                size: 16,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: false,
            }),
        })
    }

    /// Runs `problem` against the frame's maps; the per-problem buffers come from `scratch`
    /// and are reused from frame to frame.
    pub(crate) fn run(
        &self,
        ctx: &GpuContext,
        maps: FeatureBinding<'_>,
        scratch: &mut Scratch,
        problem: &TrackProblem<'_>,
        params: &FieldParams,
    ) -> Result<TrackSolution, GpuError> {
        use wgpu::BufferUsages as U;
        let k = problem.points.len();
        let n = problem.spans.len();
        let pairs = maps.pairs as usize;
        let iterations = problem.settings.iterations as usize;
        let term_bytes = (k * std::mem::size_of::<GpuTerm>()) as u64;
        let motion_bytes = (n * std::mem::size_of::<GpuMotion>()) as u64;
        let loss_bytes = ((iterations + 1) * n * 4) as u64;
        ctx.check_binding("reference descriptors", (k * pairs * 8) as u64)?;
        ctx.check_binding("keypoint terms", term_bytes)?;
        ctx.scoped("tracking keypoints", || {
            let t0 = std::time::Instant::now();
            let mut upload = |label, contents: &[u8], usage| {
                let b = scratch.get(ctx, label, contents.len() as u64, usage | U::COPY_DST);
                ctx.queue.write_buffer(&b, 0, contents);
                b
            };
            let max_dim = ctx.limits.max_compute_workgroups_per_dimension as usize;
            let row_groups = k.clamp(1, max_dim);
            let s = &problem.settings;
            let uniform = TrackParams {
                n_points: k as u32,
                n_views: maps.n_views,
                n_instances: n as u32,
                pairs: maps.pairs,
                mu: params.mu,
                eps: EPS,
                far: params.far,
                normalized: (params.normalization == Normalization::Weighted) as u32,
                f16_maps: maps.f16 as u32,
                row_groups: row_groups as u32,
                free_weight: s.free_weight,
                regularizer: s.regularizer,
                learning_rate: s.learning_rate,
                beta1: s.beta1,
                beta2: s.beta2,
                epsilon: s.epsilon,
                tolerance: s.tolerance,
                patience: s.patience,
                _pad0: 0,
                _pad1: 0,
            };
            ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&uniform));
            let points: Vec<[f32; 4]> = problem.points.iter().map(|&p| vec4(p)).collect();
            let points = upload("track keypoints", bytemuck::cast_slice(&points), U::STORAGE);
            // References pair-packed like the maps, the odd channel's partner zero.
            let c = problem.channels;
            let mut refs = vec![0.0f32; k * pairs * 2];
            for (row, src) in refs.chunks_exact_mut(pairs * 2).zip(problem.references.chunks_exact(c)) {
                row[..c].copy_from_slice(src);
            }
            let refs = upload("track references", bytemuck::cast_slice(&refs), U::STORAGE);
            let mut owner = vec![0u32; k];
            for (i, span) in problem.spans.iter().enumerate() {
                owner[span.begin as usize..span.end as usize].fill(i as u32);
            }
            let owner = upload("track owners", bytemuck::cast_slice(&owner), U::STORAGE);
            let spans: Vec<GpuSpan> = problem
                .spans
                .iter()
                .map(|s| GpuSpan { begin: s.begin, end: s.end, _pad0: 0, _pad1: 0, pivot: vec4(s.pivot) })
                .collect();
            let spans = upload("track spans", bytemuck::cast_slice(&spans), U::STORAGE);
            let motions: Vec<GpuMotion> = problem
                .start
                .iter()
                .map(|m| GpuMotion { t: vec4(m.t), omega: vec4(m.omega), ..bytemuck::Zeroable::zeroed() })
                .collect();
            let motions = upload("track motions", bytemuck::cast_slice(&motions), U::STORAGE | U::COPY_SRC);
            let terms = scratch.get(ctx, "track terms", term_bytes, U::STORAGE | U::COPY_SRC);
            let losses = scratch.get(ctx, "track losses", loss_bytes, U::STORAGE | U::COPY_SRC);
            let (maps_f32, maps_f16) =
                if maps.f16 { (&self.unused_maps, maps.maps) } else { (maps.maps, &self.unused_maps) };
            let terms_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("keypoint terms"),
                layout: &self.terms.get_bind_group_layout(0),
                entries: &[
                    entry(0, &self.params),
                    entry(1, maps.cameras),
                    entry(2, maps.depth),
                    entry(3, maps.meta),
                    entry(4, maps_f32),
                    entry(5, maps_f16),
                    entry(6, &points),
                    entry(7, &refs),
                    entry(8, &owner),
                    entry(9, &spans),
                    entry(10, &motions),
                    entry(11, &terms),
                ],
            });
            let reduce_group = |pipeline: &Pipeline| {
                ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("instance loss"),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &[
                        entry(0, &self.params),
                        entry(9, &spans),
                        entry(10, &motions),
                        entry(11, &terms),
                        entry(12, &losses),
                    ],
                })
            };
            let adam_group = reduce_group(&self.adam);
            let final_group = reduce_group(&self.final_loss);
            let (gx, gy) = (row_groups as u32, k.div_ceil(row_groups) as u32);
            // A workgroup per instance: its threads sum the instance's keypoint terms.
            let instance_groups = n as u32;
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("tracking"),
                    timestamp_writes: self.timer.as_ref().map(|t| t.writes(0, true, true)),
                });
                for it in 0..=iterations {
                    pass.set_pipeline(&self.terms);
                    pass.set_bind_group(0, &terms_group, &[]);
                    pass.dispatch_workgroups(gx, gy, 1);
                    let (pipeline, group) =
                        if it < iterations { (&self.adam, &adam_group) } else { (&self.final_loss, &final_group) };
                    pass.set_pipeline(pipeline);
                    pass.set_bind_group(0, group, &[]);
                    pass.dispatch_workgroups(instance_groups, 1, 1);
                }
                // The terms at the best motion, which `final_loss` made current.
                pass.set_pipeline(&self.terms);
                pass.set_bind_group(0, &terms_group, &[]);
                pass.dispatch_workgroups(gx, gy, 1);
            }
            let staging = U::MAP_READ | U::COPY_DST;
            let reads = [
                (scratch.get(ctx, "track motions staging", motion_bytes, staging), &motions, motion_bytes),
                (scratch.get(ctx, "track terms staging", term_bytes, staging), &terms, term_bytes),
                (scratch.get(ctx, "track losses staging", loss_bytes, staging), &losses, loss_bytes),
            ];
            for (dst, src, bytes) in &reads {
                encoder.copy_buffer_to_buffer(src, 0, dst, 0, Some(*bytes));
            }
            let stamps = self
                .timer
                .as_ref()
                .map(|t| t.resolve(ctx, scratch, &mut encoder, 0, ("pass timestamps", "tracking timestamps staging")));
            let upload_time = t0.elapsed();
            let t1 = std::time::Instant::now();
            ctx.queue.submit([encoder.finish()]);
            let mut mapped: Vec<(&wgpu::Buffer, u64)> = reads.iter().map(|(b, _, bytes)| (b, *bytes)).collect();
            mapped.extend(stamps.as_ref().map(|b| (b, 16)));
            ctx.map_read(&mapped, "tracking keypoints")?;
            let compute = t1.elapsed();
            let t2 = std::time::Instant::now();
            let bytes = GpuContext::copy_mapped(&mapped, "tracking keypoints")?;
            let motions: Vec<Motion> = bytemuck::pod_collect_to_vec::<u8, GpuMotion>(&bytes[0])
                .iter()
                .map(|m| Motion { t: Vec3::from_slice(&m.t[..3]), omega: Vec3::from_slice(&m.omega[..3]) })
                .collect();
            let terms = bytemuck::pod_collect_to_vec::<u8, GpuTerm>(&bytes[1])
                .iter()
                .map(|t| KeypointTerm {
                    point: Vec3::from_slice(&t.point_desc[..3]),
                    desc: t.point_desc[3],
                    free: t.grad_t_free[3],
                    grad_x: Vec3::from_slice(&t.grad_t_free[..3]),
                    grad_omega: Vec3::from_slice(&t.grad_omega_cosine[..3]),
                    views: t.views,
                    cosine: t.grad_omega_cosine[3],
                })
                .collect();
            let loss = bytemuck::pod_collect_to_vec::<u8, f32>(&bytes[2]);
            let timings = crate::kernel::track::TrackTimings {
                upload: upload_time,
                compute,
                readback: t2.elapsed(),
                kernel: stamps.as_ref().map(|_| PassTimer::elapsed(ctx, &bytes[3])),
                ..Default::default()
            };
            Ok(TrackSolution { motions, terms, loss, timings })
        })
    }
}
