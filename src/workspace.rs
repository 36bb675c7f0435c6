//! The workspace: the box of the world the cameras watch and the robot works in, which bounds
//! grids, association, keypoint candidates and the planner's actions. Host data.
//!
//! **May import:** nothing.

use glam::Vec3;

/// The workspace box, in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    /// Lower corner.
    pub min: Vec3,
    /// Upper corner.
    pub max: Vec3,
}

/// The workspace of a scene whose `scene.json` gives none: a 0.7 m tabletop square from just
/// below the table to 25 cm above it.
pub const DEFAULT_WORKSPACE: Workspace =
    Workspace { min: Vec3::new(-0.35, -0.35, -0.02), max: Vec3::new(0.35, 0.35, 0.25) };
