//! A lost GPU device (wgpu's `Device::destroy`, what a driver reset or a removed GPU does) gives
//! a typed error from every later call, never a panic; the engine says it is unusable and a new
//! one works.

mod common;

use d3fields::Engine;
use d3fields::GpuError;
use d3fields::{Field, FieldError, FieldParams, Outputs};

fn is_lost<T: std::fmt::Debug>(r: Result<T, FieldError>, what: &str) {
    match r {
        Err(FieldError::Gpu(GpuError::DeviceLost { .. })) => {}
        other => panic!("{what} after the device was destroyed: {other:?}"),
    }
}

#[test]
fn a_destroyed_device_gives_typed_errors_and_a_new_engine_works() {
    let Some(gpu) = common::gpu_backend() else { return };
    let mut rng = common::Rng::new(common::seed("device_faults"));
    let spec =
        common::SceneSpec { views: 3, width: 64, height: 48, features: Some((16, 12, 33)), masks: true, color: true };
    let frame = common::random_frame(&mut rng, spec);
    let points = common::random_points(&mut rng, &frame, 500);
    let engine = Engine::with_backend(Box::new(gpu));
    let mut field = Field::fuse(&engine, &frame, FieldParams::default()).unwrap();
    let before = field.query(&points, Outputs::ALL).unwrap();
    engine.health().unwrap();
    engine.destroy_device().unwrap();
    is_lost(engine.health(), "health");
    is_lost(field.query(&points, Outputs::ALL), "a query");
    let message = field.query(&points, Outputs::ALL).unwrap_err().to_string();
    assert!(message.contains("lost") && message.contains("create a new one"), "{message}");
    // A failed upload leaves the field without a frame, as any failed upload does.
    is_lost(field.upload(&frame), "an upload");
    is_lost(Field::fuse(&engine, &frame, FieldParams::default()), "a new field");
    // Dropping the broken engine and its field is fine; a new engine gives the same results.
    drop(field);
    drop(engine);
    let fresh = Engine::with_backend(Box::new(common::gpu_backend().expect("a second backend")));
    let after = Field::fuse(&fresh, &frame, FieldParams::default()).unwrap().query(&points, Outputs::ALL).unwrap();
    assert_eq!(before.dist, after.dist);
    assert_eq!(before.features, after.features);
    // The CPU backend has no device to lose.
    let cpu = Engine::cpu();
    cpu.destroy_device().unwrap();
    cpu.health().unwrap();
}

/// Repeated uploads, queries, grids and rollouts leave the GPU device's live buffers and bind
/// groups where the first calls left them (pools reused, per-call objects freed): what a soak
/// run shows over thousands of calls, here over 30. The CPU backend has no device objects.
#[test]
fn device_objects_stay_flat_over_repeated_calls() {
    assert_eq!(Engine::cpu().device_objects().unwrap(), None);
    let Some(gpu) = common::gpu_backend() else { return };
    let mut rng = common::Rng::new(common::seed("device_objects"));
    let spec =
        common::SceneSpec { views: 3, width: 64, height: 48, features: Some((16, 12, 33)), masks: true, color: true };
    let frames: Vec<_> = (0..3).map(|_| common::random_frame(&mut rng, spec)).collect();
    let points = common::random_points(&mut rng, &frames[0], 500);
    let engine = Engine::with_backend(Box::new(gpu));
    let mut field = Field::new(&engine, FieldParams::default()).unwrap();
    let mut counts = Vec::new();
    for call in 0..30 {
        field.upload(&frames[call % 3]).unwrap();
        field.query(&points, Outputs::ALL).unwrap();
        let objects = engine.device_objects().unwrap().expect("a GPU backend counts its objects");
        counts.push((objects.buffers, objects.bind_groups));
    }
    assert!(counts[5].0 > 0, "{counts:?}");
    assert_eq!(counts[5], counts[29], "live (buffers, bind groups) grew from call 5 to call 29: {counts:?}");
}

/// A memory budget (`GpuOptions::memory_budget`) turns an upload that would take the engine's
/// device memory past it into `GpuError::OverBudget` from that call, the injected form of a
/// failed allocation: the engine stays usable, a frame that fits uploads and queries as before.
#[test]
fn an_upload_over_the_memory_budget_is_a_typed_error_and_the_engine_goes_on() {
    use d3fields::gpu::GpuOptions;
    let Some(probe) = common::gpu_backend() else { return };
    let mut rng = common::Rng::new(common::seed("memory_budget"));
    let small_spec =
        common::SceneSpec { views: 2, width: 64, height: 48, features: Some((16, 12, 16)), masks: false, color: false };
    let big_spec = common::SceneSpec {
        views: 4,
        width: 256,
        height: 192,
        features: Some((64, 48, 256)),
        masks: true,
        color: true,
    };
    let (small, big) = (common::random_frame(&mut rng, small_spec), common::random_frame(&mut rng, big_spec));
    let points = common::random_points(&mut rng, &small, 200);
    let engine = Engine::with_backend(Box::new(probe));
    let f = Field::fuse(&engine, &small, FieldParams::default()).unwrap();
    let want = f.query(&points, Outputs::ALL.available_in(f.info().unwrap())).unwrap();
    drop(f);
    let mut gpu = common::gpu_backend().unwrap();
    // 4 MiB: the small frame and its query's scratch fit, the big frame (12 MiB of maps) does not.
    gpu.set_options(GpuOptions { memory_budget: Some(4 << 20), ..GpuOptions::default() });
    let engine = Engine::with_backend(Box::new(gpu));
    let mut field = Field::fuse(&engine, &small, FieldParams::default()).unwrap();
    match field.upload(&big) {
        Err(FieldError::Gpu(GpuError::OverBudget { bytes, budget, .. })) => {
            assert!(bytes > budget / 2, "{bytes} of {budget}")
        }
        other => panic!("the big frame should be over budget: {other:?}"),
    }
    engine.health().unwrap();
    field.upload(&small).unwrap();
    let got = field.query(&points, Outputs::ALL.available_in(field.info().unwrap())).unwrap();
    assert_eq!(got.dist, want.dist);
    assert_eq!(got.features, want.features);
}

/// Query timings separate the device's kernel time (GPU timestamp queries, where the device has
/// them) from the wall-clock phases, for the feature, float16 and similarity queries alike; the
/// CPU backend has no kernel time.
#[test]
fn query_timings_report_kernel_time_where_the_device_has_timestamps() {
    let mut rng = common::Rng::new(common::seed("kernel_timings"));
    let spec =
        common::SceneSpec { views: 3, width: 64, height: 48, features: Some((16, 12, 40)), masks: false, color: false };
    let frame = common::random_frame(&mut rng, spec);
    let points = common::random_points(&mut rng, &frame, 5000);
    let cpu = Field::fuse(&Engine::cpu(), &frame, FieldParams::default()).unwrap();
    assert_eq!(cpu.query(&points, Outputs::FEATURES).unwrap().timings.kernel, None);
    let Some(gpu) = common::gpu_backend() else { return };
    let has = gpu.timestamps();
    let field = Field::fuse(&Engine::with_backend(Box::new(gpu)), &frame, FieldParams::default()).unwrap();
    let t = field.query(&points, Outputs::FEATURES).unwrap().timings;
    let (_, t16) = field.query_features_f16(&points).unwrap();
    let refs: Vec<f32> = (0..3 * 40).map(|i| (i as f32 * 0.37).sin()).collect();
    let (_, tsim) = field.similarity_timed(&points, &refs).unwrap();
    for t in [t, t16, tsim] {
        assert_eq!(t.kernel.is_some(), has, "{t:?}");
        if let Some(k) = t.kernel {
            assert!(k > std::time::Duration::ZERO && k < std::time::Duration::from_secs(60), "{t:?}");
        }
    }
}
