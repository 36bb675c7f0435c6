//! Contract of `shaders/fps.wgsl`: farthest point sampling (SPEC §4). Each round the candidate
//! farthest from all picks so far (ties: the lowest index) is picked next, starting from
//! `start`; exhaustive and deterministic.

use glam::Vec3;

/// One sampling problem.
#[derive(Debug, Clone, Copy)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct FpsProblem<'a> {
    /// Candidates.
    pub points: &'a [Vec3],
    /// Picks wanted (clamped to the candidate count).
    pub k: usize,
    /// The first pick's index.
    pub start: usize,
}

/// Why a sampling problem is rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FpsError {
    /// The start index is not a candidate.
    #[error("farthest point sampling starts at candidate {start}, but there are {points} candidates")]
    StartOutOfRange {
        /// The start index.
        start: usize,
        /// Candidates.
        points: usize,
    },
    /// A candidate is NaN or infinite.
    #[error("farthest point sampling candidate {index} is {point}: candidates must be finite")]
    NonFinite {
        /// Its index.
        index: usize,
        /// Its value.
        point: Vec3,
    },
    /// More candidates than the kernel indexes (u32).
    #[error("{points} candidates: farthest point sampling indexes at most 2³² − 1")]
    TooMany {
        /// Candidates.
        points: usize,
    },
}

impl FpsProblem<'_> {
    /// Picks the problem gives: `k` clamped to the candidates.
    pub(crate) fn picks(&self) -> usize {
        self.k.min(self.points.len())
    }

    /// Checks the problem: a start among the candidates (unless nothing is picked), finite
    /// candidates.
    pub(crate) fn check(&self) -> Result<(), FpsError> {
        if self.points.len() >= u32::MAX as usize {
            return Err(FpsError::TooMany { points: self.points.len() });
        }
        if self.picks() > 0 && self.start >= self.points.len() {
            return Err(FpsError::StartOutOfRange { start: self.start, points: self.points.len() });
        }
        if let Some(index) = self.points.iter().position(|p| !p.is_finite()) {
            return Err(FpsError::NonFinite { index, point: self.points[index] });
        }
        Ok(())
    }
}

/// The smallest distance between two picked points (the quantity FPS greedily maximises).
#[cfg_attr(
    not(feature = "internals"),
    allow(dead_code, unreachable_pub, reason = "public to the parity tests through `internals`")
)]
pub fn min_pairwise_distance(points: &[Vec3], picks: &[usize]) -> f32 {
    let mut best = f32::INFINITY;
    for (a, &i) in picks.iter().enumerate() {
        for &j in &picks[a + 1..] {
            if let (Some(p), Some(q)) = (points.get(i), points.get(j)) {
                best = best.min(p.distance(*q));
            }
        }
    }
    best
}
