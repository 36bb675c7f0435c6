//! Farthest point sampling of 10⁵ candidates to 100 and to 4096 points: the CPU twin and the
//! one-dispatch GPU kernel on whatever adapter exists. `D3F_BENCH_GPU=0` skips the GPU.
#![allow(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3fields::cpu::fps::farthest_point_sampling;
use d3fields::gpu::{AdapterPreference, GpuBackend};
use d3fields::synthetic::Rng;
use glam::Vec3;

fn bench_fps(c: &mut Criterion) {
    let mut rng = Rng::new(5);
    let pts: Vec<Vec3> = (0..100_000).map(|_| rng.vec3(Vec3::splat(-0.3), Vec3::splat(0.3))).collect();
    let gpu = if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
        GpuBackend::new(AdapterPreference::Any).ok()
    } else {
        None
    };
    let mut group = c.benchmark_group("fps");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    for k in [100usize, 4096] {
        group.bench_function(BenchmarkId::new("cpu", format!("1e5_to_{k}")), |b| {
            b.iter(|| farthest_point_sampling(&pts, k, 0))
        });
        if let Some(gpu) = &gpu {
            group.bench_function(BenchmarkId::new("gpu", format!("1e5_to_{k}")), |b| {
                b.iter(|| gpu.farthest_point_sampling(&pts, k, 0).expect("fps"))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_fps);
criterion_main!(benches);
