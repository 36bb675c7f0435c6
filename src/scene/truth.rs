//! `SCENE/truth.json`, the ground truth a simulator-rendered scene may carry: each object's
//! pose per frame, which mask id of which view shows which object, and the goal pose. The demo
//! and the tests score tracking and planning against it.

use std::collections::BTreeMap;
use std::path::Path;

use glam::{Quat, Vec3};
use serde::Deserialize;

use super::SceneError;

/// An object's pose: world ← object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Position.
    pub position: Vec3,
    /// Orientation.
    pub rotation: Quat,
}

impl Pose {
    /// Maps a point fixed to the object at pose `self` to where it is at pose `to`.
    pub fn carry(&self, to: &Pose, x: Vec3) -> Vec3 {
        to.position + to.rotation * (self.rotation.inverse() * (x - self.position))
    }
}

/// The goal arrangement: one object moved to a new pose.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalTruth {
    /// The moved object.
    pub object: usize,
    /// Its goal pose.
    pub pose: Pose,
    /// Goal mask id → object index.
    pub ids: BTreeMap<u8, usize>,
}

/// The ground truth of a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// Object labels.
    pub labels: Vec<String>,
    /// `poses[t][object]`.
    pub poses: Vec<Vec<Pose>>,
    /// `views[camera][t]`: mask id → object index (`None`: a false detection).
    pub views: Vec<BTreeMap<usize, BTreeMap<u8, Option<usize>>>>,
    /// The goal, when the scene has one.
    pub goal: Option<GoalTruth>,
}

#[derive(Deserialize)]
struct RawPose {
    position: [f32; 3],
    quaternion_xyzw: [f32; 4],
}

#[derive(Deserialize)]
struct RawObject {
    label: String,
}

#[derive(Deserialize)]
struct RawGoal {
    moved_object: usize,
    position: [f32; 3],
    quaternion_xyzw: [f32; 4],
    #[serde(default)]
    ids: BTreeMap<String, usize>,
}

#[derive(Deserialize)]
struct RawTruth {
    objects: Vec<RawObject>,
    frames: Vec<Vec<RawPose>>,
    #[serde(default)]
    views: Vec<BTreeMap<String, BTreeMap<String, i64>>>,
    goal: Option<RawGoal>,
}

fn pose(p: &RawPose) -> Pose {
    let q = p.quaternion_xyzw;
    Pose { position: Vec3::from(p.position), rotation: Quat::from_xyzw(q[0], q[1], q[2], q[3]).normalize() }
}

impl Truth {
    /// Reads `root/truth.json`; `Ok(None)` when the scene has none.
    pub fn load(root: &Path) -> Result<Option<Self>, SceneError> {
        let path = root.join("truth.json");
        if !path.exists() {
            return Ok(None);
        }
        let raw: RawTruth = crate::io::read_json(&path)?;
        let n = raw.objects.len();
        let bad = |m: String| SceneError::format(&path, m);
        if raw.frames.iter().any(|f| f.len() != n) {
            return Err(bad(format!("every frame needs a pose for each of the {n} objects")));
        }
        let parse_id = |s: &str| s.parse::<u8>().map_err(|_| bad(format!("mask id '{s}' is not a number 0..255")));
        let mut views = Vec::new();
        for cam in &raw.views {
            let mut frames = BTreeMap::new();
            for (t, ids) in cam {
                let t: usize = t.parse().map_err(|_| bad(format!("frame '{t}' is not a number")))?;
                let mut map = BTreeMap::new();
                for (id, &obj) in ids {
                    if obj >= n as i64 {
                        return Err(bad(format!("mask id {id} names object {obj} of {n}")));
                    }
                    map.insert(parse_id(id)?, (obj >= 0).then_some(obj as usize));
                }
                frames.insert(t, map);
            }
            views.push(frames);
        }
        let goal = match raw.goal {
            Some(g) if g.moved_object < n => {
                let mut ids = BTreeMap::new();
                for (id, &obj) in &g.ids {
                    ids.insert(parse_id(id)?, obj);
                }
                Some(GoalTruth {
                    object: g.moved_object,
                    pose: pose(&RawPose { position: g.position, quaternion_xyzw: g.quaternion_xyzw }),
                    ids,
                })
            }
            Some(g) => return Err(bad(format!("goal moves object {} of {n}", g.moved_object))),
            None => None,
        };
        Ok(Some(Self {
            labels: raw.objects.into_iter().map(|o| o.label).collect(),
            poses: raw.frames.iter().map(|f| f.iter().map(pose).collect()).collect(),
            views,
            goal,
        }))
    }

    /// How far `tracked` (keypoints at frame `to`) lie from where the object's true pose change
    /// from frame `from` carries `initial` (the same keypoints at `from`): (mean, worst) in metres.
    pub fn keypoint_error(
        &self,
        object: usize,
        from: usize,
        to: usize,
        initial: &[Vec3],
        tracked: &[Vec3],
    ) -> (f32, f32) {
        let (a, b) = (self.poses[from][object], self.poses[to][object]);
        let errs: Vec<f32> = initial.iter().zip(tracked).map(|(&x0, &x)| (a.carry(&b, x0) - x).length()).collect();
        let mean = errs.iter().sum::<f32>() / errs.len().max(1) as f32;
        (mean, errs.iter().copied().fold(0.0, f32::max))
    }

    /// How far a planned rigid world transform (current → planned, as in `plan.json`) leaves
    /// `object` from `target`, starting from its pose at frame `t`: (position error in metres,
    /// rotation error in radians).
    pub fn pose_error(&self, object: usize, t: usize, transform: glam::Mat4, target: &Pose) -> (f32, f32) {
        let now = self.poses[t][object];
        let (_, r, _) = transform.to_scale_rotation_translation();
        let planned = Pose { position: transform.transform_point3(now.position), rotation: r * now.rotation };
        let angle = (target.rotation.inverse() * planned.rotation).normalize().to_axis_angle().1;
        let angle = if angle > std::f32::consts::PI { std::f32::consts::TAU - angle } else { angle };
        ((planned.position - target.position).length(), angle)
    }

    /// The object a consistent instance of frame `t` shows: the truth of the first view that
    /// has it (`sources`: view → mask id, as in an association).
    pub fn object_of(&self, t: usize, sources: &BTreeMap<usize, u8>) -> Option<usize> {
        sources.iter().find_map(|(&v, id)| self.views.get(v)?.get(&t)?.get(id).copied().flatten())
    }
}
