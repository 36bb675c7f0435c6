//! GenDP's per-frame semantic points (`semantic::semantic_points`) on the bundled scene's frame
//! 0 at GenDP's sizes (4 views of 640 × 360, 4000 points from ~46 000 observed 5 mm voxels, 3
//! reference descriptors of 128 channels): the whole frame (fuse + cloud + FPS + query +
//! similarity) and the observed cloud alone, on the CPU backend and the GPU backend on whatever
//! adapter exists. `D3F_BENCH_GPU=0` skips the GPU. The dataset job's per-frame cost is compared
//! with this by `benches/python/batch_throughput.py`.
#![expect(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3fields::scene::Scene;
use d3fields::semantic::{observed_cloud, semantic_points, SampleSettings, SemanticOutputs, SemanticSettings};
use d3fields::{BackendChoice, Engine, Field};

fn bench_semantic(c: &mut Criterion) {
    let scene = Scene::open(concat!(env!("CARGO_MANIFEST_DIR"), "/data/tabletop")).expect("bundled scene");
    let frame = scene.frame(0).expect("frame 0");
    let channels = frame.feature_channels().expect("descriptors");
    let references: Vec<f32> = (0..3 * channels).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
    let settings = SemanticSettings {
        sample: SampleSettings::new(scene.workspace()),
        outputs: SemanticOutputs { dist: true, similarity: true, instance: false, color: false },
        references,
    };
    let mut engines = vec![("cpu", Engine::cpu())];
    if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
        if let Ok(gpu) = Engine::new(BackendChoice::Gpu) {
            engines.push(("gpu", gpu));
        }
    }
    let mut group = c.benchmark_group("semantic");
    group.sample_size(10).measurement_time(Duration::from_secs(8)).warm_up_time(Duration::from_secs(1));
    group.bench_function("observed_cloud", |b| {
        b.iter(|| observed_cloud(&frame, &settings.sample.workspace, settings.sample.voxel))
    });
    for (name, engine) in &engines {
        group.bench_function(BenchmarkId::new(*name, "frame_4000"), |b| {
            b.iter(|| {
                let field = Field::fuse(engine, &frame, scene.field_params()).expect("fuse");
                semantic_points(&field, &frame, &settings).expect("points")
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_semantic);
criterion_main!(benches);
