//! `shaders/grasp.wgsl` against its CPU twin on random frames and random candidates: the same
//! codes, contacts, antipodality and clearance, over thousands of workgroups; and the problem
//! checks.

mod common;

use common::{gpu_backend, random_frame, seed, Rng, SceneSpec};
use d3fields::internals::cpu::fuse::near_discontinuity;
use d3fields::internals::cpu::CpuFrame;
use d3fields::internals::kernel::grasp::{template, LINE};
use d3fields::rearrange::grasp::{GraspCode, GraspError, GraspPose, GraspProblem, Gripper};
use d3fields::{Engine, Field, FieldError, FieldParams, Upload, FAR};
use glam::Vec3;

/// Distances agree to float rounding (the device may contract the pose's multiply-adds into
/// FMAs); a contact divides by a difference of two distances, so it may move by more.
const CLEARANCE_TOLERANCE: f32 = 1e-5;
const CONTACT_TOLERANCE: f32 = 1e-4;
/// The normal's cosine comes from differences of distances 8 mm apart: 1e-5 in a distance is
/// about 1e-3 in the cosine.
const COSINE_TOLERANCE: f32 = 2e-3;
/// A line sample within rounding of the surface (d = 0) may be inside on one backend and out on
/// the other, changing the code, or, with the code the same, moving the crossing to a
/// neighbouring pair of samples (the contact then moves by up to [`CROSSING_SHIFT`] sample
/// steps, and its normal with it); such candidates are rare (none in most runs), a few per
/// thousand at most.
const MAX_CODE_FLIPS: f64 = 0.005;
/// A collision sample whose pixel lies within this of a pixel boundary, or whose depth is
/// within `METRIC_MARGIN` of a truncation edge, may read another depth pixel on each backend
/// (tests/parity_fuse.rs excludes such points the same way): its distance may then differ by
/// millimetres, and the clearance with it. Measured: one candidate in 3002 over a dozen runs
/// (D3F_SEED=1797618382476448121, 2.9 mm); counted with the flips.
const PIXEL_MARGIN: f32 = 1e-4;
const METRIC_MARGIN: f32 = 1e-6;
/// How far (in closing-line sample steps) a crossing that moved to a neighbouring pair may take
/// the contact: one step for the sample, one for the interpolation inside the new pair.
const CROSSING_SHIFT: f32 = 2.0;

fn random_pose(rng: &mut Rng) -> GraspPose {
    let centre = rng.vec3(Vec3::new(-0.12, -0.12, -0.03), Vec3::new(0.12, 0.12, 0.08));
    let approach = Vec3::new(rng.range(-0.6, 0.6), rng.range(-0.6, 0.6), -1.0).normalize();
    let any = Vec3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0));
    let closing = (any - approach * any.dot(approach)).normalize();
    GraspPose { centre, closing, approach }
}

#[test]
fn grasp_scores_match_on_gpu_and_cpu() {
    let mut rng = Rng::new(seed("grasp parity"));
    let Some(gpu) = gpu_backend() else { return };
    let gpu = Engine::with_backend(Box::new(gpu));
    let cpu = Engine::cpu();
    for views in [1usize, 4] {
        let frame = random_frame(
            &mut rng,
            SceneSpec { views, width: 96, height: 72, features: None, masks: false, color: false },
        );
        let params = FieldParams::default();
        let (fc, fg) = (Field::fuse(&cpu, &frame, params).unwrap(), Field::fuse(&gpu, &frame, params).unwrap());
        let mut poses: Vec<GraspPose> = (0..3000).map(|_| random_pose(&mut rng)).collect();
        // Edge cases: far from everything (nothing seen), and straight down onto the ground.
        poses.push(GraspPose { centre: Vec3::new(5.0, 5.0, 5.0), closing: Vec3::X, approach: -Vec3::Z });
        poses.push(GraspPose { centre: Vec3::new(0.0, 0.0, 0.01), closing: Vec3::Y, approach: -Vec3::Z });
        // The closing line through the centre, and (4 views) at the pads' tips.
        let line_depth = if views == 4 { 0.005 } else { 0.0 };
        let problem = GraspProblem {
            poses: &poses,
            gripper: Gripper::default(),
            normal_step: 0.004,
            seen_free: 0.005,
            line_depth,
        };
        let (a, b) = (fc.score_grasps(&problem).unwrap(), fg.score_grasps(&problem).unwrap());
        assert_eq!(a.len(), poses.len());
        assert_eq!(b.len(), poses.len());
        let far = a[poses.len() - 2];
        assert_eq!((far.code, far.clearance), (GraspCode::Empty, FAR), "nothing seen far away");
        let mut flips = 0;
        let mut contacts = 0;
        let cpu_frame = CpuFrame::new(&frame, &Upload::ALL);
        let samples = template(&problem.gripper, line_depth);
        for (i, (c, g)) in a.iter().zip(&b).enumerate() {
            if (c.clearance - g.clearance).abs() > CLEARANCE_TOLERANCE {
                let ambiguous = samples[LINE..].iter().any(|&q| {
                    near_discontinuity(poses[i].apply(q), &cpu_frame.views, &params, PIXEL_MARGIN, METRIC_MARGIN)
                });
                assert!(ambiguous, "{views} views, candidate {i}: {c:?} vs {g:?}");
                flips += 1;
                continue;
            }
            if c.code != g.code {
                flips += 1;
                continue;
            }
            if c.code == GraspCode::Contact {
                contacts += 1;
                let moved = (0..2).map(|k| (c.contacts[k] - g.contacts[k]).abs()).fold(0.0, f32::max);
                if moved > CONTACT_TOLERANCE {
                    // A sample at d = 0 on one backend: the crossing moved to the next pair.
                    let step = Gripper::default().max_opening / (LINE - 1) as f32;
                    assert!(moved <= CROSSING_SHIFT * step + CONTACT_TOLERANCE, "{i}: {c:?} vs {g:?}");
                    flips += 1;
                    continue;
                }
                for k in 0..2 {
                    assert!((c.cosines[k] - g.cosines[k]).abs() <= COSINE_TOLERANCE, "{i}: {c:?} vs {g:?}");
                    assert!((c.normal_offset[k] - g.normal_offset[k]).abs() <= COSINE_TOLERANCE, "{i}: {c:?} vs {g:?}");
                }
                assert!(c.width() >= 0.0 && c.width() <= 0.08, "{c:?}");
            }
        }
        let counts = |code| a.iter().filter(|s| s.code == code).count();
        eprintln!(
            "{views} views: {} contact, {} blocked, {} empty; {flips} code flips",
            counts(GraspCode::Contact),
            counts(GraspCode::Blocked),
            counts(GraspCode::Empty)
        );
        assert!(contacts > 100, "the random candidates meet the ground: {contacts}");
        assert!(counts(GraspCode::Blocked) > 100 && counts(GraspCode::Empty) > 100, "every code is exercised");
        assert!((flips as f64) <= MAX_CODE_FLIPS * poses.len() as f64, "{flips} codes differ");
    }
}

#[test]
fn bad_grasp_problems_are_rejected() {
    let mut rng = Rng::new(seed("grasp checks"));
    let frame = random_frame(
        &mut rng,
        SceneSpec { views: 2, width: 32, height: 24, features: None, masks: false, color: false },
    );
    let field = Field::fuse(&Engine::cpu(), &frame, FieldParams::default()).unwrap();
    let good = GraspPose { centre: Vec3::ZERO, closing: Vec3::X, approach: -Vec3::Z };
    let bad = [
        GraspPose { closing: Vec3::new(2.0, 0.0, 0.0), ..good },
        GraspPose { closing: Vec3::Z, ..good },
        GraspPose { centre: Vec3::NAN, ..good },
    ];
    for (k, pose) in bad.into_iter().enumerate() {
        let poses = [good, pose];
        let e = field.score_grasps(&GraspProblem {
            poses: &poses,
            gripper: Gripper::default(),
            normal_step: 0.004,
            seen_free: 0.005,
            line_depth: 0.0,
        });
        assert!(matches!(e, Err(FieldError::Grasp(GraspError::Pose { index: 1 }))), "{k}: {e:?}");
    }
    let gripper = Gripper { max_opening: 0.0, ..Gripper::default() };
    let e = field.score_grasps(&GraspProblem {
        poses: &[good],
        gripper,
        normal_step: 0.004,
        seen_free: 0.005,
        line_depth: 0.0,
    });
    assert!(matches!(e, Err(FieldError::Grasp(GraspError::Gripper))), "{e:?}");
    let gripper = Gripper::default();
    for (seen_free, line_depth) in [(0.0, 0.0), (0.005, f32::NAN)] {
        let e =
            field.score_grasps(&GraspProblem { poses: &[good], gripper, normal_step: 0.004, seen_free, line_depth });
        assert!(matches!(e, Err(FieldError::Grasp(GraspError::Gripper))), "{seen_free} {line_depth}: {e:?}");
    }
    assert!(field
        .score_grasps(&GraspProblem {
            poses: &[],
            gripper: Gripper::default(),
            normal_step: 0.004,
            seen_free: 0.005,
            line_depth: 0.0
        })
        .unwrap()
        .is_empty());
}
