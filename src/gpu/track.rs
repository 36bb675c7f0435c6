//! Host side of `shaders/track.wgsl`: one frame's tracking optimisation for every instance,
//! recorded as one compute pass (per iteration one `keypoint_terms` dispatch over all
//! keypoints and one `adam_step` dispatch over all instances) and submitted once; the best
//! motions, their terms and the loss history come back in one readback.

use glam::Vec3;
use wgpu::util::DeviceExt;

use super::fuse::{entry, FeatureBinding};
use super::layout::{GpuMotion, GpuSpan, GpuTerm, TrackParams};
use super::shaders::TRACK;
use super::{GpuContext, GpuError};
use crate::field::{FieldParams, Normalization, EPS};
use crate::tracking::{KeypointTerm, Motion, TrackProblem, TrackSolution};

/// The tracking pipelines.
#[derive(Debug)]
pub struct TrackKernel {
    terms: wgpu::ComputePipeline,
    adam: wgpu::ComputePipeline,
    final_loss: wgpu::ComputePipeline,
}

fn vec4(v: Vec3) -> [f32; 4] {
    [v.x, v.y, v.z, 0.0]
}

impl TrackKernel {
    /// Builds the pipelines.
    pub fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let mut p = TRACK.pipelines(&ctx.device, &["keypoint_terms", "adam_step", "final_loss"])?;
        let final_loss = p.pop().expect("three pipelines");
        let adam = p.pop().expect("three pipelines");
        Ok(Self { terms: p.pop().expect("three pipelines"), adam, final_loss })
    }

    /// Runs `problem` against the frame's maps.
    pub fn run(
        &self,
        ctx: &GpuContext,
        maps: FeatureBinding<'_>,
        problem: &TrackProblem<'_>,
        params: &FieldParams,
    ) -> Result<TrackSolution, GpuError> {
        let k = problem.points.len();
        let n = problem.spans.len();
        let pairs = maps.pairs as usize;
        let iterations = problem.settings.iterations as usize;
        let reference_bytes = (k * pairs * 8) as u64;
        let term_bytes = (k * std::mem::size_of::<GpuTerm>()) as u64;
        for (what, bytes) in [("reference descriptors", reference_bytes), ("keypoint terms", term_bytes)] {
            if bytes > ctx.max_binding() {
                return Err(GpuError::MapTooLarge { view: 0, what, bytes, limit: ctx.max_binding() });
            }
        }
        ctx.scoped("tracking keypoints", || {
            let init = |label, contents: &[u8], usage| {
                ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents, usage })
            };
            let storage = wgpu::BufferUsages::STORAGE;
            let readable = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC;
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
            };
            let uniform = init("track params", bytemuck::bytes_of(&uniform), wgpu::BufferUsages::UNIFORM);
            let points: Vec<[f32; 4]> = problem.points.iter().map(|&p| vec4(p)).collect();
            let points = init("keypoints", bytemuck::cast_slice(&points), storage);
            // References pair-packed like the maps, the odd channel's partner zero.
            let c = problem.channels;
            let mut refs = vec![0.0f32; k * pairs * 2];
            for (row, src) in refs.chunks_exact_mut(pairs * 2).zip(problem.references.chunks_exact(c)) {
                row[..c].copy_from_slice(src);
            }
            let refs = init("reference descriptors", bytemuck::cast_slice(&refs), storage);
            let mut owner = vec![0u32; k];
            for (i, span) in problem.spans.iter().enumerate() {
                owner[span.begin as usize..span.end as usize].fill(i as u32);
            }
            let owner = init("keypoint owners", bytemuck::cast_slice(&owner), storage);
            let spans: Vec<GpuSpan> = problem
                .spans
                .iter()
                .map(|s| GpuSpan { begin: s.begin, end: s.end, pad: [0; 2], pivot: vec4(s.pivot) })
                .collect();
            let spans = init("instance spans", bytemuck::cast_slice(&spans), storage);
            let motions: Vec<GpuMotion> = problem
                .start
                .iter()
                .map(|m| GpuMotion { t: vec4(m.t), omega: vec4(m.omega), ..bytemuck::Zeroable::zeroed() })
                .collect();
            let motions = init("motions", bytemuck::cast_slice(&motions), readable);
            let empty = |label, bytes: usize, usage| {
                ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size: (bytes as u64).max(16).next_multiple_of(16),
                    usage,
                    mapped_at_creation: false,
                })
            };
            let terms = empty("keypoint terms", term_bytes as usize, readable);
            let loss_bytes = (iterations + 1) * n * 4;
            let losses = empty("losses", loss_bytes, readable);
            // The maps binding the shader does not read this time.
            let unused = empty("unused maps", 16, storage);
            let (maps_f32, maps_f16) = if maps.f16 { (&unused, maps.maps) } else { (maps.maps, &unused) };
            let terms_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("keypoint terms"),
                layout: &self.terms.get_bind_group_layout(0),
                entries: &[
                    entry(0, &uniform),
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
            let reduce_group = |pipeline: &wgpu::ComputePipeline| {
                ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("instance loss"),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &[
                        entry(0, &uniform),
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
            let instance_groups = n.div_ceil(TRACK.workgroup_width("adam_step") as usize) as u32;
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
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
            let motion_bytes = (n * std::mem::size_of::<GpuMotion>()) as u64;
            let staging = |label, bytes: u64| {
                empty(label, bytes as usize, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST)
            };
            let (sm, st, sl) = (
                staging("motions staging", motion_bytes),
                staging("terms staging", term_bytes),
                staging("loss staging", loss_bytes as u64),
            );
            encoder.copy_buffer_to_buffer(&motions, 0, &sm, 0, Some(motion_bytes));
            encoder.copy_buffer_to_buffer(&terms, 0, &st, 0, Some(term_bytes));
            encoder.copy_buffer_to_buffer(&losses, 0, &sl, 0, Some(loss_bytes as u64));
            ctx.queue.submit([encoder.finish()]);
            ctx.map_read(&[(&sm, motion_bytes), (&st, term_bytes), (&sl, loss_bytes as u64)], "tracking keypoints")?;
            let read = |b: &wgpu::Buffer, bytes: u64| -> Result<Vec<u8>, GpuError> {
                let view = b
                    .get_mapped_range(0..bytes)
                    .map_err(|e| GpuError::Operation { during: "reading tracking results", message: e.to_string() })?;
                let out = view.to_vec();
                drop(view);
                b.unmap();
                Ok(out)
            };
            let motions: Vec<Motion> = bytemuck::pod_collect_to_vec::<u8, GpuMotion>(&read(&sm, motion_bytes)?)
                .iter()
                .map(|m| Motion { t: Vec3::from_slice(&m.t[..3]), omega: Vec3::from_slice(&m.omega[..3]) })
                .collect();
            let terms = bytemuck::pod_collect_to_vec::<u8, GpuTerm>(&read(&st, term_bytes)?)
                .iter()
                .map(|t| KeypointTerm {
                    point: Vec3::from_slice(&t.point_desc[..3]),
                    desc: t.point_desc[3],
                    free: t.grad_t_free[3],
                    grad_x: Vec3::from_slice(&t.grad_t_free[..3]),
                    grad_t: Vec3::from_slice(&t.grad_t_free[..3]),
                    grad_omega: Vec3::from_slice(&t.grad_omega_cosine[..3]),
                    views: t.views,
                    cosine: t.grad_omega_cosine[3],
                })
                .collect();
            let loss = bytemuck::pod_collect_to_vec::<u8, f32>(&read(&sl, loss_bytes as u64)?);
            Ok(TrackSolution { motions, terms, loss })
        })
    }
}
