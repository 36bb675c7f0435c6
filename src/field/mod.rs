//! The field: one frame uploaded to an engine's backend, answering queries at points
//! ([`Field::query`]) and on voxel grids ([`Field::query_grid`]), computing and reading back
//! only the outputs asked for, and running tracking against it ([`Field::track`]).
//!
//! A [`Field`] holds its frame on the backend until it is dropped or given another frame
//! ([`Field::upload`]); any number of fields can live on one engine.
//!
//! **May import:** `engine`, `kernel`, `frame`, `scene` and `output` (reading and writing
//! projections). Capabilities build on this and `engine`.

pub(crate) mod grid;
mod projection;

use std::time::Instant;

use glam::Vec3;

pub(crate) use crate::engine::{DeviceLayout, DeviceQuery, Engine};
pub use crate::kernel::fuse::{Layers, OutputSlices, QueryTimings, Upload, UploadTimings, DEFAULT_MU, EPS};
pub use crate::kernel::FrameStorage;
pub(crate) use crate::kernel::{BackendChoice, FieldError, FieldOutput, FieldParams, FrameInfo, Outputs, Projection};
pub use grid::depth_reach;
pub(crate) use grid::VoxelGrid;

use crate::frame::Frame;
use crate::kernel::{FrameKey, TrackProblem, TrackSolution};

/// Points per backend call when a grid is evaluated in slabs (bounds host scratch memory and
/// paces the progress callback).
pub const GRID_SLAB_POINTS: usize = 1 << 18;

/// How a frame's views become a vision transformer's batches (each with the views it holds).
pub type BatchesOf = dyn Fn(&Frame) -> Result<Vec<(Vec<usize>, crate::engine::VitBatch)>, FieldError> + Send + Sync;

/// Where a field's descriptor maps come from instead of the frames: a vision transformer
/// prepared on the field's engine, and how it batches a frame's colour images (what
/// `dinov2::OnEngine::source` makes). Every upload to a field with a source computes the maps
/// with it ([`Field::upload_vit`]): on a GPU engine they never leave the device, whichever
/// capability uploads (tracking's step, say).
#[derive(Clone)]
pub struct DescriptorSource {
    vit: std::sync::Arc<crate::engine::Vit>,
    batches: std::sync::Arc<BatchesOf>,
}

impl std::fmt::Debug for DescriptorSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DescriptorSource").field("vit", &self.vit).finish_non_exhaustive()
    }
}

impl DescriptorSource {
    /// A source from a prepared model and its batching.
    pub fn new(vit: std::sync::Arc<crate::engine::Vit>, batches: std::sync::Arc<BatchesOf>) -> Self {
        Self { vit, batches }
    }
}

/// A fused field over one frame at a time, on an engine.
pub struct Field {
    engine: Engine,
    key: FrameKey,
    params: FieldParams,
    info: Option<FrameInfo>,
    source: Option<DescriptorSource>,
}

impl std::fmt::Debug for Field {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Field")
            .field("backend", &self.engine.describe())
            .field("params", &self.params)
            .field("info", &self.info)
            .finish()
    }
}

impl Drop for Field {
    fn drop(&mut self) {
        self.engine.release(self.key);
    }
}

impl Field {
    /// An empty field on `engine` (upload a frame before querying).
    pub fn new(engine: &Engine, params: FieldParams) -> Result<Self, FieldError> {
        params.check()?;
        Ok(Self { engine: engine.clone(), key: engine.frame_key(), params, info: None, source: None })
    }

    /// A field holding `frame`.
    pub fn fuse(engine: &Engine, frame: &Frame, params: FieldParams) -> Result<Self, FieldError> {
        let mut field = Self::new(engine, params)?;
        field.upload(frame)?;
        Ok(field)
    }

    /// The engine it lives on.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Why the backend is not the one asked for, if it is not.
    pub fn note(&self) -> Option<&str> {
        self.engine.note()
    }

    /// The backend and adapter.
    pub fn describe(&self) -> String {
        self.engine.describe().to_string()
    }

    /// The parameters.
    pub fn params(&self) -> &FieldParams {
        &self.params
    }

    /// Changes the parameters; `store_f16` takes effect at the next upload.
    pub fn set_params(&mut self, params: FieldParams) -> Result<(), FieldError> {
        params.check()?;
        self.params = params;
        Ok(())
    }

    /// What the uploaded frame offers.
    pub fn info(&self) -> Option<&FrameInfo> {
        self.info.as_ref()
    }

    /// How the frame is stored on the backend.
    pub fn storage(&self) -> Result<Option<FrameStorage>, FieldError> {
        Ok(self.engine.backend()?.storage(self.key))
    }

    /// Takes a frame, replacing the previous one.
    pub fn upload(&mut self, frame: &Frame) -> Result<UploadTimings, FieldError> {
        self.upload_projected(frame, None)
    }

    /// Takes a frame whose descriptor maps are projected by `projection` (C → k) before fusion.
    pub fn upload_projected(
        &mut self,
        frame: &Frame,
        projection: Option<&Projection>,
    ) -> Result<UploadTimings, FieldError> {
        self.upload_with(frame, &Upload { projection, layers: Layers::ALL })
    }

    /// Computes the descriptor maps of every later upload with `source` (on this field's
    /// engine) instead of taking the frames'; `None` takes the frames' maps again.
    pub fn set_descriptor_source(&mut self, source: Option<DescriptorSource>) -> Result<(), FieldError> {
        if let Some(s) = &source {
            s.vit.check_engine(&self.engine)?;
        }
        self.source = source;
        Ok(())
    }

    /// Whether uploads compute the descriptor maps ([`Self::set_descriptor_source`]).
    pub fn descriptor_source(&self) -> Option<&DescriptorSource> {
        self.source.as_ref()
    }

    /// Takes the layers of a frame `upload` names (projected when it has a projection): outputs
    /// of layers left out are then unavailable. With a descriptor source the maps are computed
    /// by it from the frame's colour images.
    pub fn upload_with(&mut self, frame: &Frame, upload: &Upload<'_>) -> Result<UploadTimings, FieldError> {
        if let Some(source) = self.source.clone().filter(|_| upload.layers.features) {
            let batches = (source.batches)(frame)?;
            return self.upload_vit(frame, upload, &source.vit, &batches);
        }
        let projection = upload.projection.filter(|_| upload.layers.features);
        if let Some(p) = projection {
            let c = frame.feature_channels().ok_or(FieldError::NoFeatures)?;
            if p.in_channels() != c {
                return Err(FieldError::BadProjection(format!(
                    "projection takes {} channels, the frame has {c}",
                    p.in_channels()
                )));
            }
        }
        let upload = Upload { projection, layers: upload.layers };
        self.replace_frame(FrameInfo::of(frame, &upload), |backend, key, params| {
            backend.upload(key, frame, &upload, params)
        })
    }

    /// Releases the frame held, then `upload`s the next under this field's key: `info`
    /// describes it once the upload succeeded (none is held after a failure).
    fn replace_frame(
        &mut self,
        info: FrameInfo,
        upload: impl FnOnce(&mut dyn crate::kernel::Backend, FrameKey, &FieldParams) -> Result<(), FieldError>,
    ) -> Result<UploadTimings, FieldError> {
        let start = Instant::now();
        self.info = None;
        let mut backend = self.engine.backend()?;
        backend.release(self.key);
        upload(backend.as_mut(), self.key, &self.params)?;
        self.info = Some(info);
        Ok(UploadTimings { upload: start.elapsed() })
    }

    /// Takes a frame whose descriptor maps the vision transformer `vit` computes, on this
    /// field's engine, from `batches` (each batch paired with the frame's views it holds, every
    /// view once; any maps the frame holds are ignored). On a GPU the maps are written into the
    /// frame's device buffers (projected there when `upload` has a projection) and never reach
    /// the host.
    pub fn upload_vit(
        &mut self,
        frame: &Frame,
        upload: &Upload<'_>,
        vit: &crate::engine::Vit,
        batches: &[(Vec<usize>, crate::engine::VitBatch)],
    ) -> Result<UploadTimings, FieldError> {
        vit.check_engine(&self.engine)?;
        let key = vit.checked(batches, frame.views().len())?;
        let width = vit.shape().width;
        let projection = upload.projection.filter(|_| upload.layers.features);
        if let Some(p) = projection.filter(|p| p.in_channels() != width) {
            return Err(FieldError::BadProjection(format!(
                "projection takes {} channels, the model gives {width}",
                p.in_channels()
            )));
        }
        let upload = Upload { projection, layers: upload.layers };
        let mut info = FrameInfo::of(frame, &upload);
        info.feature_channels = upload.layers.features.then(|| projection.map_or(width, |p| p.out_channels()));
        self.replace_frame(info, |backend, frame_key, params| {
            backend.upload_vit(frame_key, frame, &upload, params, key, batches)
        })
    }

    /// The descriptor at image pixel `uv` of view `view`'s descriptor map, as the field holds
    /// the maps (projected when the frame was uploaded projected, computed by the descriptor
    /// source when it has one): bilinear, corner-aligned, zero-padded, the fusion's own
    /// sampling. On a GPU only the (at most four) cells it reads come back, so a correspondence
    /// query's source pixel needs no map on the host.
    pub fn pixel_descriptor(&self, view: usize, uv: glam::Vec2) -> Result<Vec<f32>, FieldError> {
        let mut one = self.pixel_descriptors(view, &[uv])?;
        one.pop().ok_or(FieldError::NoFeatures)
    }

    /// [`Self::pixel_descriptor`] at each of `uvs`, read back together (one round trip on a
    /// GPU, however many pixels).
    pub fn pixel_descriptors(&self, view: usize, uvs: &[glam::Vec2]) -> Result<Vec<Vec<f32>>, FieldError> {
        let info = self.info.as_ref().ok_or(FieldError::NoFrame)?;
        info.feature_channels.ok_or(FieldError::NoFeatures)?;
        if view >= info.views {
            return Err(FieldError::BadParameter {
                name: "view",
                value: view as f32,
                requirement: "must name a view of the frame",
            });
        }
        self.engine.backend()?.pixel_descriptors(self.key, view, uvs)
    }

    /// Unit surface normals at `points` (pointing out of the surface, into free space): the
    /// normalised gradient of the fused distance by central differences `± h`, one query of
    /// `6 N` points. The projective distance of a flat surface has level sets parallel to it, so
    /// its gradient is the surface normal. `Vec3::ZERO` where a difference point is unseen or
    /// the gradient vanishes (no surface within `mu`).
    pub fn normals(&self, points: &[Vec3], h: f32) -> Result<Vec<Vec3>, FieldError> {
        let offsets = [Vec3::X, Vec3::NEG_X, Vec3::Y, Vec3::NEG_Y, Vec3::Z, Vec3::NEG_Z].map(|d| d * h);
        let probes: Vec<Vec3> = points.iter().flat_map(|&p| offsets.map(|o| p + o)).collect();
        let out = self.query(&probes, Outputs::GEOMETRY)?;
        let (dist, valid) = (out.dist.unwrap_or_default(), out.valid.unwrap_or_default());
        Ok((0..points.len())
            .map(|i| {
                let (d, v) = (&dist[6 * i..6 * i + 6], &valid[6 * i..6 * i + 6]);
                if !v.iter().all(|&x| x) {
                    return Vec3::ZERO;
                }
                Vec3::new(d[0] - d[1], d[2] - d[3], d[4] - d[5]).normalize_or_zero()
            })
            .collect())
    }

    /// Fuses the field at `points`.
    pub fn query(&self, points: &[Vec3], want: Outputs) -> Result<FieldOutput, FieldError> {
        let mut output = FieldOutput::default();
        self.query_into(points, want, &mut output)?;
        Ok(output)
    }

    /// Fuses the field at `points` into `output`, reusing its buffers: a caller that queries
    /// every frame allocates (and page-faults) its outputs once.
    pub fn query_into(&self, points: &[Vec3], want: Outputs, output: &mut FieldOutput) -> Result<(), FieldError> {
        check_points(points)?;
        let info = self.checked(want, points.len())?;
        output.reshape(points.len(), want, &info);
        output.timings = self.engine.backend()?.query(self.key, points, &self.params, output.slices())?;
        Ok(())
    }

    /// A device-resident query (GPU backend only): points from the caller's buffer, outputs to
    /// the caller's buffers, all on the engine's device with no host round trip. Recorded and
    /// submitted, not waited for: the returned submission index is the last of the query's
    /// work on the engine's queue. The layout (16 bytes per point in; per output its stride from
    /// [`Field::device_layout`]) and the ordering contract are in `crate::gpu::resident`.
    pub fn query_on_device(&self, query: &DeviceQuery<'_>) -> Result<crate::wgpu::SubmissionIndex, FieldError> {
        self.info.ok_or(FieldError::NoFrame)?;
        self.engine.query_resident(self.key, query, &self.params)
    }

    /// Bytes per point of each output of [`Field::query_on_device`] on the uploaded frame.
    pub fn device_layout(&self) -> Result<DeviceLayout, FieldError> {
        Ok(DeviceLayout::of(&self.info.ok_or(FieldError::NoFrame)?))
    }

    /// Per point the cosine similarity of the fused descriptor with each of `references`
    /// (`K × C` row-major, C the field's descriptor width, 1 ≤ K ≤
    /// `crate::kernel::MAX_REFERENCES`): `points × K` values, 0 where no view sees a point or
    /// its fused descriptor is zero. The descriptors are summed and reduced on the backend and
    /// never written (on the GPU a workgroup per point; on the CPU a cache-resident row per
    /// task), so it costs a fraction of a feature query followed by the cosine. A GPU frame whose
    /// descriptor maps span several storage bindings is fused into descriptors slab by slab and
    /// reduced on the host (the GPU backend's fallback).
    pub fn similarity(&self, points: &[Vec3], references: &[f32]) -> Result<Vec<f32>, FieldError> {
        Ok(self.similarity_timed(points, references)?.0)
    }

    /// [`Field::similarity`] with where its time went (the kernels' device time where the
    /// device has timestamps).
    pub fn similarity_timed(
        &self,
        points: &[Vec3],
        references: &[f32],
    ) -> Result<(Vec<f32>, QueryTimings), FieldError> {
        check_points(points)?;
        let info = self.info.ok_or(FieldError::NoFrame)?;
        let c =
            info.feature_channels.ok_or(FieldError::Unavailable("similarity", "the frame has no descriptor maps"))?;
        if !references.len().is_multiple_of(c) {
            return Err(FieldError::BadReferences(format!(
                "{} values are not whole rows of the field's {c} descriptor channels",
                references.len()
            )));
        }
        let refs = crate::kernel::References::new(references.to_vec(), c)?;
        let k = refs.count();
        self.check_output_bytes(points.len(), k as u64 * 4)?;
        let mut out = crate::kernel::fuse::fresh_output(points.len() * k);
        let timings = self.engine.backend()?.similarity(self.key, points, &refs, &self.params, &mut out)?;
        Ok((out, timings))
    }

    /// The fused descriptors at `points` as float16 (`points × C`, rounded to nearest even):
    /// half the output memory of [`Field::query`]'s float32 descriptors and, on a GPU, half the
    /// device-to-host traffic (the kernel sums in float32 and writes packed float16 pairs). The
    /// CPU backend fuses in float32 and converts.
    pub fn query_features_f16(&self, points: &[Vec3]) -> Result<(Vec<half::f16>, QueryTimings), FieldError> {
        check_points(points)?;
        let info = self.checked(Outputs::FEATURES, 0)?;
        let c = info.feature_channels.expect("checked");
        self.check_output_bytes(points.len(), c as u64 * 2)?;
        let mut bits = crate::kernel::fuse::fresh_output(points.len() * c);
        let timings = self.engine.backend()?.query_features_f16(self.key, points, &self.params, c, &mut bits)?;
        Ok((bytemuck::cast_vec(bits), timings))
    }

    /// Fuses the field at `points` into the caller's slices (`None` for an output not wanted):
    /// each given slice must be `points × channels` long. For callers that own their output
    /// memory (Python's `out=`, a ring of buffers reused every frame): nothing is allocated.
    pub fn query_slices(&self, points: &[Vec3], out: OutputSlices<'_>) -> Result<QueryTimings, FieldError> {
        check_points(points)?;
        let want = Outputs {
            dist: out.dist.is_some(),
            valid: out.valid.is_some(),
            features: out.features.is_some(),
            instance: out.instance.is_some(),
            color: out.color.is_some(),
        };
        let info = self.checked(want, 0)?;
        let n = points.len();
        let check = |name: &'static str, got: Option<usize>, per: usize| match got {
            Some(len) if len != n * per => Err(FieldError::OutputSize { name, len, expected: n * per }),
            _ => Ok(()),
        };
        check("dist", out.dist.as_ref().map(|s| s.len()), 1)?;
        check("valid", out.valid.as_ref().map(|s| s.len()), 1)?;
        check("features", out.features.as_ref().map(|s| s.len()), info.feature_channels.unwrap_or(0))?;
        check("instance", out.instance.as_ref().map(|s| s.len()), info.instance_channels.unwrap_or(0))?;
        check("color", out.color.as_ref().map(|s| s.len()), 3)?;
        self.engine.backend()?.query(self.key, points, &self.params, out)
    }

    /// Runs one frame's keypoint tracking optimisation (SPEC §4) against the uploaded frame:
    /// all iterations for all instances, on the backend.
    pub fn track(&self, problem: &TrackProblem<'_>) -> Result<TrackSolution, FieldError> {
        let info = self.info.ok_or(FieldError::NoFrame)?;
        let c = info.feature_channels.ok_or(FieldError::NoFeatures)?;
        problem.check(c, info.views)?;
        if problem.points.is_empty() {
            return Ok(TrackSolution::default());
        }
        self.engine.backend()?.track(self.key, problem, &self.params)
    }

    /// Scores parallel-jaw grasp candidates against this frame's fused distance
    /// (`kernel::grasp`: contacts on the closing line, antipodality from the field's normals,
    /// the fingers' and palm's clearance), one score per candidate.
    pub fn score_grasps(
        &self,
        problem: &crate::kernel::grasp::GraspProblem<'_>,
    ) -> Result<Vec<crate::kernel::grasp::GraspScore>, FieldError> {
        self.info.ok_or(FieldError::NoFrame)?;
        problem.check()?;
        if problem.poses.is_empty() {
            return Ok(Vec::new());
        }
        self.engine.backend()?.score_grasps(self.key, problem, &self.params)
    }

    /// Fuses the field at the cell centres of `grid`, in slabs of [`GRID_SLAB_POINTS`], calling
    /// `progress(done, total)` after each.
    pub fn query_grid(
        &self,
        grid: &VoxelGrid,
        want: Outputs,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<FieldOutput, FieldError> {
        let total = grid.len();
        let info = self.checked(want, total)?;
        let mut output = FieldOutput::allocate(total, want, &info);
        let mut timings = QueryTimings::default();
        {
            let mut rest = output.slices();
            let mut done = 0;
            while done < total {
                let n = GRID_SLAB_POINTS.min(total - done);
                let points = grid.points(done..done + n);
                let slab = rest.split_rows(n, &info);
                timings += self.engine.backend()?.query(self.key, &points, &self.params, slab)?;
                done += n;
                progress(done, total);
            }
        }
        output.timings = timings;
        Ok(output)
    }

    /// The frame's info after checking that it can give `want` for `points` within the output
    /// memory limit.
    fn checked(&self, want: Outputs, points: usize) -> Result<FrameInfo, FieldError> {
        let info = self.info.ok_or(FieldError::NoFrame)?;
        if want.features && info.feature_channels.is_none() {
            return Err(FieldError::Unavailable("features", "the frame has no descriptor maps"));
        }
        if want.instance && info.instance_channels.is_none() {
            return Err(FieldError::Unavailable("instance", "the frame has no instance masks"));
        }
        if want.color && !info.has_color {
            return Err(FieldError::Unavailable("color", "the frame has no colour images"));
        }
        self.check_output_bytes(points, want.bytes_per_point(&info))?;
        Ok(info)
    }

    /// `FieldError::OutputTooLarge` when `points × per_point` bytes pass the output limit.
    fn check_output_bytes(&self, points: usize, per_point: u64) -> Result<(), FieldError> {
        let bytes = per_point.saturating_mul(points as u64);
        let limit = self.params.max_output_bytes.unwrap_or_else(default_output_limit);
        if bytes > limit {
            return Err(FieldError::OutputTooLarge { points, bytes, limit });
        }
        Ok(())
    }
}

/// `FieldError::BadPoint` for the first point that is not finite.
fn check_points(points: &[Vec3]) -> Result<(), FieldError> {
    match points.iter().position(|p| !p.is_finite()) {
        Some(index) => Err(FieldError::BadPoint { index, point: points[index] }),
        None => Ok(()),
    }
}

/// Half the memory the OS reports available, or 4 GiB where it reports nothing.
fn default_output_limit() -> u64 {
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
        let line = s.lines().find(|l| l.starts_with("MemAvailable:"))?;
        line.split_whitespace().nth(1)?.parse::<u64>().ok()
    });
    available.map_or(4 << 30, |kib| kib * 1024 / 2)
}
