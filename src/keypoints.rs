//! Keypoint initialisation (SPEC §4): candidates near an instance's surface, found coarse to
//! fine, then farthest point sampling; their fused descriptors are the references a tracker
//! compares against (tracking: [`crate::tracking`]).
//!
//! A candidate is a cell centre of a fine grid (default 1 mm) that is `valid`, has
//! `|d| < surface` (5 mm) and whose normalised probability of the wanted instance exceeds
//! `min_probability` (0.6). The public pipeline evaluates the dense fine grid (~100 M queries
//! over the workspace). Here the fine grid is split into blocks of `refine³` cells and only
//! blocks that can hold a candidate are evaluated. The test is conservative by construction,
//! not by a smoothness assumption (the fused distance jumps where a view's visibility changes):
//! a candidate has `|d| < surface <= mu`, so some view sees it with `|r_i| < mu`, which puts it
//! within `R = mu·ray_factor + half a pixel's footprint` of that view's back-projected depth
//! pixel. Blocks whose centre is farther than `R + h` (`h` the block's half-diagonal) from every
//! back-projected depth point are skipped.

//!
//! **May import:** `field` (queries, and its engine's farthest point sampling), `frame`.

use glam::{Vec2, Vec3};

use crate::field::grid::depth_reach;
use crate::field::{Field, FieldError, FieldOutput, Outputs, VoxelGrid, GRID_SLAB_POINTS};
use crate::frame::Frame;
use crate::kernel::ErrorKind;

/// Why keypoints could not be initialised.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum KeypointError {
    /// The field failed.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// Parameters out of range.
    #[error("keypoints need refine >= 1, 0 < surface <= mu and min_probability >= 0.5 (refine {refine}, surface {surface}, mu {mu}, min_probability {min_probability})")]
    Params {
        /// Fine cells per block.
        refine: usize,
        /// The surface band.
        surface: f32,
        /// The field's truncation.
        mu: f32,
        /// The instance threshold.
        min_probability: f32,
    },
    /// Zero keypoints per instance asked for.
    #[error("keypoints per instance must be at least 1 (got {0})")]
    Count(usize),
    /// An instance with no candidate.
    #[error("instance {instance} has no surface candidates ({source_kind})")]
    NoCandidates {
        /// The instance.
        instance: usize,
        /// Where candidates came from.
        source_kind: &'static str,
    },
}

impl KeypointError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Field(e) => e.kind(),
            _ => ErrorKind::Input,
        }
    }
}

/// Keypoint parameters; defaults are the SPEC's, the block size is this engine's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeypointParams {
    /// Candidates have |d| below this (metres); at most the field's `mu`.
    pub surface: f32,
    /// ...and a normalised instance probability above this.
    pub min_probability: f32,
    /// The fine grid step (metres).
    pub step: f32,
    /// Fine cells per block along each axis.
    pub refine: usize,
    /// Keypoints per instance.
    pub count: usize,
}

impl Default for KeypointParams {
    fn default() -> Self {
        Self { surface: 0.005, min_probability: 0.6, step: 0.001, refine: 8, count: 100 }
    }
}

/// The instance point `i` of a query output is a candidate of, if any (min_probability > 0.5
/// makes it unique).
fn candidate_of(out: &FieldOutput, i: usize, params: &KeypointParams) -> Option<usize> {
    let (d, v) = (*out.dist.as_ref()?.get(i)?, *out.valid.as_ref()?.get(i)?);
    if !v || d.abs() >= params.surface {
        return None;
    }
    let m = out.instance_channels;
    let row = out.instance.as_ref()?.get(i * m..(i + 1) * m)?;
    let sum: f32 = row.iter().sum();
    (1..m).find(|&k| sum > 0.0 && row[k] / sum > params.min_probability)
}

fn wanted() -> Outputs {
    Outputs { dist: true, valid: true, instance: true, ..Default::default() }
}

/// Candidates of every instance on the full fine grid over [lower, upper]: the dense
/// reference. Entry `k` lists the fine-grid indices of consistent instance `k` (entry 0,
/// background, is empty).
pub fn candidates_dense(
    field: &Field,
    lower: Vec3,
    upper: Vec3,
    params: &KeypointParams,
) -> Result<Vec<Vec<usize>>, KeypointError> {
    check(field, params)?;
    let grid = VoxelGrid::new(lower, upper, params.step)?;
    let out = field.query_grid(&grid, wanted(), |_, _| {})?;
    let mut lists = vec![Vec::new(); out.instance_channels.max(1)];
    for i in 0..grid.len() {
        if let Some(k) = candidate_of(&out, i, params) {
            lists[k].push(i);
        }
    }
    Ok(lists)
}

fn check(field: &Field, params: &KeypointParams) -> Result<(), KeypointError> {
    if params.count == 0 {
        return Err(KeypointError::Count(params.count));
    }
    let mu = field.params().mu;
    if params.refine == 0
        || !(params.surface > 0.0 && params.surface <= mu)
        || params.min_probability.is_nan()
        || params.min_probability < 0.5
    {
        return Err(KeypointError::Params {
            refine: params.refine,
            surface: params.surface,
            mu,
            min_probability: params.min_probability,
        });
    }
    Ok(())
}

/// The same candidates as [`candidates_dense`], coarse to fine (see the module doc); `frame`
/// is the one the field holds. Also returns the fraction of fine cells evaluated.
pub fn candidates(
    field: &Field,
    frame: &Frame,
    lower: Vec3,
    upper: Vec3,
    params: &KeypointParams,
) -> Result<(Vec<Vec<usize>>, f32), KeypointError> {
    check(field, params)?;
    let mu = field.params().mu;
    let fine = VoxelGrid::new(lower, upper, params.step)?;
    let fine_ids = fine.cells_near_depth(frame, depth_reach(frame, mu), params.refine);
    let fraction = fine_ids.len() as f32 / fine.len() as f32;
    let mut lists: Vec<Vec<usize>> = Vec::new();
    for chunk in fine_ids.chunks(GRID_SLAB_POINTS) {
        let pts: Vec<Vec3> = chunk.iter().map(|&i| fine.point(i)).collect();
        let out = field.query(&pts, wanted())?;
        lists.resize(out.instance_channels.max(1), Vec::new());
        for (j, &i) in chunk.iter().enumerate() {
            if let Some(k) = candidate_of(&out, j, params) {
                lists[k].push(i);
            }
        }
    }
    if lists.is_empty() {
        lists.resize(field.info().and_then(|i| i.instance_channels).unwrap_or(1), Vec::new());
    }
    lists.iter_mut().for_each(|l| l.sort_unstable());
    Ok((lists, fraction))
}

/// An instance's keypoints and their reference descriptors.
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoints {
    /// The consistent instance id.
    pub instance: usize,
    /// Keypoint positions.
    pub points: Vec<Vec3>,
    /// Their fused descriptors, `points × channels`.
    pub descriptors: Vec<f32>,
    /// Descriptor width.
    pub channels: usize,
}

/// Where candidates come from (SPEC §4, supplement §1.3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CandidateSource {
    /// Cell centres of the fine grid over a box, found coarse to fine ([`candidates`]).
    Grid {
        /// Lower corner.
        lower: Vec3,
        /// Upper corner.
        upper: Vec3,
    },
    /// The instance's observed point cloud: every view's depth pixels whose (consistent) mask
    /// label is the instance, back-projected ([`cloud_candidates`]).
    Cloud,
}

/// Candidates of `instance` from its observed point cloud: the back-projected masked depth of
/// every view, kept when the field passes the same test as grid candidates. `frame` is the one
/// the field holds, with consistent mask ids (see [`crate::association::Association::apply`]).
pub fn cloud_candidates(
    field: &Field,
    frame: &Frame,
    instance: usize,
    params: &KeypointParams,
) -> Result<Vec<Vec3>, KeypointError> {
    check(field, params)?;
    let mut points = Vec::new();
    for v in frame.views() {
        let Some(mask) = &v.mask else { continue };
        let w = v.camera.width() as usize;
        for (i, (&d, &label)) in v.depth.data.iter().zip(&mask.labels).enumerate() {
            if d > 0.0 && label as usize == instance {
                points.push(v.camera.back_project(Vec2::new((i % w) as f32, (i / w) as f32), d));
            }
        }
    }
    let mut kept = Vec::new();
    for chunk in points.chunks(GRID_SLAB_POINTS) {
        let out = field.query(chunk, wanted())?;
        kept.extend((0..chunk.len()).filter(|&j| candidate_of(&out, j, params) == Some(instance)).map(|j| chunk[j]));
    }
    Ok(kept)
}

/// Keypoints of each of `instances` (consistent ids) on the frame the field holds: candidates
/// from `source` (the grid's computed once for all), farthest point sampling to
/// `params.count` from the first candidate (fewer candidates give that many keypoints: a
/// stated clamp), and their fused descriptors as references. An instance without candidates
/// is an error naming it.
pub fn initialize_instances(
    field: &Field,
    frame: &Frame,
    source: CandidateSource,
    instances: &[usize],
    params: &KeypointParams,
) -> Result<Vec<Keypoints>, KeypointError> {
    let grid = match source {
        CandidateSource::Grid { lower, upper } => {
            let fine = VoxelGrid::new(lower, upper, params.step)?;
            Some((candidates(field, frame, lower, upper, params)?.0, fine))
        }
        CandidateSource::Cloud => None,
    };
    let mut out = Vec::with_capacity(instances.len());
    for &instance in instances {
        let pts: Vec<Vec3> = match &grid {
            Some((lists, fine)) => {
                lists.get(instance).map(|ids| ids.iter().map(|&i| fine.point(i)).collect()).unwrap_or_default()
            }
            None => cloud_candidates(field, frame, instance, params)?,
        };
        if pts.is_empty() {
            let source_kind = match source {
                CandidateSource::Grid { .. } => "grid",
                CandidateSource::Cloud => "observed cloud",
            };
            return Err(KeypointError::NoCandidates { instance, source_kind });
        }
        let picks = field.engine().farthest_point_sampling(&pts, params.count, 0)?;
        let points: Vec<Vec3> = picks.iter().map(|&i| pts[i]).collect();
        let f = field.query(&points, Outputs::FEATURES)?;
        out.push(Keypoints {
            instance,
            channels: f.feature_channels,
            descriptors: f.features.unwrap_or_default(),
            points,
        });
    }
    Ok(out)
}

/// Initialises `params.count` keypoints of `instance` from grid candidates over the box (see
/// [`initialize_instances`]).
pub fn initialize(
    field: &Field,
    frame: &Frame,
    lower: Vec3,
    upper: Vec3,
    instance: usize,
    params: &KeypointParams,
) -> Result<Keypoints, KeypointError> {
    let source = CandidateSource::Grid { lower, upper };
    let mut all = initialize_instances(field, frame, source, &[instance], params)?;
    all.pop().ok_or(KeypointError::NoCandidates { instance, source_kind: "grid" })
}
