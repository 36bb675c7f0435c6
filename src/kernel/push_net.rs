//! The learned push model of `shaders/rollout.wgsl` (part of the rollout contract,
//! [`super::rollout`]): a small graph network over the object's keypoints that predicts each
//! keypoint's displacement for one push, and the step that turns the prediction into the next
//! planar pose. The CPU twin runs [`PushNet::forward`] and `rollout::learned_step`; the shader mirrors
//! them; training (PyTorch, `python/d3fields/sim/learn.py`) writes the weights this reads.
//! The step itself, [`super::rollout::learned_step`], lives with the other models' steps.
//!
//! **The network** (hidden width [`HIDDEN`], every layer float32, ReLU `σ`). The inputs are in
//! the push's frame: origin at its start point, `x` along the push, `y` to its left, `z` up, in
//! units of 10 cm ([`POSITION_SCALE`]), and the push length in units of 20 cm
//! ([`LENGTH_SCALE`]), so a model learned in one place and direction applies everywhere.
//! ```text
//! h_i = σ(W₂ σ(W₁ [x_i, y_i, z_i, L, x_i − x̄, y_i − ȳ] + b₁) + b₂)      (encoder; x̄, ȳ: the centroid)
//! repeat MESSAGE_STEPS times (shared weights):
//!     a_j = A h_j
//!     m_i = mean over neighbours j ≠ i with |p_j − p_i|_xy < RADIUS of σ(a_j + B (p_j − p_i)_xy + c)
//!     h_i = h_i + σ(U [h_i, m_i] + d)
//! δ_i = W₄ σ(W₃ h_i + b₃) + b₄                                           (decoder: dx, dy)
//! ```
//! `δ_i / POSITION_SCALE` is keypoint i's displacement in the push frame. The graph is the
//! radius graph of the keypoints on the table plane ([`RADIUS`]); the pusher enters through
//! every node's position relative to its path, and the object's extent through every node's
//! offset from the keypoints' centroid (a push turns an object by where it meets it relative to
//! its centre, which two message-passing steps over 4 cm would not reach).
//!
//! **The step.** The displaced keypoints are projected onto the nearest planar rigid motion
//! (2D Procrustes: the centroid's translation and the rotation maximising alignment), so the
//! rollout state stays one [`super::rollout::PlanarPose`] per sample, as for the analytic models, and the
//! planner's outputs (an object transform) keep their meaning. The objects pushed here are
//! rigid; the network still learns where contact happens and how much an object slides and turns.
//!
//! **Weights** (`safetensors`, float32, PyTorch's `[out, in]` row-major): `enc1.weight` (H×6),
//! `enc1.bias`, `enc2.weight` (H×H), `enc2.bias`, `msg.a` (H×H), `msg.b` (H×2), `msg.c` (H),
//! `upd.weight` (H×2H), `upd.bias`, `dec1.weight` (H×H), `dec1.bias`, `dec2.weight` (2×H),
//! `dec2.bias` (2), concatenated in that order into [`PushNet::weights`] for the shader.
//!
//! **Ensembles.** A model may hold up to [`MAX_MEMBERS`] such networks, trained apart (other
//! seeds, other resamples of the data), their tensors named `member{k}.enc1.weight` and so on
//! (a file with the plain names holds one). Every member rolls every sample out on its own; where
//! the members disagree the model does not know, and the task cost charges it
//! (`kernel::rollout::ensemble_cost`). The flat weights are the members' one after another.

use glam::{Vec2, Vec3};

/// Hidden width (the shader's `NET_HIDDEN`): small enough that a workgroup's 64 keypoints keep
/// their states in workgroup memory.
pub(crate) const HIDDEN: usize = 16;
/// Inputs per keypoint: push-frame position, push length, offset from the centroid.
pub(crate) const INPUTS: usize = 6;
/// Message-passing steps.
pub(crate) const MESSAGE_STEPS: usize = 2;
/// Neighbour radius on the table plane, metres.
pub(crate) const RADIUS: f32 = 0.04;
/// Positions are fed in units of 10 cm.
pub(crate) const POSITION_SCALE: f32 = 10.0;
/// Push lengths are fed in units of 20 cm.
pub(crate) const LENGTH_SCALE: f32 = 5.0;
/// Most keypoints the learned model rolls out (one workgroup thread each on the GPU).
pub(crate) const MAX_POINTS: usize = 64;
/// Most members of an ensemble (the shader keeps one pose per member in registers).
pub(crate) const MAX_MEMBERS: usize = 8;

/// The tensors in order: name and shape.
#[cfg_attr(not(feature = "internals"), allow(unreachable_pub, reason = "public to the tests through `internals`"))]
pub const TENSORS: [(&str, [usize; 2]); 13] = [
    ("enc1.weight", [HIDDEN, INPUTS]),
    ("enc1.bias", [HIDDEN, 1]),
    ("enc2.weight", [HIDDEN, HIDDEN]),
    ("enc2.bias", [HIDDEN, 1]),
    ("msg.a", [HIDDEN, HIDDEN]),
    ("msg.b", [HIDDEN, 2]),
    ("msg.c", [HIDDEN, 1]),
    ("upd.weight", [HIDDEN, 2 * HIDDEN]),
    ("upd.bias", [HIDDEN, 1]),
    ("dec1.weight", [HIDDEN, HIDDEN]),
    ("dec1.bias", [HIDDEN, 1]),
    ("dec2.weight", [2, HIDDEN]),
    ("dec2.bias", [2, 1]),
];

/// Offsets of the tensors in [`PushNet::weights`] (and the shader's `net` buffer).
pub(crate) const fn offsets() -> [usize; 14] {
    let mut o = [0usize; 14];
    let mut i = 0;
    while i < 13 {
        o[i + 1] = o[i] + TENSORS[i].1[0] * TENSORS[i].1[1];
        i += 1;
    }
    o
}

const OFFSETS: [usize; 14] = offsets();
/// Weights of one member.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub const WEIGHT_COUNT: usize = OFFSETS[13];

/// Why weights are rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PushNetError {
    /// A tensor is missing.
    #[error("push model: tensor '{0}' is missing")]
    Missing(&'static str),
    /// A tensor has another shape.
    #[error("push model: tensor '{name}' has shape {got:?}, expected {want:?} (hidden width {HIDDEN})")]
    Shape {
        /// The tensor.
        name: &'static str,
        /// Its shape.
        got: Vec<usize>,
        /// The shape wanted.
        want: Vec<usize>,
    },
    /// A weight is NaN or infinite.
    #[error("push model: tensor '{0}' holds a non-finite weight")]
    NonFinite(&'static str),
    /// No member, or more than the kernel rolls out.
    #[error("push model: {0} ensemble members, expected 1 to {MAX_MEMBERS} (tensors member0.*, member1.*, ...)")]
    Members(usize),
}

super::weights::tensor_fault_of!(PushNetError);

/// The weights of the learned push model: one network or an ensemble of them.
#[derive(Debug, Clone, PartialEq)]
pub struct PushNet {
    /// The members' flat weights, one after another.
    weights: Vec<f32>,
    /// Per member, the CPU twin's copy of the dense layers, transposed (`in × out`), and the message
    /// layer's `B` split by input: the layers then run over all outputs at once (one vector
    /// register at H = 16) while each output still sums its inputs in order, so the results are
    /// those of the row-major dot products bit for bit.
    host: Vec<HostLayers>,
}

#[derive(Debug, Clone, PartialEq)]
struct HostLayers {
    /// Per tensor index (`TENSORS`), the transposed weights of the dense ones, else empty.
    transposed: Vec<Vec<f32>>,
    bx: [f32; HIDDEN],
    by: [f32; HIDDEN],
}

impl HostLayers {
    fn of(weights: &[f32]) -> Self {
        let tensor = |i: usize| &weights[OFFSETS[i]..OFFSETS[i + 1]];
        let transposed = TENSORS
            .iter()
            .enumerate()
            .map(|(i, (_, [rows, cols]))| {
                if *cols == 1 || i == 5 {
                    return Vec::new(); // biases, and msg.b (split below)
                }
                let w = tensor(i);
                (0..rows * cols).map(|j| w[(j % rows) * cols + j / rows]).collect()
            })
            .collect();
        let b = tensor(5);
        Self { transposed, bx: std::array::from_fn(|k| b[2 * k]), by: std::array::from_fn(|k| b[2 * k + 1]) }
    }
}

/// A dense layer `W x + b` from its transposed weights `wt` (`x.len() × O`), with ReLU when
/// `relu`: each output sums `w·x` over the inputs in order from 0, then adds its bias, as a
/// row-major dot product does.
#[inline(always)]
fn dense<const O: usize>(wt: &[f32], b: Option<&[f32]>, x: &[f32], relu: bool) -> [f32; O] {
    let mut acc = [0.0f32; O];
    for (xk, w) in x.iter().zip(wt.chunks_exact(O)) {
        for o in 0..O {
            acc[o] += w[o] * xk;
        }
    }
    if let Some(b) = b {
        acc.iter_mut().zip(b).for_each(|(o, b)| *o += b);
    }
    if relu {
        acc.iter_mut().for_each(|o| *o = o.max(0.0));
    }
    acc
}

/// [`dense`] over every row of `xs`, four rows at a time: the four rows' sums are independent
/// chains the CPU overlaps (one row's 16 outputs are two vector registers whose sums each wait
/// on the last), while each output still sums its inputs in order, so the results are
/// [`dense`]'s bit for bit.
#[inline(always)]
fn dense_rows<const I: usize, const O: usize>(
    wt: &[f32],
    b: Option<&[f32]>,
    xs: &[[f32; I]],
    relu: bool,
) -> Vec<[f32; O]> {
    /// `acc += w · x`, one vector operation per register of outputs.
    #[inline(always)]
    fn axpy<const O: usize>(acc: &mut [f32; O], w: &[f32; O], x: f32) {
        for o in 0..O {
            acc[o] += w[o] * x;
        }
    }
    let (rows, _) = wt[..I * O].as_chunks::<O>();
    let mut out = Vec::with_capacity(xs.len());
    let mut blocks = xs.as_chunks::<4>().0.iter();
    for [x0, x1, x2, x3] in &mut blocks {
        let (mut a0, mut a1, mut a2, mut a3) = ([0.0f32; O], [0.0f32; O], [0.0f32; O], [0.0f32; O]);
        for (k, w) in rows.iter().enumerate() {
            axpy(&mut a0, w, x0[k]);
            axpy(&mut a1, w, x1[k]);
            axpy(&mut a2, w, x2[k]);
            axpy(&mut a3, w, x3[k]);
        }
        for mut acc in [a0, a1, a2, a3] {
            if let Some(b) = b {
                acc.iter_mut().zip(b).for_each(|(o, b)| *o += b);
            }
            if relu {
                acc.iter_mut().for_each(|o| *o = o.max(0.0));
            }
            out.push(acc);
        }
    }
    out.extend(xs[xs.len() / 4 * 4..].iter().map(|x| dense::<O>(wt, b, x, relu)));
    out
}

impl PushNet {
    /// The model from named tensors (name, shape, values), checked against `TENSORS`; a
    /// bias may be given as a vector (`[n]`) or a column (`[n, 1]`). An ensemble's tensors
    /// are named `member{k}.` and the plain name, for k = 0, 1, ... while `member{k}.enc1.weight`
    /// exists; a model without `member0.enc1.weight` is one network with the plain names.
    pub fn from_tensors<'a>(
        mut get: impl FnMut(&str) -> Option<(&'a [usize], &'a [f32])>,
    ) -> Result<Self, PushNetError> {
        let first = TENSORS[0].0;
        let prefixes: Vec<String> = if get(&format!("member0.{first}")).is_some() {
            (0..=MAX_MEMBERS)
                .map(|k| format!("member{k}."))
                .take_while(|p| get(&format!("{p}{first}")).is_some())
                .collect()
        } else {
            vec![String::new()]
        };
        if prefixes.len() > MAX_MEMBERS {
            return Err(PushNetError::Members(prefixes.len()));
        }
        let mut weights = Vec::with_capacity(WEIGHT_COUNT * prefixes.len());
        for prefix in &prefixes {
            for (name, shape) in TENSORS {
                let values = super::weights::checked(get(&format!("{prefix}{name}")), shape)
                    .map_err(|fault| PushNetError::of(name, fault))?;
                weights.extend_from_slice(values);
            }
        }
        Ok(Self::new(weights))
    }

    fn new(weights: Vec<f32>) -> Self {
        let host = weights.chunks_exact(WEIGHT_COUNT).map(HostLayers::of).collect();
        Self { weights, host }
    }

    /// The model from the flat weights (layout in the module doc; an ensemble's members one
    /// after another), checked.
    pub fn from_flat(weights: Vec<f32>) -> Result<Self, PushNetError> {
        if weights.is_empty() || !weights.len().is_multiple_of(WEIGHT_COUNT) {
            return Err(PushNetError::Shape { name: "all", got: vec![weights.len()], want: vec![WEIGHT_COUNT] });
        }
        if weights.len() / WEIGHT_COUNT > MAX_MEMBERS {
            return Err(PushNetError::Members(weights.len() / WEIGHT_COUNT));
        }
        if weights.iter().any(|v| !v.is_finite()) {
            return Err(PushNetError::NonFinite("all"));
        }
        Ok(Self::new(weights))
    }

    /// The flat weights (the shader's `net` buffer): every member's, one after another.
    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    /// Members of the ensemble (1 for one network).
    pub fn members(&self) -> usize {
        self.host.len()
    }

    fn tensor(&self, member: usize, i: usize) -> &[f32] {
        let base = member * WEIGHT_COUNT;
        &self.weights[base + OFFSETS[i]..base + OFFSETS[i + 1]]
    }

    /// Displacements (push frame, metres) of keypoints at `points` (push frame, metres: x along
    /// the push from its start, y to its left, z up) for a push of `length` metres, by
    /// ensemble member `member` (less than [`Self::members`]).
    pub fn forward(&self, member: usize, points: &[Vec3], length: f32) -> Vec<Vec2> {
        // The same code with 256-bit vectors where the CPU has them (a layer's 16 outputs in
        // two registers; AVX-512 measured no faster). No FMA: products and sums round as the
        // plain build's, bit for bit.
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            #[target_feature(enable = "avx2")]
            unsafe fn wide(net: &PushNet, member: usize, points: &[Vec3], length: f32) -> Vec<Vec2> {
                net.forward_body(member, points, length)
            }
            // SAFETY: the CPU has AVX2 (checked), all `wide` needs.
            return unsafe { wide(self, member, points, length) };
        }
        self.forward_body(member, points, length)
    }

    /// The forward pass, written with plain loops: closures would be compiled apart from
    /// `wide`'s target features, and they hold the work.
    #[inline(always)]
    fn forward_body(&self, member: usize, points: &[Vec3], length: f32) -> Vec<Vec2> {
        let n = points.len();
        if n == 0 {
            return Vec::new();
        }
        let host = &self.host[member];
        let t = |i: usize| self.tensor(member, i);
        let wt = |i: usize| host.transposed[i].as_slice();
        let mut scaled = Vec::with_capacity(n);
        let mut centroid = Vec2::ZERO;
        for p in points {
            let q = *p * POSITION_SCALE;
            centroid += q.truncate();
            scaled.push(q);
        }
        centroid /= n.max(1) as f32;
        let inputs: Vec<[f32; INPUTS]> =
            scaled.iter().map(|p| [p.x, p.y, p.z, length * LENGTH_SCALE, p.x - centroid.x, p.y - centroid.y]).collect();
        let e = dense_rows::<INPUTS, HIDDEN>(wt(0), Some(t(1)), &inputs, true);
        let mut h = dense_rows::<HIDDEN, HIDDEN>(wt(2), Some(t(3)), &e, true);
        // The radius graph, the same for every message step: node i's neighbours are the set
        // bits of its row `near[i * words..]`, read in order of j, each row's tests a branchless
        // loop over the coordinates (which vectorises).
        let r2 = (RADIUS * POSITION_SCALE).powi(2);
        let words = n.div_ceil(64);
        let (xs, ys): (Vec<f32>, Vec<f32>) = scaled.iter().map(|p| (p.x, p.y)).unzip();
        let mut near = vec![0u64; n * words];
        for (i, row) in near.chunks_exact_mut(words).enumerate() {
            let (xi, yi) = (xs[i], ys[i]);
            for (w, bits) in row.iter_mut().enumerate() {
                let (xw, yw) = (&xs[w * 64..n.min(w * 64 + 64)], &ys[w * 64..n.min(w * 64 + 64)]);
                for (k, (x, y)) in xw.iter().zip(yw).enumerate() {
                    let (dx, dy) = (x - xi, y - yi);
                    *bits |= ((dx * dx + dy * dy < r2) as u64) << k;
                }
            }
            row[i / 64] &= !(1u64 << (i % 64));
        }
        // The message σ(a_j + B (p_j − p_i) + c) as σ(a′_j − b_i), with b_i = B p_i per node
        // and a′_j = (a_j + c) + b_j per node and step: one subtraction per edge.
        let (bx, by, c) = (&host.bx, &host.by, t(6));
        let bp: Vec<[f32; HIDDEN]> =
            scaled.iter().map(|p| std::array::from_fn(|k| bx[k] * p.x + by[k] * p.y)).collect();
        let mut cat = vec![[0.0f32; 2 * HIDDEN]; n];
        for _ in 0..MESSAGE_STEPS {
            let mut a = dense_rows::<HIDDEN, HIDDEN>(wt(4), None, &h, false);
            for (aj, bj) in a.iter_mut().zip(&bp) {
                for k in 0..HIDDEN {
                    aj[k] = (aj[k] + c[k]) + bj[k];
                }
            }
            for (i, row) in cat.iter_mut().enumerate() {
                let mut m = [0.0f32; HIDDEN];
                let mut count = 0u32;
                for (w, &bits) in near[i * words..(i + 1) * words].iter().enumerate() {
                    count += bits.count_ones();
                    let mut bits = bits;
                    while bits != 0 {
                        let j = w * 64 + bits.trailing_zeros() as usize;
                        bits &= bits - 1;
                        for k in 0..HIDDEN {
                            m[k] += (a[j][k] - bp[i][k]).max(0.0);
                        }
                    }
                }
                let inv = 1.0 / count.max(1) as f32;
                row[..HIDDEN].copy_from_slice(&h[i]);
                for k in 0..HIDDEN {
                    row[HIDDEN + k] = m[k] * inv;
                }
            }
            let u = dense_rows::<{ 2 * HIDDEN }, HIDDEN>(wt(7), Some(t(8)), &cat, true);
            for (hi, ui) in h.iter_mut().zip(&u) {
                for k in 0..HIDDEN {
                    hi[k] += ui[k];
                }
            }
        }
        let d = dense_rows::<HIDDEN, HIDDEN>(wt(9), Some(t(10)), &h, true);
        dense_rows::<HIDDEN, 2>(wt(11), Some(t(12)), &d, false)
            .iter()
            .map(|o| Vec2::new(o[0], o[1]) / POSITION_SCALE)
            .collect()
    }
}
/// The nearest planar rigid motion taking points `a` to `b` (2D Procrustes on the table
/// plane): (rotation angle, centroid of `a`, centroid of `b`).
pub(crate) fn procrustes(a: &[Vec2], b: &[Vec2]) -> (f32, Vec2, Vec2) {
    let n = a.len().max(1) as f32;
    let ca = a.iter().copied().sum::<Vec2>() / n;
    let cb = b.iter().copied().sum::<Vec2>() / n;
    let (mut cross, mut dot) = (0.0f32, 0.0f32);
    for (p, q) in a.iter().zip(b) {
        let (u, v) = (*p - ca, *q - cb);
        cross += u.x * v.y - u.y * v.x;
        dot += u.x * v.x + u.y * v.y;
    }
    (cross.atan2(dot), ca, cb)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_layout_is_as_documented() {
        assert_eq!(WEIGHT_COUNT, 16 * 6 + 16 + 256 + 16 + 256 + 32 + 16 + 512 + 16 + 256 + 16 + 32 + 2);
        assert!(matches!(PushNet::from_flat(vec![0.0; 3]), Err(PushNetError::Shape { .. })));
        let mut w = vec![0.0; WEIGHT_COUNT];
        w[5] = f32::NAN;
        assert!(matches!(PushNet::from_flat(w), Err(PushNetError::NonFinite(_))));
        assert!(matches!(
            PushNet::from_flat(vec![0.0; WEIGHT_COUNT * (MAX_MEMBERS + 1)]),
            Err(PushNetError::Members(9))
        ));
        assert!(matches!(PushNet::from_flat(vec![0.0; WEIGHT_COUNT + 1]), Err(PushNetError::Shape { .. })));
    }

    /// An ensemble's members are the networks of their weights, by flat layout and by the
    /// `member{k}.` names; a member with a tensor missing is named.
    #[test]
    fn an_ensemble_is_its_members() {
        let mut rng = crate::rng::Rng::new(7);
        let w: Vec<f32> = (0..3 * WEIGHT_COUNT).map(|_| rng.range(-0.5, 0.5)).collect();
        let ens = PushNet::from_flat(w.clone()).unwrap();
        assert_eq!(ens.members(), 3);
        let pts: Vec<Vec3> = (0..12).map(|i| Vec3::new(0.01 * i as f32, 0.005 * (i % 4) as f32, 0.02)).collect();
        let shapes: Vec<Vec<usize>> =
            TENSORS.iter().map(|(_, [r, c])| if *c == 1 { vec![*r] } else { vec![*r, *c] }).collect();
        fn lookup<'a>(w: &'a [f32], shapes: &'a [Vec<usize>], name: &str) -> Option<(&'a [usize], &'a [f32])> {
            let (k, rest) = name.strip_prefix("member")?.split_once('.')?;
            let k: usize = k.parse().ok().filter(|k| *k < 3)?;
            let i = TENSORS.iter().position(|(n, _)| *n == rest)?;
            Some((shapes[i].as_slice(), &w[k * WEIGHT_COUNT + OFFSETS[i]..k * WEIGHT_COUNT + OFFSETS[i + 1]]))
        }
        let by_name = PushNet::from_tensors(|n| lookup(&w, &shapes, n)).unwrap();
        assert_eq!(by_name, ens);
        for k in 0..3 {
            let one = PushNet::from_flat(w[k * WEIGHT_COUNT..(k + 1) * WEIGHT_COUNT].to_vec()).unwrap();
            assert_eq!(ens.forward(k, &pts, 0.1), one.forward(0, &pts, 0.1), "member {k}");
        }
        assert_ne!(ens.forward(0, &pts, 0.1), ens.forward(1, &pts, 0.1));
    }

    /// The forward pass as the module doc writes it, row-major dot products one output at a
    /// time (the shader's order): the vectorised twin must give these numbers bit for bit.
    fn forward_row_major(net: &PushNet, points: &[Vec3], length: f32) -> Vec<Vec2> {
        let t = |i| net.tensor(0, i);
        let layer = |w: &[f32], b: Option<&[f32]>, x: &[f32], relu: bool| -> Vec<f32> {
            w.chunks_exact(x.len())
                .enumerate()
                .map(|(o, row)| {
                    let mut s = 0.0f32;
                    for (a, v) in row.iter().zip(x) {
                        s += a * v;
                    }
                    let s = s + b.map_or(0.0, |b| b[o]);
                    if relu {
                        s.max(0.0)
                    } else {
                        s
                    }
                })
                .collect()
        };
        let p: Vec<Vec3> = points.iter().map(|p| *p * POSITION_SCALE).collect();
        let cen = p.iter().map(|q| q.truncate()).sum::<Vec2>() / p.len() as f32;
        let mut h: Vec<Vec<f32>> = p
            .iter()
            .map(|q| {
                let x = [q.x, q.y, q.z, length * LENGTH_SCALE, q.x - cen.x, q.y - cen.y];
                layer(t(2), Some(t(3)), &layer(t(0), Some(t(1)), &x, true), true)
            })
            .collect();
        let r2 = (RADIUS * POSITION_SCALE).powi(2);
        for _ in 0..MESSAGE_STEPS {
            let a: Vec<Vec<f32>> = h.iter().map(|hj| layer(t(4), None, hj, false)).collect();
            let mut next = h.clone();
            for i in 0..p.len() {
                let (mut m, mut count) = (vec![0.0f32; HIDDEN], 0);
                for j in 0..p.len() {
                    let d = Vec2::new(p[j].x - p[i].x, p[j].y - p[i].y);
                    if j != i && d.length_squared() < r2 {
                        for k in 0..HIDDEN {
                            let b = |q: Vec3| t(5)[2 * k] * q.x + t(5)[2 * k + 1] * q.y;
                            m[k] += ((a[j][k] + t(6)[k]) + b(p[j]) - b(p[i])).max(0.0);
                        }
                        count += 1;
                    }
                }
                let inv = 1.0 / count.max(1) as f32;
                let cat: Vec<f32> = h[i].iter().copied().chain(m.iter().map(|v| v * inv)).collect();
                let u = layer(t(7), Some(t(8)), &cat, true);
                next[i] = h[i].iter().zip(&u).map(|(a, b)| a + b).collect();
            }
            h = next;
        }
        h.iter()
            .map(|hi| {
                let o = layer(t(11), Some(t(12)), &layer(t(9), Some(t(10)), hi, true), false);
                Vec2::new(o[0], o[1]) / POSITION_SCALE
            })
            .collect()
    }

    #[test]
    fn the_vectorised_forward_is_the_row_major_one_bit_for_bit() {
        let mut rng = crate::rng::Rng::new(20261218);
        // 100 keypoints: two words of neighbour bits per keypoint.
        for (n, spread) in [(40, 0.06), (64, 0.1), (100, 0.1), (7, 0.02), (1, 0.0), (0, 0.0)] {
            let net = PushNet::from_flat((0..WEIGHT_COUNT).map(|_| rng.range(-0.5, 0.5)).collect()).unwrap();
            let pts: Vec<Vec3> = (0..n)
                .map(|_| Vec3::new(rng.range(-spread, spread), rng.range(-spread, spread), rng.range(0.0, 0.05)))
                .collect();
            let (got, want) = (net.forward(0, &pts, 0.12), forward_row_major(&net, &pts, 0.12));
            let bits = |v: &[Vec2]| v.iter().flat_map(|p| [p.x.to_bits(), p.y.to_bits()]).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{n} keypoints");
        }
    }

    #[test]
    fn procrustes_recovers_a_rigid_motion() {
        let a: Vec<Vec2> = (0..7).map(|i| Vec2::new(i as f32 * 0.01, (i * i) as f32 * 0.002)).collect();
        let rot = Vec2::from_angle(0.3);
        let b: Vec<Vec2> = a.iter().map(|p| rot.rotate(*p) + Vec2::new(0.05, -0.02)).collect();
        let (theta, ca, cb) = procrustes(&a, &b);
        assert!((theta - 0.3).abs() < 1e-5);
        assert!((rot.rotate(a[3] - ca) + cb - b[3]).length() < 1e-6);
    }
}

#[cfg(test)]
mod shader_constants {
    /// The shader's tensor offsets and sizes are this contract's.
    #[test]
    fn the_shader_uses_the_contracts_offsets() {
        let wgsl = include_str!("../../shaders/rollout.wgsl");
        let value = |name: &str| -> usize {
            let line = wgsl
                .lines()
                .find(|l| l.starts_with(&format!("const {name}: u32 = ")))
                .unwrap_or_else(|| panic!("{name}"));
            line.rsplit(' ').next().unwrap().trim_end_matches(';').trim_end_matches('u').parse().unwrap()
        };
        let names = [
            "ENC1_W", "ENC1_B", "ENC2_W", "ENC2_B", "MSG_A", "MSG_B", "MSG_C", "UPD_W", "UPD_B", "DEC1_W", "DEC1_B",
            "DEC2_W", "DEC2_B",
        ];
        let offsets = super::offsets();
        for (i, n) in names.iter().enumerate() {
            assert_eq!(value(&format!("NET_{n}")), offsets[i], "NET_{n}");
        }
        assert_eq!(value("NET_HIDDEN"), super::HIDDEN);
        assert_eq!(value("NET_WEIGHTS"), super::WEIGHT_COUNT);
        assert_eq!(value("MAX_MEMBERS"), super::MAX_MEMBERS);
        assert_eq!(value("NET_STEPS"), super::MESSAGE_STEPS);
    }
}
