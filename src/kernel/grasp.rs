//! Contract of `shaders/grasp.wgsl`: scoring a batch of parallel-jaw grasp candidates against a
//! frame's fused distance (SPEC §2's `d`), one candidate per workgroup on the GPU.
//!
//! A candidate is a gripper pose: its centre (between the pads), the closing direction `c` (the
//! fingers close along ±c) and the approach direction `a` (the hand moves along +a to reach the
//! centre; `a ⟂ c`). In the gripper frame x = c, y = a × c, z = a. The [`template`] places
//! [`TEMPLATE`] points in that frame: [`LINE`] on the closing line between the open fingers,
//! then the two open fingers' volumes and the palm behind them. Per candidate the kernel fuses
//! the distance at every template point and reduces:
//! - **free space** ([`GraspProblem::seen_free`]): a sample that some view sees at least
//!   `seen_free` in front of the surface its pixel shows is empty (that camera's ray passed
//!   through it), whatever the projective average says: the fused distance counts a point up to
//!   `mu` behind a surface as inside for the camera that surface occludes it from, so without
//!   this the space beside an object that one camera sees past reads as solid, and a finger
//!   opening there looks blocked. Such a sample is never inside on the closing line. The
//!   clearance does not use it: free space that reads inside is mostly free space near a
//!   surface (the projective error is largest within `mu` of one), and a finger there would
//!   touch it (in the simulator fingertips 1 mm from a duck's side were cleared so);
//! - **contacts** ([`contacts`]): walking the closing line in from each open finger, the first
//!   sample at or below the surface (`d ≤ 0`, not seen free) and the one before it give the
//!   contact by linear interpolation; the line must start free at both fingers (else the object
//!   is wider than the opening, or something sits where a finger opens) and must meet a surface;
//! - **antipodality**: the field's normal at each contact (the central-difference gradient of
//!   `d` at [`GraspProblem::normal_step`], normalised) against the direction the finger pushes:
//!   `cos_a = n_a · (−c)` at the contact on the −c side, `cos_b = n_b · c` on the other;
//! - **normal offset**: the contact normals' mean components along the gripper's y and its
//!   approach (0 where no normal is known). Both point away from the closing line's nearest
//!   approach to a round object's centre: on a sphere of radius `R` the line passes `R` times
//!   that vector off the centre (the grasp choice above moves candidates by it);
//!   on flat sides it is zero;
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
    /// A finger's thickness along the closing direction at its tip...
    pub finger_thickness: f32,
    /// ...and at its root (the outer face is sampled as a straight line between them).
    pub finger_root_thickness: f32,
    /// A finger's width across it (along y).
    pub finger_width: f32,
    /// A finger's length along the approach, from its tip to its root.
    pub finger_length: f32,
    /// How far the fingertips reach past the grasp centre along the approach.
    pub tip_past: f32,
    /// The pads' length along the approach from the tips (the fingers' flat inner faces; the
    /// fingers step back behind them).
    pub pad_length: f32,
    /// The palm's extent along x, y and z.
    pub palm: Vec3,
    /// How far behind the grasp centre (against the approach) the palm's underside is.
    pub palm_behind: f32,
}

impl Default for Gripper {
    /// The Franka Emika hand as its collision meshes in PyBullet's `franka_panda` model have
    /// it (`finger.obj`, `hand.obj`, the joints' offsets): an 8 cm stroke; fingers 2.1 cm wide,
    /// 5.4 cm long, 1.4 cm thick at the tip and 2.6 cm at the root, their tips 7 mm past the
    /// grasp point (`panda_grasptarget`), their flat pads the last 1.9 cm; the hand body
    /// 20.8 × 6.3 × 9.2 cm, its underside 3.9 cm behind the grasp point (the fingers' roots
    /// slide into it).
    fn default() -> Self {
        Self {
            max_opening: 0.08,
            finger_thickness: 0.014,
            finger_root_thickness: 0.026,
            finger_width: 0.021,
            finger_length: 0.054,
            tip_past: 0.007,
            pad_length: 0.019,
            palm: Vec3::new(0.208, 0.063, 0.092),
            palm_behind: 0.039,
        }
    }
}

/// The [`TEMPLATE`] points of `gripper` in its frame: the closing line from `−max_opening/2`
/// to `+max_opening/2` at `line_depth` along the approach, then the −x finger, the +x finger (2 × 2 × 8 samples each, open),
/// then the palm (4 × 2 × 4). The volumes are sampled on their faces and edges (the first and
/// last samples of each axis on the box's sides), not at cell centres: a surface that touches
/// a finger's inner face or the palm's underside is a collision, and cell centres left a band
/// inside each face unchecked (in the simulator the hand's underside came down on a duck's
/// head that the palm's lowest cell centres, 7.5 mm up, cleared; the palm was also modelled
/// 5 mm higher than the Franka hand's is).
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests through `internals`")
)]
pub fn template(gripper: &Gripper, line_depth: f32) -> Vec<Vec3> {
    let h = gripper.max_opening / 2.0;
    let mut out = Vec::with_capacity(TEMPLATE);
    for i in 0..LINE {
        out.push(Vec3::new(line_offset(h, i), 0.0, line_depth));
    }
    let w = gripper.finger_width;
    let tip = gripper.tip_past;
    let root = tip - gripper.finger_length;
    // From `a` to `b` inclusive in `n` samples.
    let span = |a: f32, b: f32, k: usize, n: usize| a + (b - a) * k as f32 / (n - 1) as f32;
    for side in [-1.0f32, 1.0] {
        for ix in 0..2 {
            for iy in 0..2 {
                for iz in 0..8 {
                    let t = span(gripper.finger_thickness, gripper.finger_root_thickness, iz, 8);
                    let x = side * (h + span(0.0, t, ix, 2));
                    out.push(Vec3::new(x, span(-w / 2.0, w / 2.0, iy, 2), span(tip, root, iz, 8)));
                }
            }
        }
    }
    let p = gripper.palm;
    let under = -gripper.palm_behind;
    for ix in 0..4 {
        for iy in 0..2 {
            for iz in 0..4 {
                out.push(Vec3::new(
                    span(-p.x / 2.0, p.x / 2.0, ix, 4),
                    span(-p.y / 2.0, p.y / 2.0, iy, 2),
                    span(under, under - p.z, iz, 4),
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
    /// A sample some view sees at least this far in front of its surface is free space
    /// (metres; module doc).
    pub seen_free: f32,
    /// How far along the approach from the centre the closing line (and its contacts'
    /// normals) is sampled (metres; 0 through the centre, positive towards the fingertips:
    /// a flat object is held by the pads' tips).
    pub line_depth: f32,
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
    /// The contact normals' mean components along the gripper's y and its approach (module
    /// doc), 0 where neither normal is known.
    pub normal_offset: [f32; 2],
}

impl GraspScore {
    /// The width between the contacts.
    pub fn width(&self) -> f32 {
        self.contacts[1] - self.contacts[0]
    }
}

/// The contacts on the closing line from its fused distances `d`, validity and free-space
/// evidence (module doc): `Ok([x_a, x_b])` offsets, or the code saying why not. `h` is half the
/// opening.
pub(crate) fn contacts(d: &[f32], valid: &[bool], free: &[bool], h: f32) -> Result<[f32; 2], GraspCode> {
    let inside = |i: usize| valid[i] && d[i] <= 0.0 && !free[i];
    if inside(0) || inside(LINE - 1) {
        return Err(GraspCode::Blocked);
    }
    let crossing = |from: usize, to: usize| {
        let (x0, x1) = (line_offset(h, from), line_offset(h, to));
        // d[to] <= 0; a free `from` (d > 0) interpolates, an unseen one or one seen free at
        // d <= 0 puts the contact at `from`.
        let d0 = if valid[from] && d[from] > 0.0 { d[from] } else { 0.0 };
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

/// The world points whose fused distances give the two contact normals (on the closing line
/// `depth` along the approach): for contact `j` and axis `k`, `taps[6j + 2k]` at `+step` and
/// `taps[6j + 2k + 1]` at `−step`.
pub(crate) fn normal_taps(pose: &GraspPose, contacts: [f32; 2], step: f32, depth: f32) -> [Vec3; NORMAL_TAPS] {
    let mut out = [Vec3::ZERO; NORMAL_TAPS];
    for (j, &x) in contacts.iter().enumerate() {
        let p = pose.centre + pose.closing * x + pose.approach * depth;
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
    let (mut offset, mut known) = ([0.0f32; 2], 0.0f32);
    let side = pose.approach.cross(pose.closing);
    for (j, cos) in cosines.iter_mut().enumerate() {
        if valid[6 * j..6 * j + 6].iter().all(|&v| v) {
            let g = Vec3::new(d[6 * j] - d[6 * j + 1], d[6 * j + 2] - d[6 * j + 3], d[6 * j + 4] - d[6 * j + 5]);
            let len = g.length();
            if len > 0.0 {
                let push = if j == 0 { -pose.closing } else { pose.closing };
                *cos = g.dot(push) / len;
                offset[0] += g.dot(side) / len;
                offset[1] += g.dot(pose.approach) / len;
                known += 1.0;
            }
        }
    }
    let normal_offset = if known > 0.0 { offset.map(|o| o / known) } else { [0.0; 2] };
    GraspScore { code: GraspCode::Contact, contacts, cosines, clearance, normal_offset }
}

/// The score of a candidate with no contacts.
pub(crate) fn failed(code: GraspCode, clearance: f32) -> GraspScore {
    GraspScore { code, contacts: [0.0; 2], cosines: [0.0; 2], clearance, normal_offset: [0.0; 2] }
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
    /// A gripper size, step or margin that is not positive, or a line depth that is not finite.
    #[error(
        "the gripper's sizes, the normal step and the free-space margin must be positive and finite, the line depth finite"
    )]
    Gripper,
}

/// How far from unit length and perpendicular a pose's directions may be (float32 rounding of
/// normalised vectors is about 1e-7; 1e-4 leaves room for directions built by rotations).
pub(crate) const POSE_TOLERANCE: f32 = 1e-4;

impl GraspProblem<'_> {
    /// Checks the poses and the gripper.
    pub fn check(&self) -> Result<(), GraspError> {
        let g = &self.gripper;
        let sizes = [
            g.max_opening,
            g.finger_thickness,
            g.finger_root_thickness,
            g.finger_width,
            g.finger_length,
            g.pad_length,
            g.palm_behind,
            self.normal_step,
            self.seen_free,
        ];
        if !self.line_depth.is_finite() {
            return Err(GraspError::Gripper);
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A line whose samples `lo..hi` are inside an object (d = −1 cm), free (d = +1 cm) elsewhere.
    fn line(lo: usize, hi: usize) -> ([f32; LINE], [bool; LINE], [bool; LINE]) {
        let d = std::array::from_fn(|i| if (lo..hi).contains(&i) { -0.01 } else { 0.01 });
        (d, [true; LINE], [false; LINE])
    }

    #[test]
    fn space_a_camera_sees_through_is_not_inside() {
        let h = 0.04;
        let (d, valid, mut free) = line(10, 22);
        let [a, b] = contacts(&d, &valid, &free, h).unwrap();
        assert!(a < 0.0 && b > 0.0 && b - a > 0.0);
        // A finger's end reads inside projectively (behind another object for one camera)...
        let mut blocked = d;
        blocked[0] = -0.005;
        assert_eq!(contacts(&blocked, &valid, &free, h), Err(GraspCode::Blocked));
        // ...but a camera sees it free: the line starts free, and the contacts are the same.
        free[0] = true;
        assert_eq!(contacts(&blocked, &valid, &free, h), Ok([a, b]));
        // A sample seen free inside the object's span splits nothing: the contacts stay at the
        // outer surfaces, and one seen free next to a crossing puts the contact at it.
        let mut split = free;
        split[15] = true;
        assert_eq!(contacts(&d, &valid, &split, h), Ok([a, b]));
        let mut edge = free;
        edge[10] = true;
        let [a2, _] = contacts(&d, &valid, &edge, h).unwrap();
        assert!(a2 > a, "the contact moves in past the free sample: {a2} vs {a}");
    }

    #[test]
    fn the_template_samples_the_fingers_inner_faces_and_the_palms_underside() {
        let g = Gripper::default();
        let t = template(&g, 0.0);
        assert_eq!(t.len(), TEMPLATE);
        let h = g.max_opening / 2.0;
        let fingers = &t[LINE..LINE + 2 * FINGER_SAMPLES];
        let palm = &t[LINE + 2 * FINGER_SAMPLES..];
        let near = |a: f32, b: f32| (a - b).abs() < 1e-6;
        for side in [-1.0f32, 1.0] {
            let finger: Vec<&Vec3> = fingers.iter().filter(|p| p.x * side > 0.0).collect();
            assert_eq!(finger.len(), FINGER_SAMPLES);
            assert!(finger.iter().any(|p| near(p.x, side * h)), "the inner face");
            assert!(finger.iter().any(|p| near(p.z, g.tip_past)), "the tip");
            assert!(finger.iter().any(|p| near(p.x, side * (h + g.finger_root_thickness))), "the root's outer face");
        }
        assert!(palm.iter().all(|p| p.z <= -g.palm_behind + 1e-6));
        assert!(palm.iter().any(|p| near(p.z, -g.palm_behind)), "the underside");
        assert!(palm.iter().any(|p| near(p.x.abs(), g.palm.x / 2.0)), "the ends");
    }
}
