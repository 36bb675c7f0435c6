//! Keypoint tracking (SPEC §4): the bundled sequence against its ground truth, synthetic rigid
//! motions, an object that leaves, analytic gradients against finite differences, GPU/CPU
//! parity of the optimisation, and bad input.

mod common;

use common::bundled_scene;
use d3fields::association::{associate, query_labels, AssociationParams};
use d3fields::field::{BackendChoice, Field, FieldParams};
use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use d3fields::scene::truth::Truth;
use d3fields::tracking::{TrackParams, Tracker};
use d3fields::Scene;

/// Worst tolerated tracking error of the moving mug's keypoints per frame (metres): a few
/// millimetres, against a motion of 2.5 cm and 12° per frame.
const MOVING_MEAN: f32 = 0.003;
const MOVING_WORST: f32 = 0.008;
/// How far the still objects' keypoints may wander (metres).
const STILL_WORST: f32 = 0.002;

/// Tracks the bundled sequence on `field`; per frame and instance the (mean, worst) error
/// against the truth and whether it was lost.
fn track_bundled(field: &mut Field) -> Vec<Vec<(f32, f32, bool, bool)>> {
    let scene = Scene::open(bundled_scene()).unwrap();
    let truth = Truth::load(scene.root()).unwrap().unwrap();
    let frame0 = scene.frame(0).unwrap();
    let ws = scene.config().workspace.unwrap();
    let a =
        associate(&frame0, &query_labels(&scene, &frame0), &AssociationParams { workspace: ws, ..Default::default() })
            .unwrap();
    let frame0 = a.apply(&frame0);
    field.upload(&frame0).unwrap();
    let ids: Vec<usize> = a.instances.iter().map(|i| i.id as usize).collect();
    let objects: Vec<usize> = a.instances.iter().map(|i| truth.object_of(0, &i.views).unwrap()).collect();
    let kps = initialize_instances(field, &frame0, CandidateSource::Cloud, &ids, &KeypointParams::default()).unwrap();
    let mut tracker = Tracker::new(&frame0, kps.clone(), TrackParams::default()).unwrap();
    let mut out = Vec::new();
    for t in 1..scene.frames().len() {
        let steps = tracker.step(field, &scene.frame(t).unwrap()).unwrap();
        let mut row = Vec::new();
        for (s, step) in steps.iter().enumerate() {
            let o = objects[s];
            let errs: Vec<f32> = kps[s]
                .points
                .iter()
                .zip(&step.points)
                .map(|(&x0, &x)| (truth.poses[0][o].carry(&truth.poses[t][o], x0) - x).length())
                .collect();
            let mean = errs.iter().sum::<f32>() / errs.len() as f32;
            let worst = errs.iter().copied().fold(0.0, f32::max);
            let moving = (truth.poses[t][o].position - truth.poses[0][o].position).length() > 0.01;
            eprintln!(
                "frame {t} instance {} ({}{}): error mean {:.2} mm, worst {:.2} mm; held {:.2}, lost {}",
                step.instance,
                truth.labels[o],
                if moving { ", moving" } else { "" },
                mean * 1e3,
                worst * 1e3,
                step.held,
                step.lost
            );
            row.push((mean, worst, moving, step.lost));
        }
        out.push(row);
    }
    out
}

fn check_bundled(result: &[Vec<(f32, f32, bool, bool)>]) {
    let mut moving_seen = false;
    for (t, row) in result.iter().enumerate() {
        for &(mean, worst, moving, lost) in row {
            assert!(!lost, "frame {}: an instance was flagged lost", t + 1);
            if moving {
                moving_seen = true;
                assert!(
                    mean < MOVING_MEAN && worst < MOVING_WORST,
                    "frame {}: moving mug off by {mean} m mean, {worst} m worst",
                    t + 1
                );
            } else {
                assert!(worst < STILL_WORST, "frame {}: a still object's keypoints moved {worst} m", t + 1);
            }
        }
    }
    assert!(moving_seen, "the sequence has a moving object");
}

#[test]
fn bundled_sequence_follows_the_true_motion() {
    let mut field = Field::new(BackendChoice::Cpu, FieldParams::default()).unwrap();
    check_bundled(&track_bundled(&mut field));
}

#[test]
fn bundled_sequence_on_the_gpu_path() {
    let Some(gpu) = common::gpu_backend() else { return };
    let mut field = Field::with_backend(Box::new(gpu), FieldParams::default()).unwrap();
    check_bundled(&track_bundled(&mut field));
}

use d3fields::cpu::track::{apply_motion, instance_loss, keypoint_term};
use d3fields::cpu::CpuFrame;
use d3fields::field::Normalization;
use d3fields::tracking::{InstanceSpan, KeypointTerm, Motion, TrackSettings};
use glam::Vec3;

/// Finite-difference step (metres): small against a pixel's footprint (~1 cm here), large
/// against float32 rounding of positions near 1 m.
const FD_STEP: f32 = 2e-4;
/// Relative agreement of gradients: differences at FD_STEP carry O(h²) curvature error and
/// float32 noise of ~1e-7·loss/h.
const FD_TOLERANCE: f32 = 2e-2;

/// Central differences of the loss of one keypoint (desc + free_weight · free) along each axis.
fn fd_grad(f: impl Fn(Vec3) -> f32, x: Vec3, h: f32) -> Vec3 {
    let mut g = Vec3::ZERO;
    for k in 0..3 {
        let mut e = Vec3::ZERO;
        e[k] = h;
        g[k] = (f(x + e) - f(x - e)) / (2.0 * h);
    }
    g
}

#[test]
fn keypoint_gradients_match_finite_differences() {
    let mut rng = common::Rng::new(common::seed("keypoint_gradients_match_finite_differences"));
    let spec =
        common::SceneSpec { views: 3, width: 80, height: 60, features: Some((16, 12, 8)), masks: false, color: false };
    let frame = common::random_frame(&mut rng, spec);
    let cpu = CpuFrame::new(&frame, None);
    let maps = cpu.features.as_ref().unwrap();
    let (mut checked, mut total) = (0, 0);
    for normalization in [Normalization::Visible, Normalization::Weighted] {
        let params = FieldParams { normalization, ..Default::default() };
        let points = common::random_points(&mut rng, &frame, 400);
        for x in points {
            let reference: Vec<f32> = (0..8).map(|_| rng.range(-1.0, 1.0)).collect();
            let (mut taps, mut row) = (Vec::new(), Vec::new());
            let mut eval =
                |x: Vec3| keypoint_term(x, &reference, &cpu.views, maps, &params, 100.0, &mut taps, &mut row);
            let t = eval(x);
            if t.views == 0 {
                continue;
            }
            let loss = |p: Vec3| {
                let u =
                    keypoint_term(p, &reference, &cpu.views, maps, &params, 100.0, &mut Vec::new(), &mut Vec::new());
                u.desc + 100.0 * u.free
            };
            // Where the loss is not differentiable within reach of the step (a depth pixel
            // edge, a visibility edge, a map cell edge), differences at two step sizes
            // disagree: such points are skipped, and must be a minority.
            // (A kink, e.g. |r| = mu or a bilinear cell edge, shows as one-sided differences
            // that disagree.)
            let (fd, fine) = (fd_grad(&loss, x, FD_STEP), fd_grad(&loss, x, FD_STEP / 4.0));
            let l0 = loss(x);
            let one_sided = |s: f32| {
                let h = s * FD_STEP / 4.0;
                Vec3::from_array([0, 1, 2].map(|k| (loss(x + Vec3::AXES[k] * h) - l0) / h))
            };
            let scale = fd.length().max(t.grad_x.length()).max(1.0);
            total += 1;
            if (fd - fine).length() > FD_TOLERANCE * scale
                || (one_sided(1.0) - one_sided(-1.0)).length() > FD_TOLERANCE * scale
            {
                continue;
            }
            assert!(
                (fd - t.grad_x).length() <= FD_TOLERANCE * scale,
                "{normalization:?} at {x}: analytic {} vs differences {fd}",
                t.grad_x
            );
            checked += 1;
        }
    }
    eprintln!("{checked} of {total} seen points compared");
    assert!(
        checked > 100 && checked * 10 > total * 7,
        "most points are differentiable at this scale ({checked} of {total})"
    );
}
