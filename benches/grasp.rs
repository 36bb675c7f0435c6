//! Scoring grasp candidates (`shaders/grasp.wgsl`, CPU twin `cpu::grasp`) on the bundled
//! scene's frame 0: the 648 candidates the session proposes for one object (9 centres × 2
//! depths × 12 yaws × 3 approaches), and 20 736 (32 objects' worth), on the CPU backend and the
//! GPU backend on whatever adapter exists; and `choose` for that object (both batches: the
//! candidates, then the feasible and the not antipodal ones moved and scored again).
//! `D3F_BENCH_GPU=0` skips the GPU.
#![expect(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3fields::rearrange::grasp::GraspPose;
use d3fields::rearrange::grasp::GraspProblem;
use d3fields::rearrange::grasp::{candidates, choose, GraspSettings};
use d3fields::scene::Scene;
use d3fields::{BackendChoice, Engine, Field};
use glam::{Mat4, Vec3};

fn bench_grasps(c: &mut Criterion) {
    let scene = Scene::open(concat!(env!("CARGO_MANIFEST_DIR"), "/data/tabletop")).expect("bundled scene");
    let frame = scene.frame(0).expect("frame 0");
    let settings = GraspSettings::default();
    // A mug-sized ring of keypoints at the bundled scene's centre.
    let ring: Vec<Vec3> = (0..40)
        .map(|k| {
            let a = std::f32::consts::TAU * k as f32 / 40.0;
            Vec3::new(0.04 * a.cos(), 0.04 * a.sin(), 0.02 + 0.07 * (k % 2) as f32)
        })
        .collect();
    let one: Vec<GraspPose> = candidates(&ring, &settings);
    let many: Vec<GraspPose> = (0..32).flat_map(|_| one.iter().copied()).collect();
    let mut engines = vec![("cpu", Engine::cpu())];
    if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
        if let Ok(gpu) = Engine::new(BackendChoice::Gpu) {
            engines.push(("gpu", gpu));
        }
    }
    let mut group = c.benchmark_group("grasp_scores");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    for (name, engine) in &engines {
        let field = Field::fuse(engine, &frame, scene.field_params()).expect("fuse");
        for poses in [&one, &many] {
            let problem = GraspProblem {
                poses,
                gripper: settings.gripper,
                normal_step: settings.normal_step,
                seen_free: settings.seen_free,
                line_depth: 0.0,
            };
            group.bench_function(BenchmarkId::new(*name, poses.len()), |b| {
                b.iter(|| field.score_grasps(&problem).expect("scores"))
            });
        }
        group.bench_function(BenchmarkId::new(format!("{name}/choose"), one.len()), |b| {
            b.iter(|| choose(&field, &ring, Mat4::IDENTITY, &settings, &[]).expect("choice"))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_grasps);
criterion_main!(benches);
