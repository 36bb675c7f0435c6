//! CPU twin of `shaders/goal_match.wgsl`: for each keypoint descriptor and each goal instance
//! (group of goal map cells), the best cosine match among the group's cells and its pixel,
//! refined by a soft-argmax over the cells around the best one (SPEC §5).

use glam::Vec2;
use rayon::prelude::*;

use crate::kernel::common::map_pixel;
use crate::kernel::goal_match::{GoalMatch, GoalMatchProblem, NO_CELL, NO_GROUP, NO_MATCH_COSINE};

#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).fold(0.0f32, |s, (&x, &y)| s + x * y)
}

/// Every keypoint's match in every group, `matches[k * groups + g]`. `query_inv` and
/// `cell_inv` are `kernel::goal_match::inverse_norms` of the queries and of the map's cells.
pub(crate) fn goal_match(problem: &GoalMatchProblem<'_>, query_inv: &[f32], cell_inv: &[f32]) -> Vec<GoalMatch> {
    let c = problem.channels;
    let g_count = problem.groups as usize;
    let map = problem.map;
    let (w, h) = (map.width, map.height);
    let cosine = |q: &[f32], qi: f32, cell: usize| dot(q, &map.data[cell * c..(cell + 1) * c]) * qi * cell_inv[cell];
    problem
        .queries
        .par_chunks_exact(c)
        .zip(query_inv)
        .flat_map_iter(|(q, &qi)| {
            let mut best = vec![(NO_MATCH_COSINE, NO_CELL); g_count];
            for (cell, &g) in problem.cell_groups.iter().enumerate() {
                if g == NO_GROUP {
                    continue;
                }
                let s = cosine(q, qi, cell);
                let b = &mut best[g as usize];
                if s > b.0 {
                    *b = (s, cell as u32);
                }
            }
            best.into_iter().enumerate().map(move |(g, (s, cell))| {
                if cell == NO_CELL {
                    return GoalMatch { cosine: s, cell, pixel: Vec2::ZERO };
                }
                let (bx, by) = ((cell % w) as i64, (cell / w) as i64);
                let r = problem.settings.radius as i64;
                let (mut sum_w, mut sum_p) = (0.0f32, Vec2::ZERO);
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (x, y) = (bx + dx, by + dy);
                        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                            continue;
                        }
                        let n = (y * w as i64 + x) as usize;
                        if problem.cell_groups[n] != g as u32 {
                            continue;
                        }
                        let wt = ((cosine(q, qi, n) - s) / problem.settings.temperature).exp();
                        sum_w += wt;
                        sum_p += wt * map_pixel(Vec2::new(x as f32, y as f32), problem.image, (w, h));
                    }
                }
                GoalMatch { cosine: s, cell, pixel: sum_p / sum_w }
            })
        })
        .collect()
}
