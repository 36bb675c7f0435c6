//! Semantic point observations for policy learning, the input GenDP gives its policy: every
//! view's observed points inside the workspace, averaged per voxel, farthest point sampling to a
//! fixed count, and the field at the picks: truncated distance, the cosine similarity of the
//! fused descriptor to a few reference descriptors, instance probabilities and colour. One call
//! per frame; the dataset job (`python -m d3fields.batch`) runs it over every frame of every
//! episode.
//!
//! **May import:** `field`, `engine`, `kernel`, host data (`frame`, `workspace`).

use std::time::{Duration, Instant};

use glam::{Vec2, Vec3};

use crate::field::Field;
use crate::frame::Frame;
use crate::kernel::{ErrorKind, FieldError, Outputs};
use crate::workspace::Workspace;

/// GenDP's point count: "a few thousand" surface points per frame.
pub const DEFAULT_COUNT: usize = 4000;

/// The default voxel (metres) the observed cloud is averaged over before sampling: 5 mm keeps
/// every object's shape (the 1–2 cm details a policy needs) while a 4-view 640 × 360 frame's
/// few hundred thousand pixels become a few tens of thousands of candidates, so farthest point
/// sampling (each round a pass over all candidates) costs tens of milliseconds, not seconds.
pub const DEFAULT_VOXEL: f32 = 0.005;

/// How the points are sampled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleSettings {
    /// Points per frame (every frame gives exactly this many, or an error).
    pub count: usize,
    /// Only observed points inside this box are candidates.
    pub workspace: Workspace,
    /// The voxel (metres) candidates are averaged over; 0 keeps every observed pixel.
    pub voxel: f32,
}

impl SampleSettings {
    /// [`DEFAULT_COUNT`] points of `workspace` over [`DEFAULT_VOXEL`] voxels.
    pub fn new(workspace: Workspace) -> Self {
        Self { count: DEFAULT_COUNT, workspace, voxel: DEFAULT_VOXEL }
    }
}

/// Which values to evaluate at the sampled points (the positions always come back).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SemanticOutputs {
    /// Truncated distance.
    pub dist: bool,
    /// Cosine similarity to each reference descriptor (needs references).
    pub similarity: bool,
    /// Instance probabilities.
    pub instance: bool,
    /// RGB.
    pub color: bool,
}

/// One frame's request: sampling, outputs and the reference descriptors (`K × C` row-major, C
/// the field's descriptor width; empty when no similarity is wanted).
#[derive(Debug, Clone, PartialEq)]
pub struct SemanticSettings {
    /// Sampling.
    pub sample: SampleSettings,
    /// Outputs.
    pub outputs: SemanticOutputs,
    /// Reference descriptors for the similarity.
    pub references: Vec<f32>,
}

/// Where one frame's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SemanticTimings {
    /// Back-projecting the views and averaging per voxel (host).
    pub cloud: Duration,
    /// Farthest point sampling (backend).
    pub fps: Duration,
    /// The field query: distance, instance, colour (backend).
    pub query: Duration,
    /// The similarity reduction (backend).
    pub similarity: Duration,
}

impl SemanticTimings {
    /// The whole call.
    pub fn total(&self) -> Duration {
        self.cloud + self.fps + self.query + self.similarity
    }
}

/// One frame's semantic points; each output is `count × channels` row-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SemanticPoints {
    /// The sampled points, in farthest point order.
    pub positions: Vec<Vec3>,
    /// Truncated distance, if asked.
    pub dist: Option<Vec<f32>>,
    /// Similarity to each reference (`count × references`), if asked.
    pub similarity: Option<Vec<f32>>,
    /// Reference descriptors.
    pub references: usize,
    /// Instance probabilities (`count × instance_channels`, channel 0 background), if asked.
    pub instance: Option<Vec<f32>>,
    /// Instance channels.
    pub instance_channels: usize,
    /// RGB in [0, 1] (`count × 3`), if asked.
    pub color: Option<Vec<f32>>,
    /// Observed candidates the points were sampled from.
    pub candidates: usize,
    /// Time spent.
    pub timings: SemanticTimings,
}

/// Why a frame's semantic points cannot be made.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SemanticError {
    /// A setting out of range, or outputs the frame cannot give.
    #[error("semantic points: {0}")]
    Settings(String),
    /// Fewer observed candidates than points asked for: a dataset needs the same count every
    /// frame, so this is an error, not a shorter answer.
    #[error(
        "only {found} observed points (after {voxel} m voxels) lie inside the workspace, fewer than the {count} asked \
         for: ask for fewer points, a smaller voxel or a larger workspace"
    )]
    TooFewPoints {
        /// Candidates found.
        found: usize,
        /// Points asked for.
        count: usize,
        /// The voxel used.
        voxel: f32,
    },
    /// The field failed.
    #[error(transparent)]
    Field(#[from] FieldError),
}

impl SemanticError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Field(e) => e.kind(),
            _ => ErrorKind::Input,
        }
    }
}

/// Every view's observed points (depth > 0) inside `workspace`, averaged per `voxel` cell (0:
/// every point). The order is deterministic: cells by index (x fastest, then y, then z), each
/// cell's mean summed in pixel order (views in order, rows top to bottom).
pub fn observed_cloud(frame: &Frame, workspace: &Workspace, voxel: f32) -> Vec<Vec3> {
    let mut points = Vec::new();
    for v in frame.views() {
        let w = v.camera.width() as usize;
        for (i, &d) in v.depth.data.iter().enumerate() {
            if d > 0.0 {
                let p = v.camera.back_project(Vec2::new((i % w) as f32, (i / w) as f32), d);
                if p.cmpge(workspace.min).all() && p.cmple(workspace.max).all() {
                    points.push(p);
                }
            }
        }
    }
    if voxel <= 0.0 {
        return points;
    }
    let cells = voxel_cells(workspace, voxel);
    let cell = |p: Vec3| {
        let c = ((p - workspace.min) / voxel).as_uvec3().min(cells - 1);
        (c.z as u64 * cells.y as u64 + c.y as u64) * cells.x as u64 + c.x as u64
    };
    // Cell index above, pixel order below: one integer sort groups the cells and keeps each
    // cell's points in pixel order, so each mean is summed the same way every run. (The
    // settings check keeps the cell count and the point count under 2³².)
    let mut keyed: Vec<u64> = points.iter().enumerate().map(|(i, &p)| (cell(p) << 32) | i as u64).collect();
    keyed.sort_unstable();
    let mut out = Vec::new();
    let mut i = 0;
    while i < keyed.len() {
        let key = keyed[i] >> 32;
        let (mut sum, mut n) = (Vec3::ZERO, 0u32);
        while i < keyed.len() && keyed[i] >> 32 == key {
            sum += points[(keyed[i] & 0xffff_ffff) as usize];
            n += 1;
            i += 1;
        }
        out.push(sum / n as f32);
    }
    out
}

/// The voxel grid over the workspace (at least one cell a side).
fn voxel_cells(workspace: &Workspace, voxel: f32) -> glam::UVec3 {
    ((workspace.max - workspace.min) / voxel).ceil().as_uvec3().max(glam::UVec3::ONE)
}

/// One frame's semantic points on the field that holds `frame` (see the module doc).
pub fn semantic_points(
    field: &Field,
    frame: &Frame,
    settings: &SemanticSettings,
) -> Result<SemanticPoints, SemanticError> {
    check(field, frame, settings)?;
    let s = &settings.sample;
    let mut timings = SemanticTimings::default();
    let t = Instant::now();
    let cloud = observed_cloud(frame, &s.workspace, s.voxel);
    timings.cloud = t.elapsed();
    if cloud.len() < s.count {
        return Err(SemanticError::TooFewPoints { found: cloud.len(), count: s.count, voxel: s.voxel });
    }
    let t = Instant::now();
    let picks = field.engine().farthest_point_sampling(&cloud, s.count, 0)?;
    let positions: Vec<Vec3> = picks.iter().map(|&i| cloud[i]).collect();
    timings.fps = t.elapsed();

    let o = settings.outputs;
    let mut out = SemanticPoints { candidates: cloud.len(), ..Default::default() };
    let want = Outputs { dist: o.dist, valid: false, features: false, instance: o.instance, color: o.color };
    if o.dist || o.instance || o.color {
        let t = Instant::now();
        let q = field.query(&positions, want)?;
        timings.query = t.elapsed();
        out.dist = q.dist;
        out.instance = q.instance;
        out.instance_channels = q.instance_channels;
        out.color = q.color;
    }
    if o.similarity {
        let t = Instant::now();
        out.similarity = Some(field.similarity(&positions, &settings.references)?);
        timings.similarity = t.elapsed();
        let c = field.info().and_then(|i| i.feature_channels).unwrap_or(1);
        out.references = settings.references.len() / c;
    }
    out.positions = positions;
    out.timings = timings;
    Ok(out)
}

/// The settings against the field: a count, a finite voxel, a box, references when similarity
/// is asked (and none otherwise), and outputs the frame has.
fn check(field: &Field, frame: &Frame, settings: &SemanticSettings) -> Result<(), SemanticError> {
    let bad = |m: String| Err(SemanticError::Settings(m));
    let s = &settings.sample;
    if s.count == 0 {
        return bad("the point count must be at least 1".into());
    }
    if !s.voxel.is_finite() || s.voxel < 0.0 {
        return bad(format!("the voxel must be a finite size ≥ 0 m, not {}", s.voxel));
    }
    let (lo, hi) = (s.workspace.min, s.workspace.max);
    if !lo.is_finite() || !hi.is_finite() || lo.cmpge(hi).any() {
        return bad(format!("the workspace {lo} .. {hi} is not a box"));
    }
    if s.voxel > 0.0 {
        let c = ((hi - lo) / s.voxel).ceil();
        if c.x as f64 * c.y as f64 * c.z as f64 >= u32::MAX as f64 {
            return bad(format!("{} m voxels over the workspace {lo} .. {hi} are more than 2³² cells", s.voxel));
        }
    }
    let pixels: usize = frame.views().iter().map(|v| v.depth.data.len()).sum();
    if pixels >= u32::MAX as usize {
        return bad(format!("{pixels} pixels: the observed cloud indexes at most 2³² − 1"));
    }
    let info = field.info().ok_or(FieldError::NoFrame)?;
    let o = settings.outputs;
    if o.similarity {
        let Some(c) = info.feature_channels else {
            return bad("similarity needs descriptor maps, and the frame has none".into());
        };
        if settings.references.is_empty() || !settings.references.len().is_multiple_of(c) {
            return bad(format!(
                "similarity needs reference descriptors of the field's {c} channels; {} values are not whole rows",
                settings.references.len()
            ));
        }
    } else if !settings.references.is_empty() {
        return bad("reference descriptors were given but the similarity output was not asked for".into());
    }
    if o.instance && info.instance_channels.is_none() {
        return bad("instance probabilities need instance masks, and the frame has none".into());
    }
    if o.color && !info.has_color {
        return bad("colour needs colour images, and the frame has none".into());
    }
    Ok(())
}
