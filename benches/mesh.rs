//! From a loaded frame to a coloured mesh on the bundled scene, stage by stage: the distance
//! grid (CPU backend and GPU backend on whatever adapter exists), marching cubes, and the vertex
//! colour query; and the whole extraction, dense against near-depth cells only (with the cell
//! selection alone). `cargo bench --bench mesh`; `D3F_BENCH_GPU=0` skips the GPU.
#![expect(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3fields::depth_reach;
use d3fields::gpu::GpuBackend;
use d3fields::internals::Backend;
use d3fields::mesh::{self, ColorMode, Surface};
use d3fields::scene::Scene;
use d3fields::AdapterPreference;
use d3fields::{Field, FieldParams, Outputs, VoxelGrid};

fn bench_mesh(c: &mut Criterion) {
    let scene = Scene::open(concat!(env!("CARGO_MANIFEST_DIR"), "/data/tabletop")).expect("bundled scene");
    let frame = scene.frame(0).expect("frame 0");
    let w = scene.config().workspace.expect("workspace");
    let mut group = c.benchmark_group("mesh");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    for step in [0.004f32, 0.002] {
        let grid = VoxelGrid::new(w.min, w.max, step).expect("grid");
        let label = format!("{}mm", step * 1000.0);
        let mut fields = vec![("cpu", Field::new(&d3fields::Engine::cpu(), FieldParams::default()).expect("cpu"))];
        if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
            if let Ok(gpu) = GpuBackend::new(AdapterPreference::Any) {
                let b: Box<dyn Backend> = Box::new(gpu);
                fields.push((
                    "gpu",
                    Field::new(&d3fields::Engine::with_backend(b), FieldParams::default()).expect("gpu"),
                ));
            }
        }
        for (name, field) in &mut fields {
            field.upload(&frame).expect("upload");
            group.bench_function(BenchmarkId::new(format!("grid_{name}"), &label), |b| {
                b.iter(|| field.query_grid(&grid, Outputs::GEOMETRY, |_, _| {}).expect("grid"))
            });
            group.bench_function(BenchmarkId::new(format!("extract_near_depth_{name}"), &label), |b| {
                b.iter(|| mesh::extract_near_depth(field, &frame, &grid, Surface::Observed, |_, _| {}).expect("mesh"))
            });
        }
        let reach = depth_reach(&frame, FieldParams::default().mu) + 3f32.sqrt() * step;
        group.bench_function(BenchmarkId::new("select_near_cells", &label), |b| {
            b.iter(|| grid.cells_near_depth(&frame, reach, 2))
        });
        group.bench_function(BenchmarkId::new("extract_dense_cpu", &label), |b| {
            b.iter(|| mesh::extract(&fields[0].1, &grid, Surface::Observed, |_, _| {}).expect("mesh"))
        });
        let (_, cpu) = &mut fields[0];
        let g = cpu.query_grid(&grid, Outputs::GEOMETRY, |_, _| {}).expect("grid");
        group.bench_function(BenchmarkId::new("marching_cubes", &label), |b| {
            b.iter(|| mesh::from_grid(&grid, &g, mesh::Unseen::Skip))
        });
        let m = mesh::from_grid(&grid, &g, mesh::Unseen::Skip).expect("mesh");
        group.bench_function(BenchmarkId::new("colors_rgb_cpu", &label), |b| {
            b.iter(|| mesh::vertex_colors(cpu, &m.positions, ColorMode::Rgb, None).expect("colours"))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_mesh);
criterion_main!(benches);
