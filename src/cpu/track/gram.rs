//! The CPU backend's fast evaluation of tracking terms: the same loss, gradient and cosine as
//! [`super::keypoint_term`], from dot products cached for the frame instead of passes over the
//! channels at every iteration.
//!
//! A keypoint's fused descriptor is `f = Σ_t w_t A_t`, a weighted sum of the map cells its taps
//! read (at most four per view). Everything the term needs is a quadratic form in those weights:
//! `‖f − f⁰‖² = wᵀGw − 2wᵀr + ‖f⁰‖²`, `(f − f⁰)·A_t = (Gw)_t − r_t`, `f·f⁰ = wᵀr`, with
//! `G` the Gram matrix of the tapped cells and `r` their dot products with the reference. The
//! cells an instance's keypoints tap change little while the motion is optimised, so each
//! instance keeps, for the frame, a local index of the cells its keypoints have tapped, their
//! Gram matrix, and each keypoint's dots with them; a new cell costs one pass over the channels
//! per cell already known, and a term then costs O(taps²) instead of O(taps · channels). The
//! dot products accumulate exact float32 products in float64, so the quadratic form loses
//! nothing to cancellation near a match (it is more accurate than the float32 sum it replaces).

use glam::Vec3;
use rayon::prelude::*;

use super::{finish_term, tap_geometry, Tap};
use crate::cpu::common::{MapData, ViewData};
use crate::kernel::fuse::FieldParams;
use crate::kernel::track::KeypointTerm;

/// Cells one instance may cache before its terms fall back to the direct evaluation: the
/// Gram matrix grows with the square of the cells, and an instance whose keypoints spread over
/// this many cells of the maps shares too few of them for the cache to pay.
pub(crate) const MAX_CACHED_CELLS: usize = 1024;

/// Taps of one keypoint: four per view.
const MAX_TAPS: usize = 4 * crate::kernel::track::MAX_VIEWS;

/// `Σ a_i b_i` of two float32 rows, the products exact in float64, in eight lanes.
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { dot_avx2(a, b) };
        }
    }
    dot_portable(a, b)
}

#[inline(always)]
fn dot_portable(a: &[f32], b: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] as f64 * y[k] as f64;
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(&x, &y)| x as f64 * y as f64).sum();
    acc.iter().sum::<f64>() + tail
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f64 {
    dot_portable(a, b)
}

/// One instance's cached dot products for one frame.
#[derive(Debug)]
pub(crate) struct SpanCache {
    /// Per view, per map cell: its local index + 1 (0: not cached).
    index: Vec<Vec<u32>>,
    /// The cached cells (view, cell), in local index order.
    cells: Vec<(u32, u32)>,
    /// Gram matrix of the cached cells, row-major with `stride` columns; an entry is filled when
    /// two cells are first tapped by one keypoint (`known` marks it).
    gram: Vec<f64>,
    known: Vec<bool>,
    stride: usize,
    /// Per keypoint: the local indices of its taps at the last [`Self::add_cells`].
    last: Vec<Vec<u32>>,
    /// Whether the cache gave up (too many cells): terms are evaluated directly.
    overflow: bool,
}

impl SpanCache {
    /// An empty cache over `maps`.
    pub(crate) fn new(maps: &[MapData]) -> Self {
        Self {
            index: maps.iter().map(|m| vec![0; m.width as usize * m.height as usize]).collect(),
            cells: Vec::new(),
            gram: Vec::new(),
            known: Vec::new(),
            stride: 0,
            last: Vec::new(),
            overflow: false,
        }
    }

    /// Whether the span's terms must be evaluated directly.
    pub(crate) fn overflowed(&self) -> bool {
        self.overflow
    }

    /// The row of a cached cell.
    fn row<'m>(&self, maps: &'m [MapData], local: usize, c: usize) -> &'m [f32] {
        let (v, cell) = self.cells[local];
        &maps[v as usize].data[cell as usize * c..(cell as usize + 1) * c]
    }

    /// Caches every cell `taps` (one list per keypoint) read that is not cached yet, and the
    /// Gram entries of every pair of cells one keypoint taps together that are not known yet
    /// (a keypoint whose taps did not change is skipped).
    pub(crate) fn add_cells(&mut self, taps: &[Vec<Tap>], maps: &[MapData], c: usize) {
        if self.overflow {
            return;
        }
        self.last.resize(taps.len(), Vec::new());
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        let mut local: Vec<u32> = Vec::with_capacity(MAX_TAPS);
        for (k, keypoint) in taps.iter().enumerate() {
            local.clear();
            for t in keypoint {
                let slot = &mut self.index[t.view as usize][t.cell as usize];
                if *slot == 0 {
                    self.cells.push((t.view, t.cell));
                    *slot = self.cells.len() as u32;
                }
                local.push(*slot - 1);
            }
            if local == self.last[k] {
                continue;
            }
            if self.cells.len() > MAX_CACHED_CELLS {
                self.overflow = true;
                return;
            }
            self.grow(self.cells.len());
            for (i, &a) in local.iter().enumerate() {
                for &b in &local[i..] {
                    let (a, b) = (a.min(b) as usize, a.max(b) as usize);
                    let known = &mut self.known[a * self.stride + b];
                    if !*known {
                        *known = true;
                        pairs.push((a, b));
                    }
                }
            }
            self.last[k].clone_from(&local);
        }
        if pairs.is_empty() {
            return;
        }
        let dots: Vec<f64> = pairs.par_iter().map(|&(a, b)| dot(self.row(maps, a, c), self.row(maps, b, c))).collect();
        for ((a, b), g) in pairs.into_iter().zip(dots) {
            self.gram[a * self.stride + b] = g;
            self.gram[b * self.stride + a] = g;
        }
    }

    /// Room for `n` cells in the Gram matrix, keeping what is there.
    fn grow(&mut self, n: usize) {
        if n <= self.stride {
            return;
        }
        let stride = (n * 2).clamp(64, MAX_CACHED_CELLS);
        let mut gram = vec![0.0f64; stride * stride];
        let mut known = vec![false; stride * stride];
        for i in 0..self.stride {
            let (from, to) = (i * self.stride..(i + 1) * self.stride, i * stride..i * stride + self.stride);
            gram[to.clone()].copy_from_slice(&self.gram[from.clone()]);
            known[to].copy_from_slice(&self.known[from]);
        }
        (self.gram, self.known, self.stride) = (gram, known, stride);
    }

    /// The term of keypoint `j` of the span, at `x` with its taps and geometry, from the cache
    /// (the reference's dots with new cells computed here); `reference` is its row.
    #[expect(clippy::too_many_arguments, reason = "one term's inputs, as the direct evaluation's")]
    pub(crate) fn term(
        &self,
        refs: &mut (Vec<f64>, f64),
        x: Vec3,
        taps: &[Tap],
        geo: &super::TapGeometry,
        reference: &[f32],
        maps: &[MapData],
        free_weight: f32,
    ) -> KeypointTerm {
        let c = reference.len();
        let (dots, rr) = refs;
        if dots.len() < self.cells.len() {
            dots.resize(self.cells.len(), f64::NAN);
        }
        let n = taps.len().min(MAX_TAPS);
        let (mut local, mut w, mut gw) = ([0usize; MAX_TAPS], [0.0f64; MAX_TAPS], [0.0f64; MAX_TAPS]);
        for (k, t) in taps[..n].iter().enumerate() {
            let l = self.index[t.view as usize][t.cell as usize] as usize - 1;
            if dots[l].is_nan() {
                dots[l] = dot(reference, self.row(maps, l, c));
            }
            (local[k], w[k]) = (l, t.weight as f64);
        }
        // (Gw)_t and the quadratic forms.
        for a in 0..n {
            let row = &self.gram[local[a] * self.stride..];
            gw[a] = (0..n).map(|b| row[local[b]] * w[b]).sum();
        }
        let ff: f64 = (0..n).map(|a| w[a] * gw[a]).sum();
        let fr: f64 = (0..n).map(|a| w[a] * dots[local[a]]).sum();
        let dd = (ff - 2.0 * fr + *rr).max(0.0);
        // ∂‖f − f⁰‖/∂x = Σ_taps ∂weight · ((f − f⁰) · A_tap) / ‖f − f⁰‖.
        let g = (0..n).fold(Vec3::ZERO, |g, a| g + taps[a].grad * (gw[a] - dots[local[a]]) as f32);
        finish_term(x, geo, dd as f32, g, ff as f32, fr as f32, *rr as f32, free_weight)
    }
}

/// Per reference row (`channels` wide): its dots with cached cells by local index (NaN until
/// computed; filled by [`SpanCache::term`]) and its squared norm.
pub(crate) fn reference_norms(references: &[f32], channels: usize) -> Vec<(Vec<f64>, f64)> {
    references.chunks_exact(channels.max(1)).map(|r| (Vec::new(), dot(r, r))).collect()
}

/// The geometry and taps of every keypoint at its moved position, in parallel.
pub(crate) fn geometries(
    positions: &[Vec3],
    views: &[ViewData],
    maps: &[MapData],
    params: &FieldParams,
    taps: &mut [Vec<Tap>],
) -> Vec<super::TapGeometry> {
    positions.par_iter().zip(taps.par_iter_mut()).map(|(&x, t)| tap_geometry(x, views, maps, params, t)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dots_are_exact_products_summed() {
        let a: Vec<f32> = (0..37).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..37).map(|i| (i as f32 * 0.91).cos()).collect();
        let want: f64 = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
        assert!((dot(&a, &b) - want).abs() < 1e-12);
    }
}
