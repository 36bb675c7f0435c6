//! CPU twin of `shaders/fps.wgsl`: farthest point sampling (SPEC §4; contract:
//! `kernel::fps`).
//!
//! Keeps each candidate's squared distance to its nearest pick; each round the candidate
//! farthest from all picks (ties: the lowest index) is picked next.
//!
//! The candidates are held as three coordinate arrays and each round's pass keeps
//! `LANES` running maxima (each with the lowest index that reached it), so the compiler
//! vectorises the update and the arg-max together; large candidate sets split each round's
//! pass over the rayon pool in `CHUNK`-candidate pieces. The squared distance is summed
//! `(dx² + dy²) + dz²` like `Vec3::dot`, and the picks are the plain loop's, bit for bit.

use rayon::prelude::*;

use crate::kernel::fps::{FpsError, FpsProblem};

/// Running maxima per pass: eight f32 lanes (one AVX register, two SSE ones).
const LANES: usize = 8;

/// Candidates per parallel piece of a round: below two pieces a round runs on one thread,
/// since a pass over 32 768 candidates (~10 µs vectorised) is about what handing work to the
/// pool costs.
const CHUNK: usize = 32_768;

/// Picks `problem.picks()` candidates starting from `problem.start`; returns the picked indices
/// in order, or why the problem is rejected.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub fn farthest_point_sampling(problem: &FpsProblem<'_>) -> Result<Vec<usize>, FpsError> {
    problem.check()?;
    let (points, k) = (problem.points, problem.picks());
    if k == 0 {
        return Ok(Vec::new());
    }
    let xs: Vec<f32> = points.iter().map(|p| p.x).collect();
    let ys: Vec<f32> = points.iter().map(|p| p.y).collect();
    let zs: Vec<f32> = points.iter().map(|p| p.z).collect();
    let mut nearest = vec![f32::MAX; points.len()];
    let mut picks = Vec::with_capacity(k);
    picks.push(problem.start);
    let mut last = problem.start;
    for _ in 1..k {
        let p = [xs[last], ys[last], zs[last]];
        let best = if points.len() >= 2 * CHUNK {
            nearest
                .par_chunks_mut(CHUNK)
                .enumerate()
                .map(|(c, m)| {
                    let o = c * CHUNK;
                    let r = o..o + m.len();
                    let (bd, bi) = pass(&xs[r.clone()], &ys[r.clone()], &zs[r], m, p);
                    (bd, bi + o)
                })
                .reduce(|| (-1.0, usize::MAX), better)
        } else {
            pass(&xs, &ys, &zs, &mut nearest, p)
        };
        picks.push(best.1);
        last = best.1;
    }
    Ok(picks)
}

/// The farther of two (distance, index) candidates; ties go to the lower index.
fn better(a: (f32, usize), b: (f32, usize)) -> (f32, usize) {
    if b.0 > a.0 || (b.0 == a.0 && b.1 < a.1) {
        b
    } else {
        a
    }
}

/// One round over a piece: lowers each candidate's nearest squared distance by the new pick
/// `p` and returns the piece's farthest (distance, index within the piece).
fn pass(xs: &[f32], ys: &[f32], zs: &[f32], nearest: &mut [f32], p: [f32; 3]) -> (f32, usize) {
    let n = nearest.len();
    let body = n - n % LANES;
    let mut bd = [-1.0f32; LANES];
    let mut bi = [0u32; LANES];
    for base in (0..body).step_by(LANES) {
        let (x, y, z) = (&xs[base..base + LANES], &ys[base..base + LANES], &zs[base..base + LANES]);
        let m = &mut nearest[base..base + LANES];
        for l in 0..LANES {
            let (dx, dy, dz) = (x[l] - p[0], y[l] - p[1], z[l] - p[2]);
            let d = m[l].min(dx * dx + dy * dy + dz * dz);
            m[l] = d;
            // Strictly greater: a lane keeps the lowest index that reached its maximum.
            if d > bd[l] {
                bd[l] = d;
                bi[l] = (base + l) as u32;
            }
        }
    }
    let mut best = (-1.0f32, usize::MAX);
    for l in 0..LANES {
        if (bi[l] as usize) < body {
            best = better(best, (bd[l], bi[l] as usize));
        }
    }
    for i in body..n {
        let (dx, dy, dz) = (xs[i] - p[0], ys[i] - p[1], zs[i] - p[2]);
        let d = nearest[i].min(dx * dx + dy * dy + dz * dz);
        nearest[i] = d;
        best = better(best, (d, i));
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    /// The plain loop the vectorised one must equal.
    fn reference(points: &[Vec3], k: usize, start: usize) -> Vec<usize> {
        let mut nearest = vec![f32::MAX; points.len()];
        let mut picks = vec![start];
        let mut last = start;
        for _ in 1..k.min(points.len()) {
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

    #[test]
    fn equals_the_plain_loop_bit_for_bit() {
        let mut s = 0x9e37_79b9_u32;
        let mut r = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 8) as f32 / (1 << 24) as f32 - 0.5
        };
        // Sizes around the lane width and the parallel threshold; a grid with many exact ties.
        for &(n, k) in &[(1usize, 1usize), (7, 7), (9, 5), (1000, 60), (2 * CHUNK + 13, 40)] {
            let pts: Vec<Vec3> = (0..n).map(|_| Vec3::new(r(), r(), r())).collect();
            let got = farthest_point_sampling(&FpsProblem { points: &pts, k, start: n / 3 }).unwrap();
            assert_eq!(got, reference(&pts, k, n / 3), "n {n}");
        }
        let grid: Vec<Vec3> = (0..(3 * CHUNK)).map(|i| Vec3::new((i % 7) as f32, (i / 7 % 5) as f32, 0.0)).collect();
        let got = farthest_point_sampling(&FpsProblem { points: &grid, k: 30, start: 0 }).unwrap();
        assert_eq!(got, reference(&grid, 30, 0), "ties go to the lowest index");
    }
}
