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

/// The tensors in order: name and shape.
pub(crate) const TENSORS: [(&str, [usize; 2]); 13] = [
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
/// Weights in all.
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
}

/// The weights of the learned push model.
#[derive(Debug, Clone, PartialEq)]
pub struct PushNet {
    weights: Vec<f32>,
}

/// A dense layer `W x + b` (W: `out × in`, row-major) written into `out`, with ReLU when `relu`.
#[inline]
fn dense(w: &[f32], b: Option<&[f32]>, x: &[f32], out: &mut [f32], relu: bool) {
    let n_in = x.len();
    for (o, row) in out.iter_mut().zip(w.chunks_exact(n_in)) {
        let mut s = 0.0f32;
        for (a, v) in row.iter().zip(x) {
            s += a * v;
        }
        *o = s;
    }
    if let Some(b) = b {
        out.iter_mut().zip(b).for_each(|(o, b)| *o += b);
    }
    if relu {
        out.iter_mut().for_each(|o| *o = o.max(0.0));
    }
}

impl PushNet {
    /// The model from named tensors (name, shape, values), checked against `TENSORS`; a
    /// bias may be given as a vector (`[n]`) or a column (`[n, 1]`).
    pub fn from_tensors<'a>(
        mut get: impl FnMut(&str) -> Option<(&'a [usize], &'a [f32])>,
    ) -> Result<Self, PushNetError> {
        let mut weights = Vec::with_capacity(WEIGHT_COUNT);
        for (name, shape) in TENSORS {
            let (got, values) = get(name).ok_or(PushNetError::Missing(name))?;
            let as_vector = shape[1] == 1 && got == [shape[0]];
            if !(got == shape || as_vector) || values.len() != shape[0] * shape[1] {
                return Err(PushNetError::Shape {
                    name,
                    got: got.to_vec(),
                    want: if shape[1] == 1 { vec![shape[0]] } else { shape.to_vec() },
                });
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err(PushNetError::NonFinite(name));
            }
            weights.extend_from_slice(values);
        }
        Ok(Self { weights })
    }

    /// The model from the flat weights (layout in the module doc), checked.
    pub fn from_flat(weights: Vec<f32>) -> Result<Self, PushNetError> {
        if weights.len() != WEIGHT_COUNT {
            return Err(PushNetError::Shape { name: "all", got: vec![weights.len()], want: vec![WEIGHT_COUNT] });
        }
        if weights.iter().any(|v| !v.is_finite()) {
            return Err(PushNetError::NonFinite("all"));
        }
        Ok(Self { weights })
    }

    /// The flat weights (the shader's `net` buffer).
    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    fn tensor(&self, i: usize) -> &[f32] {
        &self.weights[OFFSETS[i]..OFFSETS[i + 1]]
    }

    /// Displacements (push frame, metres) of keypoints at `points` (push frame, metres: x along
    /// the push from its start, y to its left, z up) for a push of `length` metres.
    pub fn forward(&self, points: &[Vec3], length: f32) -> Vec<Vec2> {
        let n = points.len();
        let t = |i| self.tensor(i);
        let scaled: Vec<Vec3> = points.iter().map(|p| *p * POSITION_SCALE).collect();
        let centroid = scaled.iter().map(|p| p.truncate()).sum::<Vec2>() / n.max(1) as f32;
        let mut h = vec![[0.0f32; HIDDEN]; n];
        let mut tmp = [0.0f32; HIDDEN];
        for (hi, p) in h.iter_mut().zip(&scaled) {
            let input = [p.x, p.y, p.z, length * LENGTH_SCALE, p.x - centroid.x, p.y - centroid.y];
            dense(t(0), Some(t(1)), &input, &mut tmp, true);
            dense(t(2), Some(t(3)), &tmp, hi, true);
        }
        let r2 = (RADIUS * POSITION_SCALE).powi(2);
        for _ in 0..MESSAGE_STEPS {
            let a: Vec<[f32; HIDDEN]> = h
                .iter()
                .map(|hj| {
                    let mut o = [0.0f32; HIDDEN];
                    dense(t(4), None, hj, &mut o, false);
                    o
                })
                .collect();
            let mut next = h.clone();
            for i in 0..n {
                let mut m = [0.0f32; HIDDEN];
                let mut count = 0u32;
                for j in 0..n {
                    let d = Vec2::new(scaled[j].x - scaled[i].x, scaled[j].y - scaled[i].y);
                    if j == i || d.length_squared() >= r2 {
                        continue;
                    }
                    let (bw, c) = (t(5), t(6));
                    for k in 0..HIDDEN {
                        m[k] += (a[j][k] + bw[2 * k] * d.x + bw[2 * k + 1] * d.y + c[k]).max(0.0);
                    }
                    count += 1;
                }
                let inv = 1.0 / count.max(1) as f32;
                let mut cat = [0.0f32; 2 * HIDDEN];
                cat[..HIDDEN].copy_from_slice(&h[i]);
                for k in 0..HIDDEN {
                    cat[HIDDEN + k] = m[k] * inv;
                }
                dense(t(7), Some(t(8)), &cat, &mut tmp, true);
                for k in 0..HIDDEN {
                    next[i][k] = h[i][k] + tmp[k];
                }
            }
            h = next;
        }
        h.iter()
            .map(|hi| {
                let mut o = [0.0f32; 2];
                dense(t(9), Some(t(10)), hi, &mut tmp, true);
                dense(t(11), Some(t(12)), &tmp, &mut o, false);
                Vec2::new(o[0], o[1]) / POSITION_SCALE
            })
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
        assert_eq!(value("NET_STEPS"), super::MESSAGE_STEPS);
    }
}
