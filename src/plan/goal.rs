//! Goal correspondences (SPEC §5): where each keypoint's descriptor is in the goal image, and
//! which goal instance each current instance is to become.
//!
//! A keypoint is matched against the goal descriptor map once per goal instance (the cells of
//! its mask; the whole map without masks) by cosine similarity, refined by a soft-argmax
//! around the best cell (`shaders/goal_match.wgsl`, one dispatch for all keypoints and
//! instances; CPU twin [`crate::cpu::goal_match`]). Matching is multimodal, as two mugs'
//! keypoints match both goal mugs, so instances are assigned to goal instances jointly: an
//! instance whose keypoints already lie on a goal instance's mask in the reference camera
//! keeps it, and the rest take the free goal instances of their label at the lowest total
//! matching cost. A keypoint's goal pixel is its match in its instance's goal instance; its
//! confidence is that cosine (clamped at 0), 0 when the instance got no goal instance.

use std::collections::BTreeSet;

use glam::{Vec2, Vec3};

use super::{PlanError, PlanInstance};
use crate::camera::Camera;
use crate::cpu::common::nearest_index;
use crate::field::Field;
use crate::frame::AttributeMap;
use crate::scene::Goal;

/// A map cell in no group (background in the goal mask).
pub const NO_GROUP: u32 = u32::MAX;
/// No cell: the group is empty.
pub const NO_CELL: u32 = u32::MAX;
/// The cosine reported for an empty group (below any real cosine).
pub const NO_MATCH_COSINE: f32 = -2.0;
/// Largest soft-argmax radius: the kernel takes the (2r + 1)² window one cell per thread of 64.
pub const MAX_RADIUS: u32 = 3;
/// Fraction of an instance's keypoints on a goal instance's mask for it to count as already
/// there.
pub const ALREADY_THERE: f32 = 0.5;
/// Instances beyond this are assigned greedily instead of exactly.
pub const EXACT_ASSIGNMENT: usize = 8;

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

impl GoalMatchProblem<'_> {
    pub(crate) fn check(&self) -> Result<(), crate::FieldError> {
        let bad = |m: String| Err(crate::FieldError::BadParams(m));
        let cells = self.map.width as usize * self.map.height as usize;
        if self.channels == 0 || self.map.channels != self.channels {
            return bad(format!(
                "keypoint descriptors have {} channels, the goal descriptor map {}",
                self.channels, self.map.channels
            ));
        }
        if !self.queries.len().is_multiple_of(self.channels) || self.cell_groups.len() != cells {
            return bad(format!(
                "{} descriptor values for {} channels, {} cell groups for {cells} cells",
                self.queries.len(),
                self.channels,
                self.cell_groups.len()
            ));
        }
        if self.cell_groups.iter().any(|&g| g != NO_GROUP && g >= self.groups) || self.groups > 255 {
            return bad(format!("cell groups must be below {} (at most 255) or NO_GROUP", self.groups));
        }
        let s = self.settings;
        if s.radius > MAX_RADIUS || !(s.temperature > 0.0 && s.temperature.is_finite()) {
            return bad(format!(
                "soft-argmax radius {} (at most {MAX_RADIUS}) and temperature {} (> 0)",
                s.radius, s.temperature
            ));
        }
        if self.queries.iter().any(|v| !v.is_finite()) {
            return bad("keypoint descriptors must be finite".into());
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

/// A goal instance: a mask instance of the goal, or the whole goal image.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalInstance {
    /// Its mask id (`None`: the goal has no masks).
    pub id: Option<u8>,
    /// Its label (`None`: any).
    pub label: Option<String>,
}

/// The goal's map cells grouped by goal instance.
#[derive(Debug, Clone)]
pub struct GoalGroups {
    /// The goal instances.
    pub instances: Vec<GoalInstance>,
    /// Per map cell: its instance, or [`NO_GROUP`].
    pub cell_groups: Vec<u32>,
}

impl GoalGroups {
    /// Groups the goal map's cells by the mask label at each cell's pixel (nearest).
    pub fn of(goal: &Goal) -> Self {
        let map = &goal.features;
        let image = (goal.camera.width(), goal.camera.height());
        let Some(mask) = &goal.mask else {
            return Self {
                instances: vec![GoalInstance { id: None, label: None }],
                cell_groups: vec![0; map.width as usize * map.height as usize],
            };
        };
        let instances: Vec<GoalInstance> =
            mask.instances.iter().map(|i| GoalInstance { id: Some(i.id), label: Some(i.label.clone()) }).collect();
        let mut cell_groups = Vec::with_capacity(map.width as usize * map.height as usize);
        for y in 0..map.height {
            for x in 0..map.width {
                let px = crate::cpu::common::map_pixel(Vec2::new(x as f32, y as f32), image, (map.width, map.height));
                let g = nearest_index(px, mask.width, mask.height)
                    .and_then(|i| mask.instances.iter().position(|m| m.id == mask.labels[i]))
                    .map_or(NO_GROUP, |g| g as u32);
                cell_groups.push(g);
            }
        }
        Self { instances, cell_groups }
    }
}

/// The goal correspondences of every instance.
#[derive(Debug, Clone)]
pub struct Correspondences {
    /// The goal instances.
    pub goal_instances: Vec<GoalInstance>,
    /// Per instance: its goal instance, `None` when none was free.
    pub assignment: Vec<Option<usize>>,
    /// Per instance: whether it kept a goal instance it already lies on.
    pub already_there: Vec<bool>,
    /// Per instance and keypoint: the goal pixel.
    pub pixels: Vec<Vec<Vec2>>,
    /// Per instance and keypoint: the confidence in [0, 1].
    pub confidence: Vec<Vec<f32>>,
    /// Per instance and goal instance: the mean matching cost `1 − max(cos, 0)` (1 where the
    /// labels differ).
    pub costs: Vec<Vec<f32>>,
}

/// Matches every instance's keypoints in the goal and assigns goal instances (module doc).
/// `camera` is the reference camera the goal image is seen by.
pub fn correspond(
    field: &mut Field,
    goal: &Goal,
    camera: &Camera,
    instances: &[PlanInstance],
    settings: MatchSettings,
) -> Result<Correspondences, PlanError> {
    let groups = GoalGroups::of(goal);
    let channels = goal.features.channels;
    for inst in instances {
        if inst.channels != channels {
            return Err(PlanError::Widths { instance: inst.id, got: inst.channels, goal: channels });
        }
    }
    let queries: Vec<f32> = instances.iter().flat_map(|i| i.descriptors.iter().copied()).collect();
    let problem = GoalMatchProblem {
        queries: &queries,
        channels,
        map: &goal.features,
        image: (goal.camera.width(), goal.camera.height()),
        cell_groups: &groups.cell_groups,
        groups: groups.instances.len() as u32,
        settings,
    };
    let matches = field.goal_match(&problem)?;
    let g_count = groups.instances.len();
    let mut offset = 0;
    let mut per_instance = Vec::new();
    for inst in instances {
        let k = inst.points.len();
        per_instance.push(&matches[offset * g_count..(offset + k) * g_count]);
        offset += k;
    }
    let compatible = |i: usize, g: usize| groups.instances[g].label.as_ref().is_none_or(|l| *l == instances[i].label);
    let costs: Vec<Vec<f32>> = (0..instances.len())
        .map(|i| {
            (0..g_count)
                .map(|g| {
                    let m = per_instance[i];
                    if !compatible(i, g) || m.is_empty() {
                        return 1.0;
                    }
                    let k = (m.len() / g_count) as f32;
                    m.chunks_exact(g_count).map(|row| 1.0 - row[g].cosine.max(0.0)).sum::<f32>() / k
                })
                .collect()
        })
        .collect();
    let (assignment, already_there) = match &goal.mask {
        None => (vec![Some(0); instances.len()], vec![false; instances.len()]),
        Some(mask) => {
            // Each instance's keypoints projected once: the goal mask id under each (0: none).
            let under: Vec<Vec<u8>> = instances
                .iter()
                .map(|inst| {
                    inst.points
                        .iter()
                        .map(|&x| {
                            camera
                                .project(x)
                                .and_then(|(uv, _)| nearest_index(uv, mask.width, mask.height))
                                .map_or(0, |p| mask.labels[p])
                        })
                        .collect()
                })
                .collect();
            let on = |i: usize, g: usize| {
                let id = groups.instances[g].id;
                under[i].iter().filter(|&&m| m != 0 && Some(m) == id).count() as f32 / under[i].len().max(1) as f32
            };
            assign(instances.len(), g_count, &costs, &compatible, &on)
        }
    };
    let mut pixels = Vec::new();
    let mut confidence = Vec::new();
    for (i, m) in per_instance.iter().enumerate() {
        let (p, c): (Vec<Vec2>, Vec<f32>) = m
            .chunks_exact(g_count)
            .map(|row| match assignment[i] {
                Some(g) if row[g].cell != NO_CELL => (row[g].pixel, row[g].cosine.clamp(0.0, 1.0)),
                _ => (Vec2::ZERO, 0.0),
            })
            .unzip();
        pixels.push(p);
        confidence.push(c);
    }
    Ok(Correspondences { goal_instances: groups.instances, assignment, already_there, pixels, confidence, costs })
}

/// Joint assignment: instances already on a goal instance keep it (the one with the larger
/// share when several are), the rest take free compatible goal instances, as many as can be
/// assigned at the lowest total cost (exact up to [`EXACT_ASSIGNMENT`] instances, greedy
/// beyond).
fn assign(
    n: usize,
    g_count: usize,
    costs: &[Vec<f32>],
    compatible: &dyn Fn(usize, usize) -> bool,
    on: &dyn Fn(usize, usize) -> f32,
) -> (Vec<Option<usize>>, Vec<bool>) {
    let mut assignment = vec![None; n];
    let mut there = vec![false; n];
    let mut taken = BTreeSet::new();
    let mut pins: Vec<(f32, usize, usize)> = Vec::new();
    for i in 0..n {
        for g in 0..g_count {
            let share = on(i, g);
            if compatible(i, g) && share >= ALREADY_THERE {
                pins.push((share, i, g));
            }
        }
    }
    pins.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (_, i, g) in pins {
        if assignment[i].is_none() && !taken.contains(&g) {
            assignment[i] = Some(g);
            there[i] = true;
            taken.insert(g);
        }
    }
    let free: Vec<usize> = (0..n).filter(|&i| assignment[i].is_none()).collect();
    if free.len() <= EXACT_ASSIGNMENT {
        let mut best: (usize, f32, Vec<Option<usize>>) = (0, f32::INFINITY, vec![None; free.len()]);
        let mut current = vec![None; free.len()];
        #[allow(clippy::too_many_arguments, reason = "a local recursive search")]
        fn search(
            d: usize,
            free: &[usize],
            g_count: usize,
            costs: &[Vec<f32>],
            compatible: &dyn Fn(usize, usize) -> bool,
            taken: &mut BTreeSet<usize>,
            current: &mut Vec<Option<usize>>,
            score: (usize, f32),
            best: &mut (usize, f32, Vec<Option<usize>>),
        ) {
            if d == free.len() {
                if score.0 > best.0 || (score.0 == best.0 && score.1 < best.1) {
                    *best = (score.0, score.1, current.clone());
                }
                return;
            }
            let i = free[d];
            for g in 0..g_count {
                if compatible(i, g) && !taken.contains(&g) {
                    taken.insert(g);
                    current[d] = Some(g);
                    search(
                        d + 1,
                        free,
                        g_count,
                        costs,
                        compatible,
                        taken,
                        current,
                        (score.0 + 1, score.1 + costs[i][g]),
                        best,
                    );
                    taken.remove(&g);
                }
            }
            current[d] = None;
            search(d + 1, free, g_count, costs, compatible, taken, current, score, best);
        }
        search(0, &free, g_count, costs, compatible, &mut taken, &mut current, (0, 0.0), &mut best);
        for (d, &i) in free.iter().enumerate() {
            assignment[i] = best.2[d];
        }
    } else {
        let mut pairs: Vec<(f32, usize, usize)> = free
            .iter()
            .flat_map(|&i| (0..g_count).filter(move |&g| compatible(i, g)).map(move |g| (costs[i][g], i, g)))
            .collect();
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, i, g) in pairs {
            if assignment[i].is_none() && !taken.contains(&g) {
                assignment[i] = Some(g);
                taken.insert(g);
            }
        }
    }
    (assignment, there)
}

/// Keypoints of `points` that the camera sees inside its image.
pub fn visible(camera: &Camera, points: &[Vec3]) -> usize {
    points
        .iter()
        .filter(|&&x| {
            camera.project(x).is_some_and(|(uv, _)| nearest_index(uv, camera.width(), camera.height()).is_some())
        })
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn assignment_keeps_objects_in_place_and_minimises_cost() {
        // Two mugs and two goal mugs: instance 0 matches goal 0 best, but instance 1 already
        // lies on goal 0, so instance 0 takes goal 1.
        let costs = vec![vec![0.1, 0.3], vec![0.2, 0.25]];
        let on = |i: usize, g: usize| if i == 1 && g == 0 { 0.9 } else { 0.0 };
        let (a, there) = assign(2, 2, &costs, &|_, _| true, &on);
        assert_eq!(a, vec![Some(1), Some(0)]);
        assert_eq!(there, vec![false, true]);
        // Nobody in place: the lowest total (0.1 + 0.25 < 0.3 + 0.2).
        let (a, _) = assign(2, 2, &costs, &|_, _| true, &|_, _| 0.0);
        assert_eq!(a, vec![Some(0), Some(1)]);
        // A label with no goal instance stays unassigned.
        let (a, _) = assign(2, 2, &costs, &|i, _| i == 0, &|_, _| 0.0);
        assert_eq!(a, vec![Some(0), None]);
    }
}
