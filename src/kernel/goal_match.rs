//! Contract of `shaders/goal_match.wgsl`: for each keypoint descriptor and each goal instance
//! (a group of goal map cells), the best cosine match among the group's cells and its pixel,
//! refined by a soft-argmax over the cells around the best one (SPEC §5).

use glam::Vec2;
use rayon::prelude::*;

use crate::frame::AttributeMap;

/// A map cell in no group (background in the goal mask).
pub const NO_GROUP: u32 = u32::MAX;
/// No cell: the group is empty.
pub const NO_CELL: u32 = u32::MAX;
/// The cosine reported for an empty group (below any real cosine).
pub const NO_MATCH_COSINE: f32 = -2.0;
/// Largest soft-argmax radius: the kernel takes the (2r + 1)² window one cell per thread of 64.
pub const MAX_RADIUS: u32 = 3;
/// Most groups (goal instances) a problem may have: one per 8-bit mask id.
pub(crate) const MAX_GROUPS: u32 = 255;

/// Matching settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchSettings {
    /// Soft-argmax window radius in map cells (0: the best cell's pixel).
    pub radius: u32,
    /// Soft-argmax temperature on the cosine.
    pub temperature: f32,
}

impl Default for MatchSettings {
    /// A 3 × 3 window at τ = 0.02: on the bundled goal (10 px cells) neighbours 0.05 below the
    /// best weigh 8 %, enough to move the pixel within the cell, not to drift to a second peak.
    fn default() -> Self {
        Self { radius: 1, temperature: 0.02 }
    }
}

/// One batched matching problem: `queries` (K × C) against the goal map's cells grouped by
/// `cell_groups`.
#[derive(Debug, Clone, Copy)]
pub struct GoalMatchProblem<'a> {
    /// Keypoint descriptors, K × `channels`.
    pub queries: &'a [f32],
    /// Channels.
    pub channels: usize,
    /// The goal descriptor map.
    pub map: &'a AttributeMap,
    /// The goal image's size (pixels of the result).
    pub image: (u32, u32),
    /// Per map cell: its group, or [`NO_GROUP`].
    pub cell_groups: &'a [u32],
    /// Groups.
    pub groups: u32,
    /// Settings.
    pub settings: MatchSettings,
}

/// Why a matching problem is rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GoalMatchError {
    /// Descriptors of another width than the goal map's.
    #[error("keypoint descriptors have {queries} channels, the goal descriptor map {map}")]
    Channels {
        /// The queries' width.
        queries: usize,
        /// The map's.
        map: usize,
    },
    /// Query values that are not rows, or not one group per cell.
    #[error("{values} descriptor values for {channels} channels, {groups} cell groups for {cells} cells")]
    Shape {
        /// Query values.
        values: usize,
        /// Channels.
        channels: usize,
        /// Cell groups given.
        groups: usize,
        /// Map cells.
        cells: usize,
    },
    /// A cell group at or above the group count, or too many groups.
    #[error("cell groups must be below {groups} (at most 255) or NO_GROUP")]
    Groups {
        /// The group count.
        groups: u32,
    },
    /// A soft-argmax radius or temperature out of range.
    #[error("soft-argmax radius {radius} (at most {MAX_RADIUS}) and temperature {temperature} (> 0)")]
    Settings {
        /// The radius.
        radius: u32,
        /// The temperature.
        temperature: f32,
    },
    /// A NaN or infinite descriptor value.
    #[error("keypoint descriptors must be finite")]
    NonFinite,
}

impl GoalMatchProblem<'_> {
    /// Keypoints in the problem.
    pub fn keypoints(&self) -> usize {
        self.queries.len().checked_div(self.channels).unwrap_or(0)
    }

    /// Checks the problem.
    pub fn check(&self) -> Result<(), GoalMatchError> {
        let cells = self.map.width as usize * self.map.height as usize;
        if self.channels == 0 || self.map.channels != self.channels {
            return Err(GoalMatchError::Channels { queries: self.channels, map: self.map.channels });
        }
        if !self.queries.len().is_multiple_of(self.channels) || self.cell_groups.len() != cells {
            return Err(GoalMatchError::Shape {
                values: self.queries.len(),
                channels: self.channels,
                groups: self.cell_groups.len(),
                cells,
            });
        }
        if self.cell_groups.iter().any(|&g| g != NO_GROUP && g >= self.groups) || self.groups > MAX_GROUPS {
            return Err(GoalMatchError::Groups { groups: self.groups });
        }
        let s = self.settings;
        if s.radius > MAX_RADIUS || !(s.temperature > 0.0 && s.temperature.is_finite()) {
            return Err(GoalMatchError::Settings { radius: s.radius, temperature: s.temperature });
        }
        if self.queries.iter().any(|v| !v.is_finite()) {
            return Err(GoalMatchError::NonFinite);
        }
        Ok(())
    }
}

/// One keypoint's best match in one group.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoalMatch {
    /// Cosine similarity ([`NO_MATCH_COSINE`] for an empty group).
    pub cosine: f32,
    /// The best cell (row-major), [`NO_CELL`] for an empty group.
    pub cell: u32,
    /// The soft-argmax pixel in the goal image.
    pub pixel: Vec2,
}

impl GoalMatch {
    /// The match of an empty group.
    pub const NONE: Self = Self { cosine: NO_MATCH_COSINE, cell: NO_CELL, pixel: Vec2::ZERO };
}

/// `1 / ‖row‖` of each `channels`-wide row, 0 for a zero row (its cosine is then 0). Both
/// backends take the cells' and queries' inverse norms from here.
pub(crate) fn inverse_norms(rows: &[f32], channels: usize) -> Vec<f32> {
    if channels == 0 {
        return Vec::new();
    }
    rows.par_chunks_exact(channels)
        .map(|r| {
            let n = r.iter().map(|v| v * v).sum::<f32>().sqrt();
            if n > 0.0 {
                1.0 / n
            } else {
                0.0
            }
        })
        .collect()
}
