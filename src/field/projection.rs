//! Fitting, saving and loading descriptor projections (the type and its contract are
//! `kernel::project_maps`): [`Projection::pca`] fits the principal directions of a frame's
//! descriptor cells (centred for the fit only); a projection round-trips through a `(k, C)`
//! float32 `.npy`, so colours stay consistent across frames and scenes.

use std::path::Path;

use rayon::prelude::*;

use crate::frame::Frame;
use crate::kernel::{FieldError, Projection};
use crate::scene::SceneError;

/// Descriptor cells sampled from a frame for a PCA fit: enough for stable leading directions,
/// few enough that the fit costs about one field query.
const PCA_SAMPLE_CELLS: usize = 4096;
/// Subspace iterations of the PCA fit; the leading directions of descriptor maps are well
/// separated, and more iterations changed the demo's colouring by less than 1e-4.
const PCA_ITERATIONS: usize = 12;

impl Projection {
    /// Saves the matrix as a `(k, C)` float32 `.npy`, so colours stay consistent across frames
    /// and scenes.
    pub fn save(&self, path: &Path) -> Result<(), crate::io::FileError> {
        crate::io::npy::write(path, &[self.out_channels(), self.in_channels()], self.matrix())
    }

    /// Loads a `(k, C)` `.npy` matrix; `channels` is the descriptor width it must take.
    pub fn load(path: &Path, channels: usize) -> Result<Self, SceneError> {
        let a = crate::io::npy::NpyArray::read(path)?;
        let bad = |problem: String| SceneError::format(path, problem);
        if a.shape.len() != 2 {
            return Err(bad(format!("a projection has shape (k, C), found {:?}", a.shape)));
        }
        if a.shape[1] != channels {
            return Err(bad(format!("projection takes {} channels but the descriptors have {channels}", a.shape[1])));
        }
        Self::new(a.shape[0], a.shape[1], a.to_f32()).map_err(|e| bad(e.to_string()))
    }

    /// The first `k` principal directions of the frame's descriptor cells (a deterministic
    /// sample of at most `PCA_SAMPLE_CELLS` cells over all views), strongest first, each
    /// signed so that its largest entry is positive.
    pub fn pca(frame: &Frame, k: usize) -> Result<Self, FieldError> {
        let c = frame.feature_channels().ok_or(FieldError::NoFeatures)?;
        if k == 0 || k > c {
            return Err(FieldError::BadProjection(format!("PCA to {k} components of {c}-channel descriptors")));
        }
        let maps: Vec<_> = frame.views().iter().filter_map(|v| v.features.as_ref()).collect();
        let total: usize = maps.iter().map(|m| m.data.len() / c).sum();
        let stride = total.div_ceil(PCA_SAMPLE_CELLS).max(1);
        let mut rows: Vec<f32> = Vec::with_capacity(PCA_SAMPLE_CELLS * c);
        let mut index = 0usize;
        for m in &maps {
            for cell in m.data.chunks_exact(c) {
                if index.is_multiple_of(stride) {
                    rows.extend_from_slice(cell);
                }
                index += 1;
            }
        }
        Self::pca_of_rows(rows, c, k)
    }

    /// The first `k` principal directions of descriptor rows (`rows` is `n × c`, row-major),
    /// strongest first, each signed so that its largest entry is positive.
    pub fn pca_of_rows(mut rows: Vec<f32>, c: usize, k: usize) -> Result<Self, FieldError> {
        if c == 0 || k == 0 || k > c || rows.len() < c || !rows.len().is_multiple_of(c) {
            return Err(FieldError::BadProjection(format!(
                "PCA to {k} components of {} values in rows of {c}",
                rows.len()
            )));
        }
        let n = rows.len() / c;
        let mut mean = vec![0.0f32; c];
        for r in rows.chunks_exact(c) {
            axpy(&mut mean, 1.0 / n as f32, r);
        }
        rows.par_chunks_exact_mut(c).for_each(|r| r.iter_mut().zip(&mean).for_each(|(v, m)| *v -= m));

        // Block power iteration on XᵀX, then Rayleigh–Ritz to order and separate the directions.
        let mut q: Vec<f32> = (0..k * c)
            .map(|i| {
                let h = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                ((h >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect();
        orthonormalize(&mut q, c);
        for _ in 0..PCA_ITERATIONS {
            q = gram_times(&rows, &q, c);
            orthonormalize(&mut q, c);
        }
        let aq = gram_times(&rows, &q, c);
        let mut small: Vec<f64> = vec![0.0; k * k];
        for i in 0..k {
            for j in 0..k {
                small[i * k + j] = dot(&q[i * c..(i + 1) * c], &aq[j * c..(j + 1) * c]) as f64;
            }
        }
        let (values, vectors) = jacobi_eigen(&mut small, k);
        let mut order: Vec<usize> = (0..k).collect();
        order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
        let mut matrix = vec![0.0f32; k * c];
        for (out, &e) in order.iter().enumerate() {
            let row = &mut matrix[out * c..(out + 1) * c];
            for j in 0..k {
                axpy(row, vectors[j * k + e] as f32, &q[j * c..(j + 1) * c]);
            }
            let big = row.iter().copied().fold(0.0f32, |a, v| if v.abs() > a.abs() { v } else { a });
            if big < 0.0 {
                row.iter_mut().for_each(|v| *v = -*v);
            }
        }
        Self::new(k, c, matrix)
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    y.iter_mut().zip(x).for_each(|(y, x)| *y += a * x);
}

/// `XᵀX Q` for the rows X (n × c) and the k vectors Q (k × c, row per vector).
fn gram_times(rows: &[f32], q: &[f32], c: usize) -> Vec<f32> {
    let k = q.len() / c;
    rows.par_chunks(c * 256)
        .map(|block| {
            let mut acc = vec![0.0f32; k * c];
            for r in block.chunks_exact(c) {
                for j in 0..k {
                    let s = dot(r, &q[j * c..(j + 1) * c]);
                    axpy(&mut acc[j * c..(j + 1) * c], s, r);
                }
            }
            acc
        })
        .reduce(
            || vec![0.0f32; k * c],
            |mut a, b| {
                axpy(&mut a, 1.0, &b);
                a
            },
        )
}

/// Modified Gram–Schmidt on the rows of `q` (each `c` long).
fn orthonormalize(q: &mut [f32], c: usize) {
    let k = q.len() / c;
    for i in 0..k {
        let (done, rest) = q.split_at_mut(i * c);
        let v = &mut rest[..c];
        for j in 0..i {
            let u = &done[j * c..(j + 1) * c];
            let s = dot(u, v);
            axpy(v, -s, u);
        }
        let norm = dot(v, v).sqrt();
        if norm > 1e-20 {
            v.iter_mut().for_each(|x| *x /= norm);
        } else {
            // A degenerate direction (rank below k): replace by a unit axis, re-orthogonalised
            // on the next pass.
            v.iter_mut().enumerate().for_each(|(t, x)| *x = if t == i % c { 1.0 } else { 0.0 });
        }
    }
}

/// Eigen-decomposition of a symmetric k × k matrix by cyclic Jacobi rotations: the eigenvalues
/// and the eigenvectors as the columns of a row-major matrix.
fn jacobi_eigen(a: &mut [f64], k: usize) -> (Vec<f64>, Vec<f64>) {
    let mut v = vec![0.0f64; k * k];
    (0..k).for_each(|i| v[i * k + i] = 1.0);
    for _sweep in 0..64 {
        let off: f64 = (0..k)
            .flat_map(|i| (0..k).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * k + j].powi(2))
            .sum();
        let diag: f64 = (0..k).map(|i| a[i * k + i].powi(2)).sum();
        if off <= 1e-24 * diag.max(1e-300) {
            break;
        }
        for p in 0..k {
            for q in p + 1..k {
                let apq = a[p * k + q];
                if apq.abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q * k + q] - a[p * k + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let cs = 1.0 / (t * t + 1.0).sqrt();
                let sn = t * cs;
                for r in 0..k {
                    let (arp, arq) = (a[r * k + p], a[r * k + q]);
                    a[r * k + p] = cs * arp - sn * arq;
                    a[r * k + q] = sn * arp + cs * arq;
                }
                for r in 0..k {
                    let (apr, aqr) = (a[p * k + r], a[q * k + r]);
                    a[p * k + r] = cs * apr - sn * aqr;
                    a[q * k + r] = sn * apr + cs * aqr;
                }
                for r in 0..k {
                    let (vrp, vrq) = (v[r * k + p], v[r * k + q]);
                    v[r * k + p] = cs * vrp - sn * vrq;
                    v[r * k + q] = sn * vrp + cs * vrq;
                }
            }
        }
    }
    ((0..k).map(|i| a[i * k + i]).collect(), v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobi_diagonalises() {
        let mut a = vec![4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 1.0];
        let orig = a.clone();
        let (vals, vecs) = jacobi_eigen(&mut a, 3);
        for e in 0..3 {
            for i in 0..3 {
                let av: f64 = (0..3).map(|j| orig[i * 3 + j] * vecs[j * 3 + e]).sum();
                assert!((av - vals[e] * vecs[i * 3 + e]).abs() < 1e-9);
            }
        }
    }
}
