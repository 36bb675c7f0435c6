//! `shaders/pile.wgsl` against its CPU twin (`kernel::pile`): the costs of random push
//! sequences on random piles, from one particle to the kernel's limit, a sample to more
//! samples than one dispatch row holds; and the planner on every engine.

mod common;

use common::{assert_device_solve_matches, engines, gpu_backend, seed, Rng, SolveTolerance};
use d3fields::internals::kernel::pile::sample_cost;
use d3fields::internals::Backend;
use d3fields::plan::pile::{
    chamfer, fraction_inside, learned_step, plan_pile, roll_out, sweep_step, PileError, PileModel, PileNet,
    PileProblem, PileSettings, PileWork,
};
use d3fields::{FieldError, DEFAULT_WORKSPACE};
use glam::Vec2;

/// The costs are sums of up to 1024 squared distances each way, added in another order on the
/// device (a tree over 64 threads) and perhaps with fused multiply-adds: a relative error of a
/// few float32 roundings per term, well under this.
const COST_REL: f32 = 1e-4;

/// A particle within this (metres) of the swept rectangle's edge, or of its start or end line,
/// may be carried on one backend and not the other: the device may contract the frame's
/// products into fused multiply-adds and round the push's length another way, which moves a
/// coordinate of up to 0.6 m by a few 1e-8 m; this is 30 times that.
const EDGE: f32 = 1e-6;

/// Whether any push of `actions` leaves a particle of `problem` within [`EDGE`] of its band's
/// boundary (replayed with the twin's math and model).
fn ambiguous(problem: &PileProblem<'_>, actions: &[f32]) -> bool {
    let (max_length, half_width) = problem.model.pusher();
    let mut work = PileWork::default();
    let mut p = problem.particles.to_vec();
    for a in actions.chunks_exact(4) {
        let start = Vec2::new(a[0], a[1]);
        let d = Vec2::new(a[2], a[3]) - start;
        let len = d.length();
        if len > 1e-6 {
            let (dir, l) = (d / len, len.min(max_length));
            for q in &p {
                let r = *q - start;
                let (along, across) = (r.dot(dir), r.x * dir.y - r.y * dir.x);
                // Carried by a band shrunk by EDGE and by one grown by EDGE: if only by one,
                // either backend may carry it.
                let inside = |e: f32| across.abs() <= half_width + e && along >= -e && along < l + e;
                if inside(-EDGE) != inside(EDGE) {
                    return true;
                }
            }
        } else if (len - 1e-6).abs() < 1e-7 {
            return true;
        }
        problem.model.step(&mut p, a, &mut work);
    }
    false
}

/// `count` pushes for a pile: through it (from up to 0.8 of the longest push before one of its
/// particles, some of them longer than the longest), others anywhere, some of no length.
fn pushes(rng: &mut Rng, particles: &[Vec2], max_length: f32, count: usize) -> Vec<f32> {
    (0..count)
        .flat_map(|_| {
            let through = particles[rng.below(particles.len())];
            let dir = Vec2::from_angle(rng.range(0.0, std::f32::consts::TAU));
            let (start, end) = match rng.below(5) {
                0 => {
                    let start = Vec2::new(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3));
                    (start, start)
                }
                1 | 2 => {
                    let start = through - dir * rng.range(0.005, 0.8 * max_length);
                    (start, start + dir * rng.range(0.5, 1.5) * max_length)
                }
                _ => (
                    Vec2::new(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3)),
                    Vec2::new(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3)),
                ),
            };
            [start.x, start.y, end.x, end.y]
        })
        .collect()
}

/// A learned pile model with random weights whose corrections are centimetres: the size a
/// trained one makes, large enough that a shader ignoring them fails the comparison.
fn random_net(rng: &mut Rng) -> PileNet {
    let layout: [(&str, &[usize]); 6] = [
        ("l1.weight", &[16, 8]),
        ("l1.bias", &[16]),
        ("l2.weight", &[16, 16]),
        ("l2.bias", &[16]),
        ("l3.weight", &[2, 16]),
        ("l3.bias", &[2]),
    ];
    let values: Vec<Vec<f32>> =
        layout.iter().map(|(_, s)| (0..s.iter().product()).map(|_| rng.range(-0.4, 0.4)).collect()).collect();
    PileNet::from_tensors(|name| {
        layout.iter().zip(&values).find(|((n, _), _)| *n == name).map(|((_, s), v)| (*s, v.as_slice()))
    })
    .unwrap()
}

fn disc(rng: &mut Rng, n: usize, centre: Vec2, radius: f32) -> Vec<Vec2> {
    (0..n)
        .map(|_| {
            let (r, t) = (radius * rng.f32().sqrt(), rng.range(0.0, std::f32::consts::TAU));
            centre + Vec2::from_angle(t) * r
        })
        .collect()
}

#[test]
fn gpu_pile_costs_match_the_twin() {
    let mut rng = Rng::new(seed("pile parity"));
    let Some(mut gpu) = gpu_backend() else { return };
    // (particles, goal particles, samples, horizon): one of each; a workgroup's 64 threads
    // ± 1; many workgroups; the kernel's limits; more samples than a dispatch row (65 535).
    let cases = [
        (1usize, 1usize, 1usize, 1usize),
        (63, 17, 300, 2),
        (65, 200, 70, 3),
        (700, 300, 130, 2),
        (1024, 1024, 40, 1),
        (8, 4, 66_000, 1),
    ];
    for (n, g, samples, horizon) in cases {
        let at = Vec2::new(rng.range(-0.1, 0.1), rng.range(-0.1, 0.1));
        let particles = disc(&mut rng, n, at, 0.06);
        let at = Vec2::new(rng.range(-0.2, 0.2), rng.range(-0.2, 0.2));
        let goal = disc(&mut rng, g, at, 0.05);
        let model = PileModel::Sweep { max_length: rng.range(0.05, 0.25), half_width: rng.range(0.005, 0.05) };
        let problem = PileProblem { particles: &particles, goal: &goal, model: &model, horizon };
        let actions = pushes(&mut rng, &particles, model.pusher().0, samples * horizon);
        let got = gpu.pile_costs(&problem, &actions, samples).unwrap();
        assert_eq!(got.len(), samples);
        let per = horizon * 4;
        let mut skipped = 0;
        let mut moved = 0;
        for (s, seq) in actions.chunks_exact(per).enumerate() {
            if ambiguous(&problem, seq) {
                skipped += 1;
                continue;
            }
            let want = sample_cost(&problem, seq);
            moved += usize::from(want != d3fields::plan::pile::chamfer(&particles, &goal));
            assert!(
                (got[s] - want).abs() <= COST_REL * want.abs() + 1e-12,
                "n {n}, goal {g}, sample {s}: GPU {} against the twin's {want}",
                got[s]
            );
        }
        // A dense pile puts a few samples in a hundred on an edge (700 particles in a 6 cm disc,
        // two pushes in five through it: about 6 %); a quarter would mean the test compares
        // too little.
        assert!(skipped * 4 <= samples, "n {n}: {skipped} of {samples} samples on a band's edge");
        // Two in five pushes run into the pile: all but a few compared samples move it.
        assert!(samples < 10 || moved * 5 >= samples, "n {n}: {moved} of {samples} samples moved the pile");
    }
}

/// Of the compared samples of the learned model, at most this share may differ from the twin's
/// beyond [`COST_REL`]: a neighbour at the radius, or a particle at the corrected region's
/// edge, after a push the device rounded another way (an ulp or two of a fused multiply-add
/// in the sweep), is counted on one backend only; its correction then moves a few particles by
/// millimetres. One in a few hundred samples at these densities; every sample of a wrong kernel.
const LEARNED_MISMATCH: f32 = 0.05;

#[test]
fn gpu_learned_pile_costs_match_the_twin() {
    let mut rng = Rng::new(seed("learned pile parity"));
    let Some(mut gpu) = gpu_backend() else { return };
    // One particle; a workgroup ± 1; the dense task size; the kernel's limit (16 particles a
    // thread); two and three pushes (corrected particles swept again).
    let cases = [(1usize, 3usize, 40usize, 1usize), (65, 50, 200, 2), (400, 300, 150, 3), (1024, 200, 30, 1)];
    for (n, g, samples, horizon) in cases {
        let at = Vec2::new(rng.range(-0.1, 0.1), rng.range(-0.1, 0.1));
        let particles = disc(&mut rng, n, at, 0.06);
        let at = Vec2::new(rng.range(-0.2, 0.2), rng.range(-0.2, 0.2));
        let goal = disc(&mut rng, g, at, 0.05);
        let net = std::sync::Arc::new(random_net(&mut rng));
        let (max_length, half_width) = (rng.range(0.1, 0.25), rng.range(0.01, 0.04));
        let model = PileModel::Learned { max_length, half_width, net };
        let sweep = PileModel::Sweep { max_length, half_width };
        let problem = PileProblem { particles: &particles, goal: &goal, model: &model, horizon };
        let actions = pushes(&mut rng, &particles, max_length, samples * horizon);
        let got = gpu.pile_costs(&problem, &actions, samples).unwrap();
        assert_eq!(got.len(), samples);
        let (mut compared, mut mismatched, mut corrected) = (0, 0, 0);
        let start = chamfer(&particles, &goal);
        for (s, seq) in actions.chunks_exact(horizon * 4).enumerate() {
            if ambiguous(&problem, seq) {
                continue;
            }
            compared += 1;
            let want = sample_cost(&problem, seq);
            let swept = chamfer(&roll_out(&PileProblem { model: &sweep, ..problem }, seq), &goal);
            corrected += usize::from(want != swept && want != start);
            if (got[s] - want).abs() > COST_REL * want.abs() + 1e-12 {
                mismatched += 1;
            }
        }
        assert!(compared * 4 >= samples * 3, "n {n}: {compared} of {samples} samples compared");
        assert!(
            mismatched as f32 <= LEARNED_MISMATCH * compared as f32,
            "n {n}: {mismatched} of {compared} samples differ from the twin's cost"
        );
        // The network moves what the sweep leaves: the comparison sees its corrections.
        assert!(n < 10 || corrected * 5 >= compared, "n {n}: {corrected} of {compared} samples corrected");
    }
}

#[test]
fn bad_pile_problems_are_typed_errors_on_every_engine() {
    let p = [Vec2::ZERO; 3];
    let model = PileModel::Sweep { max_length: 0.2, half_width: 0.02 };
    for (name, engine) in engines() {
        let none = PileProblem { particles: &[], goal: &p, model: &model, horizon: 1 };
        let e = engine.pile_costs(&none, &[0.0; 4]).unwrap_err();
        assert!(matches!(e, FieldError::Pile(PileError::Particles { .. })), "{name}: {e}");
        let ok = PileProblem { particles: &p, goal: &p, model: &model, horizon: 2 };
        let e = engine.pile_costs(&ok, &[0.0; 6]).unwrap_err();
        assert!(matches!(e, FieldError::Pile(PileError::Actions { values: 6, .. })), "{name}: {e}");
        assert!(engine.pile_costs(&ok, &[]).unwrap().is_empty(), "{name}");
    }
}

#[test]
fn the_planner_gathers_a_pile_into_its_goal_on_every_engine() {
    let mut rng = Rng::new(seed("pile planner"));
    let pile = disc(&mut rng, 60, Vec2::new(-0.12, 0.0), 0.04);
    let goal = disc(&mut rng, 60, Vec2::new(0.1, 0.06), 0.03);
    let mut settings = PileSettings::default();
    settings.mpc.horizon = 3;
    settings.mpc.samples = 256;
    settings.mpc.iterations = 15;
    let (max_length, half_width) = settings.model.pusher();
    for (name, engine) in engines() {
        let plan = plan_pile(&engine, &pile, &goal, &DEFAULT_WORKSPACE, &settings).unwrap();
        assert_eq!(plan.actions.len(), 3 * 4);
        assert!(plan.history.windows(2).all(|w| w[1] <= w[0]), "{name}: {:?}", plan.history);
        // Executed by the model it was planned with, the plan does what it predicts ...
        let mut after = pile.clone();
        for a in plan.actions.chunks_exact(4) {
            sweep_step(&mut after, a, max_length, half_width);
        }
        assert_eq!(after, plan.predicted, "{name}");
        // ... and most pieces end within 1.5 cm of the goal pile, at a fraction of the start cost.
        let inside = fraction_inside(&after, &goal, 0.015);
        let before = fraction_inside(&pile, &goal, 0.015);
        assert!(
            inside >= 0.8 && before == 0.0,
            "{name}: {inside} of the pieces inside (cost {} from {})",
            plan.cost,
            plan.start_cost
        );
        assert!(plan.cost < 0.1 * plan.start_cost, "{name}: cost {} from {}", plan.cost, plan.start_cost);
    }
}

/// The training's learned step (`python -m d3fields.sim pile-net-fixture`: numpy float32, its
/// sums pairwise rather than in order) against the twin's on the same random weights: the
/// sweep's positions are the same operations, the network's corrections of up to a few
/// centimetres differ by float32 roundings of their sums, far under this (metres).
const TRAINING_ABS: f32 = 2e-6;

#[test]
fn the_learned_pile_step_equals_the_trainings() {
    let bytes = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pile_net_fixture.safetensors")).unwrap();
    let t = d3fields::io::safetensors::read(&bytes, "fixture").unwrap();
    let net = PileNet::from_tensors(|n| t.get(n).map(|x| (x.shape.as_slice(), x.values.as_slice()))).unwrap();
    // The task's pusher (`d3fields.sim.debris`: 20 cm pushes, a 6 cm spatula).
    let (max_length, half_width) = (0.2, 0.03);
    let (mut cases, mut corrected) = (0, 0);
    for case in 0.. {
        let Some(points) = t.get(&format!("case{case}.particles")) else { break };
        let mut p: Vec<Vec2> = points.values.chunks_exact(2).map(Vec2::from_slice).collect();
        let action = &t[&format!("case{case}.action")].values;
        let want = &t[&format!("case{case}.result")].values;
        let mut swept = p.clone();
        sweep_step(&mut swept, action, max_length, half_width);
        learned_step(&mut p, action, max_length, half_width, &net, &mut PileWork::default());
        for (i, (g, w)) in p.iter().zip(want.chunks_exact(2)).enumerate() {
            assert!(
                (g.x - w[0]).abs() < TRAINING_ABS && (g.y - w[1]).abs() < TRAINING_ABS,
                "case {case} particle {i}: {g} vs {w:?}"
            );
        }
        corrected += p.iter().zip(&swept).filter(|(a, b)| (**a - **b).length() > 1e-3).count();
        cases += 1;
    }
    assert_eq!(cases, 4);
    assert!(corrected > 50, "{corrected} particles corrected by a millimetre or more");
}

#[test]
fn the_shipped_learned_model_plans_a_gathering_on_every_engine() {
    let mut rng = Rng::new(seed("learned pile planner"));
    let pile = disc(&mut rng, 80, Vec2::new(-0.12, 0.0), 0.04);
    let goal = disc(&mut rng, 80, Vec2::new(0.1, 0.06), 0.03);
    let model = d3fields::plan::pile::shipped_model().unwrap();
    let mut settings = PileSettings { model, ..PileSettings::default() };
    settings.mpc.horizon = 3;
    settings.mpc.samples = 256;
    settings.mpc.iterations = 10;
    for (name, engine) in engines() {
        let plan = plan_pile(&engine, &pile, &goal, &DEFAULT_WORKSPACE, &settings).unwrap();
        // The prediction is the twin's rollout of the plan with the learned model, which moves
        // the pile otherwise than the sweep would.
        let problem = PileProblem { particles: &pile, goal: &goal, model: &settings.model, horizon: 3 };
        assert_eq!(roll_out(&problem, &plan.actions), plan.predicted, "{name}");
        let (max_length, half_width) = settings.model.pusher();
        let mut swept = pile.clone();
        plan.actions.chunks_exact(4).for_each(|a| sweep_step(&mut swept, a, max_length, half_width));
        assert_ne!(swept, plan.predicted, "{name}");
        assert!(plan.cost < 0.2 * plan.start_cost, "{name}: cost {} from {}", plan.cost, plan.start_cost);
    }
}

/// A device solve's first batch is the host loop's up to float32 normals (a few ulps of each
/// push), which move a cost by a few float32 roundings; a particle that an ulp carries across
/// a band's edge (about 1e-8 m of the [`EDGE`] margin's 6 % of samples, so 0.06 % of bests)
/// would move it by one particle's share, and does not at these seeds' odds.
const FIRST_BATCH_REL: f32 = 1e-3;
/// After several MPPI iterations the two paths' sequences drift apart by the float32-vs-float64
/// means; both must still reach about the same cost.
const SOLVE_REL: f32 = 0.1;

#[test]
fn device_pile_solves_match_the_host_loop() {
    use d3fields::gpu::{GpuOptions, MpcDriver};
    use d3fields::plan::mpc::{MpcProblem, Optimizer};
    // The same adapter twice: the device driver and the host loop (CPU adapters default to the
    // host loop), so both cost their batches with the same kernel.
    let engine = |driver| {
        gpu_backend().map(|mut g| {
            g.set_options(GpuOptions { mpc_driver: Some(driver), ..GpuOptions::default() });
            d3fields::Engine::with_backend(Box::new(g))
        })
    };
    let (Some(device), Some(host)) = (engine(MpcDriver::Device), engine(MpcDriver::Host)) else { return };
    let mut rng = Rng::new(seed("device pile solves"));
    let mppi = Optimizer::Mppi { temperature: 0.02 };
    let net = std::sync::Arc::new(random_net(&mut rng));
    // (particles, samples, horizon, iterations, optimizer, learned): one sample; samples over
    // several sampling workgroups and more than the update's 256 threads; horizons 1 to 3.
    let cases = [
        (30, 1, 1, 3, mppi, false),
        (100, 300, 2, 4, mppi, false),
        (64, 700, 1, 3, Optimizer::Best, false),
        (80, 128, 3, 2, mppi, true),
    ];
    for (n, m, t, iterations, optimizer, learned) in cases {
        let (from, to) =
            (Vec2::new(rng.range(-0.12, 0.0), rng.range(-0.05, 0.05)), Vec2::new(rng.range(0.05, 0.12), 0.0));
        let particles = disc(&mut rng, n, from, 0.04);
        let goal = disc(&mut rng, n, to, 0.03);
        let model = if learned {
            PileModel::Learned { max_length: 0.2, half_width: 0.03, net: net.clone() }
        } else {
            PileModel::Sweep { max_length: 0.2, half_width: 0.03 }
        };
        let problem = PileProblem { particles: &particles, goal: &goal, model: &model, horizon: t };
        let (lower, upper) = (vec![-0.3; 4], vec![0.3; 4]);
        let noise = vec![0.04; 4];
        let nominal: Vec<f32> = (0..t).flat_map(|_| [-0.2, 0.0, 0.1, 0.0]).collect();
        let (bases, scales) = common::random_schedule(&mut rng, iterations);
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
        let what = format!("P={n} M={m} T={t} N={iterations} {optimizer:?} learned {learned}");
        let want = host.solve_pile(&problem, &mpc).unwrap();
        let got = device.solve_pile(&problem, &mpc).unwrap();
        let tolerance = SolveTolerance { abs: 0.0, first_batch: FIRST_BATCH_REL, solve: SOLVE_REL };
        assert_device_solve_matches(&what, &want, &got, iterations, &tolerance);
        // The best sequence read back is the one that cost that much (the same kernel, so the
        // same number), inside the bounds.
        let again = device.pile_costs(&problem, &got.best).unwrap();
        assert_eq!(again[0], got.best_cost, "{what}: the best sequence costs {} not {}", again[0], got.best_cost);
        assert!(got.best.iter().all(|v| (-0.3..=0.3).contains(v)), "{what}: {:?}", got.best);
    }
    // A solve whose horizon is not the pile problem's is a typed error.
    let particles = disc(&mut rng, 10, Vec2::ZERO, 0.03);
    let model = PileModel::Sweep { max_length: 0.2, half_width: 0.03 };
    let problem = PileProblem { particles: &particles, goal: &particles, model: &model, horizon: 2 };
    let (bounds, nominal) = (vec![0.3; 4], vec![0.0; 4]);
    let mpc = MpcProblem {
        samples: 4,
        horizon: 1,
        nominal: &nominal,
        lower: &bounds,
        upper: &bounds,
        noise: &bounds,
        smoothing: 0.5,
        bases: &[1],
        scales: &[1.0],
        optimizer: mppi,
    };
    let e = device.solve_pile(&problem, &mpc).unwrap_err();
    assert!(matches!(e, FieldError::Rollout(_)) && e.to_string().contains("2-push"), "{e}");
}

/// Where the adapter caps a shader invocation's loop iterations (llvmpipe: 65 535, all loops
/// together, then wrong numbers without an error), a pile whose invocations could run past it
/// is a typed error naming the limit; elsewhere the same pile matches the twin.
#[test]
fn a_pile_past_the_adapters_loop_limit_is_refused_not_miscounted() {
    let Some(mut gpu) = gpu_backend() else { return };
    let mut rng = Rng::new(seed("pile loop limit"));
    let limit = d3fields::gpu::adapter::loop_limit(gpu.adapter_info());
    // The kernel's largest pile, a goal as large, three pushes straight through it with the
    // learned model (every particle near the pusher): about 82 000 iterations per invocation.
    let particles = disc(&mut rng, 1024, Vec2::ZERO, 0.03);
    let goal = disc(&mut rng, 1024, Vec2::new(0.13, 0.0), 0.03);
    let model =
        PileModel::Learned { max_length: 0.2, half_width: 0.03, net: std::sync::Arc::new(random_net(&mut rng)) };
    let problem = PileProblem { particles: &particles, goal: &goal, model: &model, horizon: 3 };
    // Costs against the twin's: every compared sample within COST_REL but the rare ones at a
    // neighbour's radius (LEARNED_MISMATCH), so a wrong kernel fails.
    let matches = |problem: &PileProblem<'_>, actions: &[f32], got: &[f32]| {
        let per = problem.horizon * 4;
        let (mut compared, mut mismatched) = (0, 0);
        for (s, seq) in actions.chunks_exact(per).enumerate() {
            if ambiguous(problem, seq) {
                continue;
            }
            compared += 1;
            let want = sample_cost(problem, seq);
            mismatched += usize::from((got[s] - want).abs() > COST_REL * want.abs() + 1e-12);
        }
        compared > 0 && mismatched as f32 <= LEARNED_MISMATCH * compared as f32
    };
    let samples = 40;
    let actions: Vec<f32> = (0..samples * 3).flat_map(|i| [-0.06, 0.0004 * (i % 50) as f32 - 0.01, 0.1, 0.0]).collect();
    match limit {
        Some(limit) => {
            let e = gpu.pile_costs(&problem, &actions, samples).unwrap_err();
            assert!(e.to_string().contains(&format!("after {limit}")) && e.to_string().contains("CPU backend"), "{e}");
            // One push fits the limit, and is costed as the twin costs it.
            let one = PileProblem { horizon: 1, ..problem };
            let first: Vec<f32> = actions.chunks_exact(12).flat_map(|a| a[..4].to_vec()).collect();
            let got = gpu.pile_costs(&one, &first, samples).unwrap();
            assert!(matches(&one, &first, &got), "one push through the largest pile");
        }
        None => {
            let got = gpu.pile_costs(&problem, &actions, samples).unwrap();
            assert!(matches(&problem, &actions, &got), "three pushes through the largest pile");
        }
    }
}
