//! One tracking frame of the synthetic four-object tabletop (`synthetic::tabletop`: 4 cameras,
//! 640 × 360 images, 64 × 36 descriptor maps), upload included: per-frame time as a function of
//! keypoints per object (100, 300, 1000) and channels (128, 384, 1024) on the CPU backend, the
//! cached against the direct term evaluation, and the GPU backend on whatever adapter exists at
//! 100 keypoints per object. Each configuration's breakdown (upload, terms, cache, Adam; GPU
//! upload, compute, readback) is printed once. `D3F_BENCH_GPU=0` skips the GPU,
//! `D3F_BENCH_FULL=0` runs only the 100 × 1024 case.
#![expect(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3fields::gpu::GpuBackend;
use d3fields::internals::cpu::track::TermMethod;
use d3fields::internals::cpu::CpuBackend;
use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use d3fields::synthetic::tabletop::{TablePose, Tabletop, TabletopSpec};
use d3fields::tracking::{TrackParams, Tracker};
use d3fields::AdapterPreference;
use d3fields::Frame;
use d3fields::{Engine, Field, FieldParams};
use glam::Vec2;

/// Frames 0 and 1 of the tabletop with `channels`: object 0 slides 2 cm and turns 10°, object
/// 2 slides 1.5 cm.
fn frames(channels: usize) -> (Frame, Frame) {
    let table = Tabletop::new(TabletopSpec::four_objects(channels));
    let start = TabletopSpec::four_poses();
    let mut moved: Vec<TablePose> = start.clone();
    moved[0].xy += Vec2::new(0.02, 0.005);
    moved[0].yaw += 0.17;
    moved[2].xy += Vec2::new(-0.015, 0.0);
    (table.render(&start), table.render(&moved))
}

fn tracker(engine: &Engine, frame0: &Frame, keypoints: usize) -> (Field, Tracker) {
    let field = Field::fuse(engine, frame0, FieldParams::default()).expect("upload");
    let kp = KeypointParams { count: keypoints, ..Default::default() };
    let kps = initialize_instances(&field, frame0, CandidateSource::Cloud, &[1, 2, 3, 4], &kp).expect("keypoints");
    (field, Tracker::new(frame0, kps, TrackParams::default()).expect("tracker"))
}

fn breakdown(name: &str, tracker: &Tracker) {
    let t = tracker.timings();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    eprintln!(
        "track_frame/{name}: total {:.1} ms = upload {:.1} + solve {:.1} (CPU: terms {:.1}, cache {:.1}, adam {:.1}, summed over instances; GPU: upload {:.1}, compute {:.1}, readback {:.1})",
        ms(t.total),
        ms(t.upload),
        ms(t.solve.compute + t.solve.upload + t.solve.readback),
        ms(t.solve.terms),
        ms(t.solve.cache),
        ms(t.solve.adam),
        ms(t.solve.upload),
        ms(t.solve.compute),
        ms(t.solve.readback)
    );
}

fn bench_tracking(c: &mut Criterion) {
    let full = std::env::var("D3F_BENCH_FULL").as_deref() != Ok("0");
    let gpu = if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
        GpuBackend::new(AdapterPreference::Any).ok().map(|g| Engine::with_backend(Box::new(g)))
    } else {
        None
    };
    let mut group = c.benchmark_group("track_frame");
    group.sample_size(10).measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_millis(500));
    let channels: &[usize] = if full { &[128, 384, 1024] } else { &[1024] };
    for &ch in channels {
        let (frame0, frame1) = frames(ch);
        let keypoints: &[usize] = if full { &[100, 300, 1000] } else { &[100] };
        for &k in keypoints {
            let mut engines: Vec<(String, Engine)> = vec![(format!("cpu/4x{k}x{ch}"), Engine::cpu())];
            if k == 100 {
                let direct = CpuBackend::with_term_method(TermMethod::Direct);
                engines.push((format!("cpu_direct/4x{k}x{ch}"), Engine::with_backend(Box::new(direct))));
                if let Some(g) = &gpu {
                    engines.push((format!("gpu/4x{k}x{ch}"), g.clone()));
                }
            }
            for (name, engine) in &engines {
                let (mut field, tracker) = tracker(engine, &frame0, k);
                let mut once = tracker.clone();
                once.step(&mut field, &frame1).expect("step");
                breakdown(name, &once);
                group.bench_function(BenchmarkId::from_parameter(name), |b| {
                    b.iter(|| tracker.clone().step(&mut field, &frame1).expect("step"))
                });
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench_tracking);
criterion_main!(benches);
