//! Host side of `shaders/grasp.wgsl`: a batch of grasp candidates scored against a frame's
//! depth in one dispatch (a workgroup per candidate), read back in one copy. Candidates beyond
//! one storage binding go in chunks, each its own dispatch and readback.
//!
//! Cost on a hardware GPU: per candidate 140 fused distances (128 template points, 12 normal
//! taps) of V views each, a few hundred flops and V depth reads per distance; a thousand
//! candidates on four views is about 0.6 M depth reads, well under a millisecond, so a decision
//! is bound by its one submission and readback (32 bytes per candidate), not the arithmetic.

use glam::Vec3;

use super::common::{entry, uniform, GpuContext, Scratch};
use super::frame::GpuFrame;
use super::layout::{GpuGraspPose, GpuGraspScore, GraspParams};
use super::shaders::{Pipeline, GRASP};
use crate::kernel::fuse::{FieldParams, EPS};
use crate::kernel::grasp::{self, GraspCode, GraspProblem, GraspScore};
use crate::kernel::GpuError;

/// The scoring pipeline and its parameter buffer.
#[derive(Debug)]
pub(crate) struct GraspKernel {
    pipeline: Pipeline,
    params: wgpu::Buffer,
}

fn vec4(v: Vec3) -> [f32; 4] {
    [v.x, v.y, v.z, 0.0]
}

impl GraspKernel {
    /// Builds the pipeline.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [pipeline] = GRASP.pipelines(&ctx.device, ["score_grasps"])?;
        Ok(Self { pipeline, params: uniform(ctx, "grasp params", std::mem::size_of::<GraspParams>()) })
    }

    /// Scores `problem`'s candidates against `frame`.
    pub(crate) fn run(
        &self,
        ctx: &GpuContext,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        problem: &GraspProblem<'_>,
        params: &FieldParams,
    ) -> Result<Vec<GraspScore>, GpuError> {
        use wgpu::BufferUsages as U;
        let template: Vec<[f32; 4]> =
            grasp::template(&problem.gripper, problem.line_depth).into_iter().map(vec4).collect();
        let per = std::mem::size_of::<GpuGraspPose>().max(std::mem::size_of::<GpuGraspScore>()) as u64;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as usize;
        let chunk = ((ctx.max_binding() / per) as usize).clamp(1, max_dim * max_dim);
        let mut out = Vec::with_capacity(problem.poses.len());
        ctx.scoped("scoring grasps", || {
            let tbuf = scratch.get(ctx, "grasp template", (template.len() * 16) as u64, U::STORAGE | U::COPY_DST);
            ctx.queue.write_buffer(&tbuf, 0, bytemuck::cast_slice(&template));
            for poses in problem.poses.chunks(chunk) {
                let n = poses.len();
                let row_groups = n.clamp(1, max_dim);
                let uniform = GraspParams {
                    n_candidates: n as u32,
                    n_views: frame.n_views,
                    row_groups: row_groups as u32,
                    _pad0: 0,
                    mu: params.mu,
                    eps: EPS,
                    far: params.far,
                    half_opening: problem.gripper.max_opening / 2.0,
                    normal_step: problem.normal_step,
                    seen_free: problem.seen_free,
                    line_depth: problem.line_depth,
                    _pad3: 0,
                };
                ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&uniform));
                let gpu_poses: Vec<GpuGraspPose> = poses
                    .iter()
                    .map(|p| GpuGraspPose {
                        centre: vec4(p.centre),
                        closing: vec4(p.closing),
                        approach: vec4(p.approach),
                    })
                    .collect();
                let pbuf = scratch.get(ctx, "grasp poses", (n * 48) as u64, U::STORAGE | U::COPY_DST);
                ctx.queue.write_buffer(&pbuf, 0, bytemuck::cast_slice(&gpu_poses));
                let out_bytes = (n * std::mem::size_of::<GpuGraspScore>()) as u64;
                let scores = scratch.get(ctx, "grasp scores", out_bytes, U::STORAGE | U::COPY_SRC);
                let staging = scratch.get(ctx, "grasp scores staging", out_bytes, U::MAP_READ | U::COPY_DST);
                let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("grasp scores"),
                    layout: &self.pipeline.get_bind_group_layout(0),
                    entries: &[
                        entry(0, &self.params),
                        entry(1, &frame.cameras),
                        entry(2, &frame.depth),
                        entry(3, &tbuf),
                        entry(4, &pbuf),
                        entry(5, &scores),
                    ],
                });
                let mut encoder = ctx.device.create_command_encoder(&Default::default());
                {
                    let mut pass = encoder.begin_compute_pass(&Default::default());
                    pass.set_pipeline(&self.pipeline);
                    pass.set_bind_group(0, &bind, &[]);
                    pass.dispatch_workgroups(row_groups as u32, n.div_ceil(row_groups) as u32, 1);
                }
                encoder.copy_buffer_to_buffer(&scores, 0, &staging, 0, Some(out_bytes));
                ctx.queue.submit([encoder.finish()]);
                let bytes = ctx.read_back(&[(&staging, out_bytes)], "scoring grasps")?;
                for s in bytemuck::pod_collect_to_vec::<u8, GpuGraspScore>(&bytes[0]) {
                    let code = GraspCode::from_u32(s.code).ok_or_else(|| GpuError::Shader {
                        shader: "grasp",
                        message: format!("grasp code {} written, expected 0, 1 or 2", s.code),
                    })?;
                    out.push(GraspScore {
                        code,
                        contacts: [s.contact_a, s.contact_b],
                        cosines: [s.cos_a, s.cos_b],
                        clearance: s.clearance,
                        normal_offset: [s.normal_side, s.normal_approach],
                    });
                }
            }
            Ok(out)
        })
    }
}
