//! CPU twin of `shaders/fps.wgsl`: farthest point sampling (SPEC §4).
//!
//! Keeps each candidate's squared distance to its nearest pick; each round the candidate
//! farthest from all picks (ties: the lowest index) is picked next. Exhaustive and deterministic
//! for a given start.

use glam::Vec3;

/// Picks `k` of `points` starting from index `start`; returns the picked indices in order.
/// `k` is clamped to the number of points.
pub fn farthest_point_sampling(points: &[Vec3], k: usize, start: usize) -> Vec<usize> {
    let k = k.min(points.len());
    if k == 0 {
        return Vec::new();
    }
    let mut nearest = vec![f32::MAX; points.len()];
    let mut picks = Vec::with_capacity(k);
    picks.push(start);
    let mut last = start;
    for _ in 1..k {
        let p = points[last];
        let (mut bd, mut bi) = (-1.0f32, 0usize);
        for (i, (q, m)) in points.iter().zip(nearest.iter_mut()).enumerate() {
            let d = *q - p;
            *m = m.min(d.dot(d));
            if *m > bd {
                (bd, bi) = (*m, i);
            }
        }
        picks.push(bi);
        last = bi;
    }
    picks
}

/// The smallest distance between two picked points (the quantity FPS greedily maximises).
pub fn min_pairwise_distance(points: &[Vec3], picks: &[usize]) -> f32 {
    let mut best = f32::INFINITY;
    for (a, &i) in picks.iter().enumerate() {
        for &j in &picks[a + 1..] {
            best = best.min(points[i].distance(points[j]));
        }
    }
    best
}
