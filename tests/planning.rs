//! Planning (SPEC §5): GPU/CPU parity of the batched rollout costs and of goal matching, the
//! bundled goal planned within tolerance of its true pose on both backends, a push task whose
//! loss falls at every MPC step, and clear errors for degenerate inputs.

mod common;

use common::{assert_device_solve_matches, bundled_scene, gpu_backend, seed, Rng, SolveTolerance, TempDir};
use d3fields::app::scene_plan::{self as job, PlanJob};
use d3fields::gpu::{GoalMapLayout, GpuOptions, RolloutLayout};
use d3fields::plan::dynamics::{
    Dynamics, PickPlace, PlanarPose, Push, RolloutModel, RuleBase, DEFAULT_CONTACT_CLEARANCE,
};
use d3fields::plan::goal::{GoalMatchProblem, MatchSettings, NO_CELL, NO_GROUP};
use d3fields::plan::mpc::{Mpc, MpcSettings};
use d3fields::plan::Task;
use d3fields::plan::{self, PlanError, PlanSettings, RolloutProblem, TaskCost};
use d3fields::scene::truth::Truth;
use d3fields::scene::Scene;
use d3fields::Goal;
use d3fields::{AttributeMap, InstanceMask, MaskInstance};
use d3fields::{Camera, Intrinsics};
use d3fields::{Field, FieldParams};
use glam::{Vec2, Vec3};

/// Rollout costs: each is a sum of K float32 products w·d² accumulated in a different order on
/// the two sides (a tree on the GPU), with d² up to ~10⁶ px²; a relative 1e-4 covers that.
const COST_REL: f32 = 1e-4;
/// Absolute slack for costs near zero (px²).
const COST_ABS: f32 = 1e-3;
/// Pushes decide contact by `|across| ≤ half_width` and `along ≥ 0`; a keypoint within float
/// rounding of either edge can be swept on one side and not the other, which changes that
/// sample's cost. At most this fraction of push samples may differ so.
const PUSH_AMBIGUOUS: f64 = 0.01;
/// A keypoint whose camera depth ends up in (0, NEAR_PLANE) metres projects to pixels that
/// amplify float rounding by f·|x|/z² (a grazing point off a camera's plane); such samples are
/// ill-conditioned on both sides and compared at `NEAR_REL` instead (the random cameras and the
/// keypoints placed behind them, swung across the camera plane by the sampled turns, make this
/// common).
const NEAR_PLANE: f32 = 0.05;
const NEAR_REL: f32 = 1e-2;
/// Goal matching cosines are the same dot product in the same order on both sides, up to
/// fused multiply-adds.
const COSINE_ABS: f32 = 2e-5;
/// Soft-argmax pixels: a weighted mean of ≤ 49 cell pixels (hundreds of px) summed in a tree.
const PIXEL_ABS: f32 = 2e-2;

fn cpu_field() -> Field {
    Field::new(&d3fields::Engine::cpu(), FieldParams::default()).unwrap()
}

fn gpu_field() -> Option<Field> {
    capped_gpu_field(None)
}

/// The GPU backend with its storage bindings capped (to force bands and chunks).
fn capped_gpu_field(cap: Option<u64>) -> Option<Field> {
    layout_gpu_field(cap, None)
}

/// The GPU backend with a binding cap and a rollout layout (`None`: the adapter's).
fn layout_gpu_field(cap: Option<u64>, layout: Option<RolloutLayout>) -> Option<Field> {
    gpu_backend().map(|mut g| {
        g.set_options(GpuOptions { binding_limit: cap, rollout_layout: layout, ..GpuOptions::default() });
        Field::new(&d3fields::Engine::with_backend(Box::new(g)), FieldParams::default()).unwrap()
    })
}

fn random_camera(rng: &mut Rng) -> Camera {
    let eye = Vec3::new(rng.range(-0.4, 0.4), rng.range(-0.4, 0.4), rng.range(0.4, 1.0));
    let target = Vec3::new(rng.range(-0.1, 0.1), rng.range(-0.1, 0.1), 0.0);
    let f = rng.range(300.0, 600.0) as f64;
    Camera::look_at(eye, target, Vec3::Y, Intrinsics::new([f, f, 319.5, 179.5]).unwrap(), 640, 360).unwrap()
}

struct RandomTask {
    points: Vec<Vec3>,
    targets: Vec<Vec2>,
    weights: Vec<f32>,
    camera: Camera,
}

/// Keypoints of an object on the table, a few lifted above the camera (behind it), random goal
/// pixels, weights with zeros.
fn random_task(rng: &mut Rng, k: usize) -> RandomTask {
    let camera = random_camera(rng);
    let centre = Vec3::new(rng.range(-0.15, 0.15), rng.range(-0.15, 0.15), 0.0);
    let points = (0..k)
        .map(|i| {
            let p = centre + Vec3::new(rng.range(-0.05, 0.05), rng.range(-0.05, 0.05), rng.range(0.0, 0.08));
            if i % 97 == 5 {
                camera.center() + (camera.center() - p).normalize() * 0.05
            } else {
                p
            }
        })
        .collect();
    let targets = (0..k).map(|_| Vec2::new(rng.range(-50.0, 700.0), rng.range(-50.0, 400.0))).collect();
    let weights = (0..k).map(|i| if i % 7 == 3 { 0.0 } else { rng.range(0.0, 1.0) }).collect();
    RandomTask { points, targets, weights, camera }
}

fn random_actions(rng: &mut Rng, model: RolloutModel, pivot: Vec3, n: usize) -> Vec<f32> {
    (0..n)
        .flat_map(|i| match model {
            RolloutModel::PickPlace => {
                vec![pivot.x + rng.range(-0.2, 0.2), pivot.y + rng.range(-0.2, 0.2), rng.range(-3.5, 3.5)]
            }
            RolloutModel::Push { .. } | RolloutModel::Learned { .. } => {
                let s = Vec2::new(pivot.x, pivot.y) + Vec2::new(rng.range(-0.12, 0.12), rng.range(-0.12, 0.12));
                // Some pushes of zero length, some past the cap.
                let e = if i % 50 == 7 { s } else { s + Vec2::new(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3)) };
                vec![s.x, s.y, e.x, e.y]
            }
        })
        .collect()
}

/// The samples (index, got, want) whose costs differ beyond `abs + rel·|want|`, the
/// ill-conditioned ones (`near`) beyond `abs + NEAR_REL·|want|`.
fn differing_costs(got: &[f32], want: &[f32], near: &[bool], abs: f32, rel: f32) -> Vec<(usize, f32, f32)> {
    got.iter()
        .zip(want)
        .enumerate()
        .filter(|&(i, (g, w))| (g - w).abs() > abs + if near[i] { NEAR_REL } else { rel } * w.abs())
        .map(|(i, (g, w))| (i, *g, *w))
        .collect()
}

#[test]
fn rollout_costs_match_on_gpu_and_cpu() {
    // Both layouts (a workgroup per sample, a thread per sample), whatever the adapter.
    let Some(gpu) = layout_gpu_field(None, Some(RolloutLayout::Workgroup)) else { return };
    let per_thread = layout_gpu_field(None, Some(RolloutLayout::Thread)).unwrap();
    // Actions capped at 10 kB per binding: the larger batches run in several chunks.
    let chunked = layout_gpu_field(Some(10 << 10), Some(RolloutLayout::Workgroup)).unwrap();
    let cpu = cpu_field();
    let mut rng = Rng::new(seed("rollout_costs_match_on_gpu_and_cpu"));
    let push = RolloutModel::Push { max_length: 0.2, half_width: 0.015 };
    // (samples, horizon, keypoints): one sample and one keypoint, many workgroups, more
    // keypoints than threads, and more samples than one dispatch row holds.
    let cases = [
        (1, 1, 1, RolloutModel::PickPlace),
        (3000, 1, 300, RolloutModel::PickPlace),
        (700, 4, 67, RolloutModel::PickPlace),
        (1, 1, 1, push),
        (2000, 1, 300, push),
        (500, 5, 130, push),
        (70_000, 1, 3, RolloutModel::PickPlace),
    ];
    for (m, t, k, model) in cases {
        let task = random_task(&mut rng, k);
        let mut weights = task.weights.clone();
        weights[0] = 1.0;
        let pivot = plan::centroid(&task.points);
        let cost =
            TaskCost { points: &task.points, targets: &task.targets, weights: &weights, camera: &task.camera, pivot };
        let problem = RolloutProblem { cost, model, horizon: t, net: None };
        let actions = random_actions(&mut rng, model, pivot, m * t);
        let (want, _) = cpu.engine().rollout(&problem, &actions).unwrap();
        let (got_wg, _) = gpu.engine().rollout(&problem, &actions).unwrap();
        let (got_thread, _) = per_thread.engine().rollout(&problem, &actions).unwrap();
        if m * t * model.action_dim() * 4 > 10 << 10 && m < 10_000 {
            let (chunks, _) = chunked.engine().rollout(&problem, &actions).unwrap();
            assert_eq!(chunks, got_wg, "M={m} T={t} K={k}: chunked batches differ from one dispatch");
        }
        let per = t * model.action_dim();
        let near: Vec<bool> = actions
            .chunks_exact(per)
            .map(|seq| {
                let pose = d3fields::internals::kernel::rollout::roll_out(
                    &problem,
                    d3fields::internals::kernel::rollout::gyration(problem.cost.points, problem.cost.pivot),
                    0,
                    seq,
                );
                task.points.iter().any(|&p| {
                    let z = task.camera.to_camera(pose.apply(pivot, p)).z;
                    z > 0.0 && z < NEAR_PLANE
                })
            })
            .collect();
        for (layout, got) in [("workgroup", &got_wg), ("thread", &got_thread)] {
            assert_eq!(got.len(), m);
            let bad = differing_costs(got, &want, &near, COST_ABS, COST_REL);
            let allowed =
                if matches!(model, RolloutModel::Push { .. }) { (PUSH_AMBIGUOUS * m as f64) as usize } else { 0 };
            assert!(
                bad.len() <= allowed,
                "{layout} layout, M={m} T={t} K={k} {model:?}: {} of {m} costs differ (allowed {allowed}): {:?}",
                bad.len(),
                &bad[..bad.len().min(6)]
            );
            assert!(want.iter().all(|c| c.is_finite()));
        }
    }
}

#[test]
fn goal_matches_agree_on_gpu_and_cpu() {
    // Both goal-map layouts (the adapter's and the other), each also with bindings capped so
    // the map is bound in bands of rows. The last case, a 1280 × 960 goal image's map at 1024
    // channels, walks 196 000 loop iterations per thread in one band: past llvmpipe's cap, so
    // there the host splits it into bands that stay under it (unsplit, lavapipe matched an
    // exact copy of a cell at cosine 0.075).
    let mut fields = Vec::new();
    for layout in [GoalMapLayout::RowMajor, GoalMapLayout::ChannelMajor] {
        for cap in [None, Some(256 << 10)] {
            let Some(mut g) = gpu_backend() else { return };
            g.set_options(GpuOptions { goal_map_layout: Some(layout), binding_limit: cap, ..GpuOptions::default() });
            fields.push((
                layout,
                cap,
                Field::new(&d3fields::Engine::with_backend(Box::new(g)), FieldParams::default()).unwrap(),
            ));
        }
    }
    for (layout, cap, gpu) in fields {
        eprintln!("goal map layout {layout:?}, binding cap {cap:?}");
        let cpu = cpu_field();
        let mut rng = Rng::new(seed("goal_matches_agree_on_gpu_and_cpu"));
        for (w, h, c, k, groups, radius) in [
            (37, 23, 17, 150, 3, 1),
            (64, 36, 128, 300, 4, 2),
            (9, 5, 3, 70, 2, 3),
            (20, 10, 64, 1, 1, 0),
            (128, 96, 1024, 8, 2, 1),
        ] {
            // A capped binding that cannot hold the rows one match needs (an error, tested
            // elsewhere) skips the case.
            if cap.is_some_and(|cap| u64::from(w) * c as u64 * 4 * (2 * u64::from(radius) + 1) > cap) {
                continue;
            }
            let map = AttributeMap {
                width: w,
                height: h,
                channels: c,
                data: (0..w as usize * h as usize * c)
                    .map(|i| if (i / c) % 11 == 4 { 0.0 } else { rng.range(-1.0, 1.0) })
                    .collect(),
            };
            // Blobs of groups with background between; the last group empty.
            let cell_groups: Vec<u32> = (0..w * h)
                .map(|i| {
                    let (x, y) = (i % w, i / w);
                    let g = x * (groups - 1).max(1) / w.max(1);
                    if (x + y) % 5 == 0 || groups == 1 {
                        NO_GROUP
                    } else {
                        g
                    }
                })
                .collect();
            // Queries: random, and some copies of cells (exact matches, cosine 1).
            let mut copied = Vec::new();
            let queries: Vec<f32> = (0..k)
                .flat_map(|q| {
                    if q % 4 == 0 {
                        let cell = rng.below((w * h) as usize);
                        copied.push((q, cell));
                        map.data[cell * c..(cell + 1) * c].to_vec()
                    } else {
                        (0..c).map(|_| rng.range(-1.0, 1.0)).collect()
                    }
                })
                .collect();
            let problem = GoalMatchProblem {
                queries: &queries,
                channels: c,
                map: &map,
                image: (640, 360),
                cell_groups: &cell_groups,
                groups,
                settings: MatchSettings { radius, temperature: 0.05 },
            };
            let want = cpu.engine().goal_match(&problem).unwrap();
            let got = gpu.engine().goal_match(&problem).unwrap();
            assert_eq!(want.len(), k * groups as usize);
            for (i, (g, w_)) in got.iter().zip(&want).enumerate() {
                let what = format!("{w}×{h}×{c}, keypoint {} group {}", i / groups as usize, i % groups as usize);
                assert!((g.cosine - w_.cosine).abs() <= COSINE_ABS, "{what}: cosine {} vs {}", g.cosine, w_.cosine);
                if w_.cell == NO_CELL || g.cell == NO_CELL {
                    assert_eq!(g.cell, w_.cell, "{what}: empty group on one side only");
                    continue;
                }
                if g.cell == w_.cell {
                    assert!((g.pixel - w_.pixel).length() <= PIXEL_ABS, "{what}: pixel {} vs {}", g.pixel, w_.pixel);
                }
                // A different best cell only for a near tie.
            }
            // Known answers: a copy of a (non-zero) cell matches it in its group with cosine 1.
            for (q, cell) in copied {
                let g = cell_groups[cell];
                if g != NO_GROUP && map.data[cell * c..(cell + 1) * c].iter().any(|&v| v != 0.0) {
                    let m = want[q * groups as usize + g as usize];
                    assert!(m.cosine > 1.0 - 1e-5, "a copy of cell {cell} matched with cosine {}", m.cosine);
                }
            }
        }
    }
}

/// The bundled scene's moved object and its consistent instance id at `frame`.
fn moved_object(scene: &Scene, field: &mut Field, frame: usize) -> (usize, Vec<plan::PlanInstance>, Truth) {
    let truth = Truth::load(scene.root()).unwrap().expect("the bundled scene has truth.json");
    let object = truth.goal.as_ref().expect("and a goal").object;
    let f = scene.frame(frame).unwrap();
    let a = d3fields::association::associate_in_scene(scene, &f).unwrap();
    let inst = a.instances.iter().find(|i| truth.object_of(frame, &i.views) == Some(object)).unwrap();
    let instances =
        job::instances_at(scene, field.engine(), frame, &d3fields::keypoints::KeypointParams::default()).unwrap();
    (inst.id as usize, instances, truth)
}

fn check_bundled_plan(field: &mut Field) {
    let scene = Scene::open(bundled_scene()).unwrap();
    let t = 3;
    let (id, instances, truth) = moved_object(&scene, field, t);
    let goal = scene.goal().unwrap().unwrap();
    let o = instances.iter().position(|i| i.id == id).unwrap();
    let p = plan::plan(
        field.engine(),
        &goal,
        &goal.camera,
        &instances,
        o,
        &PickPlace,
        &scene.workspace(),
        &PlanSettings::default(),
    )
    .unwrap();
    let target = truth.goal.as_ref().unwrap().pose;
    let (dp, da) = truth.pose_error(truth.goal.as_ref().unwrap().object, t, p.transform, &target);
    eprintln!("{}: planned pose off by {:.1} mm, {:.1}°", field.describe(), dp * 1e3, da.to_degrees());
    assert!(dp < 0.015 && da < 10f32.to_radians(), "off by {:.1} mm and {:.1}°", dp * 1e3, da.to_degrees());
    assert!(p.cost.windows(2).all(|w| w[1] <= w[0]), "best cost never rises: {:?}", p.cost);
    // The other mug is already at a goal mug and kept it; the moved one took the other.
    let corr = &p.correspondences;
    let other = instances.iter().position(|i| i.label == "mug" && i.id != id).unwrap();
    assert!(corr.already_there[other] && !corr.already_there[o]);
    assert_ne!(corr.assignment[other], corr.assignment[o]);
    assert_eq!(p.predicted.len(), instances[o].points.len());
}

#[test]
fn bundled_goal_is_planned_within_tolerance_on_cpu() {
    check_bundled_plan(&mut cpu_field());
}

#[test]
fn bundled_goal_is_planned_within_tolerance_on_gpu() {
    if let Some(mut field) = gpu_field() {
        check_bundled_plan(&mut field);
    }
}

/// A flat square object of keypoints seen from above; the goal is the same object moved by
/// `shift` and turned by `turn` about its centre.
fn push_world(shift: Vec3, turn: f32) -> (Camera, Vec<Vec3>, Vec<Vec2>) {
    let camera = Camera::look_at(
        Vec3::new(0.0, 0.0, 0.9),
        Vec3::ZERO,
        Vec3::Y,
        Intrinsics::new([470.0, 470.0, 319.5, 179.5]).unwrap(),
        640,
        360,
    )
    .unwrap();
    let points: Vec<Vec3> =
        (0..100).map(|i| Vec3::new(-0.1 + (i % 10) as f32 * 0.006, -0.03 + (i / 10) as f32 * 0.006, 0.02)).collect();
    let goal = PlanarPose { t: Vec2::new(shift.x, shift.y), yaw: turn };
    let pivot = plan::centroid(&points);
    let targets = points.iter().map(|&p| camera.project(goal.apply(pivot, p)).unwrap().0).collect();
    (camera, points, targets)
}

/// Receding-horizon push MPC on [`push_world`]: the task loss after each executed push.
fn push_losses(shift: Vec3, turn: f32, steps: usize) -> Vec<f32> {
    let (camera, mut points, targets) = push_world(shift, turn);
    let weights = vec![1.0; points.len()];
    let dynamics = Push::default();
    let workspace = d3fields::DEFAULT_WORKSPACE;
    let field = cpu_field();
    let settings = MpcSettings { samples: 256, horizon: 3, iterations: 10, seed: 7, ..Default::default() };
    let pivot = plan::centroid(&points);
    let (lo, hi) = dynamics.bounds(&workspace, pivot);
    let mut mpc = Mpc::new(settings.clone(), lo, hi, dynamics.noise(), &dynamics.initial(pivot)).unwrap();
    let loss = |points: &[Vec3]| {
        let cost =
            TaskCost { points, targets: &targets, weights: &weights, camera: &camera, pivot: plan::centroid(points) };
        d3fields::internals::kernel::rollout::task_cost(&cost, PlanarPose::default())
    };
    let mut losses = vec![loss(&points)];
    for _ in 0..steps {
        let pivot = plan::centroid(&points);
        let cost = TaskCost { points: &points, targets: &targets, weights: &weights, camera: &camera, pivot };
        let r = mpc.optimize(plan::evaluator(field.engine(), &cost, &dynamics, settings.horizon).unwrap()).unwrap();
        // Execute the first action on the (simulated) object, then plan again from there.
        let pose = dynamics.step(&points, pivot, PlanarPose::default(), &r.actions[..4]);
        points = points.iter().map(|&p| pose.apply(pivot, p)).collect();
        mpc.shift();
        losses.push(loss(&points));
    }
    losses
}

#[test]
fn push_plans_reduce_the_task_loss_at_every_mpc_step() {
    // 15 cm straight, then 10 cm with a 30° turn (off-centre pushes).
    for (shift, turn, end) in [(Vec3::new(0.12, 0.09, 0.0), 0.0, 0.01), (Vec3::new(0.08, 0.06, 0.0), 0.52, 0.01)] {
        let losses = push_losses(shift, turn, 6);
        eprintln!("push to {shift} turned {turn}: task loss per MPC step {losses:?}");
        assert!(losses.windows(2).all(|w| w[1] <= w[0]), "the loss rose: {losses:?}");
        assert!(losses.last().unwrap() < &(end * losses[0]), "the pushes did not get close: {losses:?}");
    }
}

#[test]
fn degenerate_inputs_give_clear_errors() {
    let scene = Scene::open(bundled_scene()).unwrap();
    let mut field = cpu_field();
    let (id, instances, _) = moved_object(&scene, &mut field, 3);
    let o = instances.iter().position(|i| i.id == id).unwrap();
    let goal = scene.goal().unwrap().unwrap();
    let ws = scene.workspace();
    let run = |field: &mut Field, goal: &Goal, camera: &Camera, settings: &PlanSettings| {
        plan::plan(field.engine(), goal, camera, &instances, o, &PickPlace, &ws, settings).unwrap_err()
    };
    let default = PlanSettings::default();
    // A goal whose masks show no mug.
    let mut no_mug = goal.clone();
    let mask = no_mug.mask.as_mut().unwrap();
    for inst in &mut mask.instances {
        if inst.label == "mug" {
            inst.label = "bowl".into();
        }
    }
    let e = run(&mut field, &no_mug, &goal.camera, &default);
    assert!(matches!(e, PlanError::GoalMissing { .. }), "{e}");
    assert!(e.to_string().contains("'mug'"), "{e}");
    // A goal with masks but no pixels of either goal mug: zero confidence.
    let mut empty = goal.clone();
    let m = empty.mask.as_mut().unwrap();
    *m = InstanceMask {
        labels: vec![0; m.labels.len()],
        instances: vec![
            MaskInstance { id: 8, label: "mug".into(), confidence: 1.0 },
            MaskInstance { id: 9, label: "mug".into(), confidence: 1.0 },
        ],
        ..m.clone()
    };
    let e = run(&mut field, &empty, &goal.camera, &default);
    assert!(matches!(e, PlanError::NoConfidence { .. }), "{e}");
    // A reference camera that looks away from the table sees no keypoint.
    let away = Camera::look_at(
        Vec3::new(0.0, 0.0, 0.9),
        Vec3::new(0.0, 0.0, 2.0),
        Vec3::Y,
        goal.camera.intrinsics(),
        goal.camera.width(),
        goal.camera.height(),
    )
    .unwrap();
    let mut unmasked = goal.clone();
    unmasked.mask = None;
    let e = run(&mut field, &unmasked, &away, &default);
    assert!(matches!(e, PlanError::Unseen { .. }), "{e}");
    // Zero samples, horizon 0.
    for (samples, horizon, what) in [(0, 1, "zero samples"), (16, 0, "horizon 0")] {
        let s = PlanSettings { mpc: MpcSettings { samples, horizon, ..Default::default() }, ..Default::default() };
        let e = run(&mut field, &goal, &goal.camera, &s);
        assert!(matches!(e, PlanError::Settings(_)) && e.to_string().contains(what), "{e}");
    }
    // A NaN in a user-given reference camera: the file is named.
    let dir = TempDir::new("plan-nan-camera");
    let mut extr = [1.0f32, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    extr[3] = f32::NAN;
    d3fields::io::npy::write(&dir.path().join("camera_extrinsics.npy"), &[4, 4], &extr).unwrap();
    d3fields::io::npy::write(&dir.path().join("camera_params.npy"), &[4], &[400.0, 400.0, 320.0, 180.0]).unwrap();
    let job = PlanJob {
        frame: Some(3),
        goal: None,
        reference: Some(dir.path().to_path_buf()),
        object: id.to_string(),
        task: Task::PickPlace,
        push_model: Default::default(),
        keypoints: Default::default(),
        settings: PlanSettings::default(),
    };
    let e = job::run(&scene, field.engine(), &job, |_| {}).unwrap_err().to_string();
    assert!(e.contains("camera_extrinsics.npy") || e.contains("camera_params.npy"), "{e}");
    // The label 'mug' names two instances.
    let e = d3fields::plan::find_object(&instances, "mug").unwrap_err().to_string();
    assert!(e.contains("name one by id"), "{e}");
    // Rollout problems with bad shapes.
    let weights = vec![0.0; instances[o].points.len()];
    let targets = vec![Vec2::ZERO; instances[o].points.len()];
    let cost = TaskCost {
        points: &instances[o].points,
        targets: &targets,
        weights: &weights,
        camera: &goal.camera,
        pivot: Vec3::ZERO,
    };
    let problem = RolloutProblem { cost, model: RolloutModel::PickPlace, horizon: 1, net: None };
    assert!(field.engine().rollout(&problem, &[0.0; 3]).unwrap_err().to_string().contains("not all zero"));
    let ones = vec![1.0; weights.len()];
    let problem = RolloutProblem { cost: TaskCost { weights: &ones, ..cost }, ..problem };
    assert!(field.engine().rollout(&problem, &[0.0; 4]).unwrap_err().to_string().contains("4 action values"));
    assert!(field.engine().rollout(&problem, &[f32::NAN; 3]).unwrap_err().to_string().contains("finite"));
}

/// Smallest cosine between a fused normal and the true face normal of the synthetic box: the
/// projective distance's level sets are parallel to a flat face, but depth noise is absent and
/// the central difference spans 8 mm of a face at least 7 cm wide, so within a few degrees.
const NORMAL_COSINE: f32 = 0.95;

#[test]
fn field_normals_point_out_of_the_faces_they_are_taken_on() {
    use d3fields::synthetic::tabletop::{Tabletop, TabletopSpec};
    let table = Tabletop::new(TabletopSpec::four_objects(16));
    let poses = TabletopSpec::four_poses();
    let field = Field::fuse(&d3fields::Engine::cpu(), &table.render(&poses), FieldParams::default()).unwrap();
    // Object 2 is a box of half extents (0.05, 0.035, 0.04) standing on the table.
    let b = poses[2];
    let turn = |v: Vec3| b.to_world(v) - b.to_world(Vec3::ZERO);
    let cases = [
        (b.to_world(Vec3::new(0.01, 0.0, 0.08)), Vec3::Z),       // its top
        (b.to_world(Vec3::new(0.05, 0.0, 0.04)), turn(Vec3::X)), // a side
        (b.to_world(Vec3::new(0.0, -0.035, 0.04)), turn(Vec3::NEG_Y)), // another side
        (Vec3::new(0.0, -0.25, 0.0), Vec3::Z),                   // the table
    ];
    let points: Vec<Vec3> = cases.iter().map(|c| c.0).collect();
    let normals = field.normals(&points, plan::NORMAL_STEP).unwrap();
    for ((p, want), got) in cases.iter().zip(&normals) {
        assert!(got.dot(*want) > NORMAL_COSINE, "at {p}: normal {got}, want {want}");
    }
    // Unseen space (under the table) has no normal.
    assert_eq!(field.normals(&[Vec3::new(0.0, -0.25, -0.1)], plan::NORMAL_STEP).unwrap(), vec![Vec3::ZERO]);
}

#[test]
fn keypoints_the_reference_camera_cannot_see_leave_the_task_loss() {
    let f = 500.0;
    let camera = Camera::look_at(
        Vec3::new(0.0, 0.0, 0.75),
        Vec3::ZERO,
        Vec3::Y,
        Intrinsics::new([f, f, 319.5, 239.5]).unwrap(),
        640,
        480,
    )
    .unwrap();
    let p = Vec3::new(0.05, 0.0, 0.03);
    let instance = plan::PlanInstance {
        id: 1,
        label: "box".into(),
        points: vec![p; 5],
        descriptors: vec![0.0; 5],
        channels: 1,
        // Up (seen), a side wall (grazing: 86° from the camera), facing down, unknown, and a
        // wall tilted 30° towards the camera (seen).
        normals: vec![Vec3::Z, Vec3::X, Vec3::NEG_Z, Vec3::ZERO, Vec3::new(-0.5, 0.0, 0.866)],
    };
    assert_eq!(plan::facing(&camera, &instance), vec![1.0, 0.0, 0.0, 1.0, 1.0]);
    // Without normals every keypoint counts.
    assert_eq!(plan::facing(&camera, &plan::PlanInstance { normals: Vec::new(), ..instance }), vec![1.0; 5]);
}

/// The learned push model's forward pass against PyTorch's on the same weights: float32 sums
/// in another order through 6 layers and a mean over neighbours; displacements are metres of
/// order 0.01–1, so 1e-5 m is far above rounding and far below any effect.
const TORCH_ABS: f32 = 1e-5;

/// tests/data/push_net_fixture.safetensors (`python -m d3fields.sim push-net-fixture`: random
/// weights, random keypoints and pushes, PyTorch's outputs): its tensors and its network.
fn torch_fixture(
) -> (std::collections::BTreeMap<String, d3fields::io::safetensors::Tensor>, d3fields::plan::dynamics::PushNet) {
    let bytes = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/push_net_fixture.safetensors")).unwrap();
    let t = d3fields::io::safetensors::read(&bytes, "fixture").unwrap();
    let net = d3fields::plan::dynamics::PushNet::from_tensors(|n| {
        t.get(n).map(|x| (x.shape.as_slice(), x.values.as_slice()))
    })
    .unwrap();
    (t, net)
}

#[test]
fn the_learned_push_model_equals_pytorchs_forward() {
    let (t, net) = torch_fixture();
    let mut cases = 0;
    for case in 0.. {
        let Some(points) = t.get(&format!("case{case}.points")) else { break };
        let length = t[&format!("case{case}.length")].values[0];
        let want = &t[&format!("case{case}.displacement")].values;
        let pts: Vec<Vec3> = points.values.chunks_exact(3).map(Vec3::from_slice).collect();
        let got = net.forward(0, &pts, length);
        assert_eq!(got.len() * 2, want.len());
        for (i, (g, w)) in got.iter().zip(want.chunks_exact(2)).enumerate() {
            assert!(
                (g.x - w[0]).abs() < TORCH_ABS && (g.y - w[1]).abs() < TORCH_ABS,
                "case {case} keypoint {i}: {g} vs {w:?}"
            );
        }
        cases += 1;
    }
    assert_eq!(cases, 4);
}

/// The training's analytic push and its correction (PyTorch, `learn.rule_push` and
/// `rigid_step(base="rule")`) against the engine's on the fixture's blocks: the same closed
/// form and fit in float32, summed in another order, on displacements up to about 0.5 m from
/// the random weights.
const TORCH_RULE_ABS: f32 = 2e-5;

#[test]
fn the_trainings_rule_and_its_correction_equal_the_engines() {
    use d3fields::plan::dynamics::LearnedPush;
    let (t, net) = torch_fixture();
    let rule = Push::default();
    let corrected = LearnedPush {
        net: std::sync::Arc::new(net),
        max_length: rule.max_length,
        disagreement: 1.0,
        on_rule: Some(RuleBase::everywhere(rule.half_width)),
    };
    // Only on contact, from the start and from the fixture's clearance (`learn.FIXTURE_CLEARANCE`,
    // in its metadata) ahead of it.
    let bytes = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/push_net_fixture.safetensors")).unwrap();
    let (_, metadata) = d3fields::io::safetensors::read_with_metadata(&bytes, "fixture").unwrap();
    let clearance: f32 = metadata["clearance"].parse().unwrap();
    let on_contact = |c| LearnedPush { on_rule: Some(RuleBase::on_contact(rule.half_width, c)), ..corrected.clone() };
    let (contact, clear) = (on_contact(0.0), on_contact(clearance));
    let (mut cases, mut moved, mut cleared) = (0, 0, 0);
    for case in 0.. {
        let Some(points) = t.get(&format!("rule{case}.points")) else { break };
        let pts: Vec<Vec3> = points.values.chunks_exact(3).map(Vec3::from_slice).collect();
        let action = &t[&format!("rule{case}.action")].values;
        let pivot = plan::centroid(&pts);
        let models =
            [("after", &rule as &dyn Dynamics), ("corrected", &corrected), ("contact", &contact), ("clear", &clear)];
        for (name, model) in models {
            let pose = model.step(&pts, pivot, PlanarPose::default(), action);
            let want = &t[&format!("rule{case}.{name}")].values;
            for (i, (p, w)) in pts.iter().zip(want.chunks_exact(2)).enumerate() {
                let g = pose.apply(pivot, *p);
                assert!(
                    (g.x - w[0]).abs() < TORCH_RULE_ABS && (g.y - w[1]).abs() < TORCH_RULE_ABS,
                    "case {case} {name} keypoint {i}: {g} vs {w:?}"
                );
            }
            moved += usize::from(name == "after" && pose != PlanarPose::default());
            cleared += usize::from(name == "clear" && pose == PlanarPose::default());
        }
        cases += 1;
    }
    // Some pushes move their block, some miss it or start inside it; the clearance leaves some
    // the rule moves.
    assert!(cases == 6 && moved >= 3 && moved < cases, "{cases} cases, {moved} moved by the rule");
    assert!(cleared > cases - moved, "{cleared} left with the clearance, {} by the rule", cases - moved);
}

/// Learned rollout costs, GPU against CPU: the network's float32 sums and the Procrustes fit's
/// reductions run in another order (a tree on the GPU), compounded over a horizon of 3; an
/// ensemble's cost adds its members' spread, summed in the same member order on both.
const LEARNED_REL: f32 = 2e-3;
const LEARNED_ABS: f32 = 0.05;

#[test]
fn learned_rollout_costs_match_on_gpu_and_cpu() {
    use d3fields::internals::kernel::push_net::WEIGHT_COUNT;
    use d3fields::plan::dynamics::PushNet;
    // Whatever the layout asked for, the learned model runs a workgroup per sample.
    let Some(gpu) = layout_gpu_field(None, Some(RolloutLayout::Workgroup)) else { return };
    let per_thread = layout_gpu_field(None, Some(RolloutLayout::Thread)).unwrap();
    let cpu = cpu_field();
    let mut rng = Rng::new(seed("learned_rollout_costs_match_on_gpu_and_cpu"));
    let nets: Vec<PushNet> = [1, 3, 8]
        .iter()
        .map(|members| PushNet::from_flat((0..WEIGHT_COUNT * members).map(|_| rng.range(-0.4, 0.4)).collect()).unwrap())
        .collect();
    let model = RolloutModel::Learned { max_length: 0.2, disagreement: 1.0, on_rule: None };
    let push = RolloutModel::Push { max_length: 0.2, half_width: 0.015 };
    // (samples, horizon, keypoints, members, disagreement weight, correcting the rule (only on
    // contact from a clearance)): one of each, a full workgroup of keypoints, many samples;
    // ensembles of 3 and of the most members, weighted 0, 1 and 2.5; networks on their own, as
    // corrections to the analytic push, and as corrections only where the rule's pusher meets
    // the object from 0 and from 1 and 5 cm ahead of the start.
    let cases = [
        (1, 1, 1, 0, 1.0, None),
        (300, 3, 20, 0, 1.0, None),
        (1000, 1, 64, 0, 1.0, None),
        (64, 2, 7, 0, 1.0, None),
        (1, 1, 1, 1, 1.0, None),
        (100, 3, 20, 1, 2.5, None),
        (150, 2, 64, 1, 0.0, None),
        (40, 1, 40, 2, 1.0, None),
        (1, 1, 1, 0, 1.0, Some(None)),
        (300, 3, 30, 0, 1.0, Some(None)),
        (100, 2, 64, 1, 1.0, Some(None)),
        (1, 1, 1, 0, 1.0, Some(Some(0.0))),
        (300, 3, 30, 0, 1.0, Some(Some(0.01))),
        (200, 2, 64, 1, 2.5, Some(Some(0.0))),
        (200, 2, 40, 2, 1.0, Some(Some(0.05))),
    ];
    for (m, t, k, which, disagreement, clearance) in cases {
        let net = &nets[which];
        let on_rule = clearance.map(|contact_clearance| RuleBase { half_width: 0.015, contact_clearance });
        let model = RolloutModel::Learned { max_length: 0.2, disagreement, on_rule };
        let task = random_task(&mut rng, k);
        let mut weights = task.weights.clone();
        weights[0] = 1.0;
        let pivot = plan::centroid(&task.points);
        let gyration = d3fields::internals::kernel::rollout::gyration(&task.points, pivot);
        let cost =
            TaskCost { points: &task.points, targets: &task.targets, weights: &weights, camera: &task.camera, pivot };
        let problem = RolloutProblem { cost, model, horizon: t, net: Some(net) };
        let actions = random_actions(&mut rng, push, pivot, m * t);
        let (want, _) = cpu.engine().rollout(&problem, &actions).unwrap();
        if clearance.flatten().is_some() && m > 1 {
            // The gate is exercised: some samples cost otherwise with the correction everywhere.
            let everywhere =
                RolloutModel::Learned { max_length: 0.2, disagreement, on_rule: Some(RuleBase::everywhere(0.015)) };
            let (other, _) = cpu.engine().rollout(&RolloutProblem { model: everywhere, ..problem }, &actions).unwrap();
            let gated = want.iter().zip(&other).filter(|(a, b)| a != b).count();
            assert!(gated > 0, "M={m}: no sample's pushes miss by the rule");
        }
        // Samples leaving a keypoint near the reference camera's plane are ill-conditioned on
        // both sides (as in `rollout_costs_match_on_gpu_and_cpu`): compared at NEAR_REL.
        let near: Vec<bool> = actions
            .chunks_exact(t * 4)
            .map(|seq| {
                (0..net.members()).any(|member| {
                    let pose = d3fields::internals::kernel::rollout::roll_out(&problem, gyration, member, seq);
                    task.points.iter().any(|&p| {
                        let z = task.camera.to_camera(pose.apply(pivot, p)).z;
                        z.abs() < NEAR_PLANE
                    })
                })
            })
            .collect();
        // A correction to the rule inherits the rule's contact decisions: a keypoint within
        // rounding of the pusher's band may be swept on one side only (`PUSH_AMBIGUOUS`).
        let ambiguous = if on_rule.is_some() { (m as f64 * PUSH_AMBIGUOUS).floor() as usize } else { 0 };
        for (layout, f) in [("workgroup", &gpu), ("thread", &per_thread)] {
            let (got, _) = f.engine().rollout(&problem, &actions).unwrap();
            let bad = differing_costs(&got, &want, &near, LEARNED_ABS, LEARNED_REL);
            assert!(
                bad.len() <= ambiguous,
                "{layout} M={m} T={t} K={k} members {} on the rule {on_rule:?}: {} samples differ, e.g. {:?}",
                net.members(),
                bad.len(),
                &bad[..bad.len().min(5)]
            );
        }
    }
    // Too many keypoints, or no weights: typed errors.
    let task = random_task(&mut rng, 65);
    let pivot = plan::centroid(&task.points);
    let cost =
        TaskCost { points: &task.points, targets: &task.targets, weights: &[1.0; 65], camera: &task.camera, pivot };
    let net = &nets[0];
    let err = cpu.engine().rollout(&RolloutProblem { cost, model, horizon: 1, net: Some(net) }, &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("at most 64"), "{err}");
    let cost = TaskCost { points: &task.points[..5], targets: &task.targets[..5], weights: &[1.0; 5], ..cost };
    for bad in [-1.0, f32::NAN] {
        let model = RolloutModel::Learned { max_length: 0.2, disagreement: bad, on_rule: None };
        let err =
            cpu.engine().rollout(&RolloutProblem { cost, model, horizon: 1, net: Some(net) }, &[0.0; 4]).unwrap_err();
        assert!(err.to_string().contains("disagreement weight"), "{err}");
    }
    // A correction to a rule whose pusher has no width.
    for bad in [-0.01, 0.0, f32::INFINITY] {
        let model =
            RolloutModel::Learned { max_length: 0.2, disagreement: 1.0, on_rule: Some(RuleBase::everywhere(bad)) };
        let err =
            cpu.engine().rollout(&RolloutProblem { cost, model, horizon: 1, net: Some(net) }, &[0.0; 4]).unwrap_err();
        assert!(err.to_string().contains(&format!("half-width {bad}")), "{err}");
    }
    let err = cpu.engine().rollout(&RolloutProblem { cost, model, horizon: 1, net: None }, &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("needs its weights"), "{err}");
}

/// A device solve's first batch is the host loop's up to float32 normals (a few ulps), so its
/// best cost agrees as the costs of one batch do.
const FIRST_BATCH_REL: f32 = 1e-3;
/// After several MPPI iterations the two paths' sequences drift apart by the float32-vs-float64
/// means and ulp-level samples; both must still reach about the same cost.
const SOLVE_REL: f32 = 0.1;

#[test]
fn mpc_solves_in_one_submission_match_the_host_loop() {
    use d3fields::plan::mpc::MpcProblem;
    use d3fields::plan::mpc::Optimizer;
    // The device driver whatever the adapter (CPU adapters default to the host loop).
    let Some((gpu, limited)) = gpu_backend().map(|mut g| {
        g.set_options(GpuOptions { mpc_driver: Some(d3fields::gpu::MpcDriver::Device), ..GpuOptions::default() });
        let limited = d3fields::gpu::adapter::loop_limit(g.adapter_info()).is_some();
        (Field::new(&d3fields::Engine::with_backend(Box::new(g)), FieldParams::default()).unwrap(), limited)
    }) else {
        return;
    };
    let cpu = cpu_field();
    let mut rng = Rng::new(seed("mpc_solves_in_one_submission_match_the_host_loop"));
    let push = RolloutModel::Push { max_length: 0.2, half_width: 0.015 };
    // (samples, horizon, iterations, model, optimizer): one sample, samples over several
    // sampling workgroups and more than the update's 256 threads, horizons 1 and 3.
    let mppi = Optimizer::Mppi { temperature: 0.02 };
    let cases = [
        (1, 1, 3, RolloutModel::PickPlace, mppi),
        (700, 1, 1, RolloutModel::PickPlace, Optimizer::Best),
        (700, 1, 8, RolloutModel::PickPlace, mppi),
        (300, 3, 6, push, mppi),
        (1000, 2, 5, push, Optimizer::Best),
    ];
    // A small learned case too (the learned rollouts run a workgroup per sample, with binding 5).
    let net = d3fields::plan::dynamics::PushNet::from_flat(
        (0..2 * d3fields::internals::kernel::push_net::WEIGHT_COUNT).map(|_| rng.range(-0.4, 0.4)).collect(),
    )
    .unwrap();
    let learned =
        RolloutModel::Learned { max_length: 0.2, disagreement: 1.0, on_rule: Some(RuleBase::everywhere(0.015)) };
    // And an update whose threads loop past llvmpipe's loop limit (each averages two of the
    // 280 numbers over 40 000 samples): there the host drives that solve (it came back from
    // the device with its second iteration's update cut short, no better than the first).
    let cases = cases.into_iter().chain([(64, 2, 2, learned, mppi), (40_000, 70, 2, push, mppi)]);
    for (m, t, n, model, optimizer) in cases {
        // Few keypoints for the large batch, whose rollouts would otherwise dominate the test.
        let task = random_task(&mut rng, if m > 10_000 { 4 } else { 40 });
        let mut weights = task.weights.clone();
        weights[0] = 1.0;
        let pivot = plan::centroid(&task.points);
        let cost =
            TaskCost { points: &task.points, targets: &task.targets, weights: &weights, camera: &task.camera, pivot };
        let net = matches!(model, RolloutModel::Learned { .. }).then_some(&net);
        let problem = RolloutProblem { cost, model, horizon: t, net };
        let (lower, upper, noise) = match model {
            RolloutModel::PickPlace => (
                vec![pivot.x - 0.2, pivot.y - 0.2, -3.2],
                vec![pivot.x + 0.2, pivot.y + 0.2, 3.2],
                vec![0.05, 0.05, 0.5],
            ),
            _ => (
                vec![pivot.x - 0.15, pivot.y - 0.15, pivot.x - 0.25, pivot.y - 0.25],
                vec![pivot.x + 0.15, pivot.y + 0.15, pivot.x + 0.25, pivot.y + 0.25],
                vec![0.03; 4],
            ),
        };
        let nominal: Vec<f32> = random_actions(&mut rng, model, pivot, t)
            .iter()
            .enumerate()
            .map(|(i, v)| v.clamp(lower[i % lower.len()], upper[i % lower.len()]))
            .collect();
        let (bases, scales) = common::random_schedule(&mut rng, n);
        let mpc = MpcProblem {
            samples: m,
            horizon: t,
            nominal: &nominal,
            lower: &lower,
            upper: &upper,
            noise: &noise,
            smoothing: 0.7,
            bases: &bases,
            scales: &scales,
            optimizer,
        };
        let what = format!("M={m} T={t} N={n} {model:?} {optimizer:?}");
        let want = cpu.engine().prepare_rollouts(&problem).unwrap().solve(&mpc).unwrap();
        let got = gpu.engine().prepare_rollouts(&problem).unwrap().solve(&mpc).unwrap();
        let tolerance = SolveTolerance { abs: COST_ABS, first_batch: FIRST_BATCH_REL, solve: SOLVE_REL };
        let close = |a: f32, b: f32, rel: f32| (a - b).abs() <= COST_ABS + rel * b.abs();
        if limited && m > 10_000 {
            assert_eq!(got.timings.round_trips, n, "{what}: the host drives it");
            assert!(
                got.history.iter().zip(&want.history).all(|(g, w)| close(*g, *w, FIRST_BATCH_REL)),
                "{what}: {:?} vs {:?}",
                got.history,
                want.history
            );
        } else {
            assert_device_solve_matches(&what, &want, &got, n, &tolerance);
        }
        // The best sequence read back is the one that cost that much, re-costed by the same
        // kernel (a CPU re-cost would differ where a keypoint near the camera's plane makes the
        // cost ill-conditioned: D3F_SEED=1798148244945157413, 1.66e10 px² 9e-4 apart).
        let (again, _) = gpu.engine().rollout(&problem, &got.best).unwrap();
        assert!(
            close(again[0], got.best_cost, COST_REL),
            "{what}: best sequence costs {} not {}",
            again[0],
            got.best_cost
        );
        assert!(got.best.iter().enumerate().all(|(i, v)| *v >= lower[i % lower.len()] && *v <= upper[i % lower.len()]));
    }
}

/// Rollout batches and device MPC solves report the kernels' device time (GPU timestamp
/// queries) exactly where the device has timestamps; the CPU backend never does.
#[test]
fn rollouts_and_solves_report_kernel_time_where_the_device_has_timestamps() {
    use d3fields::plan::mpc::MpcProblem;
    use d3fields::plan::mpc::Optimizer;
    let mut rng = Rng::new(seed("rollout kernel timings"));
    let task = random_task(&mut rng, 30);
    let mut weights = task.weights.clone();
    weights[0] = 1.0;
    let pivot = plan::centroid(&task.points);
    let cost =
        TaskCost { points: &task.points, targets: &task.targets, weights: &weights, camera: &task.camera, pivot };
    let problem = RolloutProblem { cost, model: RolloutModel::PickPlace, horizon: 1, net: None };
    let actions = random_actions(&mut rng, RolloutModel::PickPlace, pivot, 64);
    let nominal = actions[..3].to_vec();
    let (lower, upper) = (vec![pivot.x - 0.2, pivot.y - 0.2, -3.2], vec![pivot.x + 0.2, pivot.y + 0.2, 3.2]);
    let (noise, bases, scales) = (vec![0.05, 0.05, 0.5], vec![1u64, 2, 3], vec![1.0, 0.85, 0.7]);
    let mpc = MpcProblem {
        samples: 64,
        horizon: 1,
        nominal: &nominal,
        lower: &lower,
        upper: &upper,
        noise: &noise,
        smoothing: 0.7,
        bases: &bases,
        scales: &scales,
        optimizer: Optimizer::Mppi { temperature: 0.02 },
    };
    let cpu = cpu_field();
    assert_eq!(cpu.engine().rollout(&problem, &actions).unwrap().1.kernel, None);
    assert_eq!(cpu.engine().prepare_rollouts(&problem).unwrap().solve(&mpc).unwrap().timings.rollout.kernel, None);
    let Some(g) = gpu_backend() else { return };
    let has = g.timestamps();
    for driver in [d3fields::gpu::MpcDriver::Host, d3fields::gpu::MpcDriver::Device] {
        let mut g = gpu_backend().unwrap();
        g.set_options(GpuOptions { mpc_driver: Some(driver), ..GpuOptions::default() });
        let engine = d3fields::Engine::with_backend(Box::new(g));
        let batch = engine.rollout(&problem, &actions).unwrap().1;
        assert_eq!(batch.kernel.is_some(), has, "{batch:?}");
        let solve = engine.prepare_rollouts(&problem).unwrap().solve(&mpc).unwrap().timings;
        assert_eq!(solve.rollout.kernel.is_some(), has, "{driver:?}: {solve:?}");
        if let Some(k) = solve.rollout.kernel {
            assert!(k > std::time::Duration::ZERO && k < std::time::Duration::from_secs(60), "{solve:?}");
        }
    }
}

/// The shipped model's tensors in a file "m.safetensors" whose only metadata is `key = value`.
fn shipped_with(
    key: &str,
    value: &str,
) -> Result<d3fields::plan::dynamics::LearnedPush, d3fields::plan::dynamics::ModelError> {
    with_metadata([(key.to_string(), value.to_string())].into_iter().collect())
}

/// The shipped model's tensors with `meta` as its only metadata.
fn with_metadata(
    meta: std::collections::BTreeMap<String, String>,
) -> Result<d3fields::plan::dynamics::LearnedPush, d3fields::plan::dynamics::ModelError> {
    use d3fields::io::safetensors::{read, write_with_metadata};
    let tensors = read(d3fields::plan::dynamics::SHIPPED_PUSH_MODEL, "shipped").unwrap();
    d3fields::plan::dynamics::LearnedPush::from_safetensors(&write_with_metadata(&tensors, &meta), "m.safetensors")
}

/// A model file's `disagreement` metadata sets the ensemble's weight in the cost (default 1);
/// a value that is no finite non-negative number is a typed error naming the file.
#[test]
fn a_model_file_carries_its_disagreement_weight() {
    use d3fields::plan::dynamics::{LearnedPush, ModelError};
    let with = |value: &str| shipped_with("disagreement", value);
    // The shipped ensemble's weight was chosen in the closed loop (docs/simulator.md).
    assert_eq!(LearnedPush::shipped().unwrap().disagreement, 2.0);
    let model = with("2.5").unwrap();
    assert_eq!(model.disagreement, 2.5);
    assert!(matches!(
        d3fields::plan::dynamics::Dynamics::model(&model),
        Some(RolloutModel::Learned { disagreement, .. }) if disagreement == 2.5
    ));
    for bad in ["-1", "NaN", "a lot"] {
        let err = with(bad).unwrap_err();
        assert!(matches!(err, ModelError::Disagreement { .. }), "{bad}: {err}");
        assert!(err.to_string().contains("m.safetensors") && err.to_string().contains(bad), "{err}");
    }
}

/// A model file's `base` metadata says whether its networks predict the whole motion (`none`,
/// the default), a correction to the analytic push (`rule`) or that correction only where the
/// rule's pusher meets the object (`rule-contact`); a zero correction predicts the rule's pushes
/// exactly.
#[test]
fn a_model_file_says_whether_it_corrects_the_rule() {
    use d3fields::plan::dynamics::{LearnedPush, ModelError};
    let with = |value: &str| shipped_with("base", value);
    let rule = Push::default();
    // The shipped ensemble corrects the rule only on contact, from the default clearance.
    assert_eq!(
        LearnedPush::shipped().unwrap().on_rule,
        Some(RuleBase::on_contact(rule.half_width, DEFAULT_CONTACT_CLEARANCE))
    );
    assert_eq!(with("none").unwrap().on_rule, None);
    // Without `disagreement` metadata the weight is 1.
    assert_eq!(with("none").unwrap().disagreement, 1.0);
    let model = with("rule").unwrap();
    assert_eq!(model.on_rule, Some(RuleBase::everywhere(rule.half_width)));
    assert!(
        matches!(model.model(), Some(RolloutModel::Learned { on_rule: Some(r), .. }) if r.half_width == rule.half_width)
    );
    let contact = with("rule-contact").unwrap();
    assert_eq!(contact.on_rule, Some(RuleBase::on_contact(rule.half_width, DEFAULT_CONTACT_CLEARANCE)));
    assert!(matches!(
        contact.model(),
        Some(RolloutModel::Learned { on_rule: Some(r), .. }) if r.contact_clearance == Some(DEFAULT_CONTACT_CLEARANCE)
    ));
    let metadata = |pairs: &[(&str, &str)]| pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    let clear = with_metadata(metadata(&[("base", "rule-contact"), ("clearance", "0.02")])).unwrap();
    assert_eq!(clear.on_rule, Some(RuleBase::on_contact(rule.half_width, 0.02)));
    for bad in ["-0.01", "inf", "a bit"] {
        let err = with_metadata(metadata(&[("base", "rule-contact"), ("clearance", bad)])).unwrap_err();
        assert!(matches!(err, ModelError::Clearance { .. }) && err.to_string().contains(bad), "{bad}: {err}");
    }
    let err = with("physics").unwrap_err();
    assert!(matches!(err, ModelError::Base { .. }) && err.to_string().contains("m.safetensors"), "{err}");
    // Zero networks on the rule: the rule's step and rollout.
    let zero = LearnedPush {
        net: std::sync::Arc::new(
            d3fields::plan::dynamics::PushNet::from_flat(vec![
                0.0;
                2 * d3fields::internals::kernel::push_net::WEIGHT_COUNT
            ])
            .unwrap(),
        ),
        on_rule: Some(RuleBase::everywhere(rule.half_width)),
        ..model
    };
    let pts: Vec<Vec3> =
        (0..12).map(|i| Vec3::new(0.3 + 0.01 * (i % 4) as f32, 0.1 + 0.012 * (i / 4) as f32, 0.02)).collect();
    let pivot = plan::centroid(&pts);
    let actions = [0.25, 0.13, 0.4, 0.13, 0.43, 0.0, 0.43, 0.15];
    let (want, got) = (rule.final_pose(&pts, pivot, &actions), zero.final_pose(&pts, pivot, &actions));
    assert!(want.t.length() > 0.01 && want.yaw.abs() > 0.01, "the rule moves and turns the block: {want:?}");
    // The same turn, up to whole turns (the fit's turn per push lies in (−π, π]).
    let turn = Vec2::from_angle(got.yaw).angle_to(Vec2::from_angle(want.yaw));
    assert!((got.t - want.t).length() < 1e-5 && turn.abs() < 1e-4, "{got:?} vs {want:?}");
}

/// An ensemble's prediction is the rigid motion nearest its members' mean keypoints: members
/// that move every keypoint by a constant (their last bias alone) predict the mean of their
/// moves, for one push (`step`) and through `final_pose` over two pushes (each member rolled out
/// on its own).
#[test]
fn an_ensembles_prediction_is_its_members_mean() {
    use d3fields::internals::kernel::push_net::WEIGHT_COUNT;
    use d3fields::plan::dynamics::{LearnedPush, PushNet};
    // Displacements leave the network in units of 10 cm (`kernel::push_net::POSITION_SCALE`).
    let member = |along: f32, left: f32| {
        let mut w = vec![0.0; WEIGHT_COUNT];
        w[WEIGHT_COUNT - 2] = along * 10.0;
        w[WEIGHT_COUNT - 1] = left * 10.0;
        w
    };
    let weights = [member(0.01, 0.0), member(0.03, 0.02)].concat();
    let model = LearnedPush {
        net: std::sync::Arc::new(PushNet::from_flat(weights).unwrap()),
        max_length: 0.2,
        disagreement: 1.0,
        on_rule: None,
    };
    let pts: Vec<Vec3> = (0..6).map(|i| Vec3::new(0.3 + 0.01 * i as f32, 0.1 + 0.004 * (i % 2) as f32, 0.02)).collect();
    let pivot = plan::centroid(&pts);
    // A push along +y: "along" is +y and "left" is −x, so the members move the keypoints by
    // (0, 1) cm and (−2, 3) cm.
    let push = [0.32, 0.0, 0.32, 0.1];
    let one = model.step(&pts, pivot, PlanarPose::default(), &push);
    assert!((one.t - Vec2::new(-0.01, 0.02)).length() < 1e-6 && one.yaw.abs() < 1e-5, "{one:?}");
    let two = model.final_pose(&pts, pivot, &[push, push].concat());
    assert!((two.t - Vec2::new(-0.02, 0.04)).length() < 1e-6 && two.yaw.abs() < 1e-5, "{two:?}");
}

/// Where the adapter caps a shader invocation's loop iterations (llvmpipe: 65 535 in all, then
/// wrong numbers without an error), rollouts too long for one thread per sample run the
/// workgroup layout instead and cost what the CPU costs; rollouts too long for that too are a
/// typed error. Elsewhere both sizes simply match the CPU.
#[test]
fn rollouts_past_the_adapters_loop_limit_switch_layout_or_are_refused() {
    let Some(gpu) = layout_gpu_field(None, Some(RolloutLayout::Thread)) else { return };
    let cpu = cpu_field();
    let mut rng = Rng::new(seed("rollouts_past_the_adapters_loop_limit"));
    let camera = random_camera(&mut rng);
    let push = RolloutModel::Push { max_length: 0.2, half_width: 0.015 };
    // 8000 keypoints over 10 pushes: about 88 000 iterations for one thread per sample, 1 400
    // for a workgroup's thread.
    let k = 8000;
    let centre = Vec3::new(rng.range(-0.1, 0.1), rng.range(-0.1, 0.1), 0.0);
    let points: Vec<Vec3> = (0..k)
        .map(|_| centre + Vec3::new(rng.range(-0.05, 0.05), rng.range(-0.05, 0.05), rng.range(0.0, 0.08)))
        .collect();
    let targets: Vec<Vec2> = (0..k).map(|_| Vec2::new(rng.range(0.0, 640.0), rng.range(0.0, 360.0))).collect();
    let weights: Vec<f32> = (0..k).map(|_| rng.range(0.1, 1.0)).collect();
    let pivot = plan::centroid(&points);
    let cost = TaskCost { points: &points, targets: &targets, weights: &weights, camera: &camera, pivot };
    let problem = RolloutProblem { cost, model: push, horizon: 10, net: None };
    let actions = random_actions(&mut rng, push, pivot, 64 * 10);
    let (want, _) = cpu.engine().rollout(&problem, &actions).unwrap();
    let (got, _) = gpu.engine().rollout(&problem, &actions).unwrap();
    for (s, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!((g - w).abs() <= COST_ABS + COST_REL * w.abs(), "sample {s}: GPU {g} against the CPU's {w}");
    }
    // A million keypoints over 20 pushes passes the limit in either layout.
    let adapter = d3fields::gpu::GpuBackend::new(d3fields::AdapterPreference::from_env().unwrap()).unwrap();
    if d3fields::gpu::adapter::loop_limit(adapter.adapter_info()).is_some() {
        let many: Vec<Vec3> = (0..1_000_000).map(|i| points[i % k]).collect();
        let (t, w) = (vec![Vec2::ZERO; many.len()], vec![1.0; many.len()]);
        let cost = TaskCost { points: &many, targets: &t, weights: &w, camera: &camera, pivot };
        let problem = RolloutProblem { cost, model: push, horizon: 20, net: None };
        let e = gpu.engine().rollout(&problem, &random_actions(&mut rng, push, pivot, 20)).unwrap_err();
        assert!(e.to_string().contains("loop iterations") && e.to_string().contains("CPU backend"), "{e}");
    }
}
