//! Field-query throughput on the CPU backend and the GPU backend (whatever adapter exists),
//! against the output-write floor measured in the same run.
//!
//! `cargo bench --bench fusion` runs the default matrix; `D3F_BENCH_FULL=1` adds every
//! combination of the matrix (N = 10⁴…10⁶, maps 36×64 and 48×64, C = 128, 384, 1024,
//! float32 and float16) on both backends; `D3F_BENCH_GPU=0` skips the GPU. Scenes are synthetic
//! (4 views, 640×360 images, a bumpy tabletop) and queries hit the workspace.

#![expect(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use d3fields::gpu::GpuBackend;
use d3fields::internals::Backend;
use d3fields::rng::Rng;
use d3fields::synthetic::{random_frame, SceneSpec, WORKSPACE_HI, WORKSPACE_LO};
use d3fields::AdapterPreference;
use d3fields::Frame;
use d3fields::{Field, FieldOutput, FieldParams, Outputs, Projection};
use glam::Vec3;

fn frame(map: (u32, u32), channels: usize) -> Frame {
    let mut rng = Rng::new(7);
    random_frame(
        &mut rng,
        SceneSpec {
            views: 4,
            width: 640,
            height: 360,
            features: Some((map.0, map.1, channels)),
            masks: false,
            color: false,
        },
    )
}

/// Points near the surface, where most views see them (the demanding case: every view
/// contributes four taps).
fn points(n: usize) -> Vec<Vec3> {
    let mut rng = Rng::new(11);
    (0..n).map(|_| rng.vec3(WORKSPACE_LO, Vec3::new(WORKSPACE_HI.x, WORKSPACE_HI.y, 0.04))).collect()
}

fn gpu_enabled() -> bool {
    std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0")
}

fn field(gpu: bool, store_f16: bool) -> Option<Field> {
    let params = FieldParams { store_f16, ..Default::default() };
    if gpu {
        let backend: Box<dyn Backend> = Box::new(GpuBackend::new(AdapterPreference::Any).ok()?);
        Field::new(&d3fields::Engine::with_backend(backend), params).ok()
    } else {
        Field::new(&d3fields::Engine::cpu(), params).ok()
    }
}

const FEATURES: Outputs = Outputs { dist: false, valid: false, features: true, instance: false, color: false };

struct Case {
    n: usize,
    map: (u32, u32),
    channels: usize,
    f16: bool,
    project: Option<usize>,
}

fn cases() -> Vec<Case> {
    let full = std::env::var("D3F_BENCH_FULL").as_deref() == Ok("1");
    let mut v = Vec::new();
    if full {
        for n in [10_000, 100_000, 1_000_000] {
            for map in [(64, 36), (64, 48)] {
                for channels in [128, 384, 1024] {
                    for f16 in [false, true] {
                        v.push(Case { n, map, channels, f16, project: None });
                    }
                }
            }
        }
    } else {
        for n in [10_000, 100_000, 1_000_000] {
            v.push(Case { n, map: (64, 36), channels: 1024, f16: false, project: None });
        }
        for channels in [128, 384] {
            v.push(Case { n: 100_000, map: (64, 36), channels, f16: false, project: None });
        }
        v.push(Case { n: 100_000, map: (64, 48), channels: 1024, f16: false, project: None });
        v.push(Case { n: 100_000, map: (64, 36), channels: 1024, f16: true, project: None });
    }
    v.push(Case { n: 100_000, map: (64, 36), channels: 1024, f16: false, project: Some(64) });
    v
}

fn bench_fusion(c: &mut Criterion) {
    let mut group = c.benchmark_group("fuse");
    group.sample_size(10).measurement_time(Duration::from_secs(4)).warm_up_time(Duration::from_secs(1));
    for case in cases() {
        let f = frame(case.map, case.channels);
        let pts = points(case.n);
        let k = case.project.unwrap_or(case.channels);
        let projection = case.project.map(|k| Projection::pca(&f, k).expect("pca"));
        group.throughput(Throughput::Elements(case.n as u64));

        // The output-write floor: writing N·k floats to memory, measured here.
        let mut floor = vec![0.0f32; case.n * k];
        let label = format!(
            "n{}_map{}x{}_c{}{}{}",
            case.n,
            case.map.1,
            case.map.0,
            case.channels,
            if case.f16 { "_f16" } else { "" },
            case.project.map_or(String::new(), |k| format!("_proj{k}"))
        );
        group.bench_function(BenchmarkId::new("write_floor", &label), |b| {
            b.iter(|| {
                floor.fill(1.0);
                criterion::black_box(&floor);
            })
        });
        drop(floor);

        for gpu in [false, true] {
            if gpu && !gpu_enabled() {
                continue;
            }
            if !gpu && case.f16 {
                continue; // float16 storage is a GPU option
            }
            // Software GPU adapters need minutes for 10⁶ × 1024: keep those to real GPUs.
            let Some(mut field) = field(gpu, case.f16) else { continue };
            if gpu && field.describe().contains("llvmpipe") && case.n * k > 100_000 * 1024 {
                continue;
            }
            field.upload_projected(&f, projection.as_ref()).expect("upload");
            let mut out = FieldOutput::default();
            field.query_into(&pts, FEATURES, &mut out).expect("warm-up query");
            let name = if gpu { "gpu" } else { "cpu" };
            // Kernel, transfer and wall time apart, once (the kernels' time from GPU timestamp
            // queries where the adapter has them).
            let t = std::time::Instant::now();
            field.query_into(&pts, FEATURES, &mut out).expect("query");
            let (wall, q) = (t.elapsed(), out.timings);
            let ms = |d: Duration| d.as_secs_f64() * 1e3;
            eprintln!(
                "fuse/{name}/{label}: wall {:.1} ms = fusion {:.1} (kernels {}) + copy to the host {:.1}",
                ms(wall),
                ms(q.fuse),
                q.kernel.map_or("not timed".into(), |k| format!("{:.1} ms", ms(k))),
                ms(q.readback)
            );
            group.bench_function(BenchmarkId::new(name, &label), |b| {
                b.iter(|| field.query_into(&pts, FEATURES, &mut out).expect("query"))
            });
        }
    }
    group.finish();
}

/// The similarity query against the full-descriptor query followed by the cosine (what a
/// user without it does), 10⁵ points × 4 views × 1024 channels, K = 3 and 16, on each backend:
/// `similarity/{backend}/{query_then_cosine,similarity_K}`; on the GPU also the host-readback
/// query into reused buffers (`host_query`), the same with float16 descriptors
/// (`host_query_f16`) and the device-resident query into the caller's
/// buffers, waited for (`resident_query`). The software adapter runs 10⁴ points (lavapipe is
/// 10–50× slower); `D3F_BENCH_FULL=1` runs 10⁶ on every backend.
fn bench_similarity(c: &mut Criterion) {
    let mut group = c.benchmark_group("similarity");
    group.sample_size(10).measurement_time(Duration::from_secs(6)).warm_up_time(Duration::from_secs(1));
    let f = frame((64, 36), 1024);
    let full = std::env::var("D3F_BENCH_FULL").as_deref() == Ok("1");
    for gpu in [false, true] {
        if gpu && !gpu_enabled() {
            continue;
        }
        let (mut field, device) = if gpu {
            let Ok(backend) = GpuBackend::new(AdapterPreference::Any) else { continue };
            let device = (backend.device().clone(), backend.queue().clone());
            let engine = d3fields::Engine::with_backend(Box::new(backend));
            (Field::new(&engine, FieldParams::default()).expect("field"), Some(device))
        } else {
            (Field::new(&d3fields::Engine::cpu(), FieldParams::default()).expect("field"), None)
        };
        field.upload(&f).expect("upload");
        let software = field.engine().describe().contains("(Cpu,");
        let n = match (full, software) {
            (true, _) => 1_000_000,
            (false, true) => 10_000,
            (false, false) => 100_000,
        };
        let pts = points(n);
        let name = if gpu { "gpu" } else { "cpu" };
        let mut rng = Rng::new(5);
        let refs16: Vec<f32> = (0..16 * 1024).map(|_| rng.range(-1.0, 1.0)).collect();
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(BenchmarkId::new(name, format!("query_then_cosine_K3_N{n}")), |b| {
            b.iter(|| {
                let out = field.query(&pts, FEATURES).expect("query");
                let feats = out.features.expect("features");
                let refs =
                    d3fields::internals::kernel::References::new(refs16[..3 * 1024].to_vec(), 1024).expect("refs");
                let mut sim = vec![0.0f32; n * 3];
                // On every core, as numpy's matrix product would run it.
                use rayon::prelude::*;
                feats.par_chunks_exact(1024).zip(sim.par_chunks_exact_mut(3)).for_each(|(row, o)| refs.cosines(row, o));
                sim
            })
        });
        for k in [3usize, 16] {
            group.bench_function(BenchmarkId::new(name, format!("similarity_K{k}_N{n}")), |b| {
                b.iter(|| field.similarity(&pts, &refs16[..k * 1024]).expect("similarity"))
            });
        }
        if let Some((device, _queue)) = &device {
            let mut out = FieldOutput::default();
            group.bench_function(BenchmarkId::new(name, format!("host_query_N{n}")), |b| {
                b.iter(|| field.query_into(&pts, FEATURES, &mut out).expect("query"))
            });
            group.bench_function(BenchmarkId::new(name, format!("host_query_f16_N{n}")), |b| {
                b.iter(|| field.query_features_f16(&pts).expect("float16 query"))
            });
            use d3fields::wgpu::{self, util::DeviceExt, BufferUsages as U};
            let padded: Vec<[f32; 4]> = pts.iter().map(|p| [p.x, p.y, p.z, 0.0]).collect();
            let points_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("bench points"),
                contents: bytemuck::cast_slice(&padded),
                usage: U::COPY_SRC,
            });
            let stride = field.device_layout().expect("layout").features.expect("descriptors");
            let features = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("bench features"),
                size: n as u64 * stride,
                usage: U::STORAGE | U::COPY_DST,
                mapped_at_creation: false,
            });
            let query = d3fields::gpu::DeviceQuery {
                features: Some(d3fields::gpu::DeviceSlice::new(&features)),
                ..d3fields::gpu::DeviceQuery::new(&points_buf, n)
            };
            group.bench_function(BenchmarkId::new(name, format!("resident_query_N{n}")), |b| {
                b.iter(|| {
                    let index = field.query_on_device(&query).expect("resident query");
                    device.poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None }).expect("poll");
                })
            });
        }
    }
    group.finish();
}

/// Uploading a frame with its descriptors projected 1024 → 64 on the backend (4 views, 64 × 36
/// maps; the PCA is fitted once, outside the loop): on the GPU the `project_maps` kernel.
fn bench_projection(c: &mut Criterion) {
    let mut group = c.benchmark_group("project");
    group.sample_size(10).measurement_time(Duration::from_secs(4)).warm_up_time(Duration::from_secs(1));
    let f = frame((64, 36), 1024);
    let pca = Projection::pca(&f, 64).expect("pca");
    for gpu in [false, true] {
        if gpu && !gpu_enabled() {
            continue;
        }
        let Some(mut field) = field(gpu, false) else { continue };
        let name = if gpu { "gpu" } else { "cpu" };
        group.bench_function(BenchmarkId::new(name, "upload_1024_to_64"), |b| {
            b.iter(|| field.upload_projected(&f, Some(&pca)).expect("upload"))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_fusion, bench_similarity, bench_projection);
criterion_main!(benches);
