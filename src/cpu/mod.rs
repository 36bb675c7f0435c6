//! The CPU reference backend: the CPU twin of each shader (same file names as `shaders/`), run
//! over points with rayon. It is the oracle the GPU backend is tested against, and the fast path
//! on machines without a hardware GPU.

pub mod common;
pub mod fuse;
pub mod project_maps;

use std::time::Instant;

use glam::Vec3;
use rayon::prelude::*;

use crate::field::{Backend, FieldError, FieldParams, FrameInfo, OutputSlices, Projection, QueryTimings};
use crate::frame::{AttributeMap, Frame};
use fuse::{MapData, TapRecord, ViewData};

/// Points per rayon task: large enough to amortise scheduling, small enough to balance two to
/// sixteen cores on 10⁴ points.
const POINTS_PER_TASK: usize = 128;

/// The CPU backend's copy of a frame.
#[derive(Debug, Clone, Default)]
pub struct CpuFrame {
    /// The views.
    pub views: Vec<ViewData>,
    /// Descriptor maps (projected when a projection was given).
    pub features: Option<Vec<MapData>>,
    /// One-hot instance maps.
    pub instance: Option<Vec<MapData>>,
    /// Colour maps.
    pub color: Option<Vec<MapData>>,
    /// What the frame offers.
    pub info: Option<FrameInfo>,
}

impl CpuFrame {
    /// The frame as the CPU loops read it.
    pub fn new(frame: &Frame, projection: Option<&Projection>) -> Self {
        let views = frame
            .views()
            .iter()
            .map(|v| ViewData {
                rows: v.camera.rows(),
                intrinsics: v.camera.intrinsics().to_array(),
                width: v.camera.width(),
                height: v.camera.height(),
                depth: v.depth.data.clone(),
            })
            .collect();
        let to_map = |m: &AttributeMap| MapData { width: m.width, height: m.height, data: m.data.clone() };
        let features = frame.feature_channels().map(|_| {
            frame
                .views()
                .iter()
                .map(|v| {
                    let m = v.features.as_ref().expect("validated frame");
                    match projection {
                        Some(p) => {
                            MapData { width: m.width, height: m.height, data: project_maps::project(&m.data, p) }
                        }
                        None => to_map(m),
                    }
                })
                .collect()
        });
        let instance = frame.instance_channels().map(|m| {
            frame.views().iter().map(|v| to_map(&v.mask.as_ref().expect("validated frame").one_hot(m))).collect()
        });
        let color = frame
            .has_color()
            .then(|| frame.views().iter().map(|v| to_map(v.color.as_ref().expect("validated frame"))).collect());
        Self { views, features, instance, color, info: Some(FrameInfo::of(frame, projection)) }
    }

    /// Fuses `points` into `out`.
    pub fn query(&self, points: &[Vec3], params: &FieldParams, mut out: OutputSlices<'_>) -> Result<(), FieldError> {
        let info = self.info.ok_or(FieldError::NoFrame)?;
        let mut tasks = Vec::with_capacity(points.len().div_ceil(POINTS_PER_TASK));
        for chunk in points.chunks(POINTS_PER_TASK) {
            tasks.push((chunk, out.split_rows(chunk.len(), &info)));
        }
        tasks.into_par_iter().for_each_init(
            || vec![TapRecord::default(); self.views.len()],
            |taps, (chunk, mut slices)| {
                let sets = [
                    (self.features.as_deref(), slices.features.take(), info.feature_channels.unwrap_or(0)),
                    (self.instance.as_deref(), slices.instance.take(), info.instance_channels.unwrap_or(0)),
                    (self.color.as_deref(), slices.color.take(), 3),
                ];
                let mut sets: Vec<_> = sets.into_iter().filter_map(|(maps, out, c)| Some((maps?, out?, c))).collect();
                for (n, &x) in chunk.iter().enumerate() {
                    let (d, valid) = fuse::geometry(x, &self.views, params, taps);
                    if let Some(o) = slices.dist.as_deref_mut() {
                        o[n] = d;
                    }
                    if let Some(o) = slices.valid.as_deref_mut() {
                        o[n] = valid;
                    }
                    for (maps, out, c) in &mut sets {
                        fuse::accumulate(taps, &self.views, maps, &mut out[n * *c..(n + 1) * *c]);
                    }
                }
            },
        );
        Ok(())
    }
}

/// The CPU reference backend.
#[derive(Debug, Default)]
pub struct CpuBackend {
    frame: CpuFrame,
}

impl CpuBackend {
    /// A CPU backend with no frame.
    pub fn new() -> Self {
        Self::default()
    }

    /// The uploaded frame.
    pub fn frame(&self) -> &CpuFrame {
        &self.frame
    }
}

impl Backend for CpuBackend {
    fn describe(&self) -> String {
        format!("cpu ({} threads)", rayon::current_num_threads())
    }

    fn upload(
        &mut self,
        frame: &Frame,
        projection: Option<&Projection>,
        _params: &FieldParams,
    ) -> Result<(), FieldError> {
        self.frame = CpuFrame::new(frame, projection);
        Ok(())
    }

    fn query(
        &mut self,
        points: &[Vec3],
        params: &FieldParams,
        out: OutputSlices<'_>,
    ) -> Result<QueryTimings, FieldError> {
        let start = Instant::now();
        self.frame.query(points, params, out)?;
        Ok(QueryTimings { fuse: start.elapsed(), readback: Default::default() })
    }
}
