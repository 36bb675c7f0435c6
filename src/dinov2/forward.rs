//! The ViT's forward pass on the host: matrix products through `matrixmultiply`'s packed SGEMM
//! split over the rayon pool by rows, attention a block of query rows at a time (its scores
//! never exceed `ROWS × tokens`), LayerNorm, exact GELU, layer scale. Float32 throughout, the
//! operations in the authors' order.

use rayon::prelude::*;

/// Query rows per attention task (and output rows per SGEMM task): enough rows that each task's
/// products run at the packed kernel's speed, few enough that a 3000-token image gives every
/// core several tasks.
const ROWS: usize = 64;

/// `out (m × n) = a (m × k) · wᵀ + bias`, with `w` an `n × k` row-major weight (PyTorch's
/// `Linear` layout).
pub(super) fn linear(a: &[f32], m: usize, k: usize, w: &[f32], n: usize, bias: Option<&[f32]>) -> Vec<f32> {
    assert!(a.len() == m * k && w.len() == n * k, "linear: shapes disagree");
    let mut out = vec![0f32; m * n];
    out.par_chunks_mut(ROWS * n).enumerate().for_each(|(c, o)| {
        let rows = o.len() / n;
        if let Some(b) = bias {
            o.chunks_exact_mut(n).for_each(|r| r.copy_from_slice(b));
        }
        let a = &a[c * ROWS * k..(c * ROWS + rows) * k];
        // SAFETY: `a` is rows × k (row stride k), `w` read as its transpose k × n (row stride 1,
        // column stride k) and `o` rows × n (row stride n); the lengths were asserted above and
        // the slices do not overlap.
        unsafe {
            matrixmultiply::sgemm(
                rows,
                k,
                n,
                1.0,
                a.as_ptr(),
                k as isize,
                1,
                w.as_ptr(),
                1,
                k as isize,
                if bias.is_some() { 1.0 } else { 0.0 },
                o.as_mut_ptr(),
                n as isize,
                1,
            );
        }
    });
    out
}

/// LayerNorm of each `dim`-wide row (biased variance, `eps` inside the root).
pub(super) fn layer_norm(x: &[f32], dim: usize, w: &[f32], b: &[f32], eps: f32) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(dim * ROWS).zip(x.par_chunks(dim * ROWS)).for_each(|(o, x)| {
        for (o, x) in o.chunks_exact_mut(dim).zip(x.chunks_exact(dim)) {
            let mean = x.iter().sum::<f32>() / dim as f32;
            let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / dim as f32;
            let inv = 1.0 / (var + eps).sqrt();
            for (((o, &v), &w), &b) in o.iter_mut().zip(x).zip(w).zip(b) {
                *o = (v - mean) * inv * w + b;
            }
        }
    });
    out
}

/// Exact GELU, `x/2 · (1 + erf(x/√2))` (PyTorch's default `nn.GELU`).
pub(super) fn gelu(x: &mut [f32]) {
    x.par_iter_mut().for_each(|v| *v = 0.5 * *v * (1.0 + libm::erff(*v * std::f32::consts::FRAC_1_SQRT_2)));
}

/// Multi-head self-attention of `tokens` rows of `qkv` (each `[q | k | v]`, `heads` heads of
/// `head_dim`): `softmax(q kᵀ / √head_dim) v` per head, written as `tokens × heads·head_dim`.
pub(super) fn attention(qkv: &[f32], tokens: usize, heads: usize, head_dim: usize) -> Vec<f32> {
    let dim = heads * head_dim;
    assert_eq!(qkv.len(), tokens * 3 * dim, "attention: shapes disagree");
    let scale = (head_dim as f32).powf(-0.5);
    let mut out = vec![0f32; tokens * dim];
    out.par_chunks_mut(ROWS * dim).enumerate().for_each(|(c, o)| {
        let rows = o.len() / dim;
        let first = c * ROWS;
        let mut scores = vec![0f32; rows * tokens];
        for h in 0..heads {
            // SAFETY: q is rows × head_dim at row stride 3·dim from token `first`, head `h`;
            // k read as its transpose head_dim × tokens (row stride 1, column stride 3·dim);
            // `scores` rows × tokens. Every index stays inside `qkv`, asserted above.
            unsafe {
                matrixmultiply::sgemm(
                    rows,
                    head_dim,
                    tokens,
                    scale,
                    qkv.as_ptr().add(first * 3 * dim + h * head_dim),
                    (3 * dim) as isize,
                    1,
                    qkv.as_ptr().add(dim + h * head_dim),
                    1,
                    (3 * dim) as isize,
                    0.0,
                    scores.as_mut_ptr(),
                    tokens as isize,
                    1,
                );
            }
            for row in scores.chunks_exact_mut(tokens) {
                let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0;
                for v in row.iter_mut() {
                    *v = (*v - max).exp();
                    sum += *v;
                }
                let inv = 1.0 / sum;
                row.iter_mut().for_each(|v| *v *= inv);
            }
            // SAFETY: scores rows × tokens; v tokens × head_dim at row stride 3·dim from head
            // `h`'s value columns; the output's rows × head_dim block of head `h` at row stride
            // dim inside `o` (rows × dim).
            unsafe {
                matrixmultiply::sgemm(
                    rows,
                    tokens,
                    head_dim,
                    1.0,
                    scores.as_ptr(),
                    tokens as isize,
                    1,
                    qkv.as_ptr().add(2 * dim + h * head_dim),
                    (3 * dim) as isize,
                    1,
                    0.0,
                    o.as_mut_ptr().add(h * head_dim),
                    dim as isize,
                    1,
                );
            }
        }
    });
    out
}
