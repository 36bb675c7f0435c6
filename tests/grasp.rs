//! Grasps from the field on rendered tabletops whose shapes are known: a narrow box is grasped
//! across its narrow side near its middle, a box wider than the hand's opening is not, a
//! neighbour where a finger would open rules out the grasp that would hit it, and a can is
//! grasped through its axis. On every engine.

mod common;

use d3fields::rearrange::grasp::{choose, GraspChoice, GraspSettings};
use d3fields::synthetic::tabletop::{Shape, TableObject, TablePose, Tabletop, TabletopSpec};
use d3fields::{Field, FieldParams};
use glam::{Mat4, Vec2, Vec3};

/// The fused distance's zero level sits a few millimetres outside a box's sides (projective
/// distances of the views that see a side at an angle, averaged), so a width measured from it
/// is this much wider than the box at most.
const WIDTH_TOLERANCE: f32 = 0.008;
/// The candidates' centres are the keypoints' centroid and keypoints themselves; the centroid
/// of [`box_points`] is the box's centre, so the best grasp is within rounding of it.
const LEVER_TOLERANCE: f32 = 0.005;
/// A closing line moved by the contact normals' offset lands on a cylinder's axis to the
/// normals' accuracy: a few degrees on a 2.5 cm radius is a few millimetres.
const AXIS_TOLERANCE: f32 = 0.005;

fn table(objects: &[(Vec3, TablePose)]) -> (Tabletop, Vec<TablePose>) {
    let spec = TabletopSpec {
        cameras: 4,
        image: (320, 240),
        map: (32, 24),
        channels: 8,
        objects: objects
            .iter()
            .map(|(half, _)| TableObject { label: "box".into(), shape: Shape::Box { half: *half }, color: [0.5; 3] })
            .collect(),
        seed: 3,
    };
    (Tabletop::new(spec), objects.iter().map(|o| o.1).collect())
}

/// Points on a box's top face and the middle of its sides (what keypoints of it would be).
fn box_points(half: Vec3, pose: TablePose) -> Vec<Vec3> {
    let mut out = Vec::new();
    for (x, y) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0), (0.0, 0.0), (0.5, 0.0), (-0.5, 0.0)] {
        out.push(pose.to_world(Vec3::new(x * half.x * 0.9, y * half.y * 0.9, 2.0 * half.z)));
        out.push(pose.to_world(Vec3::new(x * half.x, y * half.y, half.z)));
    }
    out
}

fn grasp_of(objects: &[(Vec3, TablePose)], engine: &d3fields::Engine) -> GraspChoice {
    let (t, poses) = table(objects);
    let frame = t.render(&poses);
    let field = Field::fuse(engine, &frame, FieldParams::default()).unwrap();
    let (half, pose) = objects[0];
    choose(&field, &box_points(half, pose), Mat4::IDENTITY, &GraspSettings::default(), &[]).unwrap()
}

#[test]
fn grasps_close_across_what_fits_and_clear_what_is_near() {
    let narrow = Vec3::new(0.06, 0.025, 0.03);
    let pose = TablePose { xy: Vec2::new(0.02, -0.03), yaw: 0.4 };
    let long_axis = Vec3::new(pose.yaw.cos(), pose.yaw.sin(), 0.0);
    for (name, engine) in common::engines() {
        // Alone: grasped across its 5 cm side (within 15°: the yaws tried are 15° apart), near
        // its middle, its width the box's along the closing direction.
        let GraspChoice::Found(g) = grasp_of(&[(narrow, pose)], &engine) else {
            panic!("{name}: no grasp of the narrow box: {:?}", grasp_of(&[(narrow, pose)], &engine))
        };
        eprintln!("{name}: {g:?}");
        let across = g.pose.closing.dot(long_axis).abs();
        assert!(across < 15f32.to_radians().sin(), "{name}: closes along {:?}", g.pose.closing);
        let true_width = 2.0 * narrow.y / (1.0 - across * across).sqrt();
        assert!((g.width - true_width).abs() < WIDTH_TOLERANCE, "{name}: width {} for {true_width}", g.width);
        // Near its middle: the lever penalty keeps the pads across the centroid (a grasp 2 cm
        // off it lets the box swing about the pads).
        let lever = (g.pose.centre.truncate() - pose.xy).dot(long_axis.truncate()).abs();
        assert!(lever < LEVER_TOLERANCE, "{name}: held {lever} m off the middle: {:?}", g.pose.centre);
        assert!(g.pose.centre.z > 0.02 && g.pose.centre.z < 0.06, "{name}: between the box's base and top");

        // 12 × 12 cm: wider than the 8 cm opening every way.
        let wide = Vec3::new(0.06, 0.06, 0.03);
        let choice = grasp_of(&[(wide, pose)], &engine);
        let GraspChoice::None(why) = choice else { panic!("{name}: grasped a 12 cm box: {choice:?}") };
        assert!(why.iter().any(|(w, _)| *w == "blocked"), "{name}: {why:?}");

        // A neighbour 1.5 cm from a long side, where a finger opens (4 cm from the centre): the
        // across grasps would hit it and the along ones do not fit.
        let side = Vec3::new(-pose.yaw.sin(), pose.yaw.cos(), 0.0);
        let near = TablePose { xy: pose.xy + (side * (0.025 + 0.015 + 0.05)).truncate(), yaw: pose.yaw };
        let block = Vec3::new(0.08, 0.05, 0.04);
        let choice = grasp_of(&[(narrow, pose), (block, near)], &engine);
        let GraspChoice::None(why) = &choice else { panic!("{name}: grasped into the neighbour: {choice:?}") };
        assert!(why.iter().any(|(w, _)| *w == "the fingers or palm collide"), "{name}: {why:?}");
        // 6 cm away there is room for the finger again.
        let far = TablePose { xy: pose.xy + (side * (0.025 + 0.06 + 0.05)).truncate(), yaw: pose.yaw };
        assert!(matches!(grasp_of(&[(narrow, pose), (block, far)], &engine), GraspChoice::Found(_)), "{name}");
    }
}

/// A round object whose keypoints all lie on one side of it, so that no proposed closing line
/// crosses its axis: the lines that meet it off the axis meet its side at a slant (not
/// antipodal), and the contact normals' offset moves them onto the axis, where the grasp is.
#[test]
fn a_round_object_is_grasped_through_its_axis_when_no_line_proposed_crosses_it() {
    let (radius, height) = (0.025, 0.06);
    let axis = Vec2::new(0.01, 0.02);
    let spec = TabletopSpec {
        cameras: 4,
        image: (320, 240),
        map: (32, 24),
        channels: 8,
        objects: vec![TableObject { label: "can".into(), shape: Shape::Cylinder { radius, height }, color: [0.5; 3] }],
        seed: 3,
    };
    let t = Tabletop::new(spec);
    let frame = t.render(&[TablePose { xy: axis, yaw: 0.0 }]);
    // Keypoints on the +y half of the side and top rim only: their centroid is 1.5 cm off the
    // axis, and the other proposed centres are on the surface.
    let mut points = Vec::new();
    for k in 0..8 {
        let a = std::f32::consts::PI * (k as f32 + 0.5) / 8.0;
        let rim = axis + Vec2::new(a.cos(), a.sin()) * radius;
        points.push(rim.extend(height));
        points.push(rim.extend(height / 2.0));
    }
    // No lever term: these one-sided keypoints' centroid is not the can's middle, and the test
    // is of where the contacts put the grasp.
    let settings = GraspSettings { centres: 4, lever_weight: 0.0, ..GraspSettings::default() };
    for (name, engine) in common::engines() {
        let field = Field::fuse(&engine, &frame, FieldParams::default()).unwrap();
        let choice = choose(&field, &points, Mat4::IDENTITY, &settings, &[]).unwrap();
        let GraspChoice::Found(g) = choice else { panic!("{name}: no grasp of the can: {choice:?}") };
        let off = (g.pose.centre.truncate() - axis).length();
        assert!(off < AXIS_TOLERANCE, "{name}: the grasp passes {off} m off the axis: {g:?}");
        assert!((g.width - 2.0 * radius).abs() < WIDTH_TOLERANCE, "{name}: width {}", g.width);
    }
}

/// A grasp the robot reported failed is not proposed again: the next choice is another grasp,
/// and with every candidate ruled out so the failures say so.
#[test]
fn a_failed_grasp_is_not_chosen_again() {
    let narrow = Vec3::new(0.06, 0.025, 0.03);
    let pose = TablePose { xy: Vec2::new(0.02, -0.03), yaw: 0.4 };
    let (t, poses) = table(&[(narrow, pose)]);
    let frame = t.render(&poses);
    let points = box_points(narrow, pose);
    let settings = GraspSettings::default();
    for (name, engine) in common::engines() {
        let field = Field::fuse(&engine, &frame, FieldParams::default()).unwrap();
        let GraspChoice::Found(first) = choose(&field, &points, Mat4::IDENTITY, &settings, &[]).unwrap() else {
            panic!("{name}: no grasp")
        };
        let GraspChoice::Found(second) = choose(&field, &points, Mat4::IDENTITY, &settings, &[first.pose]).unwrap()
        else {
            panic!("{name}: no second grasp")
        };
        let moved = (second.pose.centre - first.pose.centre).length();
        let turned = second.pose.closing.dot(first.pose.closing).abs().acos().to_degrees();
        let tilted = second.pose.approach.dot(first.pose.approach).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(
            moved > 0.01 || turned > 10.0 || tilted > 10.0,
            "{name}: the same grasp again: {first:?} then {second:?}"
        );
        // Every proposal ruled out: none, and the reason counted.
        let all = d3fields::rearrange::grasp::candidates(&points, &settings);
        let GraspChoice::None(why) = choose(&field, &points, Mat4::IDENTITY, &settings, &all).unwrap() else {
            panic!("{name}: a grasp among failed ones")
        };
        assert_eq!(why, vec![("failed before", all.len())], "{name}");
    }
}

/// A flat object (1 cm tall) lies below any closing line through the grasp centre, which stays
/// high enough to keep the fingertips off the table: the pads' tips hold it.
#[test]
fn a_flat_object_is_held_by_the_pads_tips() {
    let flat = Vec3::new(0.05, 0.015, 0.005);
    let pose = TablePose { xy: Vec2::new(0.0, 0.02), yaw: 0.3 };
    let (t, poses) = table(&[(flat, pose)]);
    let frame = t.render(&poses);
    // Keypoints on the top face and along the sides just above the table.
    let mut points = box_points(flat, pose);
    points.iter_mut().filter(|p| p.z < 2.0 * flat.z - 1e-4).for_each(|p| p.z = 0.001);
    let settings = GraspSettings::default();
    for (name, engine) in common::engines() {
        let field = Field::fuse(&engine, &frame, FieldParams::default()).unwrap();
        let choice = choose(&field, &points, Mat4::IDENTITY, &settings, &[]).unwrap();
        let GraspChoice::Found(g) = choice else { panic!("{name}: no grasp of the flat box: {choice:?}") };
        let tips = g.pose.centre.z - settings.gripper.tip_past;
        assert!(tips > 0.003 && tips < 2.0 * flat.z, "{name}: fingertips at {tips} m: {g:?}");
        assert!((g.width - 2.0 * flat.y).abs() < WIDTH_TOLERANCE, "{name}: width {}", g.width);
    }
}
