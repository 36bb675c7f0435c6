//! Keypoint tracking over time (SPEC §4): per instance a rigid motion applied to last frame's
//! keypoints, found by Adam on the field's descriptor distance to the references plus a
//! free-space penalty; per-keypoint confidence and a lost flag.
//!
//! The optimisation itself is a backend job (`Backend::track`): the GPU backend runs
//! all iterations for all instances in one submission (`shaders/track.wgsl`, one dispatch of
//! keypoint terms and one Adam step per iteration, no host round trip), the CPU backend runs
//! its twin (`cpu::track`). This module holds the problem's types and the [`Tracker`], which
//! keeps references and positions from frame to frame.
//!
//! Two choices beside the SPEC's loss, both documented at their types:
//! - the loss is **per instance** (each instance's means over its own keypoints and its own
//!   regulariser `‖t‖ + ‖ω‖`), so tracking an object does not depend on which others are
//!   tracked; for one instance it is exactly SPEC §4's loss;
//! - rotation is about the keypoints' **centroid** by default ([`Pivot`]).

//!
//! **May import:** `field` (uploads and the tracking kernel), `kernel::track` (the problem's
//! types, re-exported here), `keypoints`, `frame`, `camera`.

use glam::{Mat4, Vec3};

use crate::camera::Camera;
use crate::field::{Field, FieldError, Layers, Projection, Upload};
use crate::frame::Frame;
pub use crate::kernel::track::{
    InstanceSpan, KeypointTerm, Motion, TrackProblem, TrackProblemError, TrackSettings, TrackSolution, TrackTimings,
};
use crate::kernel::ErrorKind;
use crate::keypoints::Keypoints;

/// Where an instance's rotation is centred.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Pivot {
    /// The centroid of the instance's keypoints at the start of each frame: the default,
    /// because rotation and translation then barely interact (about the world origin a small
    /// rotation of an object 30 cm away also moves it by centimetres, so Adam's per-parameter
    /// steps fight each other and need more iterations).
    #[default]
    Centroid,
    /// The world origin: SPEC §4's form.
    Origin,
}

/// Why tracking could not go on.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrackError {
    /// The field failed.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// A frame's cameras are not the ones tracking started with.
    #[error("camera {view} of this frame differs from the one tracking started with: tracking assumes fixed, calibrated cameras")]
    CamerasChanged {
        /// The view.
        view: usize,
    },
    /// A frame with another number of views.
    #[error("this frame has {got} views, tracking started with {expected}")]
    ViewCount {
        /// Views at the start.
        expected: usize,
        /// Views now.
        got: usize,
    },
    /// Nothing to track.
    #[error("no keypoints to track")]
    Empty,
    /// An instance index past the tracked instances.
    #[error("instance index {index}, but {count} instances are tracked")]
    NoInstance {
        /// The index.
        index: usize,
        /// Instances tracked.
        count: usize,
    },
    /// A known motion that is not a finite rigid transform.
    #[error("the motion is not a rigid transform (finite, orthonormal rotation, last row 0 0 0 1): {problem}")]
    NotRigid {
        /// What is wrong.
        problem: &'static str,
    },
    /// An instance whose references are not as wide as the first instance's.
    #[error("instance {instance} has {values} reference values of width {channels} for {keypoints} keypoints; every instance needs width {expected}")]
    ReferenceWidth {
        /// The instance.
        instance: usize,
        /// Its reference values.
        values: usize,
        /// Its width.
        channels: usize,
        /// Its keypoints.
        keypoints: usize,
        /// The first instance's width.
        expected: usize,
    },
}

impl TrackError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Field(e) => e.kind(),
            _ => ErrorKind::Input,
        }
    }
}

/// When a keypoint counts as held and an instance as lost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackParams {
    /// Optimiser settings.
    pub settings: TrackSettings,
    /// Rotation centre.
    pub pivot: Pivot,
    /// A keypoint is held when some view sees it and its descriptor's cosine similarity to
    /// its reference is at least this.
    pub min_confidence: f32,
    /// An instance is lost when fewer than this fraction of its keypoints are held; its
    /// keypoints then keep last frame's positions instead of following a drifting optimum.
    pub min_held: f32,
    /// Start each frame's optimisation from the instance's last motion (a constant-velocity
    /// prediction) instead of from rest; a lost instance starts from rest.
    pub warm_start: bool,
}

impl Default for TrackParams {
    fn default() -> Self {
        Self {
            settings: TrackSettings::default(),
            pivot: Pivot::Centroid,
            min_confidence: 0.5,
            min_held: 0.5,
            warm_start: false,
        }
    }
}

/// One instance's result for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct InstanceStep {
    /// Consistent instance id.
    pub instance: usize,
    /// Keypoint positions after this frame (last frame's when lost).
    pub points: Vec<Vec3>,
    /// Per keypoint: `max(cosine, 0)` when some view sees it, else 0.
    pub confidence: Vec<f32>,
    /// Per keypoint: views that see it.
    pub views: Vec<u32>,
    /// Fraction of keypoints held.
    pub held: f32,
    /// Whether the instance is lost this frame.
    pub lost: bool,
    /// The motion found (about this frame's pivot).
    pub motion: Motion,
    /// Loss before each Adam step and after the last.
    pub loss: Vec<f32>,
}

/// Keypoints of several instances followed from frame to frame.
#[derive(Debug, Clone)]
pub struct Tracker {
    params: TrackParams,
    instances: Vec<Keypoints>,
    current: Vec<Vec<Vec3>>,
    cameras: Vec<Camera>,
    /// Each instance's motion in the last frame (the warm start's prediction).
    velocity: Vec<Motion>,
    /// The projection descriptors are tracked in (the references' space), if any.
    projection: Option<Projection>,
    timings: StepTimings,
}

/// Where the last [`Tracker::step`]'s time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTimings {
    /// Uploading the frame to the field.
    pub upload: std::time::Duration,
    /// The backend's optimisation, with its own breakdown.
    pub solve: TrackTimings,
    /// The whole step, checks and bookkeeping included.
    pub total: std::time::Duration,
}

/// Rigid-motion tolerance of [`Tracker::apply_motion`]: a rotation block whose `RᵀR` is off the
/// identity by more than this is not a rotation (float32 products of a few rotations stay
/// within 1e-5).
const RIGID_TOLERANCE: f32 = 1e-3;

fn check_rigid(m: &Mat4) -> Result<(), TrackError> {
    if !m.is_finite() {
        return Err(TrackError::NotRigid { problem: "not finite" });
    }
    if m.row(3) != glam::Vec4::W {
        return Err(TrackError::NotRigid { problem: "last row is not 0 0 0 1" });
    }
    let r = glam::Mat3::from_mat4(*m);
    let off = (r.transpose() * r - glam::Mat3::IDENTITY).to_cols_array().iter().fold(0.0f32, |a, v| a.max(v.abs()));
    if off > RIGID_TOLERANCE || r.determinant() <= 0.0 {
        return Err(TrackError::NotRigid { problem: "the rotation block is not a rotation" });
    }
    Ok(())
}

/// Whether two cameras are the same calibration (to float32 rounding of a re-read file).
fn same_camera(a: &Camera, b: &Camera) -> bool {
    let close = |x: f32, y: f32| (x - y).abs() <= 1e-6 * (1.0 + x.abs().max(y.abs()));
    a.width() == b.width()
        && a.height() == b.height()
        && a.intrinsics().to_array().iter().zip(b.intrinsics().to_array()).all(|(&x, y)| close(x, y))
        && a.rows().iter().zip(b.rows()).all(|(r, s)| r.to_array().iter().zip(s.to_array()).all(|(&x, y)| close(x, y)))
}

impl Tracker {
    /// Starts tracking `instances` (initialised on `frame`, see [`crate::keypoints::initialize`]).
    pub fn new(frame: &Frame, instances: Vec<Keypoints>, params: TrackParams) -> Result<Self, TrackError> {
        if instances.is_empty() || instances.iter().any(|k| k.points.is_empty()) {
            return Err(TrackError::Empty);
        }
        let c = instances[0].channels;
        if let Some(k) = instances.iter().find(|k| k.channels != c || k.descriptors.len() != k.points.len() * c) {
            return Err(TrackError::ReferenceWidth {
                instance: k.instance,
                values: k.descriptors.len(),
                channels: k.channels,
                keypoints: k.points.len(),
                expected: c,
            });
        }
        let current = instances.iter().map(|k| k.points.clone()).collect();
        let n = instances.len();
        Ok(Self {
            params,
            instances,
            current,
            cameras: frame.views().iter().map(|v| v.camera).collect(),
            velocity: vec![Motion::default(); n],
            projection: None,
            timings: StepTimings::default(),
        })
    }

    /// The tracked instances with their references.
    pub fn instances(&self) -> &[Keypoints] {
        &self.instances
    }

    /// Current keypoint positions per instance.
    pub fn positions(&self) -> &[Vec<Vec3>] {
        &self.current
    }

    /// The parameters.
    pub fn params(&self) -> &TrackParams {
        &self.params
    }

    /// Checks that `frame` has the cameras tracking started with.
    pub fn check_frame(&self, frame: &Frame) -> Result<(), TrackError> {
        let views = frame.views();
        if views.len() != self.cameras.len() {
            return Err(TrackError::ViewCount { expected: self.cameras.len(), got: views.len() });
        }
        match views.iter().zip(&self.cameras).position(|(v, c)| !same_camera(&v.camera, c)) {
            Some(view) => Err(TrackError::CamerasChanged { view }),
            None => Ok(()),
        }
    }

    /// Tracks into `frame`: uploads it to `field`, optimises every instance's motion from zero
    /// and moves the keypoints (unless the instance is lost).
    pub fn step(&mut self, field: &mut Field, frame: &Frame) -> Result<Vec<InstanceStep>, TrackError> {
        let start = std::time::Instant::now();
        self.check_frame(frame)?;
        // Tracking reads the descriptor maps only: the masks and colour stay on the host.
        let upload = field
            .upload_with(frame, &Upload { projection: self.projection.as_ref(), layers: Layers::FEATURES })?
            .upload;
        let (steps, solve) = self.solve(field, self.params.settings)?;
        for ((current, velocity), step) in self.current.iter_mut().zip(&mut self.velocity).zip(&steps) {
            current.clone_from(&step.points);
            *velocity = if step.lost { Motion::default() } else { step.motion };
        }
        self.timings = StepTimings { upload, solve, total: start.elapsed() };
        Ok(steps)
    }

    /// Moves instance `index`'s keypoints by a known rigid world motion (what the robot did to
    /// it: the executed transform of a pick-and-place, say), so the next [`Tracker::step`]
    /// starts where the object was put. Tracking optimises a small motion from the last
    /// positions; an object carried 20 cm away would otherwise be searched for where it was.
    /// Its velocity is reset (the motion is not a constant-velocity prediction).
    pub fn apply_motion(&mut self, index: usize, transform: Mat4) -> Result<(), TrackError> {
        let count = self.current.len();
        let current = self.current.get_mut(index).ok_or(TrackError::NoInstance { index, count })?;
        check_rigid(&transform)?;
        current.iter_mut().for_each(|p| *p = transform.transform_point3(*p));
        self.velocity[index] = Motion::default();
        Ok(())
    }

    /// Restarts instance `index`'s track from fresh `keypoints` (positions and reference
    /// descriptors chosen again, the instance found anew): its identity stays, its velocity is
    /// reset, the other instances are untouched.
    pub fn reinitialize(&mut self, index: usize, keypoints: Keypoints) -> Result<(), TrackError> {
        let count = self.instances.len();
        let old = self.instances.get(index).ok_or(TrackError::NoInstance { index, count })?;
        if keypoints.points.is_empty() {
            return Err(TrackError::Empty);
        }
        let c = old.channels;
        if keypoints.channels != c || keypoints.descriptors.len() != keypoints.points.len() * c {
            return Err(TrackError::ReferenceWidth {
                instance: old.instance,
                values: keypoints.descriptors.len(),
                channels: keypoints.channels,
                keypoints: keypoints.points.len(),
                expected: c,
            });
        }
        self.current[index] = keypoints.points.clone();
        self.velocity[index] = Motion::default();
        self.instances[index] = Keypoints { instance: old.instance, ..keypoints };
        Ok(())
    }

    /// Tracks in a projected descriptor space: each frame's maps are projected by `projection`
    /// (C → k) on upload, so the references must be descriptors of that space (initialise the
    /// keypoints on a field uploaded with the same projection). Fusion is linear, so the fused
    /// field in that space is exact; the loss is the distance in it.
    pub fn with_projection(mut self, projection: Projection) -> Self {
        self.projection = Some(projection);
        self
    }

    /// Where the last step's time went.
    pub fn timings(&self) -> &StepTimings {
        &self.timings
    }

    /// The terms at the current positions in the field's frame without moving (zero iterations):
    /// the confidence of the initialisation frame, say.
    pub fn evaluate(&self, field: &Field) -> Result<Vec<InstanceStep>, TrackError> {
        Ok(self.solve(field, TrackSettings { iterations: 0, ..self.params.settings })?.0)
    }

    /// One optimisation from the current positions; the steps carry the new positions (the
    /// current ones for a lost instance).
    fn solve(&self, field: &Field, settings: TrackSettings) -> Result<(Vec<InstanceStep>, TrackTimings), TrackError> {
        let channels = self.instances[0].channels;
        let mut points = Vec::new();
        let mut references = Vec::new();
        let mut spans = Vec::new();
        for (k, cur) in self.instances.iter().zip(&self.current) {
            let begin = points.len() as u32;
            points.extend_from_slice(cur);
            references.extend_from_slice(&k.descriptors);
            let pivot = match self.params.pivot {
                Pivot::Centroid => cur.iter().copied().sum::<Vec3>() / cur.len() as f32,
                Pivot::Origin => Vec3::ZERO,
            };
            spans.push(InstanceSpan { begin, end: points.len() as u32, pivot });
        }
        let start = if self.params.warm_start { self.velocity.clone() } else { vec![Motion::default(); spans.len()] };
        let problem =
            TrackProblem { points: &points, references: &references, channels, spans: &spans, start: &start, settings };
        let solution = field.track(&problem)?;
        let n = spans.len();
        let mut steps = Vec::with_capacity(n);
        for (s, span) in spans.iter().enumerate() {
            let terms = &solution.terms[span.begin as usize..span.end as usize];
            let confidence: Vec<f32> =
                terms.iter().map(|t| if t.views > 0 { t.cosine.max(0.0) } else { 0.0 }).collect();
            let held = terms.iter().filter(|t| t.views > 0 && t.cosine >= self.params.min_confidence).count() as f32
                / terms.len() as f32;
            let lost = held < self.params.min_held;
            steps.push(InstanceStep {
                instance: self.instances[s].instance,
                points: if lost { self.current[s].clone() } else { terms.iter().map(|t| t.point).collect() },
                confidence,
                views: terms.iter().map(|t| t.views).collect(),
                held,
                lost,
                motion: solution.motions[s],
                loss: (0..=settings.iterations as usize).map(|i| solution.loss[i * n + s]).collect(),
            });
        }
        Ok((steps, solution.timings))
    }
}
