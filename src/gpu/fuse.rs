//! Host side of `shaders/fuse.wgsl`: its pipelines, the passes of one chunk (geometry, taps,
//! attributes, similarity, float16 descriptors) and the three host queries, each run chunk by
//! chunk through the pipelined driver (`chunks.rs`). The frame's device buffers are
//! `frame.rs`'s; the device-resident query is `resident.rs`'s.

use std::time::Instant;

use glam::Vec3;

use super::chunks::{pipelined, take_front, QueryContext, Read, Readback, Steps, COPY_BLOCK};
use super::common::{dispatch_2d, entry, uniform, GpuContext, PassTimer};
use super::frame::{GpuAttrSet, GpuFrame, MapGroup, SetKind};
use super::layout::{AttributeParams, GeometryParams, TapSet};
use super::shaders::{Pipeline, FUSE};
use crate::kernel::{GpuError, Normalization, OutputSlices, QueryTimings, References, EPS};

/// The geometry and attribute pipelines.
#[derive(Debug)]
pub(crate) struct FuseKernel {
    pub(crate) geometry: Pipeline,
    taps: Pipeline,
    attributes_f32: Pipeline,
    attributes_f16: Pipeline,
    similarity_f32: Pipeline,
    similarity_f16: Pipeline,
    attributes_f32_out16: Pipeline,
    attributes_f16_out16: Pipeline,
    geometry_params: wgpu::Buffer,
    /// Two pairs of timestamp slots (start and end of a chunk's kernels, two chunks in
    /// flight), when the device has timestamp queries.
    timestamps: Option<PassTimer>,
}

/// Where a chunk's points come from.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Points<'a> {
    /// Host memory, written to the device.
    Host(&'a [Vec3]),
    /// `count` points of a caller's buffer from byte `offset` (`vec4<f32>` each), copied on the
    /// device.
    Device { buffer: &'a wgpu::Buffer, offset: u64, count: u64 },
}

impl Points<'_> {
    fn len(&self) -> u64 {
        match self {
            Points::Host(p) => p.len() as u64,
            Points::Device { count, .. } => *count,
        }
    }
}

/// The geometry pass of one chunk, encoded: its encoder and the buffers it fills.
pub(crate) struct Geometry {
    /// The chunk's encoder, the geometry pass recorded.
    pub(crate) encoder: wgpu::CommandEncoder,
    /// Per (point, view) tap records.
    pub(crate) taps: wgpu::Buffer,
    /// Distances.
    pub(crate) dist: wgpu::Buffer,
    /// Validity flags.
    pub(crate) valid: wgpu::Buffer,
}

impl FuseKernel {
    /// Builds the pipelines.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [geometry, taps, attributes_f32, attributes_f16, similarity_f32, similarity_f16, attributes_f32_out16, attributes_f16_out16] =
            FUSE.pipelines(
                &ctx.device,
                [
                    "geometry",
                    "taps",
                    "attributes_f32",
                    "attributes_f16",
                    "similarity_f32",
                    "similarity_f16",
                    "attributes_f32_out16",
                    "attributes_f16_out16",
                ],
            )?;
        Ok(Self {
            geometry,
            taps,
            attributes_f32,
            attributes_f16,
            similarity_f32,
            similarity_f16,
            attributes_f32_out16,
            attributes_f16_out16,
            geometry_params: uniform(ctx, "geometry params", std::mem::size_of::<GeometryParams>()),
            timestamps: PassTimer::new(ctx, "fusion timestamps", 2),
        })
    }

    /// The attribute sets of `frame` that `out` asks for.
    fn wanted<'f>(frame: &'f GpuFrame, out: &OutputSlices<'_>) -> Vec<&'f GpuAttrSet> {
        frame
            .sets
            .iter()
            .filter(|s| match s.kind {
                SetKind::Features => out.features.is_some(),
                SetKind::Instance => out.instance.is_some(),
                SetKind::Color => out.color.is_some(),
            })
            .collect()
    }

    /// Fuses `points` into `out`, chunk by chunk, pipelined.
    pub(crate) fn query(
        &self,
        mut q: QueryContext<'_>,
        points: &[Vec3],
        out: OutputSlices<'_>,
    ) -> Result<QueryTimings, GpuError> {
        let frame = q.frame;
        let wanted = Self::wanted(frame, &out);
        let max_pairs = wanted.iter().map(|s| s.pairs).max().unwrap_or(1);
        let chunk = q.chunk(max_pairs, self.geometry.width);
        let want = (out.dist.is_some(), out.valid.is_some());
        let info = frame.info;
        let mut rest = out;
        let steps = Steps {
            split: |m| rest.split_rows(m, &info),
            submit: |q: &mut QueryContext<'_>, range: std::ops::Range<usize>, parity| {
                self.submit_chunk(q, &points[range], &wanted, want, parity)
            },
            copy: |read, bytes: &[u8], out: &mut OutputSlices<'_>| copy_result(read, bytes, &wanted, out),
        };
        pipelined(&mut q, points.len(), chunk, ("fusing points", "reading fused points"), steps)
    }

    /// Encodes and submits one chunk (geometry, taps, attributes, copies to the staging set
    /// `parity`) and requests the staging buffers' mapping; `want` = (dist, valid) read back.
    fn submit_chunk(
        &self,
        q: &mut QueryContext<'_>,
        points: &[Vec3],
        wanted: &[&GpuAttrSet],
        want: (bool, bool),
        parity: usize,
    ) -> Result<super::chunks::Pending, GpuError> {
        let start = Instant::now();
        let m = points.len() as u64;
        let mut g = self.encode_geometry(q, Points::Host(points), Some(parity as u32));
        let outs = self.encode_attributes(q, &mut g, wanted, m);
        let Geometry { mut encoder, dist, valid, .. } = g;
        let mut reads = Readback::new(parity);
        reads.timestamps(q, &mut encoder, self.timestamps.as_ref());
        if want.0 {
            reads.copy(q, &mut encoder, Read::Dist, ("dist staging", "dist staging b"), &dist, m * 4);
        }
        if want.1 {
            reads.copy(q, &mut encoder, Read::Valid, ("valid staging", "valid staging b"), &valid, m * 4);
        }
        for (i, (set, out_buf)) in wanted.iter().zip(&outs).enumerate() {
            let labels = (set.kind.label("staging"), set.kind.label("staging b"));
            reads.copy(q, &mut encoder, Read::Set(i), labels, out_buf, m * set.pairs as u64 * 8);
        }
        Ok(reads.submit(q.ctx, encoder, start))
    }

    /// Encodes the attribute passes of one chunk of `m` points after its geometry `g`: per
    /// wanted set and map group the taps, then the weighted sums; the output buffers, one per
    /// set.
    pub(crate) fn encode_attributes(
        &self,
        q: &mut QueryContext<'_>,
        g: &mut Geometry,
        wanted: &[&GpuAttrSet],
        m: u64,
    ) -> Vec<wgpu::Buffer> {
        use wgpu::BufferUsages as U;
        let (ctx, frame) = (q.ctx, q.frame);
        let nv = frame.n_views as u64;
        let wg = self.attributes_f32.width as u64;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        q.sentinel(&g.dist, m * 4);
        q.sentinel(&g.valid, m * 4);
        let outs: Vec<wgpu::Buffer> =
            wanted.iter().map(|set| q.output_buffer(set.kind.label("out"), m * set.pairs as u64 * 8)).collect();
        let tap_sets = q.scratch.get(ctx, "tap sets", m * nv * std::mem::size_of::<TapSet>() as u64, U::STORAGE);
        for (set, out_buf) in wanted.iter().zip(&outs) {
            let threads = m * set.pairs as u64;
            let (x, y) = dispatch_2d(threads, wg, max_dim);
            let pipeline = if set.f16 { &self.attributes_f16 } else { &self.attributes_f32 };
            for (i, group) in set.groups.iter().enumerate() {
                // Taps of this group's views for this set's maps, then the weighted sums; the
                // tap buffer is reused by every set and group (passes run in order).
                self.encode_taps(q, &mut g.encoder, (set, group), &g.taps, &tap_sets, m);
                let ap = group.attribute_params(m, nv, set.pairs, i > 0, (x * wg) as u32, 0);
                ctx.queue.write_buffer(&group.params, 0, bytemuck::bytes_of(&ap));
                let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("attributes"),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &[
                        entry(0, &group.params),
                        entry(3, &tap_sets),
                        entry(4, out_buf),
                        entry(if set.f16 { 6 } else { 5 }, &group.maps),
                    ],
                });
                let mut pass = g.encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(pipeline);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(x as u32, y as u32, 1);
            }
        }
        outs
    }

    /// Uploads a chunk's points and encodes the geometry pass (distance, validity, tap records);
    /// with `begin`, the pass writes the start timestamp of that pair of slots.
    pub(crate) fn encode_geometry(&self, q: &mut QueryContext<'_>, points: Points<'_>, begin: Option<u32>) -> Geometry {
        use wgpu::BufferUsages as U;
        let (ctx, frame, params) = (q.ctx, q.frame, q.params);
        let m = points.len();
        let nv = frame.n_views as u64;
        let storage = U::STORAGE | U::COPY_SRC | U::COPY_DST;
        let points_buf = q.scratch.get(ctx, "points", m * 16, U::STORAGE | U::COPY_DST);
        let taps = q.scratch.get(ctx, "taps", m * nv * 16, U::STORAGE);
        let dist = q.scratch.get(ctx, "dist", m * 4, storage);
        let valid = q.scratch.get(ctx, "valid", m * 4, storage);
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        match points {
            Points::Host(points) => {
                let padded: Vec<[f32; 4]> = points.iter().map(|p| [p.x, p.y, p.z, 0.0]).collect();
                ctx.queue.write_buffer(&points_buf, 0, bytemuck::cast_slice(&padded));
            }
            Points::Device { buffer, offset, count } => {
                encoder.copy_buffer_to_buffer(buffer, offset, &points_buf, 0, Some(count * 16));
            }
        }
        let gp = GeometryParams {
            n_points: m as u32,
            n_views: nv as u32,
            mu: params.mu,
            eps: EPS,
            far: params.far,
            normalized: (params.normalization == Normalization::Weighted) as u32,
            _pad0: 0,
            _pad1: 0,
        };
        ctx.queue.write_buffer(&self.geometry_params, 0, bytemuck::bytes_of(&gp));

        let geometry_bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("geometry"),
            layout: &self.geometry.get_bind_group_layout(0),
            entries: &[
                entry(0, &self.geometry_params),
                entry(1, &frame.cameras),
                entry(2, &frame.depth),
                entry(3, &points_buf),
                entry(4, &taps),
                entry(5, &dist),
                entry(6, &valid),
            ],
        });
        {
            // The first kernel of a chunk writes the start timestamp of pair `begin`.
            let timestamp_writes = self.timestamps.as_ref().zip(begin).map(|(t, pair)| t.writes(pair, true, false));
            let mut pass =
                encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("geometry"), timestamp_writes });
            pass.set_pipeline(&self.geometry);
            pass.set_bind_group(0, &geometry_bind, &[]);
            pass.dispatch_workgroups(m.div_ceil(self.geometry.width as u64) as u32, 1, 1);
        }
        Geometry { encoder, taps, dist, valid }
    }

    /// Encodes the taps pass of one map group: each (point, view) record of the group's views
    /// into the four bilinear taps of `set`'s maps.
    fn encode_taps(
        &self,
        q: &QueryContext<'_>,
        encoder: &mut wgpu::CommandEncoder,
        (set, group): (&GpuAttrSet, &MapGroup),
        records: &wgpu::Buffer,
        tap_sets: &wgpu::Buffer,
        m: u64,
    ) {
        let (ctx, frame) = (q.ctx, q.frame);
        let nv = frame.n_views as u64;
        let wg = self.attributes_f32.width as u64;
        let (tx, ty) = dispatch_2d(m * nv, wg, ctx.limits.max_compute_workgroups_per_dimension as u64);
        let tp = group.attribute_params(m, nv, set.pairs, false, (tx * wg) as u32, 0);
        ctx.queue.write_buffer(&group.tap_params, 0, bytemuck::bytes_of(&tp));
        let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("taps"),
            layout: &self.taps.get_bind_group_layout(0),
            entries: &[
                entry(0, &group.tap_params),
                entry(1, &frame.cameras),
                entry(2, &group.meta),
                entry(3, records),
                entry(4, tap_sets),
            ],
        });
        let mut pass = encoder.begin_compute_pass(&Default::default());
        pass.set_pipeline(&self.taps);
        pass.set_bind_group(0, &bind, &[]);
        pass.dispatch_workgroups(tx as u32, ty as u32, 1);
    }

    /// Encodes one chunk's geometry (its start timestamp in pair `parity`) and taps for the
    /// descriptors' single map group, and writes the group's attribute parameters
    /// (`row_threads`, `n_refs` as the following kernel wants): the encoder and the tap sets.
    fn encode_one_group(
        &self,
        q: &mut QueryContext<'_>,
        (set, group): (&GpuAttrSet, &MapGroup),
        pts: &[Vec3],
        parity: usize,
        (row_threads, n_refs): (u32, u32),
    ) -> (wgpu::CommandEncoder, wgpu::Buffer) {
        let m = pts.len() as u64;
        let nv = q.frame.n_views as u64;
        let Geometry { mut encoder, taps, .. } = self.encode_geometry(q, Points::Host(pts), Some(parity as u32));
        let tap_bytes = m * nv * std::mem::size_of::<TapSet>() as u64;
        let tap_sets = q.scratch.get(q.ctx, "tap sets", tap_bytes, wgpu::BufferUsages::STORAGE);
        self.encode_taps(q, &mut encoder, (set, group), &taps, &tap_sets, m);
        let ap: AttributeParams = group.attribute_params(m, nv, set.pairs, false, row_threads, n_refs);
        q.ctx.queue.write_buffer(&group.params, 0, bytemuck::bytes_of(&ap));
        (encoder, tap_sets)
    }

    /// Records one chunk of a single-output kernel over the descriptors' one map group: the
    /// geometry and taps, `pass`'s kernel binding the group's parameters, tap sets and maps, its
    /// extra buffers and its output, then the end timestamp and the output's staging copy.
    fn submit_single_output(
        &self,
        q: &mut QueryContext<'_>,
        one: (&GpuAttrSet, &MapGroup),
        pts: &[Vec3],
        parity: usize,
        pass: &OnePass<'_>,
    ) -> Result<super::chunks::Pending, GpuError> {
        let start = Instant::now();
        let (set, group) = one;
        let (mut encoder, tap_sets) = self.encode_one_group(q, one, pts, parity, (pass.row_threads, pass.n_refs));
        let out = q.output_buffer(pass.label, pass.bytes);
        let mut entries = vec![
            entry(0, &group.params),
            entry(3, &tap_sets),
            entry(if set.f16 { 6 } else { 5 }, &group.maps),
            entry(pass.binding, &out),
        ];
        entries.extend(pass.extra.iter().map(|&(b, buf)| entry(b, buf)));
        let bind = q.ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(pass.label),
            layout: &pass.pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        {
            let mut cp = encoder.begin_compute_pass(&Default::default());
            cp.set_pipeline(pass.pipeline);
            cp.set_bind_group(0, &bind, &[]);
            cp.dispatch_workgroups(pass.workgroups.0, pass.workgroups.1, 1);
        }
        let mut reads = Readback::new(parity);
        reads.timestamps(q, &mut encoder, self.timestamps.as_ref());
        reads.copy(q, &mut encoder, Read::Rows, pass.staging, &out, pass.bytes);
        Ok(reads.submit(q.ctx, encoder, start))
    }

    /// Per point the cosines of the fused descriptor with `refs` into `out` (`points × K`),
    /// chunk by chunk, pipelined: geometry, taps, then `similarity_*` (a workgroup per point);
    /// the descriptors are never written. Needs the descriptor maps in one binding
    /// ([`GpuError::Unsupported`] otherwise; the backend falls back to feature queries before
    /// calling this).
    pub(crate) fn similarity(
        &self,
        mut q: QueryContext<'_>,
        points: &[Vec3],
        refs: &References,
        out: &mut [f32],
    ) -> Result<QueryTimings, GpuError> {
        use wgpu::BufferUsages as U;
        let (set, group) = q.frame.one_binding_features("similarity")?;
        let k = refs.count();
        let pairs = set.pairs as usize;
        // The references pair-packed like the maps (the odd channel's partner zero).
        let mut packed = vec![0.0f32; k * pairs * 2];
        for (dst, src) in packed.chunks_exact_mut(pairs * 2).zip(refs.values.chunks_exact(refs.channels)) {
            dst[..src.len()].copy_from_slice(src);
        }
        let ctx = q.ctx;
        let refs_buf = q.scratch.get(ctx, "similarity references", packed.len() as u64 * 4, U::STORAGE | U::COPY_DST);
        ctx.queue.write_buffer(&refs_buf, 0, bytemuck::cast_slice(&packed));
        let inv_buf = q.scratch.get(ctx, "similarity reference norms", k as u64 * 4, U::STORAGE | U::COPY_DST);
        ctx.queue.write_buffer(&inv_buf, 0, bytemuck::cast_slice(&refs.inverse_norms));
        let chunk = q.chunk(set.pairs.max(k.div_ceil(2) as u32), self.geometry.width);
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        let pipeline = if set.f16 { &self.similarity_f16 } else { &self.similarity_f32 };
        let mut rest = out;
        let steps = Steps {
            split: |m| take_front(&mut rest, m * k),
            submit: |q: &mut QueryContext<'_>, range: std::ops::Range<usize>, parity| {
                let m = range.len() as u64;
                let row_groups = m.clamp(1, max_dim);
                let pass = OnePass {
                    pipeline,
                    workgroups: (row_groups as u32, m.div_ceil(row_groups) as u32),
                    row_threads: row_groups as u32,
                    n_refs: k as u32,
                    extra: &[(7, &refs_buf), (8, &inv_buf)],
                    binding: 9,
                    label: "similarity",
                    staging: ("similarity staging", "similarity staging b"),
                    bytes: m * k as u64 * 4,
                };
                self.submit_single_output(q, (set, group), &points[range], parity, &pass)
            },
            copy: |_read, bytes: &[u8], out: &mut &mut [f32]| {
                out.copy_from_slice(bytemuck::cast_slice(bytes));
                Ok(())
            },
        };
        pipelined(&mut q, points.len(), chunk, ("similarity", "reading similarities"), steps)
    }

    /// The fused descriptors as float16 bits into `out` (`points × channels`), chunk by chunk,
    /// pipelined: geometry, taps, then `attributes_*_out16` (pairs summed in float32, written
    /// packed), so the device output, its staging copy and the readback are half the float32
    /// query's. Needs the descriptor maps in one binding (the backend converts float32 queries
    /// otherwise).
    pub(crate) fn query_f16(
        &self,
        mut q: QueryContext<'_>,
        points: &[Vec3],
        out: &mut [u16],
    ) -> Result<QueryTimings, GpuError> {
        use rayon::prelude::*;
        let (set, group) = q.frame.one_binding_features("float16 descriptors")?;
        let (c, pairs) = (set.channels, set.pairs as u64);
        let wg = self.attributes_f32.width as u64;
        let max_dim = q.ctx.limits.max_compute_workgroups_per_dimension as u64;
        let chunk = q.chunk(set.pairs, wg as u32);
        let pipeline = if set.f16 { &self.attributes_f16_out16 } else { &self.attributes_f32_out16 };
        let mut rest = out;
        let steps = Steps {
            split: |m| take_front(&mut rest, m * c),
            submit: |q: &mut QueryContext<'_>, range: std::ops::Range<usize>, parity| {
                let m = range.len() as u64;
                let (x, y) = dispatch_2d(m * pairs, wg, max_dim);
                let pass = OnePass {
                    pipeline,
                    workgroups: (x as u32, y as u32),
                    row_threads: (x * wg) as u32,
                    n_refs: 0,
                    extra: &[],
                    binding: 10,
                    label: "features out f16",
                    staging: ("features f16 staging", "features f16 staging b"),
                    bytes: m * pairs * 4,
                };
                self.submit_single_output(q, (set, group), &points[range], parity, &pass)
            },
            copy: |_read, bytes: &[u8], out: &mut &mut [u16]| {
                let values: &[u16] = bytemuck::cast_slice(bytes);
                let stride = pairs as usize * 2;
                let rows = (COPY_BLOCK / (2 * c.max(1))).max(1);
                out.par_chunks_mut(rows * c).zip(values.par_chunks(rows * stride)).for_each(|(d, s)| {
                    d.chunks_exact_mut(c).zip(s.chunks_exact(stride)).for_each(|(d, s)| d.copy_from_slice(&s[..c]))
                });
                Ok(())
            },
        };
        pipelined(&mut q, points.len(), chunk, ("fusing float16 descriptors", "reading float16 descriptors"), steps)
    }
}

/// The last kernel of a single-output chunk (similarities, float16 descriptors) and its output.
struct OnePass<'p> {
    /// The kernel.
    pipeline: &'p Pipeline,
    /// Its dispatch.
    workgroups: (u32, u32),
    /// `AttributeParams::row_threads` for it.
    row_threads: u32,
    /// `AttributeParams::n_refs` for it.
    n_refs: u32,
    /// Buffers it binds beside the map group's, by binding.
    extra: &'p [(u32, &'p wgpu::Buffer)],
    /// Its output's binding.
    binding: u32,
    /// Its output's scratch label.
    label: &'static str,
    /// The output's staging labels, one per staging set.
    staging: (&'static str, &'static str),
    /// The output's bytes.
    bytes: u64,
}

/// Copies one staging buffer of a host query's chunk into its slices (in parallel blocks for
/// the attribute sets, the host's share of a large query).
fn copy_result(read: Read, bytes: &[u8], wanted: &[&GpuAttrSet], out: &mut OutputSlices<'_>) -> Result<(), GpuError> {
    use rayon::prelude::*;
    match read {
        Read::Dist => out.dist.as_deref_mut().expect("asked").copy_from_slice(bytemuck::cast_slice(bytes)),
        Read::Valid => {
            let flags: &[u32] = bytemuck::cast_slice(bytes);
            if let Some(bad) = flags.iter().position(|&f| f > 1) {
                return Err(GpuError::Operation {
                    during: "reading results",
                    message: format!("the geometry kernel left valid[{bad}] unwritten"),
                });
            }
            out.valid.as_deref_mut().expect("asked").iter_mut().zip(flags).for_each(|(o, &f)| *o = f == 1);
        }
        Read::Set(i) => {
            let set = wanted[i];
            let dest = match set.kind {
                SetKind::Features => out.features.as_deref_mut(),
                SetKind::Instance => out.instance.as_deref_mut(),
                SetKind::Color => out.color.as_deref_mut(),
            }
            .expect("asked");
            let values: &[f32] = bytemuck::cast_slice(bytes);
            let (c, stride) = (set.channels, set.pairs as usize * 2);
            let rows = (COPY_BLOCK / (4 * c.max(1))).max(1);
            dest.par_chunks_mut(rows * c).zip(values.par_chunks(rows * stride)).for_each(|(d, s)| {
                if c == stride {
                    d.copy_from_slice(&s[..d.len()]);
                } else {
                    d.chunks_exact_mut(c).zip(s.chunks_exact(stride)).for_each(|(d, s)| d.copy_from_slice(&s[..c]));
                }
            });
        }
        Read::Rows | Read::Timestamps => {}
    }
    Ok(())
}
