//! The CPU reference backend: the CPU twin of each shader (same file names as `shaders/`), run
//! over points with rayon. It is the oracle the GPU backend is tested against, and the fast path
//! on machines without a hardware GPU.
//!
//! **May import:** `kernel` (the contracts it implements), `frame` and `camera`. Never `gpu`,
//! never a capability.

pub(crate) mod common;
pub(crate) mod fps;
pub(crate) mod fuse;
pub(crate) mod goal_match;
pub(crate) mod grasp;
pub(crate) mod mpc;
pub(crate) mod pile;
pub(crate) mod project_maps;
pub(crate) mod rollout;
pub(crate) mod track;
pub(crate) mod vit;

use std::collections::BTreeMap;
use std::time::Instant;

use glam::Vec3;
use rayon::prelude::*;

use crate::frame::{AttributeMap, Frame};
use crate::kernel::goal_match::inverse_norms;
use crate::kernel::{
    Backend, FieldError, FieldParams, FpsProblem, FrameInfo, FrameKey, FrameStorage, GoalMatch, GoalMatchProblem,
    OutputSlices, QueryTimings, References, RolloutKey, RolloutProblem, RolloutTimings, TrackProblem, TrackSolution,
    Upload,
};
use common::{MapData, ViewData};
use fuse::TapRecord;
use rollout::RolloutData;

/// Points per rayon task: large enough to amortise scheduling, small enough to balance two to
/// sixteen cores on 10⁴ points.
const POINTS_PER_TASK: usize = 128;

/// The CPU backend's copy of a frame.
#[derive(Debug, Clone)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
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
    pub info: FrameInfo,
}

impl CpuFrame {
    /// The frame as the CPU loops read it: depth and unprojected maps are the frame's own
    /// buffers (shared, not copied).
    #[cfg_attr(
        not(feature = "internals"),
        allow(unreachable_pub, reason = "public to the parity tests through `internals`")
    )]
    pub fn new(frame: &Frame, upload: &Upload<'_>) -> Self {
        let projection = upload.projection;
        let info = FrameInfo::of(frame, upload);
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
        let features = info.feature_channels.map(|_| {
            frame
                .views()
                .iter()
                .map(|v| {
                    let m = v.features.as_ref().expect("validated frame");
                    match projection {
                        Some(p) => {
                            MapData { width: m.width, height: m.height, data: project_maps::project(&m.data, p).into() }
                        }
                        None => to_map(m),
                    }
                })
                .collect()
        });
        let instance = info.instance_channels.map(|m| {
            frame.views().iter().map(|v| to_map(&v.mask.as_ref().expect("validated frame").one_hot(m))).collect()
        });
        let color = info
            .has_color
            .then(|| frame.views().iter().map(|v| to_map(v.color.as_ref().expect("validated frame"))).collect());
        Self { views, features, instance, color, info }
    }

    /// Bytes the frame occupies.
    pub(crate) fn bytes(&self) -> u64 {
        let maps = |m: &Option<Vec<MapData>>| m.iter().flatten().map(|m| m.data.len() as u64 * 4).sum::<u64>();
        self.views.iter().map(|v| v.depth.len() as u64 * 4).sum::<u64>()
            + maps(&self.features)
            + maps(&self.instance)
            + maps(&self.color)
    }

    /// Fuses `points` into `out`.
    ///
    /// When descriptor-sized rows are asked for, points are visited in a spatially coherent
    /// order (a Morton order of their positions) so that neighbouring points reuse the same map
    /// cells from cache; each result still lands in its own row.
    #[cfg_attr(
        not(feature = "internals"),
        allow(unreachable_pub, reason = "public to the parity tests through `internals`")
    )]
    pub fn query(&self, points: &[Vec3], params: &FieldParams, out: OutputSlices<'_>) {
        let info = self.info;
        let sets: Vec<(&[MapData], ScatterRows<'_, f32>)> = [
            (self.features.as_deref(), out.features, info.feature_channels.unwrap_or(0)),
            (self.instance.as_deref(), out.instance, info.instance_channels.unwrap_or(0)),
            (self.color.as_deref(), out.color, 3),
        ]
        .into_iter()
        .filter_map(|(maps, out, c)| Some((maps?, ScatterRows::new(out?, c))))
        .collect();
        let dist = out.dist.map(|d| ScatterRows::new(d, 1));
        let valid = out.valid.map(|v| ScatterRows::new(v, 1));
        let channels: usize = sets.iter().map(|(_, rows)| rows.width).sum();
        // (row, point) pairs in visiting order, the points copied so that they are read in order.
        let order: Vec<(u32, Vec3)> = if channels >= SORT_MIN_CHANNELS && points.len() > 2 * POINTS_PER_TASK {
            spatial_order(points)
        } else {
            points.iter().enumerate().map(|(i, &p)| (i as u32, p)).collect()
        };
        let task = Task { views: &self.views, params, dist: dist.as_ref(), valid: valid.as_ref(), sets: &sets };
        order.par_chunks(POINTS_PER_TASK).for_each_init(
            || (vec![TapRecord::default(); self.views.len()], Vec::with_capacity(4 * self.views.len())),
            |(taps, scratch), points| task.run(points, taps, scratch),
        );
    }
}

impl CpuFrame {
    /// Per point the cosines of the fused descriptor with `refs` into `out` (`points × K`): the
    /// descriptor is summed into a per-task row of `C` floats (cache-resident) and reduced to K
    /// numbers at once, never written out.
    pub(crate) fn similarity(
        &self,
        points: &[Vec3],
        params: &FieldParams,
        refs: &References,
        out: &mut [f32],
    ) -> Result<(), FieldError> {
        let maps = self.features.as_deref().ok_or(FieldError::NoFeatures)?;
        let k = refs.count();
        // Visited in Morton order as queries are (neighbours share map cells in cache); each
        // point's K values go to its own row of `out`.
        let order: Vec<(u32, Vec3)> = if refs.channels >= SORT_MIN_CHANNELS && points.len() > 2 * POINTS_PER_TASK {
            spatial_order(points)
        } else {
            points.iter().enumerate().map(|(i, &p)| (i as u32, p)).collect()
        };
        let rows = ScatterRows::new(out, k);
        let task = SimilarityTask { views: &self.views, params, maps, refs, rows: &rows };
        order.par_chunks(POINTS_PER_TASK).for_each_init(
            || {
                (
                    vec![TapRecord::default(); self.views.len()],
                    Vec::with_capacity(4 * self.views.len()),
                    vec![0.0f32; refs.channels],
                )
            },
            |(taps, scratch, row), points| task.run(points, taps, scratch, row),
        );
        Ok(())
    }
}

/// What every task of one similarity query shares.
struct SimilarityTask<'a, 'o> {
    views: &'a [ViewData],
    params: &'a FieldParams,
    maps: &'a [MapData],
    refs: &'a References,
    rows: &'a ScatterRows<'o, f32>,
}

impl<'a> SimilarityTask<'a, '_> {
    /// Compiled for AVX2 where the CPU has it, as [`Task::run`].
    fn run(
        &self,
        points: &[(u32, Vec3)],
        taps: &mut [TapRecord],
        scratch: &mut Vec<(f32, &'a [f32])>,
        row: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2, checked just above.
                unsafe { self.run_avx2(points, taps, scratch, row) };
                return;
            }
        }
        self.run_portable(points, taps, scratch, row);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(
        &self,
        points: &[(u32, Vec3)],
        taps: &mut [TapRecord],
        scratch: &mut Vec<(f32, &'a [f32])>,
        row: &mut [f32],
    ) {
        self.run_portable(points, taps, scratch, row)
    }

    #[inline(always)]
    fn run_portable(
        &self,
        points: &[(u32, Vec3)],
        taps: &mut [TapRecord],
        scratch: &mut Vec<(f32, &'a [f32])>,
        row: &mut [f32],
    ) {
        for &(i, x) in points {
            // SAFETY: the visiting order is a permutation of the points, so row i is borrowed
            // by this iteration alone.
            let out = unsafe { self.rows.row(i as usize) };
            let (_, seen) = fuse::geometry(x, self.views, self.params, taps);
            if seen {
                fuse::accumulate(taps, self.views, self.maps, row, scratch);
                self.refs.cosines(row, out);
            } else {
                out.fill(0.0);
            }
        }
    }
}

/// What every task of one query shares.
struct Task<'a, 'o> {
    views: &'a [ViewData],
    params: &'a FieldParams,
    dist: Option<&'a ScatterRows<'o, f32>>,
    valid: Option<&'a ScatterRows<'o, bool>>,
    sets: &'a [(&'a [MapData], ScatterRows<'o, f32>)],
}

impl<'a> Task<'a, '_> {
    /// Fuses a run of `(row, point)` pairs, compiled for AVX2 where the CPU has it (the
    /// projection's floors and the tap sums then vectorise; no FMA contraction is implied).
    fn run(&self, points: &[(u32, Vec3)], taps: &mut [TapRecord], scratch: &mut Vec<(f32, &'a [f32])>) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2, checked just above.
                unsafe { self.run_avx2(points, taps, scratch) };
                return;
            }
        }
        self.run_portable(points, taps, scratch);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, points: &[(u32, Vec3)], taps: &mut [TapRecord], scratch: &mut Vec<(f32, &'a [f32])>) {
        self.run_portable(points, taps, scratch)
    }

    #[inline(always)]
    fn run_portable(&self, points: &[(u32, Vec3)], taps: &mut [TapRecord], scratch: &mut Vec<(f32, &'a [f32])>) {
        for &(i, x) in points {
            let i = i as usize;
            let (d, seen) = fuse::geometry(x, self.views, self.params, taps);
            // SAFETY (all `row` calls): the rows of a query's visiting order are a permutation
            // of its points, so row i of each output is borrowed by this iteration alone.
            if let Some(o) = self.dist {
                (unsafe { o.row(i) })[0] = d;
            }
            if let Some(o) = self.valid {
                (unsafe { o.row(i) })[0] = seen;
            }
            for (maps, rows) in self.sets {
                fuse::accumulate(taps, self.views, maps, unsafe { rows.row(i) }, scratch);
            }
        }
    }
}

/// Channels of attribute output per point above which points are visited in Morton order:
/// below it the map reads are few and the sort would cost more than it saves.
const SORT_MIN_CHANNELS: usize = 16;

/// `(index, point)` of `points` in Morton (Z-curve) order over their bounding box, 10 bits per
/// axis.
fn spatial_order(points: &[Vec3]) -> Vec<(u32, Vec3)> {
    let (lo, hi) = points
        .iter()
        .fold((Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)), |(lo, hi), &p| (lo.min(p), hi.max(p)));
    let scale = 1023.0 / (hi - lo).max_element().max(1e-12);
    let spread = |v: u32| {
        let mut x = v as u64 & 0x3ff;
        x = (x | (x << 16)) & 0x0300_00ff;
        x = (x | (x << 8)) & 0x0300_f00f;
        x = (x | (x << 4)) & 0x030c_30c3;
        (x | (x << 2)) & 0x0924_9249
    };
    let mut keyed: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, &p)| {
            let q = ((p - lo) * scale).as_uvec3();
            (spread(q.x) | (spread(q.y) << 1) | (spread(q.z) << 2), i as u32)
        })
        .collect();
    keyed.par_sort_unstable_by_key(|&(key, _)| key);
    keyed.into_iter().map(|(_, i)| (i, points[i as usize])).collect()
}

/// Rows of a row-major output that tasks write in any order, each row from one task only.
struct ScatterRows<'a, T> {
    ptr: *mut T,
    rows: usize,
    width: usize,
    _borrow: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: the rows are disjoint and `row`'s contract keeps each borrowed by one thread at a time.
unsafe impl<T: Send> Send for ScatterRows<'_, T> {}
// SAFETY: as above: shared access hands out disjoint rows only.
unsafe impl<T: Send> Sync for ScatterRows<'_, T> {}

impl<'a, T> ScatterRows<'a, T> {
    fn new(data: &'a mut [T], width: usize) -> Self {
        let rows = data.len().checked_div(width).unwrap_or(0);
        Self { ptr: data.as_mut_ptr(), rows, width, _borrow: std::marker::PhantomData }
    }

    /// Row `i`.
    ///
    /// # Safety
    /// No other borrow of row `i` may be alive while the returned one is.
    #[expect(clippy::mut_from_ref, reason = "disjoint rows of one exclusive borrow, handed out one per task")]
    unsafe fn row(&self, i: usize) -> &mut [T] {
        assert!(i < self.rows, "row {i} of {}", self.rows);
        // SAFETY: in bounds (checked above); exclusive per the caller's contract.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(i * self.width), self.width) }
    }
}

/// The CPU reference backend: frames and rollout problems by key.
#[derive(Debug, Default)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct CpuBackend {
    frames: BTreeMap<FrameKey, CpuFrame>,
    rollouts: BTreeMap<RolloutKey, RolloutData>,
    vits: BTreeMap<crate::kernel::VitKey, vit::PreparedVit>,
    terms: track::TermMethod,
}

impl CpuBackend {
    /// A CPU backend with no frame.
    #[cfg_attr(
        not(feature = "internals"),
        allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
    )]
    pub fn new() -> Self {
        Self::default()
    }

    /// A CPU backend that evaluates tracking terms by `method` (the default is the cached
    /// evaluation; the direct one reads every channel at every iteration, as the shader does,
    /// to compare or bisect against).
    #[cfg(feature = "internals")]
    pub fn with_term_method(method: track::TermMethod) -> Self {
        Self { terms: method, ..Self::default() }
    }

    fn get(&self, key: FrameKey) -> Result<&CpuFrame, FieldError> {
        self.frames.get(&key).ok_or(FieldError::NoFrame)
    }
}

impl Backend for CpuBackend {
    fn kind(&self) -> crate::kernel::BackendKind {
        crate::kernel::BackendKind::Cpu
    }

    fn as_any_mut(&mut self) -> &mut dyn std::any::Any {
        self
    }

    fn describe(&self) -> String {
        format!("cpu ({} threads)", rayon::current_num_threads())
    }

    fn upload(
        &mut self,
        key: FrameKey,
        frame: &Frame,
        upload: &Upload<'_>,
        _params: &FieldParams,
    ) -> Result<(), FieldError> {
        self.frames.remove(&key);
        self.frames.insert(key, CpuFrame::new(frame, upload));
        Ok(())
    }

    fn release(&mut self, key: FrameKey) {
        self.frames.remove(&key);
    }

    fn storage(&self, key: FrameKey) -> Option<FrameStorage> {
        let f = self.frames.get(&key)?;
        Some(FrameStorage { bytes: f.bytes(), descriptor_bindings: f.features.as_ref().map(|_| 1) })
    }

    fn query(
        &mut self,
        key: FrameKey,
        points: &[Vec3],
        params: &FieldParams,
        out: OutputSlices<'_>,
    ) -> Result<QueryTimings, FieldError> {
        let start = Instant::now();
        self.get(key)?.query(points, params, out);
        Ok(QueryTimings { fuse: start.elapsed(), ..Default::default() })
    }

    fn pixel_descriptors(
        &mut self,
        key: FrameKey,
        view: usize,
        uvs: &[glam::Vec2],
    ) -> Result<Vec<Vec<f32>>, FieldError> {
        use crate::kernel::common::{pixel_taps, sum_taps};
        let frame = self.get(key)?;
        let maps = frame.features.as_ref().ok_or(FieldError::NoFeatures)?;
        let (v, map) = frame.views.get(view).zip(maps.get(view)).ok_or(FieldError::NoFrame)?;
        let c = map.data.len() / (map.width as usize * map.height as usize).max(1);
        let cell = |i: usize| &map.data[i * c..(i + 1) * c];
        Ok(uvs
            .iter()
            .map(|&uv| {
                let taps = pixel_taps(uv, (v.width, v.height), (map.width, map.height));
                sum_taps(taps.iter().map(|&(i, w)| (cell(i), w)), c)
            })
            .collect())
    }

    fn similarity(
        &mut self,
        key: FrameKey,
        points: &[Vec3],
        references: &References,
        params: &FieldParams,
        out: &mut [f32],
    ) -> Result<QueryTimings, FieldError> {
        let start = Instant::now();
        self.get(key)?.similarity(points, params, references, out)?;
        Ok(QueryTimings { fuse: start.elapsed(), ..Default::default() })
    }

    fn track(
        &mut self,
        key: FrameKey,
        problem: &TrackProblem<'_>,
        params: &FieldParams,
    ) -> Result<TrackSolution, FieldError> {
        let frame = self.get(key)?;
        let maps = frame.features.as_deref().ok_or(FieldError::NoFeatures)?;
        Ok(track::solve(problem, &frame.views, maps, params, self.terms))
    }

    fn score_grasps(
        &mut self,
        key: FrameKey,
        problem: &crate::kernel::grasp::GraspProblem<'_>,
        params: &FieldParams,
    ) -> Result<Vec<crate::kernel::grasp::GraspScore>, FieldError> {
        Ok(grasp::score(problem, &self.get(key)?.views, params))
    }

    fn goal_match(&mut self, problem: &GoalMatchProblem<'_>) -> Result<Vec<GoalMatch>, FieldError> {
        let query_inv = inverse_norms(problem.queries, problem.channels);
        let cell_inv = inverse_norms(&problem.map.data, problem.channels);
        Ok(goal_match::goal_match(problem, &query_inv, &cell_inv))
    }

    fn prepare_rollouts(&mut self, key: RolloutKey, problem: &RolloutProblem<'_>) -> Result<(), FieldError> {
        self.rollouts.insert(key, RolloutData::of(problem));
        Ok(())
    }

    fn rollout(
        &mut self,
        key: RolloutKey,
        actions: &[f32],
        _samples: usize,
    ) -> Result<(Vec<f32>, RolloutTimings), FieldError> {
        let data = self.rollouts.get(&key).ok_or(FieldError::NoRollouts)?;
        let t0 = Instant::now();
        let costs = data.costs(actions);
        Ok((costs, RolloutTimings { compute: t0.elapsed(), ..Default::default() }))
    }

    fn solve_mpc(
        &mut self,
        key: RolloutKey,
        problem: &crate::kernel::mpc::MpcProblem<'_>,
    ) -> Result<crate::kernel::mpc::MpcSolution, FieldError> {
        mpc::solve(self.rollouts.get(&key).ok_or(FieldError::NoRollouts)?, problem)
    }

    fn release_rollouts(&mut self, key: RolloutKey) {
        self.rollouts.remove(&key);
    }

    fn farthest_point_sampling(&mut self, problem: &FpsProblem<'_>) -> Result<Vec<usize>, FieldError> {
        Ok(fps::farthest_point_sampling(problem)?)
    }

    fn pile_costs(
        &mut self,
        problem: &crate::kernel::pile::PileProblem<'_>,
        actions: &[f32],
        _samples: usize,
    ) -> Result<Vec<f32>, FieldError> {
        Ok(pile::costs(problem, actions))
    }

    fn solve_pile(
        &mut self,
        problem: &crate::kernel::pile::PileProblem<'_>,
        mpc: &crate::kernel::mpc::MpcProblem<'_>,
    ) -> Result<crate::kernel::mpc::MpcSolution, FieldError> {
        mpc::solve_pile(problem, mpc)
    }

    fn prepare_vit(
        &mut self,
        key: crate::kernel::VitKey,
        weights: &crate::kernel::vit::VitWeights,
        precision: crate::kernel::vit::VitPrecision,
    ) -> Result<(), FieldError> {
        let prepared = if precision.f16_weights() {
            vit::PreparedVit::new(&weights.rounded_to_f16(), precision.f16_activations())
        } else {
            vit::PreparedVit::new(weights, false)
        };
        self.vits.insert(key, prepared);
        Ok(())
    }

    fn vit_tokens(
        &mut self,
        key: crate::kernel::VitKey,
        batch: &crate::kernel::vit::VitBatch,
    ) -> Result<(Vec<Vec<f32>>, crate::kernel::vit::VitTimings), FieldError> {
        Ok(self.vits.get(&key).ok_or(FieldError::NoVit)?.forward(batch))
    }

    fn release_vit(&mut self, key: crate::kernel::VitKey) {
        self.vits.remove(&key);
    }
}
