//! Host side of `shaders/fuse.wgsl`: the frame's device buffers, chunking by the adapter's
//! limits, and one recording and one submission per chunk.

use std::ops::Range;
use std::time::Instant;

use bytemuck::Zeroable;
use glam::Vec3;
use wgpu::util::DeviceExt;

use super::common::{dispatch_2d, entry, uniform, GpuContext, PassTimer, Scratch};
use super::layout::{AttributeParams, GeometryParams, GpuCamera, MapMeta, TapSet};
use super::project_maps::ProjectKernel;
use super::resident::{self, DeviceLayout, DeviceQuery, DeviceSlice};
use super::shaders::{Pipeline, FUSE};
use crate::frame::{AttributeMap, Frame};
use crate::kernel::{
    FieldParams, FrameInfo, GpuError, Normalization, OutputSlices, Projection, QueryTimings, References, Upload, EPS,
};

/// Most points in one chunk whatever the limits allow: bounds staging memory per submission.
const MAX_CHUNK_POINTS: usize = 1 << 20;

/// Which attribute set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SetKind {
    Features,
    Instance,
    Color,
}

/// Which output a staging buffer holds.
#[derive(Debug, Clone, Copy)]
enum Read {
    Dist,
    Valid,
    Set(usize),
    /// The chunk's two kernel timestamps.
    Timestamps,
}

impl SetKind {
    fn label(self, what: &str) -> &'static str {
        match (self, what) {
            (SetKind::Features, "out") => "features out",
            (SetKind::Instance, "out") => "instance out",
            (SetKind::Color, "out") => "color out",
            (SetKind::Features, "staging b") => "features staging b",
            (SetKind::Instance, "staging b") => "instance staging b",
            (SetKind::Color, "staging b") => "color staging b",
            (SetKind::Features, _) => "features staging",
            (SetKind::Instance, _) => "instance staging",
            (SetKind::Color, _) => "color staging",
        }
    }
}

/// A submitted chunk whose results are still on the device: its staging buffers (mapping
/// requested), the submission to wait for, and when it started.
struct Pending {
    reads: Vec<(Read, wgpu::Buffer, u64)>,
    mapped: std::sync::mpsc::Receiver<Result<(), wgpu::BufferAsyncError>>,
    index: wgpu::SubmissionIndex,
    start: Instant,
}

/// Bytes per parallel copy task when results are copied into the caller's slices.
const COPY_BLOCK: usize = 1 << 18;

/// Views `[begin, end)` whose maps share one buffer (one storage binding).
#[derive(Debug)]
struct MapGroup {
    views: Range<u32>,
    maps: wgpu::Buffer,
    meta: wgpu::Buffer,
    /// Parameters of this group's `taps` pass.
    tap_params: wgpu::Buffer,
    /// Parameters of this group's attribute pass.
    params: wgpu::Buffer,
}

impl MapGroup {
    /// The parameters of a taps or attribute pass over this group's views for `m` points.
    fn attribute_params(
        &self,
        m: u64,
        n_views: u64,
        pairs: u32,
        accumulate: bool,
        row_threads: u32,
        n_refs: u32,
    ) -> AttributeParams {
        AttributeParams {
            n_points: m as u32,
            n_views: n_views as u32,
            pairs,
            view_begin: self.views.start,
            view_end: self.views.end,
            accumulate: accumulate as u32,
            row_threads,
            n_refs,
        }
    }
}

/// One attribute set (descriptors, instance one-hot or colour) on the device, pair-packed.
#[derive(Debug)]
struct GpuAttrSet {
    kind: SetKind,
    channels: usize,
    pairs: u32,
    f16: bool,
    groups: Vec<MapGroup>,
}

/// A frame on the device.
#[derive(Debug)]
pub(crate) struct GpuFrame {
    n_views: u32,
    cameras: wgpu::Buffer,
    depth: wgpu::Buffer,
    sets: Vec<GpuAttrSet>,
    info: FrameInfo,
}

/// A frame's descriptor maps as a kernel that reads every view at once binds them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FeatureBinding<'a> {
    /// Views.
    pub(crate) n_views: u32,
    /// Cameras (`Camera` of `common.wgsl`).
    pub(crate) cameras: &'a wgpu::Buffer,
    /// Depth of every view.
    pub(crate) depth: &'a wgpu::Buffer,
    /// Per-view `MapMeta`.
    pub(crate) meta: &'a wgpu::Buffer,
    /// The pair-packed maps.
    pub(crate) maps: &'a wgpu::Buffer,
    /// Channel pairs per cell.
    pub(crate) pairs: u32,
    /// Whether pairs are float16.
    pub(crate) f16: bool,
}

impl GpuFrame {
    /// Bytes of device memory the frame occupies.
    pub(crate) fn bytes(&self) -> u64 {
        let maps: u64 = self.sets.iter().flat_map(|s| &s.groups).map(|g| g.maps.size() + g.meta.size()).sum();
        self.cameras.size() + self.depth.size() + maps
    }

    /// How many storage bindings (view groups) the descriptor maps span, `None` without maps.
    pub(crate) fn descriptor_bindings(&self) -> Option<usize> {
        self.sets.iter().find(|s| s.kind == SetKind::Features).map(|s| s.groups.len())
    }

    /// The descriptor set and its single map group when the maps sit in one binding (what the
    /// tracking, similarity and float16 kernels read), or why not (`what` names the work).
    fn one_binding_features(&self, what: &'static str) -> Result<(&GpuAttrSet, &MapGroup), GpuError> {
        let set = self
            .sets
            .iter()
            .find(|s| s.kind == SetKind::Features)
            .ok_or(GpuError::Unsupported { what, message: "the frame has no descriptor maps".into() })?;
        match set.groups.as_slice() {
            [group] => Ok((set, group)),
            groups => Err(GpuError::Unsupported {
                what,
                message: format!(
                    "the descriptor maps span {} storage bindings and {what} reads every view in one; project them to fewer channels or store them as float16",
                    groups.len()
                ),
            }),
        }
    }

    /// The descriptor maps in one binding, or why they are not.
    pub(crate) fn feature_binding(&self) -> Result<FeatureBinding<'_>, GpuError> {
        let (set, g) = self.one_binding_features("tracking")?;
        Ok(FeatureBinding {
            n_views: self.n_views,
            cameras: &self.cameras,
            depth: &self.depth,
            meta: &g.meta,
            maps: &g.maps,
            pairs: set.pairs,
            f16: set.f16,
        })
    }
}

/// Per-query options.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct QueryOptions {
    /// Cap on points per chunk.
    pub(crate) max_chunk_points: Option<usize>,
    /// Fill device outputs with NaN before each chunk.
    pub(crate) sentinel_prefill: bool,
}

/// Points per chunk so that every binding fits `binding` bytes (the adapter's largest storage
/// binding) and every dispatch the adapter's workgroup limits.
pub(crate) fn chunk_points(
    binding: u64,
    limits: &wgpu::Limits,
    n_views: u32,
    max_pairs: u32,
    wg: u32,
    cap: Option<usize>,
) -> usize {
    let per_point = (n_views as u64 * std::mem::size_of::<TapSet>() as u64).max(max_pairs as u64 * 8).max(16);
    let max_dim = limits.max_compute_workgroups_per_dimension as u64;
    let by_binding = binding / per_point;
    let by_geometry = max_dim * wg as u64;
    let by_attributes = max_dim * max_dim * wg as u64 / max_pairs.max(1) as u64;
    let m = by_binding.min(by_geometry).min(by_attributes).min(MAX_CHUNK_POINTS as u64) as usize;
    m.min(cap.unwrap_or(usize::MAX)).max(1)
}

/// The geometry and attribute pipelines.
#[derive(Debug)]
pub(crate) struct FuseKernel {
    geometry: Pipeline,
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

/// Pair-packs one map: float32 pairs (8 bytes) or float16 pairs in a u32 (4 bytes), the last
/// pair zero-padded when the channel count is odd.
fn pack(map: &AttributeMap, f16: bool, out: &mut Vec<u8>) {
    let c = map.channels;
    let pairs = c.div_ceil(2);
    for cell in map.data.chunks_exact(c) {
        for p in 0..pairs {
            let a = cell[2 * p];
            let b = if 2 * p + 1 < c { cell[2 * p + 1] } else { 0.0 };
            if f16 {
                let lo = half::f16::from_f32(a).to_bits() as u32;
                let hi = half::f16::from_f32(b).to_bits() as u32;
                out.extend_from_slice(&(lo | (hi << 16)).to_le_bytes());
            } else {
                out.extend_from_slice(&a.to_le_bytes());
                out.extend_from_slice(&b.to_le_bytes());
            }
        }
    }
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

    /// Uploads a frame: cameras, depth, and each attribute set pair-packed (descriptors
    /// projected on the device when a projection is given).
    pub(crate) fn upload(
        &self,
        ctx: &GpuContext,
        project: &ProjectKernel,
        frame: &Frame,
        upload: &Upload<'_>,
        store_f16: bool,
    ) -> Result<GpuFrame, GpuError> {
        let info = FrameInfo::of(frame, upload);
        let projection = upload.projection;
        ctx.scoped("uploading the frame", || {
            let views = frame.views();
            let mut cameras = Vec::with_capacity(views.len());
            let mut depth: Vec<f32> = Vec::new();
            for v in views {
                cameras.push(GpuCamera::new(&v.camera, depth.len() as u32));
                depth.extend_from_slice(&v.depth.data);
            }
            let init = |label, contents: &[u8]| {
                ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(label),
                    contents,
                    usage: wgpu::BufferUsages::STORAGE,
                })
            };
            ctx.check_binding("depth images (all views)", depth.len() as u64 * 4)?;
            let cameras_buf = init("cameras", bytemuck::cast_slice(&cameras));
            let depth_buf = init("depth", bytemuck::cast_slice(&depth));
            let mut sets = Vec::new();
            if let Some(c) = frame.feature_channels().filter(|_| upload.layers.features) {
                let maps: Vec<&AttributeMap> =
                    views.iter().map(|v| v.features.as_ref().expect("validated frame")).collect();
                sets.push(match projection {
                    None => self.upload_set(ctx, SetKind::Features, &maps, c, store_f16)?,
                    Some(p) => self.upload_projected(ctx, project, &maps, p)?,
                });
            }
            if let Some(m) = info.instance_channels {
                let one_hot: Vec<AttributeMap> =
                    views.iter().map(|v| v.mask.as_ref().expect("validated frame").one_hot(m)).collect();
                sets.push(self.upload_set(
                    ctx,
                    SetKind::Instance,
                    &one_hot.iter().collect::<Vec<_>>(),
                    m,
                    store_f16,
                )?);
            }
            if info.has_color {
                let maps: Vec<&AttributeMap> =
                    views.iter().map(|v| v.color.as_ref().expect("validated frame")).collect();
                sets.push(self.upload_set(ctx, SetKind::Color, &maps, 3, store_f16)?);
            }
            ctx.wait("uploading the frame")?;
            Ok(GpuFrame { n_views: views.len() as u32, cameras: cameras_buf, depth: depth_buf, sets, info })
        })
    }

    /// Groups views so each group's maps fit one binding.
    fn group_views(ctx: &GpuContext, what: &'static str, bytes: &[u64]) -> Result<Vec<Range<u32>>, GpuError> {
        let limit = ctx.max_binding();
        let mut groups = Vec::new();
        let (mut begin, mut size) = (0u32, 0u64);
        for (i, &b) in bytes.iter().enumerate() {
            if b > limit {
                return Err(GpuError::MapTooLarge { view: i, what, bytes: b, limit });
            }
            if size + b > limit {
                groups.push(begin..i as u32);
                (begin, size) = (i as u32, 0);
            }
            size += b;
        }
        groups.push(begin..bytes.len() as u32);
        Ok(groups)
    }

    fn group(&self, ctx: &GpuContext, views: Range<u32>, maps: wgpu::Buffer, meta: &[MapMeta]) -> MapGroup {
        let meta = ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("map meta"),
            contents: bytemuck::cast_slice(meta),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let size = std::mem::size_of::<AttributeParams>();
        MapGroup {
            views,
            maps,
            meta,
            tap_params: uniform(ctx, "tap params", size),
            params: uniform(ctx, "attribute params", size),
        }
    }

    fn upload_set(
        &self,
        ctx: &GpuContext,
        kind: SetKind,
        maps: &[&AttributeMap],
        channels: usize,
        f16: bool,
    ) -> Result<GpuAttrSet, GpuError> {
        let pairs = channels.div_ceil(2);
        let pair_bytes = if f16 { 4 } else { 8 };
        let bytes: Vec<u64> =
            maps.iter().map(|m| (m.width as u64 * m.height as u64) * (pairs * pair_bytes) as u64).collect();
        let what = match kind {
            SetKind::Features => "descriptor map",
            SetKind::Instance => "instance one-hot map",
            SetKind::Color => "colour image",
        };
        let mut groups = Vec::new();
        for range in Self::group_views(ctx, what, &bytes)? {
            let mut data = Vec::new();
            let mut meta = vec![MapMeta::zeroed(); maps.len()];
            for i in range.clone() {
                let m = maps[i as usize];
                meta[i as usize] =
                    MapMeta { width: m.width, height: m.height, offset: (data.len() / pair_bytes) as u32, _pad0: 0 };
                pack(m, f16, &mut data);
            }
            let buffer = ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(what),
                contents: &data,
                usage: wgpu::BufferUsages::STORAGE,
            });
            groups.push(self.group(ctx, range, buffer, &meta));
        }
        Ok(GpuAttrSet { kind, channels, pairs: pairs as u32, f16, groups })
    }

    fn upload_projected(
        &self,
        ctx: &GpuContext,
        project: &ProjectKernel,
        maps: &[&AttributeMap],
        p: &Projection,
    ) -> Result<GpuAttrSet, GpuError> {
        let k = p.out_channels();
        let pairs = k.div_ceil(2);
        let bytes: Vec<u64> = maps.iter().map(|m| (m.width as u64 * m.height as u64) * (pairs * 8) as u64).collect();
        let mut groups = Vec::new();
        for range in Self::group_views(ctx, "projected descriptor map", &bytes)? {
            let total: u64 = range.clone().map(|i| bytes[i as usize]).sum();
            let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("projected descriptor maps"),
                size: total.max(16),
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let mut meta = vec![MapMeta::zeroed(); maps.len()];
            let mut offset = 0u64;
            for i in range.clone() {
                let m = maps[i as usize];
                meta[i as usize] = MapMeta { width: m.width, height: m.height, offset: (offset / 8) as u32, _pad0: 0 };
                project.project_into(ctx, &m.data, p, &buffer, offset)?;
                offset += bytes[i as usize];
            }
            groups.push(self.group(ctx, range, buffer, &meta));
        }
        Ok(GpuAttrSet { kind: SetKind::Features, channels: k, pairs: pairs as u32, f16: false, groups })
    }

    /// Fuses `points` into `out`, chunk by chunk.
    #[expect(clippy::too_many_arguments, reason = "the backend's state, split so each part is borrowed on its own")]
    pub(crate) fn query(
        &self,
        ctx: &GpuContext,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        points: &[Vec3],
        params: &FieldParams,
        mut out: OutputSlices<'_>,
        options: QueryOptions,
    ) -> Result<QueryTimings, GpuError> {
        let mut timings = QueryTimings::default();
        let wanted: Vec<&GpuAttrSet> = frame
            .sets
            .iter()
            .filter(|s| match s.kind {
                SetKind::Features => out.features.is_some(),
                SetKind::Instance => out.instance.is_some(),
                SetKind::Color => out.color.is_some(),
            })
            .collect();
        let max_pairs = wanted.iter().map(|s| s.pairs).max().unwrap_or(1);
        let wg = self.geometry.width;
        let chunk =
            chunk_points(ctx.max_binding(), &ctx.limits, frame.n_views, max_pairs, wg, options.max_chunk_points);
        // Chunks pipeline: chunk k + 1 is submitted before chunk k's results are copied out,
        // so the device computes one while the host maps and copies the other (two sets of
        // staging buffers alternate; memory stays bounded at two chunks' outputs).
        let wall = Instant::now();
        let mut in_flight: Option<(Pending, OutputSlices<'_>)> = None;
        let (mut start, mut k) = (0, 0);
        while start < points.len() {
            let m = chunk.min(points.len() - start);
            let slices = out.split_rows(m, &frame.info);
            let want = (slices.dist.is_some(), slices.valid.is_some());
            let pts = &points[start..start + m];
            let pending = ctx.scoped("fusing points", || {
                self.submit_chunk(ctx, frame, scratch, pts, params, &wanted, want, options, k % 2)
            })?;
            if let Some((prev, prev_slices)) = in_flight.take() {
                timings +=
                    ctx.scoped("reading fused points", || Self::finish_chunk(ctx, prev, &wanted, prev_slices))?;
            }
            in_flight = Some((pending, slices));
            start += m;
            k += 1;
        }
        if let Some((prev, prev_slices)) = in_flight {
            timings += ctx.scoped("reading fused points", || Self::finish_chunk(ctx, prev, &wanted, prev_slices))?;
        }
        // Chunks overlap, so the per-chunk compute times would count the overlap twice: the
        // fusion time is the query's wall time less the host's copying.
        timings.fuse = wall.elapsed().saturating_sub(timings.readback);
        Ok(timings)
    }

    /// Encodes and submits one chunk (geometry, taps, attributes, copies to the staging set
    /// `parity`) and requests the staging buffers' mapping; `want` = (dist, valid) read back.
    #[expect(clippy::too_many_arguments, reason = "one chunk of `query`, with its state passed through")]
    fn submit_chunk(
        &self,
        ctx: &GpuContext,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        points: &[Vec3],
        params: &FieldParams,
        wanted: &[&GpuAttrSet],
        want: (bool, bool),
        options: QueryOptions,
        parity: usize,
    ) -> Result<Pending, GpuError> {
        use wgpu::BufferUsages as U;
        let start = Instant::now();
        let m = points.len() as u64;
        let staging_usage = U::MAP_READ | U::COPY_DST;

        let Geometry { mut encoder, taps, dist, valid } =
            self.encode_geometry(ctx, frame, scratch, Points::Host(points), params, Some(parity as u32));
        let outs = self.encode_attributes(ctx, &mut encoder, frame, scratch, wanted, &taps, &dist, &valid, m, options);
        let b = parity == 1;
        // What to read back: (which output, staging buffer, bytes).
        let mut reads: Vec<(Read, wgpu::Buffer, u64)> = Vec::new();
        if let Some(timer) = &self.timestamps {
            // An empty pass after the last kernel writes the end timestamp; both are read back
            // with the results.
            timer.end(&mut encoder, parity as u32);
            let labels =
                if b { ("timestamps b", "timestamps staging b") } else { ("timestamps", "timestamps staging") };
            reads.push((Read::Timestamps, timer.resolve(ctx, scratch, &mut encoder, parity as u32, labels), 16));
        }
        let mut copy = |what: Read, label: &'static str, src: &wgpu::Buffer, bytes: u64| {
            let staging = scratch.get(ctx, label, bytes, staging_usage);
            encoder.copy_buffer_to_buffer(src, 0, &staging, 0, Some(bytes));
            reads.push((what, staging, bytes));
        };
        if want.0 {
            copy(Read::Dist, if b { "dist staging b" } else { "dist staging" }, &dist, m * 4);
        }
        if want.1 {
            copy(Read::Valid, if b { "valid staging b" } else { "valid staging" }, &valid, m * 4);
        }
        for (i, (set, out_buf)) in wanted.iter().zip(&outs).enumerate() {
            let label = set.kind.label(if b { "staging b" } else { "staging" });
            copy(Read::Set(i), label, out_buf, m * set.pairs as u64 * 8);
        }
        let index = ctx.queue.submit([encoder.finish()]);
        let (tx, mapped) = std::sync::mpsc::channel();
        for (_, buffer, bytes) in &reads {
            let tx = tx.clone();
            buffer.map_async(wgpu::MapMode::Read, 0..*bytes, move |r| {
                let _ = tx.send(r);
            });
        }
        Ok(Pending { reads, mapped, index, start })
    }

    /// Encodes the attribute passes of one chunk of `m` points after its geometry: per wanted
    /// set and map group the taps, then the weighted sums; the output buffers, one per set.
    #[expect(clippy::too_many_arguments, reason = "one chunk's passes, with its buffers passed through")]
    fn encode_attributes(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        wanted: &[&GpuAttrSet],
        taps: &wgpu::Buffer,
        dist: &wgpu::Buffer,
        valid: &wgpu::Buffer,
        m: u64,
        options: QueryOptions,
    ) -> Vec<wgpu::Buffer> {
        use wgpu::BufferUsages as U;
        let nv = frame.n_views as u64;
        let wg = self.attributes_f32.width as u64;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        let storage = U::STORAGE | U::COPY_SRC | U::COPY_DST;
        let sentinel = |buf: &wgpu::Buffer, bytes: u64| {
            if options.sentinel_prefill {
                ctx.queue.write_buffer(buf, 0, &vec![0xFFu8; bytes as usize]);
            }
        };
        sentinel(dist, m * 4);
        sentinel(valid, m * 4);
        let outs: Vec<wgpu::Buffer> = wanted
            .iter()
            .map(|set| scratch.get(ctx, set.kind.label("out"), m * set.pairs as u64 * 8, storage))
            .collect();
        let tap_sets = scratch.get(ctx, "tap sets", m * nv * std::mem::size_of::<TapSet>() as u64, U::STORAGE);
        for (set, out_buf) in wanted.iter().zip(&outs) {
            sentinel(out_buf, m * set.pairs as u64 * 8);
            let threads = m * set.pairs as u64;
            let (x, y) = dispatch_2d(threads, wg, max_dim);
            let pipeline = if set.f16 { &self.attributes_f16 } else { &self.attributes_f32 };
            for (g, group) in set.groups.iter().enumerate() {
                // Taps of this group's views for this set's maps, then the weighted sums; the
                // tap buffer is reused by every set and group (passes run in order).
                self.encode_taps(ctx, encoder, frame, set, group, taps, &tap_sets, m);
                let ap = group.attribute_params(m, nv, set.pairs, g > 0, (x * wg) as u32, 0);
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
                let mut pass = encoder.begin_compute_pass(&Default::default());
                pass.set_pipeline(pipeline);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(x as u32, y as u32, 1);
            }
        }
        outs
    }

    /// A device-resident query (see `resident`): chunk by chunk, the caller's points are copied
    /// into the engine's points buffer, fused, and the outputs copied into the caller's buffers,
    /// one submission per chunk and no wait; the last submission's index.
    pub(crate) fn query_resident(
        &self,
        ctx: &GpuContext,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        q: &DeviceQuery<'_>,
        params: &FieldParams,
        options: QueryOptions,
    ) -> Result<wgpu::SubmissionIndex, GpuError> {
        use wgpu::BufferUsages as U;
        let n = q.count as u64;
        let layout = DeviceLayout::of(&frame.info);
        resident::check("points", &q.points, n * 16, U::COPY_SRC)?;
        // Each wanted attribute output: its set, the caller's slice and the row stride (the
        // layout's, which is the set's pair-packed row).
        let mut outputs: Vec<(&GpuAttrSet, DeviceSlice<'_>, u64)> = Vec::new();
        for (what, slice, kind, stride) in [
            ("features", q.features, SetKind::Features, layout.features),
            ("instance", q.instance, SetKind::Instance, layout.instance),
            ("color", q.color, SetKind::Color, layout.color),
        ] {
            let Some(slice) = slice else { continue };
            let (Some(stride), Some(set)) = (stride, frame.sets.iter().find(|s| s.kind == kind)) else {
                return Err(GpuError::CallerBuffer { what, message: format!("the frame has no {what} to write") });
            };
            resident::check(what, &slice, n * stride, U::COPY_DST)?;
            outputs.push((set, slice, stride));
        }
        for (what, slice, stride) in [("dist", q.dist, layout.dist), ("valid", q.valid, layout.valid)] {
            if let Some(slice) = slice {
                resident::check(what, &slice, n * stride, U::COPY_DST)?;
            }
        }
        let wanted: Vec<&GpuAttrSet> = outputs.iter().map(|(set, _, _)| *set).collect();
        let max_pairs = wanted.iter().map(|s| s.pairs).max().unwrap_or(1);
        let chunk = chunk_points(
            ctx.max_binding(),
            &ctx.limits,
            frame.n_views,
            max_pairs,
            self.geometry.width,
            options.max_chunk_points,
        ) as u64;
        if n == 0 {
            return Ok(ctx.queue.submit([]));
        }
        ctx.scoped("a device-resident query", || {
            let mut start = 0u64;
            let mut last = None;
            while start < n {
                let m = chunk.min(n - start);
                let source = Points::Device { buffer: q.points.buffer, offset: q.points.offset + start * 16, count: m };
                let Geometry { mut encoder, taps, dist, valid } =
                    self.encode_geometry(ctx, frame, scratch, source, params, None);
                let outs = self.encode_attributes(
                    ctx,
                    &mut encoder,
                    frame,
                    scratch,
                    &wanted,
                    &taps,
                    &dist,
                    &valid,
                    m,
                    options,
                );
                let mut copy = |src: &wgpu::Buffer, dst: &DeviceSlice<'_>, stride: u64| {
                    encoder.copy_buffer_to_buffer(src, 0, dst.buffer, dst.offset + start * stride, Some(m * stride));
                };
                if let Some(d) = &q.dist {
                    copy(&dist, d, layout.dist);
                }
                if let Some(v) = &q.valid {
                    copy(&valid, v, layout.valid);
                }
                for ((_, dst, stride), src) in outputs.iter().zip(&outs) {
                    copy(src, dst, *stride);
                }
                last = Some(ctx.queue.submit([encoder.finish()]));
                start += m;
            }
            Ok(last.expect("one submission at least"))
        })
    }

    /// Waits for a submitted chunk and copies its results into `out` (in parallel blocks).
    fn finish_chunk(
        ctx: &GpuContext,
        pending: Pending,
        wanted: &[&GpuAttrSet],
        mut out: OutputSlices<'_>,
    ) -> Result<QueryTimings, GpuError> {
        use rayon::prelude::*;
        let Pending { reads, mapped, index, start } = pending;
        ctx.wait_for(index, "waiting for the fusion kernels")?;
        for _ in &reads {
            let during = "waiting for the fusion kernels";
            let r = mapped.recv().map_err(|e| GpuError::Operation { during, message: e.to_string() })?;
            r.map_err(|e| GpuError::Operation { during, message: e.to_string() })?;
        }
        let fused = start.elapsed();

        let readback_start = Instant::now();
        let mut kernel = None;
        for (what, staging, bytes) in &reads {
            let view = staging
                .get_mapped_range(0..*bytes)
                .map_err(|e| GpuError::Operation { during: "reading results", message: e.to_string() })?;
            match *what {
                Read::Timestamps => kernel = Some(PassTimer::elapsed(ctx, &view)),
                Read::Dist => out.dist.as_deref_mut().expect("asked").copy_from_slice(bytemuck::cast_slice(&view)),
                Read::Valid => {
                    let flags: &[u32] = bytemuck::cast_slice(&view);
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
                    let values: &[f32] = bytemuck::cast_slice(&view);
                    let (c, stride) = (set.channels, set.pairs as usize * 2);
                    // Blocks of rows copied in parallel (the copy out of a mapped buffer is the
                    // host's share of a large query).
                    let rows = (COPY_BLOCK / (4 * c.max(1))).max(1);
                    dest.par_chunks_mut(rows * c).zip(values.par_chunks(rows * stride)).for_each(|(d, s)| {
                        if c == stride {
                            d.copy_from_slice(&s[..d.len()]);
                        } else {
                            d.chunks_exact_mut(c)
                                .zip(s.chunks_exact(stride))
                                .for_each(|(d, s)| d.copy_from_slice(&s[..c]));
                        }
                    });
                }
            }
            drop(view);
            staging.unmap();
        }
        Ok(QueryTimings { fuse: fused, readback: readback_start.elapsed(), kernel })
    }
}

/// Where a chunk's points come from.
#[derive(Debug, Clone, Copy)]
enum Points<'a> {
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
struct Geometry {
    encoder: wgpu::CommandEncoder,
    /// Per (point, view) tap records.
    taps: wgpu::Buffer,
    dist: wgpu::Buffer,
    valid: wgpu::Buffer,
}

impl FuseKernel {
    /// Uploads a chunk's points and encodes the geometry pass (distance, validity, tap records);
    /// with `begin`, the pass writes the start timestamp of that pair of slots.
    fn encode_geometry(
        &self,
        ctx: &GpuContext,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        points: Points<'_>,
        params: &FieldParams,
        begin: Option<u32>,
    ) -> Geometry {
        use wgpu::BufferUsages as U;
        let m = points.len();
        let nv = frame.n_views as u64;
        let storage = U::STORAGE | U::COPY_SRC | U::COPY_DST;
        let points_buf = scratch.get(ctx, "points", m * 16, U::STORAGE | U::COPY_DST);
        let taps = scratch.get(ctx, "taps", m * nv * 16, U::STORAGE);
        let dist = scratch.get(ctx, "dist", m * 4, storage);
        let valid = scratch.get(ctx, "valid", m * 4, storage);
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
    #[expect(clippy::too_many_arguments, reason = "one pass's buffers and shape")]
    fn encode_taps(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        frame: &GpuFrame,
        set: &GpuAttrSet,
        group: &MapGroup,
        records: &wgpu::Buffer,
        tap_sets: &wgpu::Buffer,
        m: u64,
    ) {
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
}

impl FuseKernel {
    /// Encodes one chunk's geometry and taps for `set`'s single map group and writes the group's
    /// attribute parameters (`row_threads`, `n_refs` as the following kernel wants): the
    /// encoder and the tap sets.
    #[expect(clippy::too_many_arguments, reason = "one chunk's passes, with its buffers passed through")]
    fn encode_one_group(
        &self,
        ctx: &GpuContext,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        (set, group): (&GpuAttrSet, &MapGroup),
        pts: &[Vec3],
        params: &FieldParams,
        begin: Option<u32>,
        (row_threads, n_refs): (u32, u32),
    ) -> (wgpu::CommandEncoder, wgpu::Buffer) {
        let m = pts.len() as u64;
        let nv = frame.n_views as u64;
        let Geometry { mut encoder, taps, .. } =
            self.encode_geometry(ctx, frame, scratch, Points::Host(pts), params, begin);
        let tap_bytes = m * nv * std::mem::size_of::<TapSet>() as u64;
        let tap_sets = scratch.get(ctx, "tap sets", tap_bytes, wgpu::BufferUsages::STORAGE);
        self.encode_taps(ctx, &mut encoder, frame, set, group, &taps, &tap_sets, m);
        let ap = group.attribute_params(m, nv, set.pairs, false, row_threads, n_refs);
        ctx.queue.write_buffer(&group.params, 0, bytemuck::bytes_of(&ap));
        (encoder, tap_sets)
    }

    /// A kernel output buffer of `bytes` from `scratch`, NaN-filled when the options ask.
    fn output_buffer(
        ctx: &GpuContext,
        scratch: &mut Scratch,
        label: &'static str,
        bytes: u64,
        options: QueryOptions,
    ) -> wgpu::Buffer {
        use wgpu::BufferUsages as U;
        let buffer = scratch.get(ctx, label, bytes, U::STORAGE | U::COPY_SRC | U::COPY_DST);
        if options.sentinel_prefill {
            ctx.queue.write_buffer(&buffer, 0, &vec![0xFFu8; bytes as usize]);
        }
        buffer
    }
}

impl FuseKernel {
    /// Per point the cosines of the fused descriptor with `refs` into `out` (`points × K`),
    /// chunk by chunk: geometry, taps, then `similarity_*` (a workgroup per point); the
    /// descriptors are never written. Needs the descriptor maps in one binding
    /// ([`GpuError::Unsupported`] otherwise; the backend falls back to feature queries before
    /// calling this).
    #[expect(clippy::too_many_arguments, reason = "the backend's state, split so each part is borrowed on its own")]
    pub(crate) fn similarity(
        &self,
        ctx: &GpuContext,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        points: &[Vec3],
        params: &FieldParams,
        refs: &References,
        out: &mut [f32],
        options: QueryOptions,
    ) -> Result<QueryTimings, GpuError> {
        use wgpu::BufferUsages as U;
        let (set, group) = frame.one_binding_features("similarity")?;
        let k = refs.count() as u64;
        let pairs = set.pairs as usize;
        // The references pair-packed like the maps (the odd channel's partner zero).
        let mut packed = vec![0.0f32; k as usize * pairs * 2];
        for (dst, src) in packed.chunks_exact_mut(pairs * 2).zip(refs.values.chunks_exact(refs.channels)) {
            dst[..src.len()].copy_from_slice(src);
        }
        let refs_buf = scratch.get(ctx, "similarity references", packed.len() as u64 * 4, U::STORAGE | U::COPY_DST);
        ctx.queue.write_buffer(&refs_buf, 0, bytemuck::cast_slice(&packed));
        let inv_buf = scratch.get(ctx, "similarity reference norms", k * 4, U::STORAGE | U::COPY_DST);
        ctx.queue.write_buffer(&inv_buf, 0, bytemuck::cast_slice(&refs.inverse_norms));
        let chunk = chunk_points(
            ctx.max_binding(),
            &ctx.limits,
            frame.n_views,
            set.pairs.max(k.div_ceil(2) as u32),
            self.geometry.width,
            options.max_chunk_points,
        );
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        let pipeline = if set.f16 { &self.similarity_f16 } else { &self.similarity_f32 };
        let mut timings = QueryTimings::default();
        for (pts, out) in points.chunks(chunk).zip(out.chunks_mut(chunk * k as usize)) {
            timings += ctx.scoped("similarity", || {
                let start = Instant::now();
                let m = pts.len() as u64;
                let row_groups = m.clamp(1, max_dim);
                let (mut encoder, tap_sets) = self.encode_one_group(
                    ctx,
                    frame,
                    scratch,
                    (set, group),
                    pts,
                    params,
                    None,
                    (row_groups as u32, k as u32),
                );
                let bytes = m * k * 4;
                let sim = Self::output_buffer(ctx, scratch, "similarity", bytes, options);
                let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("similarity"),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &[
                        entry(0, &group.params),
                        entry(3, &tap_sets),
                        entry(if set.f16 { 6 } else { 5 }, &group.maps),
                        entry(7, &refs_buf),
                        entry(8, &inv_buf),
                        entry(9, &sim),
                    ],
                });
                {
                    let mut pass = encoder.begin_compute_pass(&Default::default());
                    pass.set_pipeline(pipeline);
                    pass.set_bind_group(0, &bind, &[]);
                    pass.dispatch_workgroups(row_groups as u32, m.div_ceil(row_groups) as u32, 1);
                }
                let staging = scratch.get(ctx, "similarity staging", bytes, U::MAP_READ | U::COPY_DST);
                encoder.copy_buffer_to_buffer(&sim, 0, &staging, 0, Some(bytes));
                ctx.queue.submit([encoder.finish()]);
                ctx.map_read(&[(&staging, bytes)], "waiting for the similarity kernel")?;
                let fused = start.elapsed();
                let t = Instant::now();
                let view = staging
                    .get_mapped_range(0..bytes)
                    .map_err(|e| GpuError::Operation { during: "reading similarities", message: e.to_string() })?;
                out.copy_from_slice(bytemuck::cast_slice(&view));
                drop(view);
                staging.unmap();
                Ok(QueryTimings { fuse: fused, readback: t.elapsed(), kernel: None })
            })?;
        }
        Ok(timings)
    }
}

impl FuseKernel {
    /// The fused descriptors as float16 bits into `out` (`points × channels`), chunk by chunk:
    /// geometry, taps, then `attributes_*_out16` (pairs summed in float32, written packed), so
    /// the device output, its staging copy and the readback are half the float32 query's. Needs
    /// the descriptor maps in one binding (the backend converts float32 queries otherwise).
    #[expect(clippy::too_many_arguments, reason = "the backend's state, split so each part is borrowed on its own")]
    pub(crate) fn query_f16(
        &self,
        ctx: &GpuContext,
        frame: &GpuFrame,
        scratch: &mut Scratch,
        points: &[Vec3],
        params: &FieldParams,
        out: &mut [u16],
        options: QueryOptions,
    ) -> Result<QueryTimings, GpuError> {
        use rayon::prelude::*;
        use wgpu::BufferUsages as U;
        let (set, group) = frame.one_binding_features("float16 descriptors")?;
        let (c, pairs) = (set.channels, set.pairs as u64);
        let wg = self.attributes_f32.width as u64;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        let chunk =
            chunk_points(ctx.max_binding(), &ctx.limits, frame.n_views, set.pairs, wg as u32, options.max_chunk_points);
        let pipeline = if set.f16 { &self.attributes_f16_out16 } else { &self.attributes_f32_out16 };
        let mut timings = QueryTimings::default();
        for (pts, out) in points.chunks(chunk).zip(out.chunks_mut(chunk * c)) {
            timings += ctx.scoped("fusing float16 descriptors", || {
                let start = Instant::now();
                let m = pts.len() as u64;
                let (x, y) = dispatch_2d(m * pairs, wg, max_dim);
                let (mut encoder, tap_sets) = self.encode_one_group(
                    ctx,
                    frame,
                    scratch,
                    (set, group),
                    pts,
                    params,
                    Some(0),
                    ((x * wg) as u32, 0),
                );
                let bytes = m * pairs * 4;
                let out16 = Self::output_buffer(ctx, scratch, "features out f16", bytes, options);
                let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("attributes f16 out"),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &[
                        entry(0, &group.params),
                        entry(3, &tap_sets),
                        entry(if set.f16 { 6 } else { 5 }, &group.maps),
                        entry(10, &out16),
                    ],
                });
                {
                    let mut pass = encoder.begin_compute_pass(&Default::default());
                    pass.set_pipeline(pipeline);
                    pass.set_bind_group(0, &bind, &[]);
                    pass.dispatch_workgroups(x as u32, y as u32, 1);
                }
                // The end of the kernels' time (the geometry pass wrote its start), read back with
                // the results.
                let stamps = self.timestamps.as_ref().map(|timer| {
                    timer.end(&mut encoder, 0);
                    timer.resolve(ctx, scratch, &mut encoder, 0, ("timestamps", "timestamps staging"))
                });
                let staging = scratch.get(ctx, "features f16 staging", bytes, U::MAP_READ | U::COPY_DST);
                encoder.copy_buffer_to_buffer(&out16, 0, &staging, 0, Some(bytes));
                ctx.queue.submit([encoder.finish()]);
                let mut mapped = vec![(&staging, bytes)];
                mapped.extend(stamps.as_ref().map(|s| (s, 16)));
                ctx.map_read(&mapped, "waiting for the float16 descriptors")?;
                let kernel = match &stamps {
                    Some(s) => {
                        Some(PassTimer::elapsed(ctx, &GpuContext::copy_mapped(&[(s, 16)], "reading timestamps")?[0]))
                    }
                    None => None,
                };
                let fused = start.elapsed();
                let t = Instant::now();
                let view = staging.get_mapped_range(0..bytes).map_err(|e| GpuError::Operation {
                    during: "reading float16 descriptors",
                    message: e.to_string(),
                })?;
                let values: &[u16] = bytemuck::cast_slice(&view);
                let stride = pairs as usize * 2;
                let rows = (COPY_BLOCK / (2 * c.max(1))).max(1);
                out.par_chunks_mut(rows * c).zip(values.par_chunks(rows * stride)).for_each(|(d, s)| {
                    d.chunks_exact_mut(c).zip(s.chunks_exact(stride)).for_each(|(d, s)| d.copy_from_slice(&s[..c]))
                });
                drop(view);
                staging.unmap();
                Ok(QueryTimings { fuse: fused, readback: t.elapsed(), kernel })
            })?;
        }
        Ok(timings)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_respect_binding_and_dispatch_limits() {
        let limits = wgpu::Limits::downlevel_defaults();
        let binding = 128 << 20;
        // 1024 channels = 512 pairs = 4 KiB per point: 32768 points per 128 MiB binding.
        assert_eq!(chunk_points(binding, &limits, 4, 512, 64, None), 32768);
        // Few channels: the geometry dispatch (65535 workgroups of 64) binds first.
        let l = wgpu::Limits { max_compute_workgroups_per_dimension: 1000, ..limits.clone() };
        assert_eq!(chunk_points(binding, &l, 4, 2, 64, None), 64_000);
        assert_eq!(chunk_points(binding, &limits, 4, 2, 64, Some(500)), 500);
        assert_eq!(chunk_points(16, &limits, 4, 512, 64, None), 1);
        let (x, y) = dispatch_2d(10_000_000, 64, 65535);
        assert!(x <= 65535 && x * y * 64 >= 10_000_000);
    }
}
