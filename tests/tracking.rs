//! Keypoint tracking (SPEC §4): the bundled sequence against its ground truth, synthetic rigid
//! motions, an object that leaves, analytic gradients against finite differences, GPU/CPU
//! parity of the optimisation, and bad input.

mod common;

use common::bundled_scene;
use d3fields::association::associate_in_scene;
use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use d3fields::scene::truth::Truth;
use d3fields::scene::Scene;
use d3fields::tracking::{TrackParams, Tracker};
use d3fields::{Field, FieldParams};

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
    let a = associate_in_scene(&scene, &frame0).unwrap();
    let frame0 = a.apply(&frame0).unwrap();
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
            let (mean, worst) = truth.keypoint_error(o, 0, t, &kps[s].points, &step.points);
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
    let mut field = Field::new(&d3fields::Engine::cpu(), FieldParams::default()).unwrap();
    check_bundled(&track_bundled(&mut field));
}

#[test]
fn bundled_sequence_on_the_gpu_path() {
    let Some(gpu) = common::gpu_backend() else { return };
    let mut field = Field::new(&d3fields::Engine::with_backend(Box::new(gpu)), FieldParams::default()).unwrap();
    check_bundled(&track_bundled(&mut field));
}

use d3fields::internals::cpu::track::{keypoint_term, TermScratch};
use d3fields::internals::cpu::CpuFrame;
use d3fields::tracking::{InstanceSpan, Motion, TrackSettings};
use d3fields::Normalization;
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
    let cpu = CpuFrame::new(&frame, &d3fields::Upload::ALL);
    let maps = cpu.features.as_ref().unwrap();
    let (mut checked, mut total) = (0, 0);
    let mut disagree = Vec::new();
    for normalization in [Normalization::Visible, Normalization::Weighted] {
        let params = FieldParams { normalization, ..Default::default() };
        let points = common::random_points(&mut rng, &frame, 400);
        for x in points {
            let reference: Vec<f32> = (0..8).map(|_| rng.range(-1.0, 1.0)).collect();
            let t = keypoint_term(x, &reference, &cpu.views, maps, &params, 100.0, &mut TermScratch::default());
            if t.views == 0 {
                continue;
            }
            let loss = |p: Vec3| {
                let u = keypoint_term(p, &reference, &cpu.views, maps, &params, 100.0, &mut TermScratch::default());
                u.desc + 100.0 * u.free
            };
            // Where the loss is not differentiable within reach of the step (a depth pixel
            // edge, a visibility edge, a map cell edge), differences at two step sizes
            // disagree: such points are skipped, and must be a minority.
            // (A kink, e.g. |r| = mu or a bilinear cell edge, shows as one-sided differences
            // that disagree.)
            let (fd, fine) = (fd_grad(loss, x, FD_STEP), fd_grad(loss, x, FD_STEP / 4.0));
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
            if (fd - t.grad_x).length() > FD_TOLERANCE * scale {
                disagree.push(format!("{normalization:?} at {x}: analytic {} vs differences {fd}", t.grad_x));
            }
            checked += 1;
        }
    }
    eprintln!("{checked} of {total} seen points compared, {} disagree", disagree.len());
    assert!(
        checked > 100 && checked * 10 > total * 7,
        "most points are differentiable at this scale ({checked} of {total})"
    );
    // The kink tests above are heuristics: a kink a few tens of micrometres away can bend the
    // differences without tripping them (D3F_SEED=1797543390009107411: 2.36 at FD_STEP, 2.55 at a
    // quarter of it, 3.19 at a sixteenth, the analytic value), and a gradient near 0 meets the
    // differences' float32 noise (D3F_SEED=1797543480894890515). Such points turned up in about
    // one run in thirty, one point of several hundred; a wrong gradient disagrees nearly
    // everywhere. So at most one compared point in a hundred may disagree.
    assert!(
        disagree.len() * 100 <= checked,
        "{} of {checked} points disagree: {}",
        disagree.len(),
        disagree.iter().take(5).cloned().collect::<Vec<_>>().join("; ")
    );
}

/// `frame` with each view changed by `change` (given the view's index).
fn edit_views(frame: &d3fields::Frame, mut change: impl FnMut(usize, &mut d3fields::View)) -> d3fields::Frame {
    let views = frame
        .views()
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let mut v = v.clone();
            change(i, &mut v);
            v
        })
        .collect();
    d3fields::Frame::new(views).unwrap()
}

/// Largest wave number of the smooth frames' descriptor waves per axis (rad/m).
const WAVE: f32 = 25.0;

/// A frame of `spec` whose descriptor maps are smooth functions of the surface point each
/// cell sees (like the bundled stand-ins), so the descriptor loss has a basin around the truth.
fn smooth_frame(rng: &mut common::Rng, spec: common::SceneSpec, channels: usize) -> d3fields::Frame {
    let frame = common::random_frame(rng, common::SceneSpec { features: None, ..spec });
    let waves: Vec<(Vec3, f32)> =
        (0..channels).map(|_| (rng.vec3(Vec3::splat(-WAVE), Vec3::splat(WAVE)), rng.range(0.0, 6.3))).collect();
    edit_views(&frame, |_, v| {
        let (w, h) = (v.camera.width() / 2, v.camera.height() / 2);
        let mut data = Vec::with_capacity((w * h) as usize * channels);
        for y in 0..h {
            for x in 0..w {
                // The image pixel of this cell (corner-aligned), its depth, its surface point.
                let u = x as f32 * (v.camera.width() - 1) as f32 / (w - 1) as f32;
                let vv = y as f32 * (v.camera.height() - 1) as f32 / (h - 1) as f32;
                let d = v.depth.at(u.round() as i64, vv.round() as i64);
                let p = v.camera.back_project(glam::Vec2::new(u, vv), if d > 0.0 { d } else { 1.0 });
                data.extend(waves.iter().map(|&(k, phase)| (k.dot(p) + phase).sin()));
            }
        }
        v.features = Some(d3fields::AttributeMap { width: w, height: h, channels, data: data.into() });
    })
}

/// The frame as seen after the whole world moved by `x ↦ R x + t`: the same images, each camera
/// composed with the inverse motion.
fn moved_world(frame: &d3fields::Frame, r: glam::Quat, t: Vec3) -> d3fields::Frame {
    edit_views(frame, |_, v| {
        let m = v.camera.world_to_camera() * glam::Mat4::from_rotation_translation(r, t).inverse();
        let rows = m.transpose().to_cols_array_2d().map(|row| row.map(f64::from));
        v.camera = d3fields::Camera::new(v.camera.intrinsics(), rows, v.camera.width(), v.camera.height()).unwrap();
    })
}

/// Surface points of `frame` seen by at least two views, with their descriptors.
fn surface_keypoints(
    field: &mut Field,
    frame: &d3fields::Frame,
    rng: &mut common::Rng,
    n: usize,
) -> (Vec<Vec3>, Vec<f32>) {
    let view = &frame.views()[0];
    let (w, h) = (view.camera.width() as usize, view.camera.height() as usize);
    let mut points = Vec::new();
    while points.len() < n {
        let (u, v) = (w / 4 + rng.below(w / 2), h / 4 + rng.below(h / 2));
        let d = view.depth.data[v * w + u];
        if d.is_finite() && d > 0.0 {
            let p = view.camera.back_project(glam::Vec2::new(u as f32, v as f32), d);
            let out = field.query(&[p], d3fields::Outputs::GEOMETRY).unwrap();
            if out.valid.unwrap()[0] && out.dist.unwrap()[0].abs() < 0.005 {
                points.push(p);
            }
        }
    }
    let f = field.query(&points, d3fields::Outputs { features: true, ..Default::default() }).unwrap();
    (points, f.features.unwrap())
}

/// Random smooth scenes with a known 1.5 cm, 4.6° motion of the whole world, tracked from rest.
/// Adam at its fixed rate misses the basin on about one random scene in thirty (the loss rises
/// from the start, or overshoots: D3F_SEED=1797543912651491651 on the CPU backend), so each
/// engine tracks five scenes and must recover the motion in at least three (two misses of three,
/// about one run in 150 over both engines, happened: D3F_SEED=1797607251099862146; three of five,
/// about one in 1 300); a broken gradient, optimiser or kernel misses it in all of them.
#[test]
fn a_known_rigid_motion_is_recovered() {
    let mut rng = common::Rng::new(common::seed("a_known_rigid_motion_is_recovered"));
    let seeds: Vec<u64> = (0..5).map(|_| rng.next_u64()).collect();
    for (name, engine) in common::engines() {
        let errors: Vec<f32> = seeds.iter().map(|&s| rigid_motion_error(&engine, s)).collect();
        eprintln!("{name}: mean keypoint errors {errors:?} m");
        let recovered = errors.iter().filter(|&&e| e < 0.002).count();
        assert!(recovered >= 3, "{name}: the motion was recovered in {recovered} of 5 scenes ({errors:?} m)");
    }
}

/// The mean keypoint error (metres) after tracking a random smooth scene from `seed` through a
/// known rigid motion.
fn rigid_motion_error(engine: &d3fields::Engine, seed: u64) -> f32 {
    let mut rng = common::Rng::new(seed);
    let spec = common::SceneSpec { views: 4, width: 160, height: 120, features: None, masks: false, color: false };
    let frame = smooth_frame(&mut rng, spec, 16);
    let mut field = Field::new(engine, FieldParams::default()).unwrap();
    field.upload(&frame).unwrap();
    let (points, references) = surface_keypoints(&mut field, &frame, &mut rng, 100);
    let (r, t) = (
        glam::Quat::from_axis_angle(rng.vec3(Vec3::splat(-1.0), Vec3::ONE).normalize(), 0.08),
        Vec3::new(0.012, -0.008, 0.004),
    );
    field.upload(&moved_world(&frame, r, t)).unwrap();
    let pivot = points.iter().copied().sum::<Vec3>() / points.len() as f32;
    let spans = [InstanceSpan { begin: 0, end: 100, pivot }];
    let problem = d3fields::tracking::TrackProblem {
        points: &points,
        references: &references,
        channels: 16,
        spans: &spans,
        start: &[Motion::default()],
        settings: TrackSettings { iterations: 200, ..Default::default() },
    };
    let solution = field.track(&problem).unwrap();
    let errs: Vec<f32> =
        points.iter().zip(&solution.terms).map(|(&x, term)| (r * x + t - term.point).length()).collect();
    let mean = errs.iter().sum::<f32>() / errs.len() as f32;
    eprintln!(
        "scene {seed}: recovered motion {:?}; keypoint error mean {:.2} mm, worst {:.2} mm",
        solution.motions[0],
        mean * 1e3,
        errs.iter().copied().fold(0.0, f32::max) * 1e3
    );
    mean
}

#[test]
fn an_object_that_leaves_is_flagged_lost_and_stays_put() {
    for (name, engine) in common::engines() {
        eprintln!("{name}");
        lost_object_on(&engine);
    }
}

fn lost_object_on(engine: &d3fields::Engine) {
    let mut rng = common::Rng::new(common::seed("an_object_that_leaves_is_flagged_lost_and_stays_put"));
    let spec = common::SceneSpec { views: 3, width: 120, height: 90, features: None, masks: false, color: false };
    let frame = smooth_frame(&mut rng, spec, 16);
    let mut field = Field::new(engine, FieldParams::default()).unwrap();
    field.upload(&frame).unwrap();
    let (points, descriptors) = surface_keypoints(&mut field, &frame, &mut rng, 50);
    let kp = d3fields::keypoints::Keypoints { instance: 1, points: points.clone(), descriptors, channels: 16 };
    let mut tracker = Tracker::new(&frame, vec![kp], TrackParams::default()).unwrap();
    // Still there: held.
    let step = tracker.step(&mut field, &frame).unwrap().remove(0);
    assert!(!step.lost && step.held > 0.9, "a still object is held ({})", step.held);
    // Gone: the surface left the workspace (no depth readings where it was, other content).
    let gone = edit_views(&frame, |_, v| v.depth.data.iter_mut().for_each(|d| *d = 0.0));
    let before = tracker.positions()[0].clone();
    let step = tracker.step(&mut field, &gone).unwrap().remove(0);
    assert!(step.lost, "an object that left is lost (held {})", step.held);
    assert!(step.confidence.iter().all(|&c| c == 0.0));
    assert_eq!(step.points, before, "a lost instance keeps last frame's keypoints");
    // Its surface replaced by another (another frame's content under the same cameras): lost.
    let other = smooth_frame(&mut common::Rng::new(rng.next_u64()), spec, 16);
    let replaced = edit_views(&frame, |i, v| {
        v.features.clone_from(&other.views()[i].features);
        (v.color, v.mask) = (None, None);
    });
    let step = tracker.step(&mut field, &replaced).unwrap().remove(0);
    assert!(step.lost, "different content is not the object (held {})", step.held);
}

#[test]
fn tracking_input_errors_are_typed() {
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame = scene.frame(0).unwrap();
    let mut field = Field::new(&d3fields::Engine::cpu(), FieldParams::default()).unwrap();
    field.upload(&frame).unwrap();
    let kp = d3fields::keypoints::Keypoints {
        instance: 1,
        points: vec![Vec3::new(0.0, 0.0, 0.05)],
        descriptors: vec![0.0; 128],
        channels: 128,
    };
    assert!(matches!(Tracker::new(&frame, vec![], TrackParams::default()), Err(d3fields::tracking::TrackError::Empty)));
    let mut tracker = Tracker::new(&frame, vec![kp.clone()], TrackParams::default()).unwrap();
    // A frame whose camera moved.
    let moved = moved_world(&frame, glam::Quat::IDENTITY, Vec3::new(0.01, 0.0, 0.0));
    let e = tracker.step(&mut field, &moved).unwrap_err();
    assert!(matches!(e, d3fields::tracking::TrackError::CamerasChanged { view: 0 }), "{e}");
    // A frame with fewer views.
    let fewer = d3fields::Frame::new(frame.views()[..2].to_vec()).unwrap();
    assert!(matches!(
        tracker.step(&mut field, &fewer),
        Err(d3fields::tracking::TrackError::ViewCount { expected: 4, got: 2 })
    ));
    // References of the wrong width, spans that do not cover, NaN points, bad settings.
    let pts = [Vec3::ZERO, Vec3::X * 0.01];
    let refs = vec![0.0f32; 2 * 128];
    let spans = [InstanceSpan { begin: 0, end: 2, pivot: Vec3::ZERO }];
    let ok = d3fields::tracking::TrackProblem {
        points: &pts,
        references: &refs,
        channels: 128,
        spans: &spans,
        start: &[Motion::default()],
        settings: TrackSettings::default(),
    };
    assert!(field.track(&ok).is_ok());
    let short = [InstanceSpan { begin: 0, end: 1, pivot: Vec3::ZERO }];
    let nan = [Vec3::NAN, Vec3::ZERO];
    for (what, p) in [
        ("width", d3fields::tracking::TrackProblem { channels: 64, references: &refs[..128], ..ok }),
        ("spans", d3fields::tracking::TrackProblem { spans: &short, ..ok }),
        ("start", d3fields::tracking::TrackProblem { start: &[], ..ok }),
        ("nan", d3fields::tracking::TrackProblem { points: &nan, ..ok }),
        (
            "lr",
            d3fields::tracking::TrackProblem {
                settings: TrackSettings { learning_rate: -1.0, ..Default::default() },
                ..ok
            },
        ),
    ] {
        let e = field.track(&p).unwrap_err();
        eprintln!("{what}: {e}");
    }
    // No descriptors in the frame.
    let bare = edit_views(&frame, |_, v| v.features = None);
    field.upload(&bare).unwrap();
    assert!(matches!(field.track(&ok), Err(d3fields::FieldError::NoFeatures)));
}

/// Keypoint terms on the GPU against the CPU twin: both evaluate the same float32 expressions;
/// they differ by the device's `exp`/`sin`/`cos` (a few ulp), FMA contraction and the order of
/// the channel sums (a tree of 64 partial sums against a running sum), so values built from
/// ≤ 16 taps and ≤ 384 channels agree to ~1e-5 relative. Gradients divide by ‖f − f⁰‖ and
/// carry 1/z² factors: 1e-3 relative, 1e-4 absolute.
const TERM_REL: f32 = 1e-3;
const TERM_ABS: f32 = 1e-4;
/// Keypoints within this many pixels of a rounding edge (or metres of a visibility edge) may
/// be classified differently by two correct implementations.
const PIXEL_MARGIN: f32 = 1e-4;
const METRIC_MARGIN: f32 = 1e-6;

#[test]
fn gpu_terms_and_optimisation_match_the_cpu_twin() {
    let Some(gpu) = common::gpu_backend() else { return };
    let mut rng = common::Rng::new(common::seed("gpu_terms_and_optimisation_match_the_cpu_twin"));
    let mut gpu = Field::new(&d3fields::Engine::with_backend(Box::new(gpu)), FieldParams::default()).unwrap();
    let mut cpu = Field::new(&d3fields::Engine::cpu(), FieldParams::default()).unwrap();
    // views, image, map (w, h, C), keypoints
    let cases = [(4, (96, 72), (48, 36, 128), 3000), (3, (64, 48), (7, 5, 17), 700), (1, (40, 30), (40, 30, 384), 300)];
    for (case, &(views, (w, h), (fw, fh, c), n)) in cases.iter().enumerate() {
        for f16 in [false, true] {
            let spec = common::SceneSpec {
                views,
                width: w,
                height: h,
                features: Some((fw, fh, c)),
                masks: false,
                color: false,
            };
            let mut frame = common::random_frame(&mut rng, spec);
            if f16 {
                // Both sides read the same float16-rounded values.
                frame = edit_views(&frame, |_, v| {
                    let f = v.features.as_mut().unwrap();
                    f.data.iter_mut().for_each(|x| *x = half::f16::from_f32(*x).to_f32());
                });
            }
            let params = FieldParams {
                mu: rng.range(0.01, 0.03),
                normalization: if rng.below(2) == 0 { Normalization::Visible } else { Normalization::Weighted },
                store_f16: f16,
                ..Default::default()
            };
            gpu.set_params(params).unwrap();
            cpu.set_params(params).unwrap();
            gpu.upload(&frame).unwrap();
            cpu.upload(&frame).unwrap();
            let points = common::random_points(&mut rng, &frame, n);
            let references: Vec<f32> = (0..n * c).map(|_| rng.range(-1.0, 1.0)).collect();
            // Three instances with random non-zero start motions and pivots.
            let cuts = [0, n / 5, n / 2, n];
            let spans: Vec<InstanceSpan> = cuts
                .windows(2)
                .map(|w| InstanceSpan {
                    begin: w[0] as u32,
                    end: w[1] as u32,
                    pivot: rng.vec3(Vec3::splat(-0.1), Vec3::splat(0.1)),
                })
                .collect();
            let start: Vec<Motion> = (0..3)
                .map(|_| Motion {
                    t: rng.vec3(Vec3::splat(-0.01), Vec3::splat(0.01)),
                    omega: rng.vec3(Vec3::splat(-0.2), Vec3::splat(0.2)),
                })
                .collect();
            let problem = d3fields::tracking::TrackProblem {
                points: &points,
                references: &references,
                channels: c,
                spans: &spans,
                start: &start,
                settings: TrackSettings { iterations: 0, ..Default::default() },
            };
            let (g, w) = (gpu.track(&problem).unwrap(), cpu.track(&problem).unwrap());
            let cpu_frame = CpuFrame::new(&frame, &d3fields::Upload::ALL);
            let mut ambiguous = 0;
            let what = format!("case {case} (f16 {f16}, {:?})", params.normalization);
            for (k, (a, b)) in g.terms.iter().zip(&w.terms).enumerate() {
                if d3fields::internals::cpu::fuse::near_discontinuity(
                    b.point,
                    &cpu_frame.views,
                    &params,
                    PIXEL_MARGIN,
                    METRIC_MARGIN,
                ) {
                    ambiguous += 1;
                    continue;
                }
                let close = |x: f32, y: f32| (x - y).abs() <= TERM_ABS + TERM_REL * y.abs();
                let close3 = |x: Vec3, y: Vec3| (x - y).length() <= TERM_ABS + TERM_REL * y.length();
                assert!(
                    close3(a.point, b.point)
                        && close(a.desc, b.desc)
                        && close(a.free, b.free)
                        && close(a.cosine, b.cosine)
                        && a.views == b.views
                        && close3(a.grad_x, b.grad_x)
                        && close3(a.grad_omega, b.grad_omega),
                    "{what}: keypoint {k}: gpu {a:?} vs cpu {b:?}"
                );
            }
            assert!(ambiguous * 100 <= n, "{what}: {ambiguous} of {n} keypoints ambiguous");
            for (a, b) in g.loss.iter().zip(&w.loss) {
                assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{what}: loss {a} vs {b}");
            }
        }
    }
}

/// Motions after an Adam step: a step moves by ~lr, so a wrong moment, bias correction or
/// sign shows as ~1e-2; float differences in the gradients move it by ~1e-6. (Later steps
/// are not compared: Adam divides by √v̂, so a component whose gradient changes sign between
/// steps, or a landscape with depth-pixel jumps, amplifies float noise into whole steps.)
const MOTION_TOLERANCE: f32 = 1e-4;

#[test]
fn gpu_optimisation_matches_the_cpu_twin() {
    let Some(gpu) = common::gpu_backend() else { return };
    let mut rng = common::Rng::new(common::seed("gpu_optimisation_matches_the_cpu_twin"));
    let mut gpu = Field::new(&d3fields::Engine::with_backend(Box::new(gpu)), FieldParams::default()).unwrap();
    let mut cpu = Field::new(&d3fields::Engine::cpu(), FieldParams::default()).unwrap();
    let spec = common::SceneSpec { views: 4, width: 160, height: 120, features: None, masks: false, color: false };
    let frame = smooth_frame(&mut rng, spec, 24);
    cpu.upload(&frame).unwrap();
    let (points, references) = surface_keypoints(&mut cpu, &frame, &mut rng, 200);
    let moved = moved_world(&frame, glam::Quat::from_rotation_z(0.05), Vec3::new(0.01, 0.005, 0.0));
    cpu.upload(&moved).unwrap();
    gpu.upload(&moved).unwrap();
    let spans = [
        InstanceSpan { begin: 0, end: 120, pivot: points[0] },
        InstanceSpan { begin: 120, end: 200, pivot: Vec3::ZERO },
    ];
    let start = [Motion::default(); 2];
    let problem = d3fields::tracking::TrackProblem {
        points: &points,
        references: &references,
        channels: 24,
        spans: &spans,
        start: &start,
        settings: TrackSettings { iterations: 1, ..Default::default() },
    };
    let (g, w) = (gpu.track(&problem).unwrap(), cpu.track(&problem).unwrap());
    let n = spans.len();
    // Adam's first step is lr·sign(g) per component: a component within float noise of zero
    // may step either way on two correct implementations. Such instances are not compared.
    let at_start = cpu
        .track(&d3fields::tracking::TrackProblem {
            settings: TrackSettings { iterations: 0, ..problem.settings },
            ..problem
        })
        .unwrap();
    let decisive: Vec<bool> = spans
        .iter()
        .zip(&start)
        .map(|(span, m)| {
            let (_, [gt, gw]) = d3fields::internals::cpu::track::instance_loss(
                &at_start.terms[span.begin as usize..span.end as usize],
                m,
                &problem.settings,
            );
            let all = [gt.to_array(), gw.to_array()].concat();
            let largest = all.iter().fold(0.0f32, |a, v| a.max(v.abs()));
            all.iter().all(|v| v.abs() > 1e-3 * largest)
        })
        .collect();
    assert!(decisive.iter().any(|&d| d), "some instance has a decisive gradient");
    for (s, (a, b)) in g.motions.iter().zip(&w.motions).enumerate() {
        if !decisive[s] {
            continue;
        }
        // Each side returns its lowest-loss iterate; a near tie may pick different ones.
        let best = |loss: &[f32]| (0..=1).min_by(|&i, &j| loss[i * n + s].total_cmp(&loss[j * n + s])).unwrap();
        let (bg, bc) = (best(&g.loss), best(&w.loss));
        if bg != bc {
            let (x, y) = (w.loss[bg * n + s], w.loss[bc * n + s]);
            assert!(
                (x - y).abs() <= 1e-3 * (1.0 + y.abs()),
                "instance {s}: best iterates {bg} vs {bc} are no tie ({x} vs {y})"
            );
            continue;
        }
        assert!(
            (a.t - b.t).length() < MOTION_TOLERANCE && (a.omega - b.omega).length() < MOTION_TOLERANCE,
            "motion {a:?} vs {b:?}"
        );
    }
    for (i, (a, b)) in g.loss.iter().zip(&w.loss).enumerate() {
        if !decisive[i % n] {
            continue;
        }
        // After the step, one of the ~100 keypoints landing within float noise of a depth
        // pixel edge on one side only moves the mean by up to ~0.5 %.
        assert!((a - b).abs() <= 1e-2 * (1.0 + b.abs()), "loss {i}: {a} vs {b}");
    }
}

/// Cached and direct term evaluation (`cpu::track::TermMethod`) on the CPU: the same terms,
/// to float32 rounding of the direct sums over the channels (the cached one accumulates exact
/// products in float64): 1e-4 relative for values. The gradient, `Σ_taps ∂w · ((f − f⁰)·A)`
/// over ‖f − f⁰‖, cancels across a view's taps (their ∂w sum to zero, and neighbouring cells'
/// dot products are close), which amplifies the direct sums' float32 rounding:
/// D3F_SEED=1798147741347758456 had a keypoint 1.3e-3 off relative (‖∇‖ = 0.24, from dot
/// products the size of ‖f − f⁰‖ = 14), so 3e-3. A wrong tap or weight moves a gradient by
/// tens of percent.
const CACHED_REL: f32 = 1e-4;
const CACHED_GRAD_REL: f32 = 3e-3;

#[test]
fn cached_terms_equal_the_direct_evaluation() {
    use d3fields::internals::cpu::track::{solve, TermMethod};
    let mut rng = common::Rng::new(common::seed("cached_terms_equal_the_direct_evaluation"));
    for (case, (views, map, c, n, spread)) in
        [(4, (48, 36), 256, 400, false), (3, (16, 12), 33, 900, false), (4, (64, 48), 64, 3000, true)]
            .into_iter()
            .enumerate()
    {
        let spec = common::SceneSpec { views, width: 128, height: 96, features: None, masks: false, color: false };
        let frame = if spread {
            // Random maps and keypoints all over the scene: more cells than one instance caches.
            common::random_frame(&mut rng, common::SceneSpec { features: Some((map.0, map.1, c)), ..spec })
        } else {
            smooth_frame(&mut rng, common::SceneSpec { features: None, ..spec }, c)
        };
        let cpu = CpuFrame::new(&frame, &d3fields::Upload::ALL);
        let maps = cpu.features.as_ref().unwrap();
        let points = common::random_points(&mut rng, &frame, n);
        let references: Vec<f32> = (0..n * c).map(|_| rng.range(-1.0, 1.0)).collect();
        let spans = [
            InstanceSpan { begin: 0, end: (n / 3) as u32, pivot: Vec3::ZERO },
            InstanceSpan { begin: (n / 3) as u32, end: n as u32, pivot: points[0] },
        ];
        let start =
            [Motion::default(), Motion { t: Vec3::new(0.003, -0.002, 0.001), omega: Vec3::new(0.0, 0.0, 0.05) }];
        for normalization in [Normalization::Visible, Normalization::Weighted] {
            let params = FieldParams { normalization, ..Default::default() };
            // Terms at given motions (the start motions): after Adam steps the two would compare
            // Adam's amplification of float noise, not the terms.
            let iterations = 0;
            {
                let problem = d3fields::tracking::TrackProblem {
                    points: &points,
                    references: &references,
                    channels: c,
                    spans: &spans,
                    start: &start,
                    settings: TrackSettings { iterations, ..Default::default() },
                };
                let a = solve(&problem, &cpu.views, maps, &params, TermMethod::Cached);
                let b = solve(&problem, &cpu.views, maps, &params, TermMethod::Direct);
                let what = format!("case {case}, {normalization:?}, {iterations} iterations");
                let close = |x: f32, y: f32, rel: f32| (x - y).abs() <= 1e-6 + rel * y.abs().max(1e-3);
                for (k, (s, t)) in a.terms.iter().zip(&b.terms).enumerate() {
                    assert!(
                        s.views == t.views
                            && (s.point - t.point).length() <= 1e-6
                            && close(s.desc, t.desc, CACHED_REL)
                            && close(s.free, t.free, CACHED_REL)
                            && close(s.cosine, t.cosine, CACHED_REL)
                            && (s.grad_x - t.grad_x).length() <= 1e-5 + CACHED_GRAD_REL * t.grad_x.length()
                            && (s.grad_omega - t.grad_omega).length() <= 1e-5 + CACHED_GRAD_REL * t.grad_omega.length(),
                        "{what}: keypoint {k}: cached {s:?} vs direct {t:?}"
                    );
                }
                for (x, y) in a.loss.iter().zip(&b.loss) {
                    assert!(close(*x, *y, CACHED_REL), "{what}: loss {x} vs {y}");
                }
            }
        }
    }
}

/// With `patience`, an instance whose loss stops improving stops: its motion stays, its loss
/// is recorded unchanged for the remaining iterations, on both backends alike. A tolerance of 1
/// counts no iteration as an improvement, so both stop after exactly `patience` iterations.
#[test]
fn an_instance_stops_early_the_same_way_on_both_backends() {
    let mut rng = common::Rng::new(common::seed("an_instance_stops_early"));
    let spec = common::SceneSpec { views: 4, width: 160, height: 120, features: None, masks: false, color: false };
    let frame = smooth_frame(&mut rng, spec, 24);
    let mut cpu = Field::new(&d3fields::Engine::cpu(), FieldParams::default()).unwrap();
    cpu.upload(&frame).unwrap();
    let (points, references) = surface_keypoints(&mut cpu, &frame, &mut rng, 120);
    let moved = moved_world(&frame, glam::Quat::from_rotation_z(0.05), Vec3::new(0.01, 0.005, 0.0));
    let mut fields = vec![("cpu", cpu)];
    if let Some(gpu) = common::gpu_backend() {
        fields
            .push(("gpu", Field::new(&d3fields::Engine::with_backend(Box::new(gpu)), FieldParams::default()).unwrap()));
    }
    let spans = [InstanceSpan { begin: 0, end: 120, pivot: points[0] }];
    let iterations = 12;
    let mut first_losses = Vec::new();
    for (name, field) in &mut fields {
        field.upload(&moved).unwrap();
        let run = |patience: u32| {
            let settings = TrackSettings { iterations, tolerance: 1.0, patience, ..Default::default() };
            let problem = d3fields::tracking::TrackProblem {
                points: &points,
                references: &references,
                channels: 24,
                spans: &spans,
                start: &[Motion::default()],
                settings,
            };
            field.track(&problem).unwrap()
        };
        let stopped = run(2);
        assert_eq!(stopped.loss.len(), iterations as usize + 1);
        assert!(
            stopped.loss[2..].iter().all(|&l| l == stopped.loss[2]),
            "{name}: loss after the stop {:?}",
            stopped.loss
        );
        let full = run(0);
        assert!(full.loss[2..].iter().any(|&l| l != full.loss[2]), "{name}: without patience every step moves");
        first_losses.push(stopped.loss[..3].to_vec());
    }
    if let [a, b] = &first_losses[..] {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 1e-2 * (1.0 + y.abs()), "the first losses agree: {a:?} vs {b:?}");
        }
    }
}

/// The tracker starts each frame from the last motion with `warm_start` (on a steady motion
/// the first loss of a frame is then lower than from rest), and uploads only descriptors.
#[test]
fn warm_start_predicts_a_steady_motion_and_tracking_uploads_descriptors_only() {
    use d3fields::synthetic::tabletop::{Tabletop, TabletopSpec};
    let spec = TabletopSpec { image: (320, 180), map: (32, 18), ..TabletopSpec::four_objects(32) };
    let table = Tabletop::new(spec);
    let start = TabletopSpec::four_poses();
    let poses = |t: usize| {
        let mut p = start.clone();
        p[0].xy += glam::Vec2::new(0.015, 0.0) * t as f32;
        p
    };
    let frames: Vec<_> = (0..3).map(|t| table.render(&poses(t))).collect();
    let mut first_loss = Vec::new();
    for warm_start in [false, true] {
        let mut field = Field::fuse(&d3fields::Engine::cpu(), &frames[0], FieldParams::default()).unwrap();
        let kps =
            initialize_instances(&field, &frames[0], CandidateSource::Cloud, &[1], &KeypointParams::default()).unwrap();
        let mut tracker = Tracker::new(&frames[0], kps, TrackParams { warm_start, ..Default::default() }).unwrap();
        tracker.step(&mut field, &frames[1]).unwrap();
        let info = *field.info().unwrap();
        assert!(info.feature_channels == Some(32) && info.instance_channels.is_none() && !info.has_color);
        let step = tracker.step(&mut field, &frames[2]).unwrap().remove(0);
        first_loss.push(step.loss[0]);
    }
    assert!(first_loss[1] < first_loss[0], "warm start's first loss {} vs from rest {}", first_loss[1], first_loss[0]);
}

#[test]
fn a_known_motion_moves_one_instance_and_bad_motions_are_refused() {
    use d3fields::tracking::TrackError;
    use glam::{Mat4, Quat, Vec3};
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame0 = scene.frame(0).unwrap();
    let a = associate_in_scene(&scene, &frame0).unwrap();
    let frame0 = a.apply(&frame0).unwrap();
    let field = Field::fuse(&d3fields::Engine::cpu(), &frame0, FieldParams::default()).unwrap();
    let ids: Vec<usize> = a.instances.iter().map(|i| i.id as usize).collect();
    let params = KeypointParams { count: 10, ..Default::default() };
    let kps = initialize_instances(&field, &frame0, CandidateSource::Cloud, &ids, &params).unwrap();
    let mut tracker = Tracker::new(&frame0, kps, TrackParams::default()).unwrap();
    let before = tracker.positions().to_vec();
    // A place: 15 cm along x and a quarter turn about z.
    let m = Mat4::from_rotation_translation(Quat::from_rotation_z(1.57), Vec3::new(0.15, 0.0, 0.0));
    tracker.apply_motion(1, m).unwrap();
    for (i, (now, was)) in tracker.positions().iter().zip(&before).enumerate() {
        for (p, q) in now.iter().zip(was) {
            let want = if i == 1 { m.transform_point3(*q) } else { *q };
            assert!((*p - want).length() < 1e-6, "instance {i}: {p} vs {want}");
        }
    }
    assert!(matches!(tracker.apply_motion(9, m), Err(TrackError::NoInstance { index: 9, count: 3 })));
    for bad in [Mat4::from_scale(Vec3::new(2.0, 1.0, 1.0)), Mat4::from_scale(Vec3::new(1.0, 1.0, -1.0)), Mat4::NAN] {
        assert!(matches!(tracker.apply_motion(0, bad), Err(TrackError::NotRigid { .. })), "{bad}");
    }
    let mut projective = Mat4::IDENTITY;
    projective.w_axis.w = 2.0;
    projective.x_axis.w = 0.1;
    assert!(matches!(tracker.apply_motion(0, projective), Err(TrackError::NotRigid { .. })));
}
