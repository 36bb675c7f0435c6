//! Host side of `shaders/goal_match.wgsl`: every keypoint against every goal instance's cells
//! in one dispatch (one workgroup per keypoint and goal instance); maps and keypoint sets
//! beyond one storage binding in bands and chunks.

use glam::Vec2;

use super::adapter::ByAdapter;
use super::common::{entry, uniform, GpuContext, Scratch};
use super::layout::{GpuMatch, MatchParams};
use super::shaders::{Pipeline, GOAL_MATCH};
use crate::kernel::goal_match::{inverse_norms, GoalMatch, GoalMatchProblem, NO_CELL};
use crate::kernel::GpuError;

/// How the goal map is laid out for the matching kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GoalMapLayout {
    /// Row-major as uploaded (cells × C): each thread streams its cell's row; what a CPU
    /// adapter runs fastest.
    RowMajor,
    /// Transposed on the device first (C × cells): a workgroup's threads read consecutive
    /// cells at every channel (coalesced); what a hardware GPU wants.
    ChannelMajor,
}

impl ByAdapter for GoalMapLayout {
    const HARDWARE: Self = Self::ChannelMajor;
    const CPU_ADAPTER: Self = Self::RowMajor;
}

/// The matching and transposing pipelines and their parameter buffer.
#[derive(Debug)]
pub(crate) struct GoalMatchKernel {
    /// The layout in use.
    pub(crate) layout: GoalMapLayout,
    pipeline: Pipeline,
    transpose: Pipeline,
    params: wgpu::Buffer,
}

/// Cells per workgroup of the transpose (`transpose_map`'s workgroup along x).
const TILE: u64 = 64;

impl GoalMatchKernel {
    /// Builds the pipeline.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [pipeline, transpose] = GOAL_MATCH.pipelines(&ctx.device, ["goal_match", "transpose_map"])?;
        Ok(Self {
            layout: GoalMapLayout::for_adapter(&ctx.info),
            pipeline,
            transpose,
            params: uniform(ctx, "goal match params", std::mem::size_of::<MatchParams>()),
        })
    }

    /// Runs a checked problem with at least one keypoint. Normally one dispatch; a map larger
    /// than one storage binding is bound in bands of rows (each with `radius` rows of context
    /// either side for the soft-argmax), keypoints in chunks when their descriptors or results
    /// would not fit, and the bands' best matches merged here (first band wins ties, which
    /// keeps the lowest cell as on the CPU).
    pub(crate) fn run(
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
        let (w, h) = (map.width as usize, map.height as usize);
        let r = problem.settings.radius as usize;
        if g == 0 {
            return Ok(Vec::new());
        }
        let limit = ctx.max_binding();
        let row_bytes = (w * c * 4) as u64;
        let band = (limit / row_bytes) as usize;
        if band <= 2 * r {
            return Err(GpuError::BufferTooLarge {
                what: "goal descriptor map rows",
                bytes: row_bytes * (2 * r as u64 + 1),
                limit,
            });
        }
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as usize;
        // The transpose's dispatch covers a band's cells in workgroups of 64 along x.
        let band = band.min(max_dim * TILE as usize / w.max(1));
        if band <= 2 * r {
            return Err(GpuError::BufferTooLarge {
                what: "goal descriptor map rows (for the transpose's dispatch)",
                bytes: row_bytes * (2 * r as u64 + 1),
                limit: (max_dim as u64 * TILE / w.max(1) as u64) * row_bytes,
            });
        }
        let band = (band - 2 * r).min(h);
        // Where the adapter caps an invocation's loop iterations, a band holds few enough cells
        // that a thread's walk over its share of them (a C-channel cosine each), the
        // soft-argmax's cosine and the reductions stay under the cap.
        // A map too wide for even one row a band is refused.
        let band = match ctx.loop_limit() {
            Some(loops) => {
                let wg = self.pipeline.width as u64;
                let (per_cell, fixed) = (c as u64 + 1, c as u64 + 128);
                let one_row = (w as u64).div_ceil(wg) * per_cell + fixed;
                let work = || format!("a descriptor map {w} cells wide with {c} channels");
                ctx.check_loops("goal matching", one_row, work, "channels (project the descriptors) or cells")?;
                band.min((loops.saturating_sub(fixed) / per_cell * wg / w.max(1) as u64) as usize)
            }
            None => band,
        };
        let per_query = ((c * 4) as u64).max((g * std::mem::size_of::<GpuMatch>()) as u64);
        let kc = ((limit / per_query) as usize).clamp(1, max_dim * max_dim).min(k);
        if (kc as u64) * per_query > limit {
            return Err(GpuError::BufferTooLarge { what: "keypoint descriptors", bytes: per_query, limit });
        }
        let query_inv = inverse_norms(problem.queries, c);
        let cell_inv = inverse_norms(&map.data, c);
        let mut out = vec![GoalMatch::NONE; k * g];
        ctx.scoped("goal matching", || {
            for r0 in (0..h).step_by(band) {
                let r1 = (r0 + band).min(h);
                let (h0, h1) = (r0.saturating_sub(r), (r1 + r).min(h));
                let mut upload = |label, contents: &[u8]| {
                    let b = scratch.get(ctx, label, contents.len() as u64, U::STORAGE | U::COPY_DST);
                    ctx.queue.write_buffer(&b, 0, contents);
                    b
                };
                let map_buf = upload("goal map", bytemuck::cast_slice(&map.data[h0 * w * c..h1 * w * c]));
                let inv_buf = upload("goal cell norms", bytemuck::cast_slice(&cell_inv[h0 * w..h1 * w]));
                let groups = upload("goal cell groups", bytemuck::cast_slice(&problem.cell_groups[h0 * w..h1 * w]));
                let channel_major = self.layout == GoalMapLayout::ChannelMajor;
                // Row-major: a placeholder stands in for the copy the kernel then does not read.
                let map_t = scratch.get(
                    ctx,
                    "goal map transposed",
                    if channel_major { map_buf.size() } else { 16 },
                    U::STORAGE,
                );
                let band_cells = ((h1 - h0) * w) as u64;
                for q0 in (0..k).step_by(kc) {
                    let n = kc.min(k - q0);
                    let row_groups = n.clamp(1, max_dim);
                    let params = MatchParams {
                        n_queries: n as u32,
                        n_groups: g as u32,
                        channels: c as u32,
                        map_width: map.width,
                        map_height: map.height,
                        image_width: problem.image.0,
                        image_height: problem.image.1,
                        radius: problem.settings.radius,
                        temperature: problem.settings.temperature,
                        row_groups: row_groups as u32,
                        row_offset: h0 as u32,
                        bound_rows: (h1 - h0) as u32,
                        cell_begin: ((r0 - h0) * w) as u32,
                        cell_end: ((r1 - h0) * w) as u32,
                        channel_major: channel_major as u32,
                        _pad1: 0,
                    };
                    ctx.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
                    let queries = scratch.get(ctx, "goal queries", (n * c * 4) as u64, U::STORAGE | U::COPY_DST);
                    ctx.queue.write_buffer(&queries, 0, bytemuck::cast_slice(&problem.queries[q0 * c..(q0 + n) * c]));
                    let qinv = scratch.get(ctx, "goal query norms", (n * 4) as u64, U::STORAGE | U::COPY_DST);
                    ctx.queue.write_buffer(&qinv, 0, bytemuck::cast_slice(&query_inv[q0..q0 + n]));
                    let out_bytes = (n * g * std::mem::size_of::<GpuMatch>()) as u64;
                    let matches = scratch.get(ctx, "goal matches", out_bytes, U::STORAGE | U::COPY_SRC);
                    let staging = scratch.get(ctx, "goal matches staging", out_bytes, U::MAP_READ | U::COPY_DST);
                    let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: Some("goal match"),
                        layout: &self.pipeline.get_bind_group_layout(0),
                        entries: &[
                            entry(0, &self.params),
                            entry(1, &map_buf),
                            entry(2, &inv_buf),
                            entry(3, &groups),
                            entry(4, &queries),
                            entry(5, &qinv),
                            entry(6, &matches),
                            entry(7, &map_t),
                        ],
                    });
                    let mut encoder = ctx.device.create_command_encoder(&Default::default());
                    {
                        let mut pass = encoder.begin_compute_pass(&Default::default());
                        if q0 == 0 && channel_major {
                            // The band's channel-major copy, once per band.
                            let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                                label: Some("goal map transpose"),
                                layout: &self.transpose.get_bind_group_layout(0),
                                entries: &[entry(0, &self.params), entry(1, &map_buf), entry(7, &map_t)],
                            });
                            pass.set_pipeline(&self.transpose);
                            pass.set_bind_group(0, &bind, &[]);
                            pass.dispatch_workgroups(band_cells.div_ceil(TILE) as u32, 1, 1);
                        }
                        pass.set_pipeline(&self.pipeline);
                        pass.set_bind_group(0, &bind, &[]);
                        pass.dispatch_workgroups(row_groups as u32, g as u32, n.div_ceil(row_groups) as u32);
                    }
                    encoder.copy_buffer_to_buffer(&matches, 0, &staging, 0, Some(out_bytes));
                    ctx.queue.submit([encoder.finish()]);
                    let bytes = ctx.read_back(&[(&staging, out_bytes)], "goal matching")?;
                    for (i, m) in bytemuck::pod_collect_to_vec::<u8, GpuMatch>(&bytes[0]).into_iter().enumerate() {
                        let best = &mut out[q0 * g + i];
                        if m.cell != NO_CELL && (best.cell == NO_CELL || m.cosine > best.cosine) {
                            *best = GoalMatch { cosine: m.cosine, cell: m.cell, pixel: Vec2::from(m.pixel) };
                        }
                    }
                }
            }
            Ok(out)
        })
    }
}
