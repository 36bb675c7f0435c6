//! Push episodes (`python -m d3fields.sim collect-push`): per episode the tracked keypoints
//! before the first push and after each, and the pushes.
//!
//! ```text
//! DIR/episode_{k}.json   {"object": label, "seed", "keypoints": [[[x, y, z] × N] × (P + 1)],
//!                         "actions": [[x0, y0, x1, y1] × P], "lost": [bool × (P + 1)],
//!                         "poses": [[x, y, yaw] × (P + 1)] (optional)}
//! ```
//!
//! `poses`, where a simulator recorded them, are the object's true planar poses at the same
//! moments as the keypoints: for evaluation against the truth, never for training.

use std::path::{Path, PathBuf};

use glam::Vec3;

use super::SceneError;

/// Most keypoints, pushes and episodes read (sizes come from files).
pub const MAX_KEYPOINTS: usize = 4096;
/// Most pushes per episode.
pub const MAX_PUSHES: usize = 10_000;

/// One episode.
#[derive(Debug, Clone, PartialEq)]
pub struct PushEpisode {
    /// Its file.
    pub path: PathBuf,
    /// The object's label.
    pub object: String,
    /// Keypoints before the first push and after each (`actions.len() + 1` sets of N).
    pub keypoints: Vec<Vec<Vec3>>,
    /// The pushes, `[x0, y0, x1, y1]`.
    pub actions: Vec<[f32; 4]>,
    /// Per keypoint set: whether tracking had lost the object.
    pub lost: Vec<bool>,
    /// Per keypoint set: the object's true pose `[x, y, yaw]` (metres, radians), where a
    /// simulator recorded it.
    pub poses: Option<Vec<[f32; 3]>>,
}

#[derive(serde::Deserialize)]
struct Raw {
    object: String,
    keypoints: Vec<Vec<[f32; 3]>>,
    actions: Vec<[f32; 4]>,
    lost: Vec<bool>,
    #[serde(default)]
    poses: Option<Vec<[f32; 3]>>,
}

impl PushEpisode {
    /// Reads and checks one episode file.
    pub fn read(path: &Path) -> Result<Self, SceneError> {
        let raw: Raw = crate::io::read_json(path)?;
        let bad = |p: String| SceneError::format(path, p);
        let p = raw.actions.len();
        if p > MAX_PUSHES || raw.keypoints.len() != p + 1 || raw.lost.len() != p + 1 {
            return Err(bad(format!(
                "{p} actions need {} keypoint sets and lost flags, found {} and {}",
                p + 1,
                raw.keypoints.len(),
                raw.lost.len()
            )));
        }
        let n = raw.keypoints[0].len();
        if n == 0 || n > MAX_KEYPOINTS || raw.keypoints.iter().any(|k| k.len() != n) {
            return Err(bad(format!("every keypoint set needs the same 1..={MAX_KEYPOINTS} keypoints")));
        }
        if raw.keypoints.iter().flatten().flatten().chain(raw.actions.iter().flatten()).any(|v| !v.is_finite()) {
            return Err(bad("keypoints and actions must be finite".into()));
        }
        if let Some(poses) = &raw.poses {
            if poses.len() != p + 1 || poses.iter().flatten().any(|v| !v.is_finite()) {
                return Err(bad(format!("{p} actions need {} finite poses, found {}", p + 1, poses.len())));
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            object: raw.object,
            keypoints: raw.keypoints.into_iter().map(|k| k.into_iter().map(Vec3::from).collect()).collect(),
            actions: raw.actions,
            lost: raw.lost,
            poses: raw.poses,
        })
    }

    /// Every `episode_*.json` of a folder, in name order.
    pub fn read_dir(dir: &Path) -> Result<Vec<Self>, SceneError> {
        let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| SceneError::io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("episode_") && n.ends_with(".json"))
            })
            .collect();
        paths.sort();
        if paths.is_empty() {
            return Err(SceneError::io(
                dir,
                std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no episode_*.json (python -m d3fields.sim collect-push)",
                ),
            ));
        }
        paths.iter().map(|p| Self::read(p)).collect()
    }
}
