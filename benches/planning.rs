//! Planning: the batched rollout costs (push dynamics, whose per-step contact search makes the
//! horizon matter) for M = 256, 1024, 4096 samples × T = 1, 10, 20 steps × K = 100, 300
//! keypoints, throughput in rollout-steps (M·T) per second; and one full MPC solve on the
//! bundled goal (M = 1024, T = 10, N = 20, goal matching included), with its time breakdown
//! printed once, and the same solve with the learned push model against the analytic one on 40
//! keypoints; goal matching alone (`goal_match`); the learned push model's forward pass alone
//! (`push_net`); pile rollouts and a pile solve (`pile`). The CPU twin and the GPU kernel on whatever adapter exists;
//! `D3F_BENCH_GPU=0` skips the GPU.
#![expect(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use d3fields::app::scene_plan as job;
use d3fields::gpu::adapter::ByAdapter;
use d3fields::gpu::{GoalMapLayout, GpuBackend, GpuOptions, MpcDriver, RolloutLayout};
use d3fields::keypoints::KeypointParams;
use d3fields::plan::dynamics::{Dynamics, LearnedPush, Push, RolloutModel};
use d3fields::plan::mpc::MpcSettings;
use d3fields::plan::{self, PlanSettings, RolloutProblem, TaskCost};
use d3fields::rng::Rng;
use d3fields::AdapterPreference;
use d3fields::Engine;
use d3fields::{Camera, Intrinsics};
use glam::{Vec2, Vec3};

/// The CPU backend, the GPU backend with its adapter's rollout layout, and on a CPU adapter
/// also the workgroup layout a hardware GPU would use (`gpu_workgroup`), for comparison.
fn engines(both_layouts: bool) -> Vec<(&'static str, Engine)> {
    let mut engines = vec![("cpu", Engine::cpu())];
    if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
        if let Ok(g) = GpuBackend::new(AdapterPreference::Any) {
            let software = RolloutLayout::for_adapter(g.adapter_info()) == RolloutLayout::Thread;
            engines.push(("gpu", Engine::with_backend(Box::new(g))));
            if software && both_layouts {
                let mut g = GpuBackend::new(AdapterPreference::Any).expect("gpu");
                g.set_options(GpuOptions { rollout_layout: Some(RolloutLayout::Workgroup), ..GpuOptions::default() });
                engines.push(("gpu_workgroup", Engine::with_backend(Box::new(g))));
            }
        }
    }
    engines
}

fn bench_rollout(c: &mut Criterion) {
    let camera = Camera::look_at(
        Vec3::new(0.0, 0.05, 0.9),
        Vec3::ZERO,
        Vec3::Y,
        Intrinsics::new([470.0, 470.0, 319.5, 179.5]).expect("intrinsics"),
        640,
        360,
    )
    .expect("camera");
    let mut rng = Rng::new(11);
    let engines = engines(true);
    let mut group = c.benchmark_group("rollout_costs");
    group.sample_size(10).measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(500));
    for k in [100usize, 300] {
        let points: Vec<Vec3> = (0..k).map(|_| rng.vec3(Vec3::new(-0.05, -0.05, 0.0), Vec3::splat(0.05))).collect();
        let targets: Vec<Vec2> = (0..k).map(|_| Vec2::new(rng.range(200.0, 400.0), rng.range(100.0, 250.0))).collect();
        let weights = vec![1.0; k];
        let cost =
            TaskCost { points: &points, targets: &targets, weights: &weights, camera: &camera, pivot: Vec3::ZERO };
        for t in [1usize, 10, 20] {
            for m in [256usize, 1024, 4096] {
                let actions: Vec<f32> = (0..m * t)
                    .flat_map(|_| {
                        let s = Vec2::new(rng.range(-0.15, 0.15), rng.range(-0.15, 0.15));
                        let e = s + Vec2::new(rng.range(-0.2, 0.2), rng.range(-0.2, 0.2));
                        [s.x, s.y, e.x, e.y]
                    })
                    .collect();
                let problem = RolloutProblem {
                    cost,
                    model: RolloutModel::Push { max_length: 0.2, half_width: 0.015 },
                    horizon: t,
                    net: None,
                };
                group.throughput(Throughput::Elements((m * t) as u64));
                for (name, engine) in &engines {
                    let rollouts = engine.prepare_rollouts(&problem).expect("prepare");
                    group.bench_function(BenchmarkId::new(*name, format!("M{m}_T{t}_K{k}")), |b| {
                        b.iter(|| rollouts.costs(&actions).expect("rollout"))
                    });
                }
            }
        }
    }
    group.finish();
}

fn bench_solve(c: &mut Criterion) {
    let scene =
        d3fields::scene::Scene::open(concat!(env!("CARGO_MANIFEST_DIR"), "/data/tabletop")).expect("bundled scene");
    let goal = scene.goal().expect("goal").expect("the bundled scene has a goal");
    let mut group = c.benchmark_group("mpc_solve");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    let settings = PlanSettings {
        mpc: MpcSettings { samples: 1024, horizon: 10, iterations: 20, ..Default::default() },
        ..Default::default()
    };
    let mut engines = engines(false);
    engines.extend(other_driver(&engines));
    for (name, engine) in engines {
        let software = engine.kind() == d3fields::BackendKind::SoftwareGpu;
        let instances = job::instances_at(&scene, &engine, 3, &Default::default()).expect("instances");
        let object = d3fields::plan::find_object(&instances, "3").expect("the moved mug");
        let solve = |engine: &Engine| {
            plan::plan(engine, &goal, &goal.camera, &instances, object, &Push::default(), &scene.workspace(), &settings)
                .expect("plan")
        };
        let p = solve(&engine);
        let t = p.timings;
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        eprintln!(
            "mpc_solve/{name}: {} host round trips; total {:.1} ms = matching {:.1} + sampling {:.1} + upload {:.1} + rollouts {:.1} (kernels {}) + readback {:.1} + update {:.1} (+ checks)",
            t.mpc.round_trips,
            ms(t.total),
            ms(t.matching),
            ms(t.mpc.sampling),
            ms(t.mpc.rollout.upload),
            ms(t.mpc.rollout.compute),
            t.mpc.rollout.kernel.map_or("not timed".into(), |k| format!("{:.1} ms", ms(k))),
            ms(t.mpc.rollout.readback),
            ms(t.mpc.update)
        );
        group.bench_function(BenchmarkId::new(name, "push_M1024_T10_N20"), |b| b.iter(|| solve(&engine)));
        if name.starts_with("gpu_") {
            continue;
        }
        // The learned push model (at most 64 keypoints: 40, as the closed loop uses) against
        // the analytic rule on the same 40 keypoints.
        let few = job::instances_at(&scene, &engine, 3, &KeypointParams { count: 40, ..Default::default() })
            .expect("instances");
        // The shipped model is an ensemble: its first member alone too (what one network costs).
        let learned = LearnedPush::shipped().expect("the shipped push model");
        let one = d3fields::internals::kernel::push_net::WEIGHT_COUNT;
        let first = LearnedPush {
            net: std::sync::Arc::new(
                d3fields::plan::dynamics::PushNet::from_flat(learned.net.weights()[..one].to_vec()).expect("member 0"),
            ),
            ..learned.clone()
        };
        let models = [
            ("push_K40", &Push::default() as &dyn Dynamics),
            ("push_learned_K40", &learned),
            ("push_learned_one_member_K40", &first),
        ];
        for (label, dynamics) in models {
            // On a software adapter one network's solve takes minutes (every workgroup barrier
            // runs as host code) and the ensemble's members each take as long: the one member's
            // single solve below is its figure.
            if label == "push_learned_K40" && software {
                continue;
            }
            let solve = |engine: &Engine| {
                plan::plan(engine, &goal, &goal.camera, &few, object, dynamics, &scene.workspace(), &settings)
                    .expect("plan")
            };
            let p = solve(&engine);
            eprintln!(
                "mpc_solve/{name}/{label}: total {:.1} ms, rollouts {:.1} ms",
                ms(p.timings.total),
                ms(p.timings.mpc.rollout.compute)
            );
            if label.starts_with("push_learned") && software {
                continue;
            }
            group.bench_function(BenchmarkId::new(name, format!("{label}_M1024_T10_N20")), |b| {
                b.iter(|| solve(&engine))
            });
        }
    }
    group.finish();
}

/// Goal matching alone: 400 keypoint descriptors × 1024 channels against a 64 × 48 goal map in 4
/// instance groups (every cell in one), 3 × 3 soft-argmax, on each backend.
fn bench_goal_match(c: &mut Criterion) {
    let mut rng = Rng::new(9);
    let (w, h, ch, k) = (64u32, 48u32, 1024usize, 400usize);
    let map = d3fields::AttributeMap::new(
        w,
        h,
        ch,
        (0..w as usize * h as usize * ch).map(|_| rng.range(-1.0, 1.0)).collect(),
    );
    let queries: Vec<f32> = (0..k * ch).map(|_| rng.range(-1.0, 1.0)).collect();
    let cell_groups: Vec<u32> = (0..w * h).map(|i| (i % w) * 4 / w).collect();
    let problem = d3fields::plan::goal::GoalMatchProblem {
        queries: &queries,
        channels: ch,
        map: &map,
        image: (640, 480),
        cell_groups: &cell_groups,
        groups: 4,
        settings: Default::default(),
    };
    let mut group = c.benchmark_group("goal_match");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    let mut engines = engines(false);
    // The other goal-map layout than the adapter's (on a CPU adapter the hardware GPU's).
    if let Some(mut g) =
        engines.iter().any(|(n, _)| *n == "gpu").then(|| GpuBackend::new(AdapterPreference::Any).ok()).flatten()
    {
        let other = match GoalMapLayout::for_adapter(g.adapter_info()) {
            GoalMapLayout::RowMajor => GoalMapLayout::ChannelMajor,
            GoalMapLayout::ChannelMajor => GoalMapLayout::RowMajor,
        };
        g.set_options(GpuOptions { goal_map_layout: Some(other), ..GpuOptions::default() });
        let name = if other == GoalMapLayout::ChannelMajor { "gpu_channel_major" } else { "gpu_row_major" };
        engines.push((name, Engine::with_backend(Box::new(g))));
    }
    for (name, engine) in engines {
        group.bench_function(BenchmarkId::new(name, format!("K{k}_C{ch}_{w}x{h}_G4")), |b| {
            b.iter(|| engine.goal_match(&problem).expect("goal match"))
        });
    }
    group.finish();
}

/// One forward pass of the shipped learned push model's first member on 40 keypoints spread
/// over an object's footprint (10 × 6 cm, up to 5 cm high: about a dozen neighbours each), the
/// CPU twin's unit of work: a solve runs it M·T·N ≈ 2·10⁵ times per member.
fn bench_push_net(c: &mut Criterion) {
    let net = LearnedPush::shipped().expect("the shipped push model").net;
    let mut rng = Rng::new(11);
    let points: Vec<Vec3> =
        (0..40).map(|_| Vec3::new(rng.range(0.02, 0.12), rng.range(-0.03, 0.03), rng.range(0.0, 0.05))).collect();
    let mut group = c.benchmark_group("push_net");
    group.sample_size(20).measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_secs(1));
    group.bench_function("forward_K40", |b| b.iter(|| net.forward(0, std::hint::black_box(&points), 0.1)));
    group.finish();
}

/// Where `engines` has the GPU: the GPU backend with the other MPC driver than its adapter's
/// (host loop: one batch submission per iteration; device: one submission per solve), for the
/// comparison of whole solves.
fn other_driver(engines: &[(&'static str, Engine)]) -> Option<(&'static str, Engine)> {
    if !engines.iter().any(|(n, _)| *n == "gpu") {
        return None;
    }
    let mut g = GpuBackend::new(AdapterPreference::Any).expect("gpu");
    let other = match MpcDriver::for_adapter(g.adapter_info()) {
        MpcDriver::Host => MpcDriver::Device,
        MpcDriver::Device => MpcDriver::Host,
    };
    g.set_options(GpuOptions { mpc_driver: Some(other), ..GpuOptions::default() });
    let name = if other == MpcDriver::Host { "gpu_host_loop" } else { "gpu_device_solve" };
    Some((name, Engine::with_backend(Box::new(g))))
}

/// Pile rollouts (`kernel::pile`: the sweep rule and the shipped learned model, the Chamfer
/// cost): a batch of M = 1024 three-push sequences on piles of 100 and the task's 400 particles
/// (the sweep's also 1000) against goals of as many, on each backend; and a whole pile solve
/// (M = 1024, T = 3, N = 20) on the 100-particle pile with each model, the GPU's with both MPC
/// drivers.
fn bench_pile(c: &mut Criterion) {
    use d3fields::plan::pile::{plan_pile, shipped_model, PileModel, PileProblem, PileSettings};
    let mut rng = Rng::new(13);
    let mut disc = |n: usize, centre: Vec2| -> Vec<Vec2> {
        (0..n).map(|_| centre + Vec2::new(rng.range(-0.04, 0.04), rng.range(-0.04, 0.04))).collect()
    };
    let piles: Vec<(usize, Vec<Vec2>, Vec<Vec2>)> = [100usize, 1000, 400]
        .into_iter()
        .map(|n| (n, disc(n, Vec2::new(-0.1, 0.0)), disc(n, Vec2::new(0.1, 0.05))))
        .collect();
    let model = PileModel::Sweep { max_length: 0.2, half_width: 0.03 };
    let learned = shipped_model().expect("the shipped pile model");
    let (m, t) = (1024usize, 3usize);
    let actions: Vec<f32> = (0..m * t * 4).map(|_| rng.range(-0.2, 0.2)).collect();
    let mut group = c.benchmark_group("pile");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    group.throughput(Throughput::Elements(m as u64));
    let engines = engines(false);
    for (name, engine) in &engines {
        let name = *name;
        for (n, pile, goal) in &piles {
            for (label, model) in [("sweep", &model), ("learned", &learned)] {
                // Both at 100 and the task's 400 particles, the sweep at 1000 too.
                if label == "learned" && *n == 1000 {
                    continue;
                }
                let problem = PileProblem { particles: pile, goal, model, horizon: t };
                group.bench_function(BenchmarkId::new(name, format!("{label}_costs_M{m}_T{t}_P{n}_G{n}")), |b| {
                    b.iter(|| engine.pile_costs(&problem, &actions).expect("pile costs"))
                });
            }
        }
    }
    let other = other_driver(&engines);
    for (name, engine) in engines.iter().chain(other.iter()) {
        let (name, (_, pile, goal)) = (*name, &piles[0]);
        for (label, model) in [("sweep", &model), ("learned", &learned)] {
            let mut settings = PileSettings { model: model.clone(), ..PileSettings::default() };
            settings.mpc.horizon = t;
            group.bench_function(BenchmarkId::new(name, format!("{label}_solve_M1024_T3_N20_P100")), |b| {
                b.iter(|| plan_pile(engine, pile, goal, &d3fields::DEFAULT_WORKSPACE, &settings).expect("pile plan"))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_rollout, bench_solve, bench_goal_match, bench_push_net, bench_pile);
criterion_main!(benches);
