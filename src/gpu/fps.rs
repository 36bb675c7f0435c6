//! Host side of `shaders/fps.wgsl`: farthest point sampling in one dispatch.

use glam::Vec3;
use wgpu::util::DeviceExt;

use super::fuse::entry;
use super::layout::FpsParams;
use super::shaders::FPS;
use super::{GpuContext, GpuError};

/// The FPS pipeline.
#[derive(Debug)]
pub struct FpsKernel {
    pipeline: wgpu::ComputePipeline,
}

impl FpsKernel {
    /// Builds the pipeline.
    pub fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        Ok(Self { pipeline: FPS.pipelines(&ctx.device, &["fps"])?.remove(0) })
    }

    /// Picks `k` of `points` from `start` (k clamped to the point count).
    pub fn run(&self, ctx: &GpuContext, points: &[Vec3], k: usize, start: usize) -> Result<Vec<usize>, GpuError> {
        let k = k.min(points.len());
        if k == 0 {
            return Ok(Vec::new());
        }
        ctx.check_binding("FPS candidates", points.len() as u64 * 16)?;
        ctx.scoped("farthest point sampling", || {
            let padded: Vec<[f32; 4]> = points.iter().map(|p| [p.x, p.y, p.z, 0.0]).collect();
            let init = |label, contents: &[u8], usage| {
                ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents, usage })
            };
            let params = FpsParams { n: points.len() as u32, k: k as u32, start: start as u32, pad: 0 };
            let params = init("fps params", bytemuck::bytes_of(&params), wgpu::BufferUsages::UNIFORM);
            let candidates = init("fps candidates", bytemuck::cast_slice(&padded), wgpu::BufferUsages::STORAGE);
            let nearest = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("fps nearest"),
                size: (points.len() * 4).max(16) as u64,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: false,
            });
            let picks = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("fps picks"),
                size: (k * 4).max(16) as u64,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("fps staging"),
                size: (k * 4).max(16) as u64,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("fps"),
                layout: &self.pipeline.get_bind_group_layout(0),
                entries: &[entry(0, &params), entry(1, &candidates), entry(2, &nearest), entry(3, &picks)],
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
