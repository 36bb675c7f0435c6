//! Goal correspondences (SPEC §5): where each keypoint's descriptor is in the goal image, and
//! which goal instance each current instance is to become.
//!
//! A keypoint is matched against the goal descriptor map once per goal instance (the cells of
//! its mask; the whole map without masks) by cosine similarity, refined by a soft-argmax
//! around the best cell (`shaders/goal_match.wgsl`, one dispatch for all keypoints and
//! instances; CPU twin `crate::cpu::goal_match`). Matching is multimodal, as two mugs'
//! keypoints match both goal mugs, so instances are assigned to goal instances jointly: an
//! instance whose keypoints already lie on a goal instance's mask in the reference camera
//! keeps it, and the rest take the free goal instances of their label at the lowest total
//! matching cost. A keypoint's goal pixel is its match in its instance's goal instance; its
//! confidence is that cosine (clamped at 0), 0 when the instance got no goal instance.

use glam::{Vec2, Vec3};

use super::{PlanError, PlanInstance};
use crate::camera::Camera;
use crate::engine::Engine;
use crate::frame::Frame;
use crate::goal::Goal;
use crate::kernel::common::{map_pixel, nearest_index, sample_map_into};
pub use crate::kernel::goal_match::{
    GoalMatch, GoalMatchError, GoalMatchProblem, MatchSettings, MAX_RADIUS, NO_CELL, NO_GROUP, NO_MATCH_COSINE,
};

/// Fraction of an instance's keypoints on a goal instance's mask for it to count as already
/// there.
pub const ALREADY_THERE: f32 = 0.5;

/// Where the keypoints' descriptors for the goal match come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DescriptorSource {
    /// The fused field's, sampled when the keypoints were chosen (the engine's way).
    #[default]
    Field,
    /// The supplement's RGBD+DINOv2 ablation (§2.5–2.6): each keypoint's nearest
    /// back-projected pixel of any view in the current frame, with that view's own descriptor
    /// ([`raw_descriptors`]): no fusion, no visibility weighting.
    Views,
}

impl std::str::FromStr for DescriptorSource {
    type Err = crate::kernel::error::ParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "fused" => Ok(Self::Field),
            "raw" => Ok(Self::Views),
            _ => Err(crate::kernel::error::ParseError {
                what: "descriptor source",
                value: s.to_string(),
                expected: "fused or raw",
            }),
        }
    }
}

/// How far around a point's projection (pixels, each way) [`raw_descriptors`] looks for the
/// view pixel nearest to it: at the simulator's 1.3 mm per pixel at 0.5 m, 2 pixels reach past
/// the depth noise.
pub const RAW_WINDOW: i64 = 2;
/// A view pixel farther than this from a point does not describe it (metres): the point is
/// then unseen by the raw cloud and its descriptor is zero, as the field's is where no view
/// sees a point.
pub const RAW_MAX_M: f32 = 0.01;

/// The RGBD+DINOv2 ablation's descriptors at `points` (`points.len() × C`, C the frame's
/// descriptor width, empty without descriptors): for each point, the back-projected pixel
/// nearest to it among every view's pixels within [`RAW_WINDOW`] of its projection, with that
/// view's own descriptor there (bilinear, the engine's sampling), or zeros when no pixel is
/// within [`RAW_MAX_M`].
pub fn raw_descriptors(frame: &Frame, points: &[Vec3]) -> Vec<f32> {
    let Some(c) = frame.feature_channels() else { return Vec::new() };
    let mut out = vec![0.0f32; points.len() * c];
    for (p, row) in points.iter().zip(out.chunks_exact_mut(c)) {
        let mut best: Option<(f32, usize, Vec2)> = None;
        for (vi, view) in frame.views().iter().enumerate() {
            let Some((uv, _)) = view.camera.project(*p) else { continue };
            let (u0, v0) = ((uv.x + 0.5).floor() as i64, (uv.y + 0.5).floor() as i64);
            for dv in -RAW_WINDOW..=RAW_WINDOW {
                for du in -RAW_WINDOW..=RAW_WINDOW {
                    let (u, v) = (u0 + du, v0 + dv);
                    let d = view.depth.at(u, v);
                    if !d.is_finite() || d <= 0.0 {
                        continue;
                    }
                    let pixel = Vec2::new(u as f32, v as f32);
                    let dist = view.camera.back_project(pixel, d).distance(*p);
                    if best.is_none_or(|(b, _, _)| dist < b) {
                        best = Some((dist, vi, pixel));
                    }
                }
            }
        }
        let Some((_, vi, pixel)) = best.filter(|b| b.0 <= RAW_MAX_M) else { continue };
        let view = &frame.views()[vi];
        let Some(map) = &view.features else { continue };
        sample_map_into(map, (view.camera.width(), view.camera.height()), pixel, row);
    }
    out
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
                let px = map_pixel(Vec2::new(x as f32, y as f32), image, (map.width, map.height));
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
    engine: &Engine,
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
    let matches = engine.goal_match(&problem)?;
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
/// assigned at the lowest total cost: an optimal assignment (Hungarian method) in
/// O(n² (n + g)) for n free instances and g goal instances, whatever their counts.
fn assign(
    n: usize,
    g_count: usize,
    costs: &[Vec<f32>],
    compatible: &dyn Fn(usize, usize) -> bool,
    on: &dyn Fn(usize, usize) -> f32,
) -> (Vec<Option<usize>>, Vec<bool>) {
    let mut assignment = vec![None; n];
    let mut there = vec![false; n];
    let mut taken = vec![false; g_count];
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
        if assignment[i].is_none() && !taken[g] {
            assignment[i] = Some(g);
            there[i] = true;
            taken[g] = true;
        }
    }
    let free: Vec<usize> = (0..n).filter(|&i| assignment[i].is_none()).collect();
    let goals: Vec<usize> = (0..g_count).filter(|&g| !taken[g]).collect();
    // Rows: free instances; columns: free goal instances, then one "unassigned" column per row.
    // An unassigned row costs more than any total of real costs (each at most 1), so more
    // assignments always win; an incompatible pair costs more still and is never chosen, as an
    // unassigned column is always free.
    let rows = free.len();
    let unassigned = rows as f64 + 1.0;
    let forbidden = 2.0 * unassigned;
    let cost = |r: usize, c: usize| -> f64 {
        match goals.get(c) {
            Some(&g) if compatible(free[r], g) => costs[free[r]][g].clamp(0.0, 1.0) as f64,
            Some(_) => forbidden,
            None => unassigned,
        }
    };
    for (r, c) in hungarian(rows, goals.len() + rows, cost).into_iter().enumerate() {
        if let Some(&g) = goals.get(c) {
            if compatible(free[r], g) {
                assignment[free[r]] = Some(g);
            }
        }
    }
    (assignment, there)
}

/// A minimum-cost assignment of `rows` rows to distinct columns of `cols ≥ rows` (the
/// Hungarian method with potentials, O(rows² · cols)): the column of each row.
fn hungarian(rows: usize, cols: usize, cost: impl Fn(usize, usize) -> f64) -> Vec<usize> {
    // 1-based potentials and matching, column 0 a sentinel.
    let mut u = vec![0.0f64; rows + 1];
    let mut v = vec![0.0f64; cols + 1];
    let mut row_of = vec![0usize; cols + 1];
    let mut way = vec![0usize; cols + 1];
    for r in 1..=rows {
        row_of[0] = r;
        let mut c0 = 0usize;
        let mut min = vec![f64::INFINITY; cols + 1];
        let mut used = vec![false; cols + 1];
        loop {
            used[c0] = true;
            let r0 = row_of[c0];
            let (mut delta, mut c1) = (f64::INFINITY, 0usize);
            for c in 1..=cols {
                if used[c] {
                    continue;
                }
                let reduced = cost(r0 - 1, c - 1) - u[r0] - v[c];
                if reduced < min[c] {
                    min[c] = reduced;
                    way[c] = c0;
                }
                if min[c] < delta {
                    delta = min[c];
                    c1 = c;
                }
            }
            for c in 0..=cols {
                if used[c] {
                    u[row_of[c]] += delta;
                    v[c] -= delta;
                } else {
                    min[c] -= delta;
                }
            }
            c0 = c1;
            if row_of[c0] == 0 {
                break;
            }
        }
        loop {
            let c1 = way[c0];
            row_of[c0] = row_of[c1];
            c0 = c1;
            if c0 == 0 {
                break;
            }
        }
    }
    let mut col_of = vec![0usize; rows];
    for c in 1..=cols {
        if row_of[c] > 0 {
            col_of[row_of[c] - 1] = c - 1;
        }
    }
    col_of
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
    fn raw_descriptors_take_the_nearest_view_pixel_s_own_descriptor() {
        use crate::camera::Intrinsics;
        use crate::frame::{AttributeMap, DepthImage, View};
        // Two views of a plane at 0.5 m in front of each, one map each (4 × 3 cells of 2
        // channels with distinct values), the second camera shifted 1 m along x.
        let intr = Intrinsics::new([40.0, 40.0, 15.5, 11.5]).unwrap();
        let view = |x: f64, base: f32| {
            let extr = [[1.0, 0.0, 0.0, -x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
            let camera = Camera::new(intr, extr, 32, 24).unwrap();
            let data: Vec<f32> = (0..4 * 3 * 2).map(|i| base + i as f32).collect();
            View {
                camera,
                depth: DepthImage::new(32, 24, vec![0.5; 32 * 24]),
                color: None,
                features: Some(AttributeMap::new(4, 3, 2, data)),
                mask: None,
            }
        };
        let frame = Frame::new(vec![view(0.0, 0.0), view(1.0, 100.0)]).unwrap();
        let views = frame.views();
        // A point on view 1's plane at its pixel (31, 23), the map's last cell: exactly that
        // cell's descriptor, from view 1's own map.
        let on = views[1].camera.back_project(Vec2::new(31.0, 23.0), 0.5);
        // A point on view 0's plane at pixel (0, 0): view 0's first cell.
        let first = views[0].camera.back_project(Vec2::new(0.0, 0.0), 0.5);
        // A point 5 cm in front of the planes: no pixel within 1 cm, zeros.
        let off = views[0].camera.back_project(Vec2::new(16.0, 12.0), 0.45);
        let d = raw_descriptors(&frame, &[on, first, off]);
        assert_eq!(d, vec![122.0, 123.0, 0.0, 1.0, 0.0, 0.0]);
        assert!(
            raw_descriptors(&Frame::new(vec![View { features: None, ..view(0.0, 0.0) }]).unwrap(), &[on]).is_empty()
        );
        assert_eq!("raw".parse::<DescriptorSource>().unwrap(), DescriptorSource::Views);
        assert!("fusion".parse::<DescriptorSource>().is_err());
    }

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

    /// The best (count, then total cost) over every assignment, by exhaustive search.
    fn brute(n: usize, g: usize, costs: &[Vec<f32>], ok: &dyn Fn(usize, usize) -> bool) -> (usize, f32) {
        fn go(
            i: usize,
            n: usize,
            g: usize,
            c: &[Vec<f32>],
            ok: &dyn Fn(usize, usize) -> bool,
            used: &mut [bool],
        ) -> (usize, f32) {
            if i == n {
                return (0, 0.0);
            }
            let mut best = go(i + 1, n, g, c, ok, used);
            for j in 0..g {
                if !used[j] && ok(i, j) {
                    used[j] = true;
                    let (k, s) = go(i + 1, n, g, c, ok, used);
                    used[j] = false;
                    let cand = (k + 1, s + c[i][j]);
                    if cand.0 > best.0 || (cand.0 == best.0 && cand.1 < best.1) {
                        best = cand;
                    }
                }
            }
            best
        }
        go(0, n, g, costs, ok, &mut vec![false; g])
    }

    #[test]
    fn assignment_is_optimal_and_its_work_is_bounded_by_the_problem_not_a_count() {
        let mut rng = crate::rng::Rng::new(5);
        for _ in 0..200 {
            let (n, g) = (1 + rng.below(5), 1 + rng.below(6));
            let costs: Vec<Vec<f32>> = (0..n).map(|_| (0..g).map(|_| rng.f32()).collect()).collect();
            let mask: Vec<Vec<bool>> = (0..n).map(|_| (0..g).map(|_| rng.f32() < 0.7).collect()).collect();
            let ok = |i: usize, j: usize| mask[i][j];
            let (a, _) = assign(n, g, &costs, &ok, &|_, _| 0.0);
            let count = a.iter().flatten().count();
            let total: f32 = a.iter().enumerate().filter_map(|(i, j)| j.map(|j| costs[i][j])).sum();
            let mut seen = vec![false; g];
            for (i, j) in a.iter().enumerate() {
                if let Some(j) = *j {
                    assert!(ok(i, j) && !seen[j], "{a:?}");
                    seen[j] = true;
                }
            }
            let (bk, bs) = brute(n, g, &costs, &ok);
            assert_eq!(count, bk, "{costs:?} {mask:?} {a:?}");
            assert!((total - bs).abs() < 1e-5, "{total} vs {bs}: {costs:?} {a:?}");
        }
        // Eight same-label objects against 30 goal masks: ~10¹¹ leaves for an exhaustive search,
        // a few thousand steps here.
        let costs: Vec<Vec<f32>> =
            (0..8).map(|i| (0..30).map(|j| ((i * 7 + j * 3) % 11) as f32 / 11.0).collect()).collect();
        let (a, _) = assign(8, 30, &costs, &|_, _| true, &|_, _| 0.0);
        assert_eq!(a.iter().flatten().count(), 8);
        let picked: Vec<f32> = a.iter().enumerate().map(|(i, j)| costs[i][j.unwrap()]).collect();
        assert!(picked.iter().all(|&c| c == 0.0), "every object has a zero-cost goal of its own: {picked:?}");
    }
}
