//! Grasps from the field: parallel-jaw grasp candidates on a tracked object, scored in a
//! batch against the fused distance ([`Field::score_grasps`], `shaders/grasp.wgsl`), the
//! feasible ones moved to their contacts' midpoint and scored again there ([`choose`]), the
//! best kept, with its approach, place and retreat poses.
//!
//! Candidates ([`candidates`]): centres at the object's keypoints' centroid and at a spread of
//! its keypoints (on the table plane), at two depths below the object's top; closing directions
//! every 15° of yaw; the approach straight down or tilted about the closing direction.
//! A candidate is feasible ([`GraspSettings`]) when both contacts are found, the width between
//! them leaves a margin inside the opening, the open fingers and the palm clear every surface
//! (other objects, the table) by a margin, both contact normals are within the friction cone's
//! allowance of the fingers' push, and the grasp and its place are within the arm's reach
//! ([`Reach`]: the wrist behind the grasp within the arm's radius). The best maximises
//! antipodality, then prefers upright approaches, centred contacts and a short lever from the
//! object's centroid ([`GraspSettings::quality`]).

use glam::{Mat3, Mat4, Vec3};

use crate::field::Field;
pub use crate::kernel::grasp::{GraspCode, GraspError, GraspPose, GraspProblem, GraspScore, Gripper};
use crate::kernel::FieldError;
use crate::plan::centroid;

/// Where the arm is and how far it reaches: its wrist (the flange the hand is mounted on)
/// within `radius` of the shoulder. The wrist sits `wrist` back along the approach from the
/// grasp centre, so a grasp tilted towards the arm reaches farther than one tilted away and a
/// low grasp no less far than a high one (a sphere about the grasp centre itself would be
/// the arm's reach only for one height and approach).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reach {
    /// The arm's shoulder (world, metres).
    pub base: Vec3,
    /// The farthest the wrist gets from it (metres).
    pub radius: f32,
    /// From the grasp centre back along the approach to the wrist (metres; 0: the centre
    /// itself must be within `radius`).
    pub wrist: f32,
}

impl Reach {
    /// Whether the arm reaches `pose`.
    pub fn reaches(&self, pose: &GraspPose) -> bool {
        (pose.centre - pose.approach * self.wrist - self.base).length() <= self.radius
    }
}

/// How grasps are proposed and which are feasible.
#[derive(Debug, Clone, PartialEq)]
pub struct GraspSettings {
    /// The gripper.
    pub gripper: Gripper,
    /// Closing directions tried, evenly over half a turn.
    pub yaws: usize,
    /// Approach tilts tried about the closing direction (degrees; 0 is straight down).
    pub tilts_deg: Vec<f32>,
    /// Grasp centres below the object's top (metres).
    pub depths: Vec<f32>,
    /// Keypoints used as extra centres (spread over the object).
    pub centres: usize,
    /// Central-difference step of the contact normals (metres).
    pub normal_step: f32,
    /// The width between the contacts must be at least this (metres)...
    pub min_width: f32,
    /// ...and leave this on each side inside the opening (metres).
    pub width_margin: f32,
    /// The fingers and the palm must clear every surface by this (metres).
    pub min_clearance: f32,
    /// A sample some camera sees at least this far in front of the surface its ray meets is
    /// free space (metres; `kernel::grasp`'s free space): 5 mm, five times the depth's 1 mm
    /// quantisation and above the nearest-pixel error of a 2 mm pixel on a sloped surface.
    pub seen_free: f32,
    /// Each contact normal within this of the finger's push (a cosine): 0.85, about 32°, the
    /// friction cone of a rubber pad on plastic or ceramic (μ ≈ 0.6). A corner's two faces meet
    /// the closing line at about 45° each and fail it; the field's normals on flat sides come
    /// out within a few degrees (`tests/grasp.rs`).
    pub min_antipodal: f32,
    /// The fingertips stay this far above the object's lowest keypoint (metres; the table).
    pub tip_above_bottom: f32,
    /// The arm's reach, `None`: not checked.
    pub reach: Option<Reach>,
    /// The pre-grasp and retreat poses back off along the approach by this (metres).
    pub approach_distance: f32,
    /// Quality lost per metre of lever (the object's centroid off the grasp, across the
    /// closing direction; [`GraspSettings::quality`]): 20, so a 2 cm lever costs 0.4, more than
    /// any difference in antipodality between feasible grasps (0.85 to 1) and a 30° tilt (0.1).
    pub lever_weight: f32,
}

impl Default for GraspSettings {
    fn default() -> Self {
        Self {
            gripper: Gripper::default(),
            yaws: 12,
            tilts_deg: vec![0.0, 30.0, -30.0],
            depths: vec![0.012, 0.025],
            centres: 8,
            normal_step: 0.004,
            min_width: 0.005,
            width_margin: 0.005,
            min_clearance: 0.003,
            seen_free: 0.005,
            min_antipodal: 0.85,
            tip_above_bottom: 0.005,
            reach: None,
            approach_distance: 0.1,
            lever_weight: 20.0,
        }
    }
}

impl GraspSettings {
    /// A feasible candidate's quality for an object whose keypoints' centroid is `mass_centre`: the lower
    /// antipodality of its two contacts, less 0.2 per radian of tilt from straight down, 5 per
    /// metre the contacts' midpoint is off the centre (a symmetric hand pushes an off-centre
    /// object as it closes) and [`GraspSettings::lever_weight`] per metre of lever: the
    /// centroid's horizontal offset across the closing direction. Two pads resist a turn
    /// about the closing line only by their friction, so an object held off its centre of mass
    /// that way swings about the pads as it is lifted and lands tilted: in the simulator a
    /// duck held 2 cm off its centroid was set down on its side.
    pub fn quality(&self, pose: &GraspPose, score: &GraspScore, mass_centre: Vec3) -> f32 {
        let tilt = pose.approach.dot(-Vec3::Z).clamp(-1.0, 1.0).acos();
        let offset = (score.contacts[0] + score.contacts[1]).abs() / 2.0;
        let across = Vec3::new(-pose.closing.y, pose.closing.x, 0.0).normalize_or_zero();
        let lever = (mass_centre - pose.centre).dot(across).abs();
        score.cosines[0].min(score.cosines[1]) - 0.2 * tilt - 5.0 * offset - self.lever_weight * lever
    }

    /// Why `score` of `pose` is not feasible, or `None` when it is.
    pub fn infeasible(&self, pose: &GraspPose, score: &GraspScore) -> Option<&'static str> {
        if score.code == GraspCode::Blocked {
            return Some("blocked");
        }
        if score.code == GraspCode::Empty {
            return Some("no surface between the fingers");
        }
        let w = score.width();
        if w < self.min_width || w > self.gripper.max_opening - 2.0 * self.width_margin {
            return Some("too narrow or too wide");
        }
        if score.clearance < self.min_clearance {
            return Some("the fingers or palm collide");
        }
        if score.cosines[0].min(score.cosines[1]) < self.min_antipodal {
            return Some(NOT_ANTIPODAL);
        }
        if self.reach.is_some_and(|r| !r.reaches(pose)) {
            return Some("out of reach");
        }
        None
    }
}

/// A chosen grasp: where the gripper closes, and the poses around it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grasp {
    /// The grasp (centred on the contacts' midpoint, as scored).
    pub pose: GraspPose,
    /// The width between the contacts (metres).
    pub width: f32,
    /// Its quality ([`GraspSettings::quality`]).
    pub quality: f32,
    /// Antipodality at the two contacts.
    pub cosines: [f32; 2],
    /// Clearance of the open fingers and palm (metres).
    pub clearance: f32,
    /// The same grasp where the object is to be placed.
    pub place: GraspPose,
    /// How far the pre-grasp, pre-place and retreat poses back off along the approach.
    pub approach_distance: f32,
}

impl Grasp {
    /// The centre before closing: backed off along the approach.
    pub fn pre_grasp(&self) -> Vec3 {
        self.pose.centre - self.pose.approach * self.approach_distance
    }

    /// The centre before placing.
    pub fn pre_place(&self) -> Vec3 {
        self.place.centre - self.place.approach * self.approach_distance
    }
}

/// The candidates for an object whose keypoints are `points` (module doc).
pub fn candidates(points: &[Vec3], settings: &GraspSettings) -> Vec<GraspPose> {
    if points.is_empty() {
        return Vec::new();
    }
    let c = centroid(points);
    let top = points.iter().map(|p| p.z).fold(f32::NEG_INFINITY, f32::max);
    let mut centres = vec![c.truncate()];
    let stride = (points.len() / settings.centres.max(1)).max(1);
    centres.extend(points.iter().step_by(stride).take(settings.centres).map(|p| p.truncate()));
    let lowest = lowest_centre(points, settings);
    let mut heights: Vec<f32> = settings.depths.iter().map(|d| (top - d).max(lowest)).collect();
    heights.dedup_by(|a, b| (*a - *b).abs() < 1e-4);
    let mut out = Vec::new();
    for xy in &centres {
        for &z in &heights {
            for k in 0..settings.yaws.max(1) {
                let yaw = std::f32::consts::PI * k as f32 / settings.yaws.max(1) as f32;
                let closing = Vec3::new(yaw.cos(), yaw.sin(), 0.0);
                for &tilt in &settings.tilts_deg {
                    let approach = Mat3::from_axis_angle(closing, tilt.to_radians()) * -Vec3::Z;
                    out.push(GraspPose { centre: xy.extend(z), closing, approach: approach.normalize() });
                }
            }
        }
    }
    out
}

/// The lowest grasp centre for an object at `points`: its fingertips
/// [`GraspSettings::tip_above_bottom`] above its lowest keypoint.
fn lowest_centre(points: &[Vec3], settings: &GraspSettings) -> f32 {
    let bottom = points.iter().map(|p| p.z).fold(f32::INFINITY, f32::min);
    bottom + settings.gripper.tip_past + settings.tip_above_bottom
}

/// The grasp's pose after the object moves by the rigid `transform`.
pub fn moved(pose: &GraspPose, transform: Mat4) -> GraspPose {
    GraspPose {
        centre: transform.transform_point3(pose.centre),
        closing: transform.transform_vector3(pose.closing).normalize(),
        approach: transform.transform_vector3(pose.approach).normalize(),
    }
}

/// What [`choose`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum GraspChoice {
    /// The best feasible grasp.
    Found(Grasp),
    /// None is feasible: how many candidates failed each way (reason, count).
    None(Vec<(&'static str, usize)>),
}

/// The best feasible grasp of the object at `points` on `field` whose place is `transform`
/// away (module doc). Three batches:
/// 1. the candidates as proposed;
/// 2. the feasible ones and those only not antipodal moved to where their contacts say the
///    object's middle is, and scored again there:
///    - every one along the closing line to the contacts' midpoint, where a symmetric hand
///      closes without pushing the object (an off-centre grasp pushes it by the offset as the
///      first finger meets it, which the quality charges); recentring moves the fingers by up
///      to half the opening, past what the first batch checked, so a centred grasp may collide
///      where its proposal did not, and the proposal stays a choice;
///    - the not antipodal ones also across the line by the contact normals' offset
///      (`GraspScore::normal_offset`): on a round object a line off its centre meets the
///      surface at a slant, and the normals say which way the centre is and how far (exactly,
///      on a sphere: `R n` with `R = (w/2)/√(1 − |n|²)`), so a ball or a fruit that no
///      proposed line crossed through its middle still gets an antipodal grasp. The move is
///      capped at [`MAX_SHIFT`] and keeps the fingertips above the lowest height proposed.
///      Feasible candidates do not move across: near a box's top edge the field's normals tilt
///      (its distance is rounded there) and would move a good grasp off;
/// 3. the closing lines of the feasible ones at the two ends of the pads ([`on_pads`]): the
///    fingers close on whatever part of the object within the pads is widest, not only on
///    the centre's height (in the simulator a line across a duck's neck found a 4.7 cm grasp
///    and the pads closed on its 7.8 cm head, knocking it over).
///
/// The best of the feasible ones is chosen as it was scored (the hand goes where its fingers
/// were checked).
///
/// Candidates near a grasp in `avoid` (one the robot reported failed on this object: within
/// [`AVOID_RADIUS`] and [`AVOID_TURN_DEG`]) are not proposed again.
pub fn choose(
    field: &Field,
    points: &[Vec3],
    transform: Mat4,
    settings: &GraspSettings,
    avoid: &[GraspPose],
) -> Result<GraspChoice, FieldError> {
    let mass = centroid(points);
    let lowest = lowest_centre(points, settings);
    let depth = line_depth(points, settings);
    let why_not = |pose: &GraspPose, score: &GraspScore| {
        let score = if depth > 0.0 { level(score) } else { *score };
        settings.infeasible(pose, &score).or_else(|| {
            let place = moved(pose, transform);
            settings.reach.filter(|r| !r.reaches(&place)).map(|_| "place out of reach")
        })
    };
    let (proposed, tried): (Vec<GraspPose>, Vec<GraspPose>) =
        candidates(points, settings).into_iter().partition(|p| !avoid.iter().any(|a| near(p, a)));
    // Per proposal, why its last variant failed; `None` for those with a feasible variant.
    let mut reasons: Vec<Option<&'static str>> = vec![None; proposed.len()];
    // (proposal, pose, score) of the feasible variants, and the second batch's poses.
    let mut options: Vec<(usize, GraspPose, GraspScore)> = Vec::new();
    let mut second: Vec<(usize, GraspPose)> = Vec::new();
    for (k, (pose, score)) in proposed.iter().zip(score(field, &proposed, settings, depth)?).enumerate() {
        match why_not(pose, &score) {
            None => {
                options.push((k, *pose, score));
                second.push((k, centre_on_contacts(pose, &score, None)));
            }
            Some(why) => {
                reasons[k] = Some(why);
                if why == NOT_ANTIPODAL {
                    second.push((k, centre_on_contacts(pose, &score, Some(lowest))));
                }
            }
        }
    }
    let poses: Vec<GraspPose> = second.iter().map(|s| s.1).collect();
    for ((k, pose), score) in second.into_iter().zip(score(field, &poses, settings, depth)?) {
        match why_not(&pose, &score) {
            None => options.push((k, pose, score)),
            Some(why) if reasons[k].is_some() => reasons[k] = Some(why),
            Some(_) => {}
        }
    }
    // Both ends in one batch: the options moved along their approach put the centre line at
    // each end (a `line_depth` per end would be one dispatch and readback each).
    let ends = pad_ends(&settings.gripper);
    let shifted: Vec<GraspPose> = options
        .iter()
        .flat_map(|(_, p, _)| ends.map(|z| GraspPose { centre: p.centre + p.approach * z, ..*p }))
        .collect();
    let pad_scores = score(field, &shifted, settings, 0.0)?;
    let mut best: Option<(f32, GraspPose, GraspScore)> = None;
    let mut survived = vec![false; proposed.len()];
    for (n, (k, pose, score)) in options.into_iter().enumerate() {
        let score = match on_pads(&score, &pad_scores[2 * n..2 * n + 2]) {
            Ok(score) => score,
            Err(why) => {
                reasons[k] = Some(why);
                continue;
            }
        };
        if let Some(why) = why_not(&pose, &score) {
            reasons[k] = Some(why);
            continue;
        }
        survived[k] = true;
        // A flat object's antipodality as judged (`level`) ranks and reports it too.
        let score = if depth > 0.0 { level(&score) } else { score };
        let q = settings.quality(&pose, &score, mass);
        if best.as_ref().is_none_or(|b| q > b.0) {
            best = Some((q, pose, score));
        }
    }
    let Some((quality, pose, score)) = best else {
        let mut failures: Vec<(&'static str, usize)> = Vec::new();
        if !tried.is_empty() {
            failures.push((FAILED_BEFORE, tried.len()));
        }
        for why in reasons.iter().zip(&survived).filter(|(_, s)| !**s).filter_map(|(r, _)| *r) {
            match failures.iter_mut().find(|f| f.0 == why) {
                Some(f) => f.1 += 1,
                None => failures.push((why, 1)),
            }
        }
        return Ok(GraspChoice::None(failures));
    };
    Ok(GraspChoice::Found(Grasp {
        pose,
        width: score.width(),
        quality,
        cosines: score.cosines,
        clearance: score.clearance,
        place: moved(&pose, transform),
        approach_distance: settings.approach_distance,
    }))
}

/// Where the pads' end lines are along the approach from the grasp centre: 2 mm inside each
/// end of the pads (metres; the tips' end positive).
fn pad_ends(gripper: &Gripper) -> [f32; 2] {
    const INSIDE: f32 = 0.002;
    [gripper.tip_past - INSIDE, gripper.tip_past - gripper.pad_length + INSIDE]
}

/// A contact from a pad's end line replaces the centre line's on its side when it is more
/// than this nearer that finger (metres): the fused distance's zero level sits up to 4 mm
/// outside a vertical side near a top edge (`tests/grasp.rs`), so the same side measured at
/// two heights differs by that much, and the centre line's normal is the better one there.
pub const PAD_TOLERANCE: f32 = 0.005;

/// The contacts the pads make ([`choose`]): on each side, the one nearest that finger among
/// the centre's line (`centre`) and the pads' end lines (`ends`, those that meet the object),
/// with its antipodality. An end line that is blocked (something where a finger opens, at
/// that height: a part wider than the opening) is an error saying so.
pub fn on_pads(centre: &GraspScore, ends: &[GraspScore]) -> Result<GraspScore, &'static str> {
    if ends.iter().any(|e| e.code == GraspCode::Blocked) {
        return Err("the pads meet a part wider than the opening");
    }
    let mut s = *centre;
    for e in ends.iter().filter(|e| e.code == GraspCode::Contact) {
        if e.contacts[0] < s.contacts[0] - PAD_TOLERANCE {
            (s.contacts[0], s.cosines[0]) = (e.contacts[0], e.cosines[0]);
        }
        if e.contacts[1] > s.contacts[1] + PAD_TOLERANCE {
            (s.contacts[1], s.cosines[1]) = (e.contacts[1], e.cosines[1]);
        }
    }
    Ok(s)
}

/// A candidate within this of a grasp the robot reported failed (metres, centre to centre)...
pub const AVOID_RADIUS: f32 = 0.015;
/// ...and closing within this of its direction, either way (degrees), is not proposed again
/// ([`choose`]): the same grasp on an object that has not moved fails the same way (in the
/// simulator a mug's wall missed seven times running). 1.5 cm and 20° are about one candidate
/// spacing (centres a few centimetres apart, closing directions 15° apart).
pub const AVOID_TURN_DEG: f32 = 20.0;

/// Why a candidate is left out ([`choose`]'s `avoid`).
const FAILED_BEFORE: &str = "failed before";

/// Whether candidate `p` is the failed grasp `a` again ([`AVOID_RADIUS`]).
fn near(p: &GraspPose, a: &GraspPose) -> bool {
    (p.centre - a.centre).length() < AVOID_RADIUS
        && p.closing.dot(a.closing).abs() > AVOID_TURN_DEG.to_radians().cos()
        && p.approach.dot(a.approach) > AVOID_TURN_DEG.to_radians().cos()
}

/// The most [`choose`] moves a candidate across its closing line (metres): the radius of the
/// largest round object the opening holds.
pub const MAX_SHIFT: f32 = 0.04;

/// Why a candidate is not antipodal ([`GraspSettings::infeasible`]).
const NOT_ANTIPODAL: &str = "not antipodal";

/// `pose` moved to its contacts' midpoint and, given the lowest centre allowed, across by
/// the normals' offset ([`choose`]).
fn centre_on_contacts(pose: &GraspPose, score: &GraspScore, across: Option<f32>) -> GraspPose {
    let mid = (score.contacts[0] + score.contacts[1]) / 2.0;
    let mut centre = pose.centre + pose.closing * mid;
    if let Some(lowest) = across {
        let [ns, na] = score.normal_offset;
        let n2 = (ns * ns + na * na).min(0.99);
        let radius = score.width() / 2.0 / (1.0 - n2).sqrt();
        let side = pose.approach.cross(pose.closing);
        let mut shift = -(side * ns + pose.approach * na) * radius;
        let limit = MAX_SHIFT.min(score.width() / 2.0);
        if shift.length() > limit {
            shift = shift.normalize_or_zero() * limit;
        }
        centre += shift;
        centre.z = centre.z.max(lowest);
    }
    GraspPose { centre, ..*pose }
}

/// `poses` scored on `field` with `settings`' gripper, the closing line `line_depth` along
/// the approach.
fn score(
    field: &Field,
    poses: &[GraspPose],
    settings: &GraspSettings,
    line_depth: f32,
) -> Result<Vec<GraspScore>, FieldError> {
    if poses.is_empty() {
        return Ok(Vec::new());
    }
    field.score_grasps(&GraspProblem {
        poses,
        gripper: settings.gripper,
        normal_step: settings.normal_step,
        seen_free: settings.seen_free,
        line_depth,
    })
}

/// The closing line's depth for an object at `points` ([`choose`]): through the centre, or,
/// for an object so flat that the lowest centre's line passes within [`FLAT_MARGIN`] of its
/// top, at the pads' tip end (the pads' tips hold it; a 6 mm fork lies below any line through
/// the centre, which stays 1.2 cm up to keep the fingertips off the table).
fn line_depth(points: &[Vec3], settings: &GraspSettings) -> f32 {
    let top = points.iter().map(|p| p.z).fold(f32::NEG_INFINITY, f32::max);
    if top < lowest_centre(points, settings) + FLAT_MARGIN {
        pad_ends(&settings.gripper)[0]
    } else {
        0.0
    }
}

/// `score` with its antipodality measured in the plane across the approach (a flat object's):
/// each contact's cosine over the length of its normal's part in that plane, with the mean
/// side component of the two. Where the line passes a few millimetres under a flat object's
/// top, the central differences straddle the top face and tilt the normals up by 30–45°
/// (the field cannot resolve a 1 cm side at a 4 mm step); a pinch by the pads' tips pushes
/// across, and the part of the normal along the approach takes no part in it.
fn level(score: &GraspScore) -> GraspScore {
    let side = score.normal_offset[0];
    let cosines = score.cosines.map(|c| if c > 0.0 { c / (c * c + side * side).sqrt() } else { c });
    GraspScore { cosines, ..*score }
}

/// An object whose top is less than this above the lowest centre's closing line is held by
/// the pads' tips ([`choose`], metres): the line then meets no more than 5 mm of its side.
pub const FLAT_MARGIN: f32 = 0.005;

#[cfg(test)]
mod tests {
    use super::*;

    fn contact(a: f32, b: f32, cos: f32) -> GraspScore {
        GraspScore {
            code: GraspCode::Contact,
            contacts: [a, b],
            cosines: [cos; 2],
            clearance: 1.0,
            normal_offset: [0.0; 2],
        }
    }

    #[test]
    fn the_pads_close_on_the_widest_part_within_them() {
        let centre = contact(-0.02, 0.02, 0.99);
        // A head 1.5 cm wider a side at the pads' top end: its contacts and normals count.
        let head = contact(-0.035, 0.035, 0.5);
        let s = on_pads(&centre, &[head, contact(-0.021, 0.022, 0.9)]).unwrap();
        assert_eq!((s.contacts, s.cosines), ([-0.035, 0.035], [0.5, 0.5]));
        // Within the tolerance (the field's rounding), the centre line's contacts stay.
        let rounding = contact(-0.02 - PAD_TOLERANCE * 0.9, 0.02, 0.7);
        assert_eq!(on_pads(&centre, &[rounding]), Ok(centre));
        // An end line that meets nothing (above the object) changes nothing; one that is
        // blocked (the object wider than the opening there) rules the grasp out.
        let nothing = GraspScore { code: GraspCode::Empty, ..head };
        assert_eq!(on_pads(&centre, &[nothing]), Ok(centre));
        let blocked = GraspScore { code: GraspCode::Blocked, ..head };
        assert!(on_pads(&centre, &[nothing, blocked]).is_err());
        // One side wider only: that side alone.
        let s = on_pads(&centre, &[contact(-0.03, 0.021, 0.8)]).unwrap();
        assert_eq!((s.contacts, s.cosines), ([-0.03, 0.02], [0.8, 0.99]));
    }

    #[test]
    fn the_reach_is_the_wrists() {
        let reach = Reach { base: Vec3::new(0.0, 0.0, 0.3), radius: 0.8, wrist: 0.1 };
        let down = GraspPose { centre: Vec3::new(0.75, 0.0, 0.2), closing: Vec3::Y, approach: -Vec3::Z };
        // The wrist 10 cm above the centre: 0.75 m out at the shoulder's height.
        assert!(reach.reaches(&down));
        assert!(!reach.reaches(&GraspPose { centre: Vec3::new(0.81, 0.0, 0.2), ..down }));
        // An approach leaning away from the arm puts the wrist back towards the shoulder; one
        // leaning towards it puts the wrist farther out.
        let tilt = 30f32.to_radians();
        let leaning_out = Vec3::new(tilt.sin(), 0.0, -tilt.cos());
        let far = GraspPose { centre: Vec3::new(0.82, 0.0, 0.2), closing: Vec3::Y, approach: leaning_out };
        assert!(reach.reaches(&far));
        assert!(!reach.reaches(&GraspPose { approach: Vec3::new(-tilt.sin(), 0.0, -tilt.cos()), ..far }));
        // No wrist: the centre itself.
        let centre = Reach { wrist: 0.0, ..reach };
        assert!(!centre.reaches(&GraspPose { centre: Vec3::new(0.78, 0.0, 0.0), ..down }));
    }
}
