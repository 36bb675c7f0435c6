//! DINOv2 on the engine (`kernel::vit`): the forward pass of 4 views on the CPU backend and on
//! the GPU backend (whatever adapter exists; float32 and float16 matrices), and a whole frame from colour images to a fused
//! 10⁵-point descriptor query three ways: the maps computed on the device and handed to fusion
//! there (`frame_query_1e5/gpu`), computed on the device but read back and uploaded as recorded
//! maps are (`gpu_host_copy`: the copy the device path saves), and computed on the host by the
//! CPU backend (`cpu`).
//!
//! Sizes: by default ViT-S/14's width with 2 blocks on 4 views of 160 × 120 (a 224 × 168 model
//! input: the software adapter runs these ~30× slower than the CPU); with `D3F_BENCH_FULL=1` (the
//! device check) full ViT-S/14 and ViT-L/14 on 4 views of 320 × 240 (336 × 448) and ViT-L/14 on 4
//! views of 640 × 480 (672 × 896). Random weights: the time does not depend on them.
//! `D3F_BENCH_GPU=0` skips the GPU.
#![expect(missing_docs, reason = "criterion's macros generate undocumented functions")]

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d3fields::dinov2::{ChannelOrder, Dinov2};
use d3fields::rng::Rng;
use d3fields::synthetic::{random_frame, random_points, SceneSpec};
use d3fields::{BackendChoice, Engine, Field, FieldParams, Outputs, VitPrecision};

/// (label, model, image width, height).
fn cases() -> Vec<(String, Dinov2, usize, usize)> {
    let model = |name: &str, depth: Option<usize>| {
        let mut config = Dinov2::released(name).expect("a released model");
        config.depth = depth.unwrap_or(config.depth);
        Dinov2::random(config, 1)
    };
    if std::env::var("D3F_BENCH_FULL").as_deref() == Ok("1") {
        vec![
            ("vits14_448x336".into(), model("vits14", None), 320, 240),
            ("vitl14_448x336".into(), model("vitl14", None), 320, 240),
            ("vitl14_896x672".into(), model("vitl14", None), 640, 480),
        ]
    } else {
        vec![("vits14_d2_224x168".into(), model("vits14", Some(2)), 160, 120)]
    }
}

fn bench_dinov2(c: &mut Criterion) {
    let mut engines = vec![("cpu", Engine::cpu())];
    if std::env::var("D3F_BENCH_GPU").as_deref() != Ok("0") {
        if let Ok(gpu) = Engine::new(BackendChoice::Gpu) {
            eprintln!("gpu: {}", gpu.describe());
            engines.push(("gpu", gpu));
        }
    }
    let mut rng = Rng::new(26);
    for (label, model, w, h) in cases() {
        let spec = SceneSpec { views: 4, width: w as u32, height: h as u32, features: None, masks: false, color: true };
        let frame = random_frame(&mut rng, spec);
        let points = random_points(&mut rng, &frame, 100_000);
        let images: Vec<Vec<u8>> = (0..4).map(|_| (0..w * h * 3).map(|_| rng.below(256) as u8).collect()).collect();
        let refs: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
        let c_out = model.config().width;
        let map_bytes = 4 * (w / 10) * (h / 10) * c_out * 4;
        eprintln!(
            "{label}: 4 views' maps are {:.1} MB (down and up again: {:.1} MB the device path saves)",
            map_bytes as f64 / 1e6,
            2.0 * map_bytes as f64 / 1e6
        );
        let mut group = c.benchmark_group(format!("dinov2/{label}"));
        // At full size (the device check: 17 rows in its 120 s phase) ten samples of each
        // row and little more; ViT-L/14 at 672 × 896 alone is about half a second a pass on a
        // hardware GPU (docs/performance.md).
        let full = std::env::var("D3F_BENCH_FULL").as_deref() == Ok("1");
        let (measure, warm) = if full { (2_000, 300) } else { (10_000, 1_000) };
        group
            .sample_size(10)
            .measurement_time(Duration::from_millis(measure))
            .warm_up_time(Duration::from_millis(warm));
        for (name, engine) in &engines {
            // The device check's full sizes: ViT-L/14 on the host is `examples/dinov2_profile`'s
            // row there (11 s and 67 s a run on this machine: too long for ten samples).
            if !engine.is_gpu() && label.starts_with("vitl14") {
                continue;
            }
            let on = model.prepare(engine).expect("prepare");
            group.bench_function(BenchmarkId::new("forward", name), |b| {
                b.iter(|| on.features_batch(&refs, w, h, ChannelOrder::Rgb).expect("forward"))
            });
            if engine.is_gpu() {
                // Float16 matrices (half the weights' memory and traffic).
                let half = model.prepare_with(engine, VitPrecision::F16Weights).expect("prepare");
                group.bench_function(BenchmarkId::new("forward", "gpu_f16_weights"), |b| {
                    b.iter(|| half.features_batch(&refs, w, h, ChannelOrder::Rgb).expect("forward"))
                });
                // Float16 activations too (about half the activations' memory and traffic).
                let f16 = model.prepare_with(engine, VitPrecision::F16).expect("prepare");
                group.bench_function(BenchmarkId::new("forward", "gpu_f16"), |b| {
                    b.iter(|| f16.features_batch(&refs, w, h, ChannelOrder::Rgb).expect("forward"))
                });
            }
            let mut field = Field::new(engine, FieldParams::default()).expect("field");
            // The maps computed on the engine and fused there (on a GPU, never on the host).
            group.bench_function(BenchmarkId::new("frame_query_1e5", name), |b| {
                b.iter(|| {
                    on.upload(&mut field, &frame, ChannelOrder::Rgb, None).expect("upload");
                    field.query(&points, Outputs::FEATURES).expect("query")
                })
            });
            if engine.is_gpu() {
                // The same maps read back and uploaded again as recorded maps are.
                let pixels: Vec<Vec<u8>> = frame
                    .views()
                    .iter()
                    .map(|v| {
                        v.color.as_ref().expect("colour").data.iter().map(|&c| (c * 255.0).round() as u8).collect()
                    })
                    .collect();
                let px: Vec<&[u8]> = pixels.iter().map(Vec::as_slice).collect();
                group.bench_function(BenchmarkId::new("frame_query_1e5", "gpu_host_copy"), |b| {
                    b.iter(|| {
                        let (maps, _) = on.features_batch(&px, w, h, ChannelOrder::Rgb).expect("maps");
                        let views = frame
                            .views()
                            .iter()
                            .zip(maps)
                            .map(|(v, m)| {
                                let mut v = v.clone();
                                v.features = Some(m);
                                v
                            })
                            .collect();
                        field.upload(&d3fields::Frame::new(views).expect("frame")).expect("upload");
                        field.query(&points, Outputs::FEATURES).expect("query")
                    })
                });
            }
        }
        group.finish();
    }
}

criterion_group!(benches, bench_dinov2);
criterion_main!(benches);
