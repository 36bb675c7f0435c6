//! The rearrangement session on the bundled scene: it moves the one object the goal moved and
//! leaves the others, it is done at once when the goal is what the cameras see, and bad input
//! is a typed error that leaves the session as it was.

mod common;

use d3fields::rearrange::{Action, Outcome, Policy, RearrangeError, RearrangeSettings, Rearranger, Status};
use d3fields::scene::truth::Truth;
use d3fields::scene::Scene;
use d3fields::tracking::TrackError;
use d3fields::{Camera, Frame, Goal};

fn bundled() -> Scene {
    Scene::open(concat!(env!("CARGO_MANIFEST_DIR"), "/data/tabletop")).unwrap()
}

fn settings(scene: &Scene) -> RearrangeSettings {
    RearrangeSettings { workspace: scene.workspace(), field: scene.field_params(), ..Default::default() }
}

/// Observing the recording frame by frame, the session picks and places the mug the goal moved
/// to within the planner's tolerance of the true goal pose, and counts the other objects placed.
#[test]
fn the_session_moves_the_object_the_goal_moved_and_leaves_the_others() {
    let scene = bundled();
    let truth = Truth::load(scene.root()).unwrap().expect("the bundled scene has truth.json");
    let moved = truth.goal.as_ref().expect("and a goal").object;
    let goal = scene.goal().unwrap().unwrap();
    for (name, engine) in common::engines() {
        let mut session = Rearranger::new(&engine, goal.clone(), settings(&scene)).unwrap();
        let mut seen = None;
        for &t in scene.frames() {
            seen = Some(session.observe(&scene.frame(t).unwrap()).unwrap());
        }
        let seen = seen.unwrap();
        assert_eq!(seen.objects.len(), 3, "{name}: the duck and two mugs");
        let decision = session.next_action().unwrap();
        let t = *scene.frames().last().unwrap();
        let Action::PickPlace { object, transform, grasp } = decision.action else {
            panic!("{name}: expected a pick-and-place, got {:?} ({})", decision.action, decision.reason)
        };
        // The chosen object is the one truth moved.
        let frame0 = scene.frame(scene.frames()[0]).unwrap();
        let a = d3fields::association::associate_in_scene(&scene, &frame0).unwrap();
        let inst = a.instances.iter().find(|i| i.id as usize == object).unwrap();
        assert_eq!(truth.object_of(scene.frames()[0], &inst.views), Some(moved), "{name}: {}", decision.reason);
        let target = truth.goal.as_ref().unwrap().pose;
        let (dp, da) = truth.pose_error(moved, t, transform, &target);
        eprintln!(
            "{name}: {} — off the true goal pose by {:.1} mm, {:.1}°",
            decision.reason,
            dp * 1e3,
            da.to_degrees()
        );
        assert!(dp < 0.015 && da < 10f32.to_radians(), "{name}: off by {:.1} mm and {:.1}°", dp * 1e3, da.to_degrees());
        // The grasp: on the mug, within the Franka hand's opening, antipodal by the field's
        // normals, clear of the table and the other objects, and carried by the plan's motion.
        let grasp = grasp.expect("grasps are planned by default");
        let points = &seen.objects.iter().find(|o| o.step.instance == object).unwrap().step.points;
        let nearest =
            points.iter().map(|p| (p.truncate() - grasp.pose.centre.truncate()).length()).fold(f32::MAX, f32::min);
        assert!(nearest < 0.03, "{name}: the grasp centre is {nearest} m from the mug's keypoints");
        assert!(grasp.width > 0.0 && grasp.width < 0.07, "{name}: {grasp:?}");
        assert!(grasp.cosines.iter().all(|&c| c >= 0.5) && grasp.clearance >= 0.003, "{name}: {grasp:?}");
        let placed = transform.transform_point3(grasp.pose.centre);
        assert!((placed - grasp.place.centre).length() < 1e-5, "{name}: the place is the grasp moved by the plan");
        assert!((grasp.pre_grasp() - grasp.pose.centre).length() > 0.05 && grasp.pre_grasp().z > grasp.pose.centre.z);
        for c in &decision.candidates {
            let want = if c.id == object { Status::Chosen } else { Status::Placed };
            assert_eq!(
                c.status,
                want,
                "{name}: object {} {} ({:.1} cm, {:.0}°)",
                c.id,
                c.label,
                c.moved_m * 1e2,
                c.turned_deg
            );
        }
        let json = decision.to_json();
        assert_eq!(json["action"]["kind"], "pick-place");
        assert_eq!(json["candidates"].as_array().unwrap().len(), 3);

        // The recording does not move the mug: the next observation finds it off where the
        // reported pick-and-place should have left it, looks for it again, and tracks it where
        // it really is.
        let before = d3fields::plan::centroid(points);
        session.report(decision.id, Outcome::Executed).unwrap();
        let seen = session.observe(&scene.frame(t).unwrap()).unwrap();
        let attempt = session.attempts().last().unwrap();
        let (dp, _) = attempt.error.expect("the observation checks the reported action");
        assert_eq!(attempt.outcome, Outcome::Executed);
        eprintln!("{name}: an executed place the recording did not make is {:.1} cm off", dp * 1e2);
        assert!(dp > 0.05 && attempt.reacquired && seen.reacquired == [object], "{name}: {attempt:?}");
        let now = &seen.objects.iter().find(|o| o.step.instance == object).unwrap().step.points;
        let back = (d3fields::plan::centroid(now) - before).truncate().length();
        assert!(back < 0.02, "{name}: found again {back} m from where it is");
        // And the next decision picks it again, from there.
        let again = session.next_action().unwrap();
        assert_eq!(again.action.object(), Some(object), "{name}: {}", again.reason);
    }
}

/// A goal image taken by one of the cameras themselves: every object is already at its goal.
/// From the bundled scene's oblique cameras its stand-in descriptors pin a mug's yaw to about
/// 10° (the simulator's reference camera looks down from above), past the default placed
/// threshold (7.5°), so the session here counts an object placed within the success
/// tolerances, 2 cm and 15°.
#[test]
fn a_goal_the_cameras_already_see_is_done_at_once() {
    use d3fields::rearrange::Policy;
    let scene = bundled();
    let frame = scene.frame(0).unwrap();
    let engine = d3fields::Engine::cpu();
    let policy = Policy { placed_m: 0.02, placed_deg: 15.0, ..Default::default() };
    let mut tried = 0;
    for view in frame.views() {
        let goal =
            Goal::new(view.camera, view.color.clone().unwrap(), view.features.clone().unwrap(), view.mask.clone())
                .unwrap();
        let mut session =
            Rearranger::new(&engine, goal, RearrangeSettings { policy: policy.clone(), ..settings(&scene) }).unwrap();
        match session.observe(&frame) {
            // A camera that does not see the duck makes a goal without one.
            Err(RearrangeError::GoalLacksLabel { label, .. }) if label == "duck" => continue,
            other => other.unwrap(),
        };
        tried += 1;
        let decision = session.next_action().unwrap();
        let moves: Vec<String> = decision
            .candidates
            .iter()
            .map(|c| format!("{} {:.1} cm {:.1}°", c.label, c.moved_m * 1e2, c.turned_deg))
            .collect();
        assert_eq!(decision.action, Action::Done, "{}: {moves:?}", decision.reason);
        assert!(decision.candidates.iter().all(|c| c.status == Status::Placed), "{moves:?}");
        // Done is an action too: it can be reported, and then the session wants an observation.
        session.report(decision.id, Outcome::Executed).unwrap();
        assert!(matches!(session.next_action(), Err(RearrangeError::Unobserved { .. })));
    }
    assert!(tried >= 3, "three of the four cameras see every object");
}

/// Every bad input names its problem and leaves the session as it was.
#[test]
fn bad_input_is_a_typed_error_that_leaves_the_session_as_it_was() {
    let scene = bundled();
    let engine = d3fields::Engine::cpu();
    let goal = scene.goal().unwrap().unwrap();
    let frame = scene.frame(0).unwrap();

    // A goal without an instance of a tracked label.
    let mut other = goal.clone();
    for i in &mut other.mask.as_mut().unwrap().instances {
        if i.label == "duck" {
            i.label = "teddy".into();
        }
    }
    let only = RearrangeSettings { labels: vec!["duck".into(), "mug".into()], ..settings(&scene) };
    let mut session = Rearranger::new(&engine, other, only).unwrap();
    let e = session.observe(&frame).unwrap_err();
    assert!(matches!(&e, RearrangeError::GoalLacksLabel { label, .. } if label == "duck"), "{e}");
    assert_eq!(e.kind(), d3fields::ErrorKind::Input);
    assert!(matches!(session.next_action(), Err(RearrangeError::NotObserved)), "still nothing observed");

    // The labels name the objects to rearrange; the others are left alone.
    let mugs = RearrangeSettings { labels: vec!["mug".into()], ..settings(&scene) };
    let seen = Rearranger::new(&engine, goal.clone(), mugs).unwrap().observe(&frame).unwrap();
    assert!(seen.objects.len() == 2 && seen.objects.iter().all(|o| o.label == "mug"));
    let teddies = RearrangeSettings { labels: vec!["teddy".into()], ..settings(&scene) };
    let e = Rearranger::new(&engine, goal.clone(), teddies).unwrap().observe(&frame).unwrap_err();
    assert!(matches!(e, RearrangeError::NothingFound { .. }), "{e}");

    let mut session = Rearranger::new(&engine, goal, settings(&scene)).unwrap();
    assert!(matches!(session.next_action(), Err(RearrangeError::NotObserved)));
    session.observe(&frame).unwrap();
    let first = session.next_action().unwrap();

    // An outcome for an action the session did not issue, or twice.
    let e = session.report(first.id + 7, Outcome::Executed).unwrap_err();
    assert!(matches!(e, RearrangeError::NotIssued { pending: Some(p), .. } if p == first.id), "{e}");
    session.report(first.id, Outcome::Failed).unwrap();
    let e = session.report(first.id, Outcome::Failed).unwrap_err();
    assert!(matches!(e, RearrangeError::NotIssued { pending: None, .. }), "{e}");
    assert!(matches!(session.next_action(), Err(RearrangeError::Unobserved { id }) if id == first.id));
    assert!("dropped".parse::<Outcome>().is_err());

    // A frame from other cameras: one camera moved by 5 cm.
    let mut views = frame.views().to_vec();
    let c = views[1].camera;
    let mut m = c.world_to_camera().transpose().to_cols_array_2d().map(|r| r.map(f64::from));
    m[0][3] += 0.05;
    views[1].camera = Camera::new(c.intrinsics(), m, c.width(), c.height()).unwrap();
    let moved = Frame::new(views).unwrap();
    let e = session.observe(&moved).unwrap_err();
    assert!(matches!(e, RearrangeError::Track(TrackError::CamerasChanged { view: 1, .. })), "{e}");
    assert!(matches!(session.next_action(), Err(RearrangeError::Unobserved { .. })), "the report still waits");

    // The session goes on: the failed action's object is where it was.
    session.observe(&frame).unwrap();
    let attempt = session.attempts().last().unwrap();
    let (dp, da) = attempt.error.unwrap();
    assert!(dp < 0.01 && da < 5.0, "a failed action leaves the object: {:.1} mm, {:.1}°", dp * 1e3, da);
    let again = session.next_action().unwrap();
    assert_eq!(again.action.kind(), first.action.kind());
    assert!(again.id > first.id);
}

/// The policy's geometry helpers.
#[test]
fn motions_and_clearances_are_measured_on_the_table() {
    use d3fields::rearrange::{closest_on_table, motion_of, pose_error};
    use glam::{Mat4, Vec3};
    let points = [Vec3::new(0.1, 0.0, 0.05), Vec3::new(0.2, 0.0, 0.0), Vec3::new(0.15, 0.05, 0.1)];
    let c = (points[0] + points[1] + points[2]) / 3.0;
    let turn = Mat4::from_translation(c) * Mat4::from_rotation_z(0.3) * Mat4::from_translation(-c);
    let (moved, turned) = motion_of(Mat4::from_translation(Vec3::new(0.03, 0.04, 0.5)) * turn, &points);
    assert!((moved - 0.05).abs() < 1e-5 && (turned - 0.3f32.to_degrees()).abs() < 1e-3, "{moved} {turned}");
    let after: Vec<Vec3> = points.iter().map(|&p| turn.transform_point3(p) + Vec3::new(0.01, 0.0, 0.0)).collect();
    let (dp, da) = pose_error(&points, &after);
    assert!((dp - 0.01).abs() < 1e-5 && (da - 0.3f32.to_degrees()).abs() < 1e-2, "{dp} {da}");
    let high = [Vec3::new(0.1, 0.03, 1.0)];
    assert!((closest_on_table(&points, &high) - 0.03).abs() < 1e-6, "heights do not count");
    assert_eq!(closest_on_table(&points, &[]), f32::INFINITY);
}

/// An object's keypoints fall on its masks; the same keypoints where it is not do not.
#[test]
fn keypoints_left_behind_are_off_the_masks() {
    use d3fields::rearrange::on_masks;
    let scene = bundled();
    let frame = scene.frame(0).unwrap();
    let mut session =
        Rearranger::new(&d3fields::Engine::cpu(), scene.goal().unwrap().unwrap(), settings(&scene)).unwrap();
    let seen = session.observe(&frame).unwrap();
    for o in &seen.objects {
        let here = on_masks(&frame, &o.step.points, &o.label).unwrap();
        // Moved to an empty corner of the table.
        let shift =
            glam::Vec3::new(0.3, 0.3, 0.0) - d3fields::plan::centroid(&o.step.points) * glam::Vec3::new(1.0, 1.0, 0.0);
        let away: Vec<glam::Vec3> = o.step.points.iter().map(|p| *p + shift).collect();
        let there = on_masks(&frame, &away, &o.label).unwrap_or(0.0);
        assert!(
            here > 0.7 && there < 0.3,
            "{} {}: {here} on its masks, {there} in an empty corner",
            o.label,
            o.step.instance
        );
    }
    assert_eq!(on_masks(&frame, &[], "mug"), None);
}

/// A push session on the bundled scene (256 samples, 8 iterations) with `push_model` and
/// `policy`, every frame of the recording observed.
fn observed_push_session(
    engine: &d3fields::Engine,
    scene: &Scene,
    push_model: d3fields::plan::PushModel,
    policy: Policy,
) -> Rearranger {
    let goal = scene.goal().unwrap().unwrap();
    let mut s = RearrangeSettings { task: d3fields::plan::Task::Push, push_model, policy, ..settings(scene) };
    (s.plan.mpc.samples, s.plan.mpc.iterations) = (256, 8);
    let mut session = Rearranger::new(engine, goal, s).unwrap();
    for &t in scene.frames() {
        session.observe(&scene.frame(t).unwrap()).unwrap();
    }
    session
}

/// A learned push model whose two members disagree by half of every push's length (each
/// moves the keypoints that far forward or back from where the rule puts them), charged a
/// million times over: its plans hardly push at all, so alone it counts every object placed.
/// With `Policy::confirm_placed` the rule it corrects plans again, and the object the goal
/// moved is pushed as the rule plans it.
#[test]
fn a_learned_models_placed_is_checked_with_the_rule() {
    use d3fields::io::safetensors::{write_with_metadata, Tensor};
    use d3fields::plan::PushModel;
    use std::collections::BTreeMap;
    let scene = bundled();
    let dir = common::TempDir::new("confirm-placed");
    let model = dir.path().join("unsure.safetensors");
    let mut tensors = BTreeMap::new();
    for (member, sign) in [(0, 1.0f32), (1, -1.0)] {
        for (name, [rows, cols]) in d3fields::internals::kernel::push_net::TENSORS {
            let mut values = vec![0.0f32; rows * cols];
            // Hidden unit 0 carries the push length (input 3, in units of 20 cm) to the
            // decoder, whose x output (along the push, in units of 10 cm) is ± it: ±L/2.
            match name {
                "enc1.weight" => values[3] = 1.0,
                "enc2.weight" | "dec1.weight" => values[0] = 1.0,
                "dec2.weight" => values[0] = sign,
                _ => {}
            }
            let shape = if cols == 1 { vec![rows] } else { vec![rows, cols] };
            tensors.insert(format!("member{member}.{name}"), Tensor { shape, values });
        }
    }
    let metadata =
        BTreeMap::from([("base".to_string(), "rule".to_string()), ("disagreement".to_string(), "1e6".to_string())]);
    std::fs::write(&model, write_with_metadata(&tensors, &metadata)).unwrap();
    let engine = d3fields::Engine::cpu();
    let decide = |push_model: PushModel, policy: Policy| {
        observed_push_session(&engine, &scene, push_model, policy).next_action().unwrap()
    };
    let learned = PushModel::Learned(Some(model.clone()));
    let confirm = Policy { confirm_placed: true, ..Policy::default() };
    let alone = decide(learned.clone(), Policy::default());
    assert_eq!(alone.action, Action::Done, "{}", alone.reason);
    assert!(alone.candidates.iter().all(|c| c.status == Status::Placed && c.moved_m < 0.01), "{:?}", alone.candidates);
    let rule = decide(PushModel::Analytic, Policy::default());
    let checked = decide(learned.clone(), confirm.clone());
    let (Action::Push { object, .. }, Action::Push { object: by_rule, .. }) = (&checked.action, &rule.action) else {
        panic!("expected pushes, got {:?} ({}) and {:?} ({})", checked.action, checked.reason, rule.action, rule.reason)
    };
    assert_eq!(object, by_rule, "the object the rule alone pushes: {}", checked.reason);
    let chosen = checked.chosen().unwrap();
    assert_eq!(chosen.plan.as_ref().unwrap().task, "push", "planned by the rule: {}", checked.reason);
    assert!(checked.reason.contains("the plan (the rule's:"), "{}", checked.reason);
    assert!(chosen.moved_m >= 0.01 || chosen.turned_deg >= 7.5, "{chosen:?}");
    // Every object's decision is the rule's (its plan was made again with the same seed), and
    // where the rule leaves it too the learned plan stands.
    for (c, r) in checked.candidates.iter().zip(&rule.candidates) {
        assert_eq!((c.id, &c.status), (r.id, &r.status), "{}", checked.reason);
        let task = c.plan.as_ref().unwrap().task;
        if c.status == Status::Placed {
            assert_eq!(task, "push-learned", "object {}", c.id);
        } else {
            assert_eq!((task, c.moved_m, c.turned_deg), ("push", r.moved_m, r.turned_deg), "object {}", c.id);
        }
    }
    // Where the rule's plan leaves the object too, it is placed.
    let lenient = Policy { placed_m: chosen.moved_m + 0.01, placed_deg: chosen.turned_deg + 1.0, ..confirm };
    let kept = decide(learned, lenient);
    assert_eq!(kept.action, Action::Done, "{}", kept.reason);
}

/// A push the robot reported executed that the recording did not follow: the next
/// observation finds the object off the prediction by the planned motion and moved by almost
/// nothing (`Attempt::moved`, against `Attempt::error`).
#[test]
fn an_executed_push_the_object_did_not_follow_is_measured_as_no_move() {
    let scene = bundled();
    let engine = d3fields::Engine::cpu();
    let mut session = observed_push_session(&engine, &scene, d3fields::plan::PushModel::default(), Policy::default());
    let first = session.next_action().unwrap();
    assert!(matches!(first.action, Action::Push { .. }), "{:?} ({})", first.action, first.reason);
    let planned = first.chosen().unwrap().moved_m;
    session.report(first.id, Outcome::Executed).unwrap();
    assert_eq!(session.attempts()[0].moved, None, "not observed yet");
    session.observe(&scene.frame(*scene.frames().last().unwrap()).unwrap()).unwrap();
    let attempt = &session.attempts()[0];
    let ((moved, turned), (err, _)) = (attempt.moved.unwrap(), attempt.error.unwrap());
    assert!(moved < 0.005 && turned < 5.0, "the recording's object stays: {moved} m, {turned}°");
    assert!((err - planned).abs() < 0.01, "off the prediction by {err} m, the plan moved it {planned} m");
}

/// With `Policy::reacquire_pushed` a pushed object is looked for again in the next frame
/// whatever tracking finds; without it only a track far off the prediction is (here none is
/// far enough: the thresholds are raised out of reach).
#[test]
fn a_pushed_object_is_looked_for_again_when_asked() {
    let scene = bundled();
    let engine = d3fields::Engine::cpu();
    let last = scene.frame(*scene.frames().last().unwrap()).unwrap();
    for again in [false, true] {
        let policy = Policy { reacquire_pushed: again, lost_m: 10.0, lost_deg: 360.0, ..Policy::default() };
        let mut session = observed_push_session(&engine, &scene, d3fields::plan::PushModel::default(), policy);
        let decision = session.next_action().unwrap();
        let Action::Push { object, .. } = decision.action else {
            panic!("{:?} ({})", decision.action, decision.reason)
        };
        session.report(decision.id, Outcome::Executed).unwrap();
        let seen = session.observe(&last).unwrap();
        assert_eq!(seen.reacquired, if again { vec![object] } else { vec![] }, "reacquire_pushed {again}");
        assert_eq!(session.attempts()[0].reacquired, again);
    }
}
