//! The goal of a rearrangement (SPEC §5): what the planner and the association compare the
//! scene with. Host data, apart from the file format it is read from (`scene`'s `Goal::open`).
//!
//! **May import:** `camera`, `frame`.

use std::path::PathBuf;

use crate::camera::Camera;
use crate::frame::{AttributeMap, InstanceMask, MaskError};

/// A goal: the goal image as its reference camera sees it, its descriptor map and optional
/// instance masks (SPEC §5), built in memory ([`Goal::new`]: a simulator's render, a live
/// camera) or read from a goal folder (`Goal::open`, SPEC §7, in `scene`).
#[derive(Debug, Clone)]
pub struct Goal {
    /// The folder (empty for a goal built in memory by [`Goal::new`]).
    pub dir: PathBuf,
    /// The reference camera.
    pub camera: Camera,
    /// The goal image (RGB in [0, 1]).
    pub color: AttributeMap,
    /// Its descriptor map.
    pub features: AttributeMap,
    /// Its instance masks, when given.
    pub mask: Option<InstanceMask>,
}

/// Why a goal ([`Goal::new`]) is inconsistent.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GoalError {
    /// The goal image is not the reference camera's size or not RGB.
    #[error("goal image is {width}×{height}×{channels}, the reference camera {camera_width}×{camera_height}×3")]
    ColorSize {
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
        /// Image channels.
        channels: usize,
        /// Camera width.
        camera_width: u32,
        /// Camera height.
        camera_height: u32,
    },
    /// The descriptor map is empty, holds a non-finite value or fewer values than its shape.
    #[error("goal descriptor map {width}×{height}×{channels}: {problem}")]
    Features {
        /// Map width.
        width: u32,
        /// Map height.
        height: u32,
        /// Channels.
        channels: usize,
        /// What is wrong.
        problem: &'static str,
    },
    /// The instance mask is not the camera's size.
    #[error("goal instance mask is {width}×{height}, the reference camera {camera_width}×{camera_height}")]
    MaskSize {
        /// Mask width.
        width: u32,
        /// Mask height.
        height: u32,
        /// Camera width.
        camera_width: u32,
        /// Camera height.
        camera_height: u32,
    },
    /// The mask disagrees with its instance list.
    #[error("goal instance mask: {0}")]
    Mask(#[from] MaskError),
}

impl Goal {
    /// A goal held in memory (a simulator's render, a live camera): the reference camera, the
    /// goal image as it sees it (RGB in [0, 1], the camera's size), its descriptor map and
    /// optional instance masks, all checked as [`Goal::open`] checks a folder.
    pub fn new(
        camera: Camera,
        color: AttributeMap,
        features: AttributeMap,
        mask: Option<InstanceMask>,
    ) -> Result<Self, GoalError> {
        let (cw, ch) = (camera.width(), camera.height());
        if (color.width, color.height, color.channels) != (cw, ch, 3)
            || color.data.len() != cw as usize * ch as usize * 3
        {
            return Err(GoalError::ColorSize {
                width: color.width,
                height: color.height,
                channels: color.channels,
                camera_width: cw,
                camera_height: ch,
            });
        }
        let features_problem = |problem| GoalError::Features {
            width: features.width,
            height: features.height,
            channels: features.channels,
            problem,
        };
        if features.width == 0 || features.height == 0 || features.channels == 0 {
            return Err(features_problem("empty"));
        }
        if features.data.len() != features.width as usize * features.height as usize * features.channels {
            return Err(features_problem("the data is not as long as the shape says"));
        }
        if !features.data.iter().all(|v| v.is_finite()) {
            return Err(features_problem("holds a non-finite value"));
        }
        if let Some(m) = &mask {
            if (m.width, m.height) != (cw, ch) {
                return Err(GoalError::MaskSize {
                    width: m.width,
                    height: m.height,
                    camera_width: cw,
                    camera_height: ch,
                });
            }
            m.check()?;
        }
        Ok(Self { dir: PathBuf::new(), camera, color, features, mask })
    }
}
