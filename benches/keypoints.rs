//! Farthest point sampling of 10⁵ candidates to 100 and to 4096 points, and one tracking frame
//! of the bundled scene (3 instances × 100 keypoints × 100 Adam iterations, frame 0 → 1:
//! upload and optimisation): the CPU twins and the GPU kernels on whatever adapter exists.
//! `D3F_BENCH_GPU=0` skips the GPU.
#![expect(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3fields::gpu::adapter::ByAdapter;
use d3fields::gpu::{FpsLayout, GpuBackend, GpuOptions};
use d3fields::internals::cpu::fps::farthest_point_sampling;
use d3fields::internals::kernel::FpsProblem;
use d3fields::internals::Backend;
use d3fields::rng::Rng;
use d3fields::AdapterPreference;
use glam::Vec3;

fn bench_fps(c: &mut Criterion) {
    let mut rng = Rng::new(5);
    let pts: Vec<Vec3> = (0..100_000).map(|_| rng.vec3(Vec3::splat(-0.3), Vec3::splat(0.3))).collect();
    let mut gpu = if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
        GpuBackend::new(AdapterPreference::Any).ok()
    } else {
        None
    };
    let mut group = c.benchmark_group("fps");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    for k in [100usize, 4096] {
        group.bench_function(BenchmarkId::new("cpu", format!("1e5_to_{k}")), |b| {
            b.iter(|| farthest_point_sampling(&FpsProblem { points: &pts, k, start: 0 }).expect("fps"))
        });
        if let Some(gpu) = &mut gpu {
            // The adapter's own layout, then (at k = 100, or every k on a hardware GPU) the other:
            // on lavapipe the many-workgroup layout pays milliseconds per dispatch.
            let own = FpsLayout::for_adapter(gpu.adapter_info());
            let software = own == FpsLayout::Workgroup;
            for layout in [own, if software { FpsLayout::Workgroups } else { FpsLayout::Workgroup }] {
                if layout != own && software && k > 100 {
                    continue;
                }
                gpu.set_options(GpuOptions { fps_layout: Some(layout), ..GpuOptions::default() });
                let name =
                    format!("gpu_{}", if layout == FpsLayout::Workgroup { "one_workgroup" } else { "workgroups" });
                group.bench_function(BenchmarkId::new(name, format!("1e5_to_{k}")), |b| {
                    b.iter(|| gpu.farthest_point_sampling(&FpsProblem { points: &pts, k, start: 0 }).expect("fps"))
                });
            }
            gpu.set_options(GpuOptions::default());
        }
    }
    group.finish();
}

fn bench_tracking(c: &mut Criterion) {
    use d3fields::association::associate_in_scene;
    use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
    use d3fields::tracking::{TrackParams, Tracker};
    use d3fields::{Field, FieldParams};
    let scene =
        d3fields::scene::Scene::open(concat!(env!("CARGO_MANIFEST_DIR"), "/data/tabletop")).expect("bundled scene");
    let frame0 = scene.frame(0).expect("frame 0");
    let a = associate_in_scene(&scene, &frame0).expect("association");
    let frame0 = a.apply(&frame0).unwrap();
    let frame1 = scene.frame(1).expect("frame 1");
    let ids: Vec<usize> = a.instances.iter().map(|i| i.id as usize).collect();
    let mut fields = vec![("cpu", Field::new(&d3fields::Engine::cpu(), FieldParams::default()).expect("cpu"))];
    if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
        if let Ok(g) = GpuBackend::new(AdapterPreference::Any) {
            fields.push((
                "gpu",
                Field::new(&d3fields::Engine::with_backend(Box::new(g)), FieldParams::default()).expect("gpu"),
            ));
        }
    }
    let mut group = c.benchmark_group("track_frame");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    for (name, field) in &mut fields {
        field.upload(&frame0).expect("upload");
        let kps = initialize_instances(field, &frame0, CandidateSource::Cloud, &ids, &KeypointParams::default())
            .expect("keypoints");
        let tracker = Tracker::new(&frame0, kps, TrackParams::default()).expect("tracker");
        // Device time apart from host time, once (GPU timestamp queries where the adapter has
        // them).
        let mut once = tracker.clone();
        once.step(field, &frame1).expect("step");
        let t = once.timings();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        eprintln!(
            "track_frame/{name}: wall {:.1} ms = upload {:.1} + solve {:.1} (kernels {}) + readback {:.1}",
            ms(t.total),
            ms(t.solve.upload),
            ms(t.solve.compute),
            t.solve.kernel.map_or("not timed".into(), |k| format!("{:.1} ms", ms(k))),
            ms(t.solve.readback)
        );
        group.bench_function(BenchmarkId::new(*name, "3x100x100"), |b| {
            b.iter(|| tracker.clone().step(field, &frame1).expect("step"))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_fps, bench_tracking);
criterion_main!(benches);
