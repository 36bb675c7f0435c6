//! Contract of `shaders/grasp.wgsl`: scoring a batch of parallel-jaw grasp candidates against a
//! frame's fused distance (SPEC §2's `d`), one candidate per workgroup on the GPU.
//!
//! A candidate is a gripper pose: its centre (between the pads), the closing direction `c` (the
//! fingers close along ±c) and the approach direction `a` (the hand moves along +a to reach the
//! centre; `a ⟂ c`). In the gripper frame x = c, y = a × c, z = a. The [`template`] places
//! [`TEMPLATE`] points in that frame: [`LINE`] on the closing line between the open fingers,
//! then the two open fingers' volumes and the palm behind them. Per candidate the kernel fuses
//! the distance at every template point and reduces:
//! - **contacts** ([`contacts`]): walking the closing line in from each open finger, the first
//!   sample at or below the surface (`d ≤ 0`) and the one before it give the contact by linear
//!   interpolation; the line must start free at both fingers (else the object is wider than the
//!   opening, or something sits where a finger opens) and must meet a surface;
//! - **antipodality**: the field's normal at each contact (the central-difference gradient of
//!   `d` at [`GraspProblem::normal_step`], normalised) against the direction the finger pushes:
//!   `cos_a = n_a · (−c)` at the contact on the −c side, `cos_b = n_b · c` on the other;
//! - **clearance**: the smallest fused distance over the finger and palm samples (unseen
//!   samples count as free): below zero a finger or the palm would be inside a surface (another
//!   object, the table) as it comes down open.
//!
//! The CPU twin is `cpu::grasp`; both call [`contacts`] and [`finish`] here.

use glam::Vec3;

/// Samples on the closing line.
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub const LINE: usize = 32;
/// Template points per candidate: the line, then 32 per finger and 32 on the palm.
pub(crate) const TEMPLATE: usize = 128;
/// Points each finger's volume is sampled at.
pub(crate) const FINGER_SAMPLES: usize = 32;
/// Points the palm is sampled at.
pub(crate) const PALM_SAMPLES: usize = TEMPLATE - LINE - 2 * FINGER_SAMPLES;
// The template's loops below: 2 × 2 × 8 per finger, 4 × 2 × 4 on the palm.
const _: () = assert!(FINGER_SAMPLES == 2 * 2 * 8 && PALM_SAMPLES == 4 * 2 * 4);
/// Distance taps of the two contact normals (± a step on three axes each).
pub(crate) const NORMAL_TAPS: usize = 12;

/// A parallel-jaw gripper's geometry (metres), in the gripper frame of the module doc.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// Widest opening between the pads.
    pub max_opening: f32,
    /// A finger's thickness along the closing direction.
    pub finger_thickness: f32,
    /// A finger's width across it (along y).
    pub finger_width: f32,
    /// A finger's length along the approach, from its tip to the palm.
    pub finger_length: f32,
    /// How far the fingertips reach past the grasp centre along the approach.
    pub tip_past: f32,
    /// The palm's extent along x, y and z (behind the fingers' base).
    pub palm: Vec3,
}

impl Default for Gripper {
    /// The Franka Emika hand: 8 cm stroke, fingers about 1 × 2 cm in section and 5.4 cm long
    /// from the palm, the pads' centre 1 cm above the tips, the hand body 20.4 × 6.3 × 6 cm.
    fn default() -> Self {
        Self {
            max_opening: 0.08,
            finger_thickness: 0.01,
            finger_width: 0.02,
            finger_length: 0.054,
            tip_past: 0.01,
            palm: Vec3::new(0.204, 0.063, 0.06),
        }
    }
}

/// The [`TEMPLATE`] points of `gripper` in its frame (module doc): the closing line from
/// `−max_opening/2` to `+max_opening/2`, then the −x finger, the +x finger (2 × 2 × 8 samples
/// each, open), then the palm (4 × 2 × 4).
pub(crate) fn template(gripper: &Gripper) -> Vec<Vec3> {
    let h = gripper.max_opening / 2.0;
    let mut out = Vec::with_capacity(TEMPLATE);
    for i in 0..LINE {
        out.push(Vec3::new(line_offset(h, i), 0.0, 0.0));
    }
    let (t, w) = (gripper.finger_thickness, gripper.finger_width);
    let tip = gripper.tip_past;
    let base = tip - gripper.finger_length;
    let lerp = |a: f32, b: f32, k: usize, n: usize| a + (b - a) * (k as f32 + 0.5) / n as f32;
    for side in [-1.0f32, 1.0] {
        for ix in 0..2 {
            for iy in 0..2 {
                for iz in 0..8 {
                    let x = side * (h + lerp(0.0, t, ix, 2));
                    out.push(Vec3::new(x, lerp(-w / 2.0, w / 2.0, iy, 2), lerp(tip, base, iz, 8)));
                }
            }
        }
    }
    let p = gripper.palm;
    for ix in 0..4 {
        for iy in 0..2 {
            for iz in 0..4 {
                out.push(Vec3::new(
                    lerp(-p.x / 2.0, p.x / 2.0, ix, 4),
                    lerp(-p.y / 2.0, p.y / 2.0, iy, 2),
                    lerp(base, base - p.z, iz, 4),
                ));
            }
        }
    }
    out
}

/// The closing-line sample `i`'s offset along x for a half opening `h`.
#[inline]
pub(crate) fn line_offset(h: f32, i: usize) -> f32 {
    -h + 2.0 * h * i as f32 / (LINE - 1) as f32
}

/// A candidate pose (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspPose {
    /// The grasp centre, world.
    pub centre: Vec3,
    /// Unit closing direction.
    pub closing: Vec3,
    /// Unit approach direction, perpendicular to `closing`.
    pub approach: Vec3,
}

impl GraspPose {
    /// The world point of gripper-frame point `q`.
    #[inline]
    pub fn apply(&self, q: Vec3) -> Vec3 {
        let side = self.approach.cross(self.closing);
        self.centre + self.closing * q.x + side * q.y + self.approach * q.z
    }
}

/// A batch of candidates to score.
#[derive(Debug, Clone, Copy)]
pub struct GraspProblem<'a> {
    /// The candidates.
    pub poses: &'a [GraspPose],
    /// The gripper.
    pub gripper: Gripper,
    /// Central-difference step of the contact normals (metres).
    pub normal_step: f32,
}

/// Why a candidate has no grasp (or that it has one).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum GraspCode {
    /// Both contacts found.
    Contact = 0,
    /// The closing line is not free where a finger opens (the object is wider than the
    /// opening, or something is in the way).
    Blocked = 1,
    /// The closing line meets no surface.
    Empty = 2,
}

impl GraspCode {
    /// The code the kernel writes.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Contact),
            1 => Some(Self::Blocked),
            2 => Some(Self::Empty),
            _ => None,
        }
    }
}

/// One candidate's score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspScore {
    /// Whether both contacts were found.
    pub code: GraspCode,
    /// The contacts' offsets along the closing direction from the centre (−x side, +x side).
    pub contacts: [f32; 2],
    /// Antipodality at each contact (module doc), 0 where a normal is unknown.
    pub cosines: [f32; 2],
    /// Smallest fused distance over the fingers and the palm (metres).
    pub clearance: f32,
}

impl GraspScore {
    /// The width between the contacts.
    pub fn width(&self) -> f32 {
        self.contacts[1] - self.contacts[0]
    }
}

/// The contacts on the closing line from its fused distances `d` and validity (module doc):
/// `Ok([x_a, x_b])` offsets, or the code saying why not. `h` is half the opening.
pub(crate) fn contacts(d: &[f32], valid: &[bool], h: f32) -> Result<[f32; 2], GraspCode> {
    let inside = |i: usize| valid[i] && d[i] <= 0.0;
    if inside(0) || inside(LINE - 1) {
        return Err(GraspCode::Blocked);
    }
    let crossing = |from: usize, to: usize| {
        let (x0, x1) = (line_offset(h, from), line_offset(h, to));
        // d[from] > 0 (free) and d[to] <= 0; an unseen `from` (far) puts the contact at `from`.
        let d0 = if valid[from] { d[from] } else { 0.0 };
        let s = if d0 - d[to] > 0.0 { d0 / (d0 - d[to]) } else { 1.0 };
        x0 + (x1 - x0) * s
    };
    let a = (1..LINE).find(|&i| inside(i)).map(|i| crossing(i - 1, i));
    let b = (0..LINE - 1).rev().find(|&i| inside(i)).map(|i| crossing(i + 1, i));
    match (a, b) {
        (Some(a), Some(b)) => Ok([a, b]),
        _ => Err(GraspCode::Empty),
    }
}

/// The world points whose fused distances give the two contact normals: for contact `j` and
/// axis `k`, `taps[6j + 2k]` at `+step` and `taps[6j + 2k + 1]` at `−step`.
pub(crate) fn normal_taps(pose: &GraspPose, contacts: [f32; 2], step: f32) -> [Vec3; NORMAL_TAPS] {
    let mut out = [Vec3::ZERO; NORMAL_TAPS];
    for (j, &x) in contacts.iter().enumerate() {
        let p = pose.centre + pose.closing * x;
        for k in 0..3 {
            let e = Vec3::AXES[k] * step;
            out[6 * j + 2 * k] = p + e;
            out[6 * j + 2 * k + 1] = p - e;
        }
    }
    out
}

/// The score from the contacts, the normal taps' distances (`d`, `valid`, as [`normal_taps`]
/// orders them) and the clearance.
pub(crate) fn finish(pose: &GraspPose, contacts: [f32; 2], d: &[f32], valid: &[bool], clearance: f32) -> GraspScore {
    let mut cosines = [0.0f32; 2];
    for (j, cos) in cosines.iter_mut().enumerate() {
        if valid[6 * j..6 * j + 6].iter().all(|&v| v) {
            let g = Vec3::new(d[6 * j] - d[6 * j + 1], d[6 * j + 2] - d[6 * j + 3], d[6 * j + 4] - d[6 * j + 5]);
            let len = g.length();
            if len > 0.0 {
                let push = if j == 0 { -pose.closing } else { pose.closing };
                *cos = g.dot(push) / len;
            }
        }
    }
    GraspScore { code: GraspCode::Contact, contacts, cosines, clearance }
}

/// The score of a candidate with no contacts.
pub(crate) fn failed(code: GraspCode, clearance: f32) -> GraspScore {
    GraspScore { code, contacts: [0.0; 2], cosines: [0.0; 2], clearance }
}

/// The clearance of the collision samples' distances: the smallest seen one, `far` (the field's
/// distance of unseen points) when none is seen.
pub(crate) fn clearance(d: &[f32], valid: &[bool], far: f32) -> f32 {
    d.iter().zip(valid).filter(|(_, &v)| v).map(|(&d, _)| d).fold(far, f32::min)
}

/// Why a grasp problem is rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GraspError {
    /// A pose whose directions are not unit and perpendicular, or not finite.
    #[error("grasp candidate {index}: closing and approach must be finite, unit and perpendicular")]
    Pose {
        /// The candidate.
        index: usize,
    },
    /// A gripper or step that is not positive.
    #[error("the gripper's sizes and the normal step must be positive and finite")]
    Gripper,
}

/// How far from unit length and perpendicular a pose's directions may be (float32 rounding of
/// normalised vectors is about 1e-7; 1e-4 leaves room for directions built by rotations).
pub(crate) const POSE_TOLERANCE: f32 = 1e-4;

impl GraspProblem<'_> {
    /// Checks the poses and the gripper.
    pub fn check(&self) -> Result<(), GraspError> {
        let g = &self.gripper;
        let sizes = [g.max_opening, g.finger_thickness, g.finger_width, g.finger_length, self.normal_step];
        if !(sizes.iter().all(|s| s.is_finite() && *s > 0.0) && g.palm.is_finite() && g.palm.min_element() > 0.0) {
            return Err(GraspError::Gripper);
        }
        for (index, p) in self.poses.iter().enumerate() {
            let ok = p.centre.is_finite()
                && (p.closing.length() - 1.0).abs() < POSE_TOLERANCE
                && (p.approach.length() - 1.0).abs() < POSE_TOLERANCE
                && p.closing.dot(p.approach).abs() < POSE_TOLERANCE;
            if !ok {
                return Err(GraspError::Pose { index });
            }
        }
        Ok(())
    }
}
