//! Grasps from the field: parallel-jaw grasp candidates on a tracked object, scored in one
//! batch against the fused distance ([`Field::score_grasps`], `shaders/grasp.wgsl`), the best
//! feasible one kept, with its approach, place and retreat poses.
//!
//! Candidates ([`candidates`]): centres at the object's keypoints' centroid and at a spread of
//! its keypoints (on the table plane), at two depths below the object's top; closing directions
//! every 15° of yaw; the approach straight down or tilted about the closing direction.
//! A candidate is feasible ([`GraspSettings`]) when both contacts are found, the width between
//! them leaves a margin inside the opening, the open fingers and the palm clear every surface
//! (other objects, the table) by a margin, both contact normals are within the friction cone's
//! allowance of the fingers' push, and the grasp and its place are within the arm's reach. The
//! best maximises antipodality, then prefers upright approaches and centred contacts
//! ([`GraspSettings::quality`]).

use glam::{Mat3, Mat4, Vec3};

use crate::field::Field;
pub use crate::kernel::grasp::{GraspCode, GraspError, GraspPose, GraspProblem, GraspScore, Gripper};
use crate::kernel::FieldError;
use crate::plan::centroid;

/// Where the arm is and how far it reaches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reach {
    /// The arm's shoulder (world, metres).
    pub base: Vec3,
    /// The farthest grasp centre from it (metres).
    pub radius: f32,
}

/// How grasps are proposed and which are feasible.
#[derive(Debug, Clone, PartialEq)]
pub struct GraspSettings {
    /// The gripper.
    pub gripper: Gripper,
    /// Closing directions tried, evenly over half a turn.
    pub yaws: usize,
    /// Approach tilts tried about the closing direction (degrees; 0 is straight down).
    pub tilts_deg: Vec<f32>,
    /// Grasp centres below the object's top (metres).
    pub depths: Vec<f32>,
    /// Keypoints used as extra centres (spread over the object).
    pub centres: usize,
    /// Central-difference step of the contact normals (metres).
    pub normal_step: f32,
    /// The width between the contacts must be at least this (metres)...
    pub min_width: f32,
    /// ...and leave this on each side inside the opening (metres).
    pub width_margin: f32,
    /// The fingers and the palm must clear every surface by this (metres).
    pub min_clearance: f32,
    /// Each contact normal within this of the finger's push (a cosine): 0.85, about 32°, the
    /// friction cone of a rubber pad on plastic or ceramic (μ ≈ 0.6). A corner's two faces meet
    /// the closing line at about 45° each and fail it; the field's normals on flat sides come
    /// out within a few degrees (`tests/grasp.rs`).
    pub min_antipodal: f32,
    /// The fingertips stay this far above the object's lowest keypoint (metres; the table).
    pub tip_above_bottom: f32,
    /// The arm's reach, `None`: not checked.
    pub reach: Option<Reach>,
    /// The pre-grasp and retreat poses back off along the approach by this (metres).
    pub approach_distance: f32,
}

impl Default for GraspSettings {
    fn default() -> Self {
        Self {
            gripper: Gripper::default(),
            yaws: 12,
            tilts_deg: vec![0.0, 30.0, -30.0],
            depths: vec![0.012, 0.025],
            centres: 8,
            normal_step: 0.004,
            min_width: 0.005,
            width_margin: 0.005,
            min_clearance: 0.003,
            min_antipodal: 0.85,
            tip_above_bottom: 0.005,
            reach: None,
            approach_distance: 0.1,
        }
    }
}

impl GraspSettings {
    /// A feasible candidate's quality: the lower antipodality of its two contacts, less 0.2 per
    /// radian of tilt from straight down and 5 per metre the contacts' midpoint is off the
    /// centre (a symmetric hand pushes an off-centre object as it closes).
    pub fn quality(&self, pose: &GraspPose, score: &GraspScore) -> f32 {
        let tilt = pose.approach.dot(-Vec3::Z).clamp(-1.0, 1.0).acos();
        let offset = (score.contacts[0] + score.contacts[1]).abs() / 2.0;
        score.cosines[0].min(score.cosines[1]) - 0.2 * tilt - 5.0 * offset
    }

    /// Why `score` of `pose` is not feasible, or `None` when it is.
    pub fn infeasible(&self, pose: &GraspPose, score: &GraspScore) -> Option<&'static str> {
        if score.code == GraspCode::Blocked {
            return Some("blocked");
        }
        if score.code == GraspCode::Empty {
            return Some("no surface between the fingers");
        }
        let w = score.width();
        if w < self.min_width || w > self.gripper.max_opening - 2.0 * self.width_margin {
            return Some("too narrow or too wide");
        }
        if score.clearance < self.min_clearance {
            return Some("the fingers or palm collide");
        }
        if score.cosines[0].min(score.cosines[1]) < self.min_antipodal {
            return Some("not antipodal");
        }
        if let Some(r) = self.reach {
            if (pose.centre - r.base).length() > r.radius {
                return Some("out of reach");
            }
        }
        None
    }
}

/// A chosen grasp: where the gripper closes, and the poses around it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grasp {
    /// The grasp (centre recentred on the contacts' midpoint).
    pub pose: GraspPose,
    /// The width between the contacts (metres).
    pub width: f32,
    /// Its quality ([`GraspSettings::quality`]).
    pub quality: f32,
    /// Antipodality at the two contacts.
    pub cosines: [f32; 2],
    /// Clearance of the open fingers and palm (metres).
    pub clearance: f32,
    /// The same grasp where the object is to be placed.
    pub place: GraspPose,
    /// How far the pre-grasp, pre-place and retreat poses back off along the approach.
    pub approach_distance: f32,
}

impl Grasp {
    /// The centre before closing: backed off along the approach.
    pub fn pre_grasp(&self) -> Vec3 {
        self.pose.centre - self.pose.approach * self.approach_distance
    }

    /// The centre before placing.
    pub fn pre_place(&self) -> Vec3 {
        self.place.centre - self.place.approach * self.approach_distance
    }
}

/// The candidates for an object whose keypoints are `points` (module doc).
pub fn candidates(points: &[Vec3], settings: &GraspSettings) -> Vec<GraspPose> {
    if points.is_empty() {
        return Vec::new();
    }
    let c = centroid(points);
    let top = points.iter().map(|p| p.z).fold(f32::NEG_INFINITY, f32::max);
    let bottom = points.iter().map(|p| p.z).fold(f32::INFINITY, f32::min);
    let mut centres = vec![c.truncate()];
    let stride = (points.len() / settings.centres.max(1)).max(1);
    centres.extend(points.iter().step_by(stride).take(settings.centres).map(|p| p.truncate()));
    let lowest = bottom + settings.gripper.tip_past + settings.tip_above_bottom;
    let mut heights: Vec<f32> = settings.depths.iter().map(|d| (top - d).max(lowest)).collect();
    heights.dedup_by(|a, b| (*a - *b).abs() < 1e-4);
    let mut out = Vec::new();
    for xy in &centres {
        for &z in &heights {
            for k in 0..settings.yaws.max(1) {
                let yaw = std::f32::consts::PI * k as f32 / settings.yaws.max(1) as f32;
                let closing = Vec3::new(yaw.cos(), yaw.sin(), 0.0);
                for &tilt in &settings.tilts_deg {
                    let approach = Mat3::from_axis_angle(closing, tilt.to_radians()) * -Vec3::Z;
                    out.push(GraspPose { centre: xy.extend(z), closing, approach: approach.normalize() });
                }
            }
        }
    }
    out
}

/// The grasp's pose after the object moves by the rigid `transform`.
pub fn moved(pose: &GraspPose, transform: Mat4) -> GraspPose {
    GraspPose {
        centre: transform.transform_point3(pose.centre),
        closing: transform.transform_vector3(pose.closing).normalize(),
        approach: transform.transform_vector3(pose.approach).normalize(),
    }
}

/// What [`choose`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum GraspChoice {
    /// The best feasible grasp.
    Found(Grasp),
    /// None is feasible: how many candidates failed each way (reason, count).
    None(Vec<(&'static str, usize)>),
}

/// The best feasible grasp of the object at `points` on `field` whose place is `transform`
/// away (module doc).
pub fn choose(
    field: &Field,
    points: &[Vec3],
    transform: Mat4,
    settings: &GraspSettings,
) -> Result<GraspChoice, FieldError> {
    let poses = candidates(points, settings);
    let problem = GraspProblem { poses: &poses, gripper: settings.gripper, normal_step: settings.normal_step };
    let scores = field.score_grasps(&problem)?;
    let mut best: Option<(f32, usize)> = None;
    let mut failures: Vec<(&'static str, usize)> = Vec::new();
    for (i, (pose, score)) in poses.iter().zip(&scores).enumerate() {
        let why = settings.infeasible(pose, score).or_else(|| {
            let place = moved(pose, transform);
            settings.reach.filter(|r| (place.centre - r.base).length() > r.radius).map(|_| "place out of reach")
        });
        if let Some(why) = why {
            match failures.iter_mut().find(|f| f.0 == why) {
                Some(f) => f.1 += 1,
                None => failures.push((why, 1)),
            }
            continue;
        }
        let q = settings.quality(pose, score);
        if best.is_none_or(|(b, _)| q > b) {
            best = Some((q, i));
        }
    }
    let Some((quality, i)) = best else { return Ok(GraspChoice::None(failures)) };
    let (pose, score) = (poses[i], scores[i]);
    let mid = (score.contacts[0] + score.contacts[1]) / 2.0;
    let pose = GraspPose { centre: pose.centre + pose.closing * mid, ..pose };
    Ok(GraspChoice::Found(Grasp {
        pose,
        width: score.width(),
        quality,
        cosines: score.cosines,
        clearance: score.clearance,
        place: moved(&pose, transform),
        approach_distance: settings.approach_distance,
    }))
}
