//! Contract of `shaders/track.wgsl`: one frame's keypoint tracking problem (SPEC §4), its
//! settings, solution and checks, and the rigid-motion math both backends share.
//!
//! Per instance a rigid motion `x' = R(ω)ᵀ (x − c) + c + t` about a pivot `c` is applied to last
//! frame's keypoints and found by Adam on
//! `mean(‖f(x') − f⁰‖) + w_free·mean(max(valid·d(x'), 0)) + w_reg(‖t‖ + ‖ω‖)`; the loss is per
//! instance (each instance's means over its own keypoints and its own regulariser), so tracking
//! an object does not depend on which others are tracked.

use glam::{Mat3, Vec3};

/// Most views a tracking problem may have: the shader keeps each keypoint's taps (four per
/// view) in a workgroup table of `4 · MAX_VIEWS` entries.
pub(crate) const MAX_VIEWS: usize = 16;

/// A fused descriptor shorter than this fraction of its reference has cosine 0.
pub(crate) const VANISHING: f32 = 1e-6;

/// Below this rotation angle (radians) the Rodrigues coefficients come from their series:
/// the closed forms cancel catastrophically in float32 there.
const SMALL_ANGLE: f32 = 0.1;

/// Most Adam iterations one frame may ask for.
pub(crate) const MAX_ITERATIONS: u32 = 100_000;

/// Optimiser settings. Adam's are SPEC §4's; the two weights are not (SPEC §4 has 100 and 1)
/// because those do not track the bundled sequence: a free-space weight of 100 makes sinking
/// the keypoints into the surface cheaper than matching descriptors (every instance sank
/// 2–10 cm), and a regulariser of 1 costs a 12° turn (0.21) more than the descriptor match
/// gains from it (0.06), so rotation was never found. With 1 and 0.01 the moving mug is
/// followed within 1–2 mm mean (tests/tracking.rs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackSettings {
    /// Adam iterations per frame.
    pub iterations: u32,
    /// Adam learning rate (metres and radians per step, roughly).
    pub learning_rate: f32,
    /// Adam β₁.
    pub beta1: f32,
    /// Adam β₂.
    pub beta2: f32,
    /// Adam ε.
    pub epsilon: f32,
    /// Weight of the free-space penalty `mean(max(valid·d, 0))` (SPEC: 100).
    pub free_weight: f32,
    /// Weight of the motion regulariser `‖t‖ + ‖ω‖` (SPEC: 1).
    pub regularizer: f32,
    /// Early stop: an instance stops when its loss has not improved by more than this fraction
    /// of its best for [`Self::patience`] iterations.
    pub tolerance: f32,
    /// Iterations without such an improvement before an instance stops (0: run every iteration).
    pub patience: u32,
}

impl Default for TrackSettings {
    fn default() -> Self {
        Self {
            iterations: 100,
            learning_rate: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            free_weight: 1.0,
            regularizer: 0.01,
            tolerance: 0.0,
            patience: 0,
        }
    }
}

/// A rigid motion: `x' = R(ω)ᵀ (x − c) + c + t` about a pivot `c`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Motion {
    /// Translation (metres).
    pub t: Vec3,
    /// Axis-angle rotation (radians).
    pub omega: Vec3,
}

impl Motion {
    /// The moved point.
    pub fn apply(&self, pivot: Vec3, x: Vec3) -> Vec3 {
        apply_motion(self, pivot, x).0
    }
}

/// One instance's keypoints in a [`TrackProblem`]: `points[begin..end]`, rotated about `pivot`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct InstanceSpan {
    /// First keypoint.
    pub begin: u32,
    /// One past the last.
    pub end: u32,
    /// Rotation centre.
    pub pivot: Vec3,
}

/// One frame's tracking problem for every instance, against a field's frame.
#[derive(Debug, Clone, Copy)]
pub struct TrackProblem<'a> {
    /// Last frame's keypoints, instance after instance.
    pub points: &'a [Vec3],
    /// Their reference descriptors, `points × channels`.
    pub references: &'a [f32],
    /// Descriptor width (the field's feature channels).
    pub channels: usize,
    /// The instances, covering `points` in order.
    pub spans: &'a [InstanceSpan],
    /// Starting motion of each instance (zero in SPEC §4).
    pub start: &'a [Motion],
    /// Optimiser settings.
    pub settings: TrackSettings,
}

/// Why a tracking problem is rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TrackProblemError {
    /// References of another width than the field's descriptors.
    #[error("references have {references} channels, the field's descriptors {field}")]
    Channels {
        /// The problem's width.
        references: usize,
        /// The field's.
        field: usize,
    },
    /// More views than the kernel's tap table holds.
    #[error("tracking supports at most {max} views, the frame has {views}")]
    TooManyViews {
        /// The frame's views.
        views: usize,
        /// `MAX_VIEWS`.
        max: usize,
    },
    /// A reference buffer that is not `points × channels`.
    #[error("{values} reference values for {keypoints} keypoints of {channels} channels")]
    References {
        /// Values given.
        values: usize,
        /// Keypoints.
        keypoints: usize,
        /// Channels.
        channels: usize,
    },
    /// Not one start motion per instance.
    #[error("{motions} start motions for {instances} instances")]
    StartMotions {
        /// Motions given.
        motions: usize,
        /// Instances.
        instances: usize,
    },
    /// A span that is empty, out of order or has a non-finite pivot.
    #[error("instance {instance} spans keypoints {begin}..{end} (pivot {pivot}): spans must be non-empty, in order and cover every keypoint")]
    Span {
        /// The instance.
        instance: usize,
        /// Its first keypoint.
        begin: u32,
        /// One past its last.
        end: u32,
        /// Its pivot.
        pivot: Vec3,
    },
    /// The spans leave keypoints out.
    #[error("the instances cover {covered} of {keypoints} keypoints")]
    Coverage {
        /// Keypoints covered.
        covered: usize,
        /// Keypoints.
        keypoints: usize,
    },
    /// A keypoint is NaN or infinite.
    #[error("keypoint {index} is {point}: keypoints must be finite")]
    Point {
        /// Its index.
        index: usize,
        /// Its value.
        point: Vec3,
    },
    /// A reference or start motion is NaN or infinite.
    #[error("references and start motions must be finite")]
    NonFinite,
    /// An optimiser setting out of range.
    #[error("optimiser setting {name} = {value} {requirement}")]
    Setting {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        requirement: &'static str,
    },
}

impl TrackProblem<'_> {
    /// Checks the problem against a frame with `channels` descriptor channels and `views` views.
    pub fn check(&self, channels: usize, views: usize) -> Result<(), TrackProblemError> {
        use TrackProblemError as E;
        if self.channels != channels {
            return Err(E::Channels { references: self.channels, field: channels });
        }
        if views > MAX_VIEWS {
            return Err(E::TooManyViews { views, max: MAX_VIEWS });
        }
        if Some(self.references.len()) != self.points.len().checked_mul(channels) {
            return Err(E::References { values: self.references.len(), keypoints: self.points.len(), channels });
        }
        if self.start.len() != self.spans.len() {
            return Err(E::StartMotions { motions: self.start.len(), instances: self.spans.len() });
        }
        let mut next = 0u32;
        for (instance, s) in self.spans.iter().enumerate() {
            if s.begin != next || s.end <= s.begin || !s.pivot.is_finite() {
                return Err(E::Span { instance, begin: s.begin, end: s.end, pivot: s.pivot });
            }
            next = s.end;
        }
        if next as usize != self.points.len() {
            return Err(E::Coverage { covered: next as usize, keypoints: self.points.len() });
        }
        if let Some(index) = self.points.iter().position(|p| !p.is_finite()) {
            return Err(E::Point { index, point: self.points[index] });
        }
        if self.references.iter().any(|r| !r.is_finite())
            || self.start.iter().any(|m| !(m.t.is_finite() && m.omega.is_finite()))
        {
            return Err(E::NonFinite);
        }
        self.settings.check()
    }
}

impl TrackSettings {
    /// Checks the settings: iterations at most `MAX_ITERATIONS`, a positive learning rate
    /// and ε, β in [0, 1), non-negative finite weights.
    pub fn check(&self) -> Result<(), TrackProblemError> {
        let bad =
            |name, value: f32, requirement| Err(TrackProblemError::Setting { name, value: value as f64, requirement });
        if self.iterations > MAX_ITERATIONS {
            return Err(TrackProblemError::Setting {
                name: "iterations",
                value: self.iterations as f64,
                requirement: "must be at most 100000",
            });
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return bad("learning_rate", self.learning_rate, "must be positive and finite");
        }
        for (name, v) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&v) {
                return bad(name, v, "must be in [0, 1)");
            }
        }
        if !(self.epsilon > 0.0 && self.epsilon.is_finite()) {
            return bad("epsilon", self.epsilon, "must be positive and finite");
        }
        for (name, v) in
            [("free_weight", self.free_weight), ("regularizer", self.regularizer), ("tolerance", self.tolerance)]
        {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(name, v, "must be non-negative and finite");
            }
        }
        Ok(())
    }
}

/// The loss terms of one keypoint at its moved position.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KeypointTerm {
    /// The moved position.
    pub point: Vec3,
    /// `‖f(x') − f⁰‖` (the reference's norm when unseen: its fused descriptor is zero).
    pub desc: f32,
    /// `max(valid · d(x'), 0)`.
    pub free: f32,
    /// Gradient of `desc + free_weight · free` with respect to the position, which is also
    /// the gradient with respect to the instance's translation.
    pub grad_x: Vec3,
    /// ...with respect to its rotation vector.
    pub grad_omega: Vec3,
    /// Views that see the point (0: not valid).
    pub views: u32,
    /// Cosine similarity of `f(x')` and `f⁰` (0 when unseen or when `f(x')` vanishes, shorter
    /// than `VANISHING` of `f⁰`).
    pub cosine: f32,
}

/// What a backend's tracking run gives.
#[derive(Debug, Clone, Default)]
pub struct TrackSolution {
    /// Final motion of each instance: the iterate of lowest loss.
    pub motions: Vec<Motion>,
    /// Each keypoint's terms at the final motion.
    pub terms: Vec<KeypointTerm>,
    /// Loss of each instance before each step and after the last: `(iterations + 1) × instances`.
    pub loss: Vec<f32>,
    /// Where the time went.
    pub timings: TrackTimings,
}

/// Solutions are equal when their motions, terms and losses are (not their timings).
impl PartialEq for TrackSolution {
    fn eq(&self, o: &Self) -> bool {
        (&self.motions, &self.terms, &self.loss) == (&o.motions, &o.terms, &o.loss)
    }
}

/// Where a tracking run's time went. Fields a backend cannot separate stay zero.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TrackTimings {
    /// Writing the problem to the device (GPU).
    pub upload: std::time::Duration,
    /// The whole optimisation: every iteration's terms and Adam steps (on the GPU, the
    /// submission until its completion).
    pub compute: std::time::Duration,
    /// Of `compute`, on the CPU: evaluating keypoint terms.
    pub terms: std::time::Duration,
    /// Of `compute`, on the CPU: dot products of newly tapped map cells (cached evaluation).
    pub cache: std::time::Duration,
    /// Of `compute`, on the CPU: instance losses and Adam steps.
    pub adam: std::time::Duration,
    /// Reading the solution back (GPU).
    pub readback: std::time::Duration,
    /// The device's own time for the kernels (GPU timestamp queries), where the device has
    /// them.
    pub kernel: Option<std::time::Duration>,
}

/// `(a, b, α, β)` of Rodrigues' formula `R(φ) y = y + a (φ × y) + b φ × (φ × y)`, with
/// `a = sin θ / θ`, `b = (1 − cos θ) / θ²`, `α = a'(θ) / θ` and `β = b'(θ) / θ`.
#[inline]
fn rodrigues_coefficients(theta2: f32) -> (f32, f32, f32, f32) {
    if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        let t4 = theta2 * theta2;
        (
            1.0 - theta2 / 6.0 + t4 / 120.0,
            0.5 - theta2 / 24.0 + t4 / 720.0,
            -1.0 / 3.0 + theta2 / 30.0 - t4 / 840.0,
            -1.0 / 12.0 + theta2 / 180.0 - t4 / 6720.0,
        )
    } else {
        let theta = theta2.sqrt();
        let (s, c) = theta.sin_cos();
        let half = (0.5 * theta).sin();
        let one_minus_cos = 2.0 * half * half;
        (
            s / theta,
            one_minus_cos / theta2,
            (theta * c - s) / (theta2 * theta),
            (theta * s - 2.0 * one_minus_cos) / (theta2 * theta2),
        )
    }
}

/// `R(φ) y` for the axis-angle vector `φ`.
#[inline]
pub(crate) fn rotate(phi: Vec3, y: Vec3) -> Vec3 {
    let (a, b, _, _) = rodrigues_coefficients(phi.length_squared());
    let c = phi.cross(y);
    y + a * c + b * phi.cross(c)
}

/// `∂(R(φ) y) / ∂φ` (columns: derivatives along φ's components).
#[inline]
pub(crate) fn rotate_jacobian(phi: Vec3, y: Vec3) -> Mat3 {
    let (a, b, alpha, beta) = rodrigues_coefficients(phi.length_squared());
    let c = phi.cross(y);
    let cc = phi.cross(c);
    let outer = |u: Vec3, v: Vec3| Mat3::from_cols(u * v.x, u * v.y, u * v.z);
    // ∂(φ × y)/∂φ = −[y]×, whose columns are e_k × y.
    let minus_skew_y = Mat3::from_cols(Vec3::X.cross(y), Vec3::Y.cross(y), Vec3::Z.cross(y));
    let d_cc = Mat3::from_diagonal(Vec3::splat(phi.dot(y))) + outer(phi, y) - outer(y, phi) * 2.0;
    minus_skew_y * a + outer(c, phi) * alpha + d_cc * b + outer(cc, phi) * beta
}

/// The moved keypoint `x' = R(ω)ᵀ (x − c) + c + t` (SPEC §4 with the pivot `c`; `c = 0` is
/// the world-origin form) and `∂x'/∂ω`.
#[inline]
pub(crate) fn apply_motion(motion: &Motion, pivot: Vec3, x: Vec3) -> (Vec3, Mat3) {
    let y = x - pivot;
    // R(ω)ᵀ = R(−ω), so ∂x'/∂ω = −(∂R(φ)y/∂φ at φ = −ω).
    (rotate(-motion.omega, y) + pivot + motion.t, rotate_jacobian(-motion.omega, y) * -1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_matches_an_axis_rotation_and_its_jacobian_matches_differences() {
        let phi = Vec3::new(0.0, 0.0, 0.5);
        let y = Vec3::new(1.0, 0.0, 0.3);
        let r = rotate(phi, y);
        assert!((r - Vec3::new(0.5f32.cos(), 0.5f32.sin(), 0.3)).length() < 1e-6, "{r}");
        for phi in [Vec3::ZERO, Vec3::new(0.01, -0.02, 0.03), Vec3::new(0.05, 0.06, -0.04), Vec3::new(0.4, -0.9, 1.3)] {
            let j = rotate_jacobian(phi, y);
            let h = 1e-3;
            for k in 0..3 {
                let mut e = Vec3::ZERO;
                e[k] = h;
                let fd = (rotate(phi + e, y) - rotate(phi - e, y)) / (2.0 * h);
                assert!((fd - j.col(k)).length() < 2e-3, "phi {phi} axis {k}: fd {fd} vs {}", j.col(k));
            }
        }
    }
}
