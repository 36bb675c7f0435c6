//! A frame on the device: the cameras, the depth images and each attribute set (descriptor
//! maps, instance masks as one-hot maps, colour images) pair-packed into groups of views whose
//! maps fit one storage binding. Uploaded once per frame and read by the fusion, similarity,
//! float16 and tracking kernels (`fuse.rs`, `track.rs`).

use std::ops::Range;

use bytemuck::Zeroable;
use wgpu::util::DeviceExt;

use super::common::{f16_pair, uniform, GpuContext};
use super::layout::{AttributeParams, GpuCamera, MapMeta};
use super::project_maps::{Cells, ProjectKernel, Projected};
use crate::frame::{AttributeMap, Frame};
use crate::kernel::{FrameInfo, GpuError, Projection, Upload};

/// Which attribute set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SetKind {
    /// Descriptor maps.
    Features,
    /// Instance masks as one-hot maps.
    Instance,
    /// Colour images.
    Color,
}

impl SetKind {
    /// The scratch buffer label of this set's output (`"out"`) or staging copy.
    pub(crate) fn label(self, what: &str) -> &'static str {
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
/// Views `[begin, end)` whose maps share one buffer (one storage binding).
#[derive(Debug)]
pub(crate) struct MapGroup {
    /// The views.
    pub(crate) views: Range<u32>,
    /// Their pair-packed maps.
    pub(crate) maps: wgpu::Buffer,
    /// Per-view `MapMeta`.
    pub(crate) meta: wgpu::Buffer,
    /// The same, on the host (where a view's cells are, for reading a few back).
    pub(crate) layout: Vec<MapMeta>,
    /// Parameters of this group's `taps` pass.
    pub(crate) tap_params: wgpu::Buffer,
    /// Parameters of this group's attribute pass.
    pub(crate) params: wgpu::Buffer,
}

impl MapGroup {
    /// The parameters of a taps or attribute pass over this group's views for `m` points.
    pub(crate) fn attribute_params(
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
pub(crate) struct GpuAttrSet {
    /// Which set.
    pub(crate) kind: SetKind,
    /// Channels per cell.
    pub(crate) channels: usize,
    /// Channel pairs per cell (the last zero-padded when `channels` is odd).
    pub(crate) pairs: u32,
    /// Whether pairs are float16.
    pub(crate) f16: bool,
    /// The view groups, each in one binding.
    pub(crate) groups: Vec<MapGroup>,
}

/// A frame on the device.
#[derive(Debug)]
pub(crate) struct GpuFrame {
    /// Views.
    pub(crate) n_views: u32,
    /// Cameras (`Camera` of `common.wgsl`).
    pub(crate) cameras: wgpu::Buffer,
    /// Depth of every view.
    pub(crate) depth: wgpu::Buffer,
    /// Each view's image size (width, height).
    pub(crate) images: Vec<(u32, u32)>,
    /// The attribute sets uploaded.
    pub(crate) sets: Vec<GpuAttrSet>,
    /// What the frame holds.
    pub(crate) info: FrameInfo,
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

    /// The descriptor maps' set, if the frame has one.
    fn features(&self) -> Option<&GpuAttrSet> {
        self.sets.iter().find(|s| s.kind == SetKind::Features)
    }

    /// How many storage bindings (view groups) the descriptor maps span, `None` without maps.
    pub(crate) fn descriptor_bindings(&self) -> Option<usize> {
        self.features().map(|s| s.groups.len())
    }

    /// The descriptor set and its single map group when the maps sit in one binding (what the
    /// tracking, similarity and float16 kernels read), or why not (`what` names the work).
    pub(crate) fn one_binding_features(&self, what: &'static str) -> Result<(&GpuAttrSet, &MapGroup), GpuError> {
        let set = self
            .features()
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

    /// The descriptors at image pixels `uvs` of view `view`'s map (`Backend::pixel_descriptors`):
    /// the at most four cells each pixel's taps read are copied into one small staging buffer,
    /// read back in one round trip, then summed in tap order on the host as the CPU twin sums
    /// them.
    pub(crate) fn pixel_descriptors(
        &self,
        ctx: &GpuContext,
        view: usize,
        uvs: &[glam::Vec2],
    ) -> Result<Vec<Vec<f32>>, GpuError> {
        let unsupported = |message: String| GpuError::Unsupported { what: "a pixel's descriptor", message };
        let set = self.features().ok_or_else(|| unsupported("the frame has no descriptor maps".into()))?;
        let group = set
            .groups
            .iter()
            .find(|g| g.views.contains(&(view as u32)))
            .ok_or_else(|| unsupported(format!("the frame has no view {view}")))?;
        let meta = group.layout[view];
        let taps: Vec<Vec<(usize, f32)>> = uvs
            .iter()
            .map(|&uv| crate::kernel::common::pixel_taps(uv, self.images[view], (meta.width, meta.height)))
            .collect();
        let pair_bytes: u64 = if set.f16 { 4 } else { 8 };
        let cell_bytes = set.pairs as u64 * pair_bytes;
        let cells = taps.iter().map(Vec::len).sum::<usize>() as u64;
        let bytes = (cells * cell_bytes).max(4);
        let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("pixel descriptor staging"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("pixel") });
        for (k, &(cell, _)) in taps.iter().flatten().enumerate() {
            let from = (meta.offset as u64 + cell as u64 * set.pairs as u64) * pair_bytes;
            encoder.copy_buffer_to_buffer(&group.maps, from, &staging, k as u64 * cell_bytes, cell_bytes);
        }
        ctx.queue.submit([encoder.finish()]);
        let raw = ctx.read_back(&[(&staging, bytes)], "reading pixels' descriptors")?.remove(0);
        let mut values = raw.chunks_exact(cell_bytes as usize).map(|cell| {
            let mut v: Vec<f32> = match set.f16 {
                false => bytemuck::pod_collect_to_vec(cell),
                true => {
                    bytemuck::pod_collect_to_vec::<u8, half::f16>(cell).into_iter().map(half::f16::to_f32).collect()
                }
            };
            v.truncate(set.channels);
            v
        });
        Ok(taps
            .iter()
            .map(|t| {
                let read: Vec<Vec<f32>> = values.by_ref().take(t.len()).collect();
                crate::kernel::common::sum_taps(
                    read.iter().zip(t).map(|(cell, &(_, w))| (cell.as_slice(), w)),
                    set.channels,
                )
            })
            .collect())
    }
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
                out.extend_from_slice(&f16_pair(a, b).to_le_bytes());
            } else {
                out.extend_from_slice(&a.to_le_bytes());
                out.extend_from_slice(&b.to_le_bytes());
            }
        }
    }
}

/// Uploads a frame: cameras, depth, and each attribute set pair-packed (descriptors
/// projected on the device when a projection is given).
pub(crate) fn upload(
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
                None => upload_set(ctx, SetKind::Features, &maps, c, store_f16)?,
                Some(p) => upload_projected(ctx, project, &maps, p)?,
            });
        }
        if let Some(m) = info.instance_channels {
            let one_hot: Vec<AttributeMap> =
                views.iter().map(|v| v.mask.as_ref().expect("validated frame").one_hot(m)).collect();
            sets.push(upload_set(ctx, SetKind::Instance, &one_hot.iter().collect::<Vec<_>>(), m, store_f16)?);
        }
        if info.has_color {
            let maps: Vec<&AttributeMap> = views.iter().map(|v| v.color.as_ref().expect("validated frame")).collect();
            sets.push(upload_set(ctx, SetKind::Color, &maps, 3, store_f16)?);
        }
        ctx.wait("uploading the frame")?;
        let images = views.iter().map(|v| (v.camera.width(), v.camera.height())).collect();
        Ok(GpuFrame { n_views: views.len() as u32, cameras: cameras_buf, depth: depth_buf, images, sets, info })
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

fn group(ctx: &GpuContext, views: Range<u32>, maps: wgpu::Buffer, layout: Vec<MapMeta>) -> MapGroup {
    let meta = ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("map meta"),
        contents: bytemuck::cast_slice(&layout),
        usage: wgpu::BufferUsages::STORAGE,
    });
    let size = std::mem::size_of::<AttributeParams>();
    MapGroup {
        views,
        maps,
        meta,
        layout,
        tap_params: uniform(ctx, "tap params", size),
        params: uniform(ctx, "attribute params", size),
    }
}

fn upload_set(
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
    for range in group_views(ctx, what, &bytes)? {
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
            // Copied from only to read a few cells back (`GpuFrame::pixel_descriptor`).
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        });
        groups.push(group(ctx, range, buffer, meta));
    }
    Ok(GpuAttrSet { kind, channels, pairs: pairs as u32, f16, groups })
}

/// A descriptor set of `channels` float32 channels (float16 pairs with `f16`) for maps of
/// `dims` (width, height per view), its buffers allocated and grouped to fit one binding each
/// but not yet written; with each view's place (its group's buffer and the byte offset of its
/// first cell) for the kernel that writes them (the projection, or the vision transformer).
pub(crate) fn allocate_features(
    ctx: &GpuContext,
    what: &'static str,
    dims: &[(u32, u32)],
    channels: usize,
    f16: bool,
) -> Result<(GpuAttrSet, Vec<(usize, u64)>), GpuError> {
    let pairs = channels.div_ceil(2);
    let pair_bytes: u64 = if f16 { 4 } else { 8 };
    let bytes: Vec<u64> = dims.iter().map(|&(w, h)| (w as u64 * h as u64) * pairs as u64 * pair_bytes).collect();
    let mut groups = Vec::new();
    let mut places = vec![(0, 0); dims.len()];
    for range in group_views(ctx, what, &bytes)? {
        let total: u64 = range.clone().map(|i| bytes[i as usize]).sum();
        let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(what),
            size: total.max(16),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let mut meta = vec![MapMeta::zeroed(); dims.len()];
        let mut offset = 0u64;
        for i in range.clone() {
            let (width, height) = dims[i as usize];
            meta[i as usize] = MapMeta { width, height, offset: (offset / pair_bytes) as u32, _pad0: 0 };
            places[i as usize] = (groups.len(), offset);
            offset += bytes[i as usize];
        }
        groups.push(group(ctx, range, buffer, meta));
    }
    Ok((GpuAttrSet { kind: SetKind::Features, channels, pairs: pairs as u32, f16, groups }, places))
}

fn upload_projected(
    ctx: &GpuContext,
    project: &ProjectKernel,
    maps: &[&AttributeMap],
    p: &Projection,
) -> Result<GpuAttrSet, GpuError> {
    let dims: Vec<(u32, u32)> = maps.iter().map(|m| (m.width, m.height)).collect();
    let (set, places) = allocate_features(ctx, "projected descriptor maps", &dims, p.out_channels(), false)?;
    let jobs: Vec<Projected<'_>> = maps
        .iter()
        .zip(&places)
        .map(|(m, &(g, offset))| Projected { cells: Cells::Host(&m.data), dest: &set.groups[g].maps, offset })
        .collect();
    project.project(ctx, &jobs, p)?;
    Ok(set)
}
