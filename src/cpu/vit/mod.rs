//! CPU twin of `shaders/vit.wgsl`: the vision transformer's forward pass (`kernel::vit`) on the
//! host, with its weights prepared once ([`PreparedVit`]: every `Linear` packed for the matrix
//! kernel). Matrix products through the packed SGEMM of `gemm.rs`
//! split over the rayon pool by rows, attention a block of query rows at a time (its scores
//! never exceed `ROWS × tokens`), LayerNorm, exact GELU, layer scale. Float32 throughout, the
//! operations in the authors' order; `exp` and `erf` are branch-free polynomials (PyTorch's own
//! vectorised CPU kernels use such) so the softmax and GELU loops vectorise instead of calling
//! the C library per element, which was a third of the model's time.

mod gemm;

use std::time::Instant;

use rayon::prelude::*;

use crate::kernel::vit::{head_tokens, VitBatch, VitShape, VitTimings, VitWeights, EPS, PATCH_VALUES};
use gemm::{matmul, Kernel, Out, PackedWeight};

/// Rows per task of a `Linear`, of attention's queries and of a LayerNorm: enough rows that
/// each task's products run at the packed kernel's speed (a task packs only its rows of the
/// input; weights, keys and values are packed once for all tasks), few enough that a 700-token
/// image gives every core several tasks; a multiple of both kernels' tile rows (12 and 6), so
/// only the last task of a batch (or of a view's queries) has a short tile.
const ROWS: usize = 120;

/// Runs `f` compiled for AVX-512 where the CPU has it, else for AVX2 with FMA where it has
/// those (the body is inlined into each; no build fuses a multiply and an add the code does not
/// write as one, so every build gives the same numbers).
macro_rules! dispatch {
    ($body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        unsafe fn wide<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn eight<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        // The build of the packed kernel this CPU runs (`gemm::detected`).
        #[cfg(target_arch = "x86_64")]
        match gemm::detected() {
            // SAFETY: AVX-512F was detected on this CPU.
            Some(Kernel::Avx512) => return unsafe { wide(|| $body) },
            // SAFETY: AVX2 and FMA were detected on this CPU.
            Some(Kernel::Avx2) => return unsafe { eight(|| $body) },
            None => {}
        }
        $body
    }};
}

/// `out (m × n) = a (m × k) · wᵀ + bias`, with `w` a packed `n × k` weight (PyTorch's
/// `Linear` layout), into the caller's buffer (reused across blocks: no page faults).
fn linear_into(a: &[f32], m: usize, k: usize, w: &PackedWeight, bias: &[f32], out: &mut [f32]) {
    let n = bias.len();
    assert!(a.len() == m * k && out.len() == m * n, "linear: shapes disagree");
    out.par_chunks_mut(ROWS * n).enumerate().for_each(|(c, o)| {
        let rows = o.len() / n;
        matmul(&a[c * ROWS * k..(c * ROWS + rows) * k], k, rows, w, o, n, Out::Bias(bias));
    });
}

/// LayerNorm of each `dim`-wide row (biased variance, `eps` inside the root).
fn layer_norm(x: &[f32], dim: usize, w: &[f32], b: &[f32], eps: f32) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    layer_norm_into(x, dim, w, b, eps, &mut out);
    out
}

/// [`layer_norm`] into the caller's buffer.
fn layer_norm_into(x: &[f32], dim: usize, w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    assert_eq!(x.len(), out.len(), "layer norm: shapes disagree");
    out.par_chunks_mut(dim * ROWS).zip(x.par_chunks(dim * ROWS)).for_each(|(o, x)| {
        dispatch!(for (o, x) in o.chunks_exact_mut(dim).zip(x.chunks_exact(dim)) {
            let mean = lane_sum(x, |v| v) / dim as f32;
            let var = lane_sum(x, |v| (v - mean) * (v - mean)) / dim as f32;
            let inv = 1.0 / (var + eps).sqrt();
            for (((o, &v), &w), &b) in o.iter_mut().zip(x).zip(w).zip(b) {
                *o = (v - mean) * inv * w + b;
            }
        })
    });
}

/// `Σ f(v)` over `x` in eight running sums, so the loop vectorises (a single sum is a chain of
/// dependent additions: the compiler may not reorder float addition).
#[inline(always)]
fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut sums = [0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (s, &v) in sums.iter_mut().zip(c) {
            *s += f(v);
        }
    }
    chunks.remainder().iter().fold(sums.iter().sum::<f32>(), |s, &v| s + f(v))
}

/// `eˣ` without a library call, so loops over it vectorise: Cephes' `expf` (range reduction to
/// `[−ln2/2, ln2/2]`, a degree-6 polynomial, the exponent set from bits), within 3·10⁻⁷
/// relative on [−87, 87]; below −87.3 it returns ~2⁻¹²⁶ rather than subnormals, which softmax
/// cannot tell apart. Its callers pass x ≤ 0 (softmax after the row maximum, GELU's e^(−x²)).
///
/// The reduction and the polynomial are written as fused multiply-adds (`mul_add`, one
/// rounding each): the AVX2 and AVX-512 builds run them as FMA instructions, which made the
/// softmax 1.5× faster than separate multiplies and adds, and every build gives the same
/// numbers, since a fused multiply-add is exactly rounded wherever it runs (a CPU without FMA
/// computes it in software, slowly; only x86 CPUs from before 2013 lack it).
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // Adding and subtracting 1.5·2²³ rounds to the nearest integer without a library call.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.336_55, 88.376_26);
    let n = x.mul_add(LOG2E, ROUND) - ROUND;
    let r = n.mul_add(2.121_944_4e-4, n.mul_add(-0.693_359_4, x));
    let z = r * r;
    let p = 1.987_569_1e-4f32
        .mul_add(r, 1.398_199_9e-3)
        .mul_add(r, 8.333_452e-3)
        .mul_add(r, 4.166_579_6e-2)
        .mul_add(r, 1.666_666_5e-1)
        .mul_add(r, 0.5)
        .mul_add(z, r)
        + 1.0;
    // 2ⁿ from bits: 2²³ + n + 127 holds n + 127 in its low mantissa bits (n is an integer in
    // [−126, 127]); `as i32` would saturate and map NaN, which keeps the loop scalar.
    let biased = (n + (127.0 + 8_388_608.0)).to_bits() - 0x4b00_0000;
    p * f32::from_bits(biased << 23)
}

/// `erf(x)` as PyTorch's vectorised CPU kernels compute it (Abramowitz and Stegun 7.1.26,
/// absolute error below 1.5·10⁻⁷; its polynomial in fused multiply-adds), branch-free so it
/// vectorises.
#[inline(always)]
fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / 0.327_591_1f32.mul_add(a, 1.0);
    let r =
        1.061_405_4f32.mul_add(t, -1.453_152).mul_add(t, 1.421_413_8).mul_add(t, -0.284_496_74).mul_add(t, 0.254_829_6);
    (-(r * t)).mul_add(exp(-x * x), 1.0).copysign(x)
}

/// Exact GELU, `x/2 · (1 + erf(x/√2))` (PyTorch's default `nn.GELU`, with its erf), in place.
/// (Applying it to each tile as the matrix kernel stores it measured no faster, on ViT-S or on
/// ViT-L whose hidden layer outgrows the L3.)
fn gelu(x: &mut [f32]) {
    x.par_chunks_mut(1 << 14).for_each(gelu_chunk);
}

fn gelu_chunk(c: &mut [f32]) {
    dispatch!(for v in c.iter_mut() {
        *v = gelu_one(*v);
    })
}

#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// Softmax of each `tokens`-wide row of `scores` in place.
fn softmax_rows(scores: &mut [f32], tokens: usize) {
    // A plain loop: `for_each` would leave the fold out of line, compiled without AVX-512.
    dispatch!(for row in scores.chunks_exact_mut(tokens) {
        softmax(row)
    })
}

/// Softmax of one row in place.
#[inline(always)]
fn softmax(row: &mut [f32]) {
    // Sixteen running maxima and eight sums so both loops vectorise (float max and addition
    // are not reassociated for us); eight lanes of `exp` at a time keep its constants in
    // registers.
    const L: usize = 8;
    let mut maxes = [f32::NEG_INFINITY; 16];
    let mut chunks = row.chunks_exact(16);
    for c in &mut chunks {
        for (m, &v) in maxes.iter_mut().zip(c) {
            *m = if v > *m { v } else { *m };
        }
    }
    let max = chunks.remainder().iter().chain(&maxes).copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sums = [0f32; L];
    let mut chunks = row.chunks_exact_mut(L);
    for c in &mut chunks {
        for (v, s) in c.iter_mut().zip(sums.iter_mut()) {
            *v = exp(*v - max);
            *s += *v;
        }
    }
    let mut sum: f32 = sums.iter().sum();
    for v in chunks.into_remainder() {
        *v = exp(*v - max);
        sum += *v;
    }
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
}

/// Multi-head self-attention of each view's `tokens` rows of `qkv` (each `[q | k | v]`,
/// `heads` heads of `head_dim`; the views one after another): `softmax(q kᵀ / √head_dim) v` per
/// view and head, written into `out` (`views·tokens × heads·head_dim`, overwritten; every column
/// is written, so its old values never matter). Each view's heads' scaled keys and values are
/// packed once (in parallel over views and heads) and shared by every row task of the view.
/// The row tasks of all views run in one parallel pass: per view, a 769-token image's seven
/// tasks (the last a short one) left one of two cores idle for a task's time in every view.
fn attention_into(qkv: &[f32], tokens: usize, heads: usize, head_dim: usize, out: &mut [f32]) {
    let dim = heads * head_dim;
    let views = if tokens == 0 { 0 } else { qkv.len() / (tokens * 3 * dim) };
    assert!(qkv.len() == views * tokens * 3 * dim && out.len() == views * tokens * dim, "attention: shapes disagree");
    let scale = (head_dim as f32).powf(-0.5);
    let packed: Vec<(PackedWeight, PackedWeight)> = (0..views * heads)
        .into_par_iter()
        .map(|vh| {
            let (v, h) = (vh / heads, vh % heads);
            let q = &qkv[v * tokens * 3 * dim..];
            let keys = PackedWeight::from_strided(&q[dim + h * head_dim..], head_dim, tokens, 1, 3 * dim, scale);
            let values = PackedWeight::from_strided(&q[2 * dim + h * head_dim..], tokens, head_dim, 3 * dim, 1, 1.0);
            (keys, values)
        })
        .collect();
    let tasks = out
        .par_chunks_mut(tokens * dim)
        .enumerate()
        .flat_map(|(v, o)| o.par_chunks_mut(ROWS * dim).enumerate().map(move |(c, o)| (v, c * ROWS, o)));
    // One scores buffer per rayon split, reused by its tasks, rather than one per task.
    tasks.for_each_init(Vec::new, |scores, (v, first, o)| {
        let rows = o.len() / dim;
        let q = &qkv[(v * tokens + first) * 3 * dim..];
        scores.clear();
        scores.resize(rows * tokens, 0.0);
        // Both products write their outputs (no zeroing pass over the scores or the output).
        for (h, (keys, values)) in packed[v * heads..(v + 1) * heads].iter().enumerate() {
            matmul(&q[h * head_dim..], 3 * dim, rows, keys, scores, tokens, Out::Set);
            softmax_rows(scores, tokens);
            matmul(scores, tokens, rows, values, &mut o[h * head_dim..], dim, Out::Set);
        }
    });
}

/// A `Linear`: its weight packed for the matrix kernel, and its bias.
#[derive(Debug, Clone)]
struct Linear {
    w: PackedWeight,
    b: Vec<f32>,
}

impl Linear {
    /// From PyTorch's `n × k` weight and `n` bias.
    fn new((w, b): &(Vec<f32>, Vec<f32>), k: usize) -> Self {
        Self { w: PackedWeight::new(w, b.len(), k), b: b.clone() }
    }

    fn apply_into(&self, x: &[f32], rows: usize, k: usize, out: &mut [f32]) {
        linear_into(x, rows, k, &self.w, &self.b, out)
    }
}

#[derive(Debug, Clone)]
struct Block {
    norm1: (Vec<f32>, Vec<f32>),
    qkv: Linear,
    proj: Linear,
    ls1: Vec<f32>,
    norm2: (Vec<f32>, Vec<f32>),
    fc1: Linear,
    fc2: Linear,
    ls2: Vec<f32>,
}

/// A model's weights as the CPU runs them: every matrix packed once.
#[derive(Debug, Clone)]
pub(crate) struct PreparedVit {
    shape: VitShape,
    patch: Linear,
    head: (Vec<f32>, Vec<f32>),
    blocks: Vec<Block>,
    norm: (Vec<f32>, Vec<f32>),
    /// Whether the activations the GPU holds as float16 are rounded to float16 values
    /// (`VitPrecision::F16`).
    f16_activations: bool,
}

impl PreparedVit {
    /// Packs checked weights; `f16_activations` rounds the activations between the GPU's
    /// kernels to float16 as it stores them.
    pub(crate) fn new(w: &VitWeights, f16_activations: bool) -> Self {
        let c = w.shape.width;
        let blocks = w
            .blocks
            .iter()
            .map(|b| Block {
                norm1: b.norm1.clone(),
                qkv: Linear::new(&b.qkv, c),
                proj: Linear::new(&b.proj, c),
                ls1: b.ls1.clone(),
                norm2: b.norm2.clone(),
                fc1: Linear::new(&b.fc1, c),
                fc2: Linear::new(&b.fc2, w.shape.hidden),
                ls2: b.ls2.clone(),
            })
            .collect();
        Self {
            shape: w.shape,
            patch: Linear::new(&w.patch, PATCH_VALUES),
            head: (w.cls.clone(), w.registers.clone()),
            blocks,
            norm: w.norm.clone(),
            f16_activations,
        }
    }

    /// `x_norm_patchtokens` of each view of a checked batch (`patches × C`, row-major), with
    /// where the time went. Every product runs over all the views' tokens together (attention
    /// stays per view), so the matrix kernel sees more rows per weight it streams.
    pub(crate) fn forward(&self, batch: &VitBatch) -> (Vec<Vec<f32>>, VitTimings) {
        let mut timings = VitTimings::default();
        let start = Instant::now();
        let VitShape { width: c, heads, hidden, registers } = self.shape;
        let (views, n_patch) = (batch.views, batch.patches());
        let tokens = self.shape.tokens(n_patch);
        let mut patches = vec![0f32; views * n_patch * c];
        self.patch.apply_into(&batch.columns, views * n_patch, PATCH_VALUES, &mut patches);
        // Where the GPU stores an activation as float16 (`VitPrecision::F16`), the same values.
        let stored = |x: &mut [f32]| {
            if self.f16_activations {
                round_to_f16(x)
            }
        };
        stored(&mut patches);
        let head = head_tokens(&self.head.0, &self.head.1, &batch.cls_pos);
        let mut h = Vec::with_capacity(views * tokens * c);
        for v in 0..views {
            h.extend_from_slice(&head);
            h.extend(patches[v * n_patch * c..(v + 1) * n_patch * c].iter().zip(&batch.pos).map(|(a, b)| a + b));
        }
        let head_dim = c / heads;
        let all = views * tokens;
        timings.embed = start.elapsed();
        // One set of buffers for every block: fresh ones per block cost page faults and zeroing.
        let mut y = vec![0f32; all * c];
        let mut qkv = vec![0f32; all * 3 * c];
        let mut att = vec![0f32; all * c];
        let mut proj = vec![0f32; all * c];
        let mut mid = vec![0f32; all * hidden];
        for b in &self.blocks {
            let t = Instant::now();
            layer_norm_into(&h, c, &b.norm1.0, &b.norm1.1, EPS, &mut y);
            stored(&mut y);
            b.qkv.apply_into(&y, all, c, &mut qkv);
            stored(&mut qkv);
            attention_into(&qkv, tokens, heads, head_dim, &mut att);
            stored(&mut att);
            b.proj.apply_into(&att, all, c, &mut proj);
            add_scaled(&mut h, &proj, &b.ls1, c);
            timings.attention += t.elapsed();
            let t = Instant::now();
            layer_norm_into(&h, c, &b.norm2.0, &b.norm2.1, EPS, &mut y);
            stored(&mut y);
            b.fc1.apply_into(&y, all, c, &mut mid);
            gelu(&mut mid);
            stored(&mut mid);
            b.fc2.apply_into(&mid, all, hidden, &mut proj);
            add_scaled(&mut h, &proj, &b.ls2, c);
            timings.mlp += t.elapsed();
        }
        let t = Instant::now();
        let skip = 1 + registers;
        let out = h
            .chunks_exact(tokens * c)
            .map(|v| layer_norm(&v[skip * c..], c, &self.norm.0, &self.norm.1, EPS))
            .collect();
        timings.norm = t.elapsed();
        timings.total = start.elapsed();
        (out, timings)
    }
}

/// Each value rounded to the nearest float16 (ties to even, as `pack2x16float` rounds on the
/// adapters here), in place.
fn round_to_f16(x: &mut [f32]) {
    x.par_chunks_mut(1 << 14).for_each(|c| c.iter_mut().for_each(|v| *v = half::f16::from_f32(*v).to_f32()));
}

/// `h += gamma ⊙ x` row by row (layer scale and the residual).
fn add_scaled(h: &mut [f32], x: &[f32], gamma: &[f32], c: usize) {
    h.par_chunks_mut(c * ROWS).zip(x.par_chunks(c * ROWS)).for_each(|(h, x)| {
        for (hr, xr) in h.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for ((h, &x), &g) in hr.iter_mut().zip(xr).zip(gamma) {
                *h += g * x;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    #[test]
    fn exp_and_gelu_match_the_library() {
        let mut worst = 0f32;
        for i in -1975..=1975 {
            let x = i as f32 * 0.044;
            let (got, want) = (super::exp(x), x.exp());
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 3e-7, "exp relative error {worst}");
        for i in -800..=800 {
            let x = i as f32 * 0.01;
            let got = super::gelu_one(x);
            let want = 0.5 * x * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2));
            assert!((got - want).abs() < 1e-6, "gelu({x}) = {got} vs {want}");
        }
    }
}
