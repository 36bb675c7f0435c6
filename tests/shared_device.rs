//! An engine on the caller's wgpu device (`Engine::from_wgpu`): opened with exactly the limits
//! the engine says it needs (`gpu::required_limits`), every kernel runs and agrees with the CPU
//! backend; a device opened with less is refused with an error listing what is missing; the
//! caller keeps using its device and queue beside the engine.

mod common;

use d3fields::gpu::{adapter, required_limits};
use d3fields::AdapterPreference;
use d3fields::Engine;
use d3fields::{Field, FieldParams, Outputs};
use glam::Vec3;

/// Attribute values fused from ≤ 16 float32 taps on two backends (`tests/parity_fuse.rs`).
const ABS: f32 = 2e-5;
const REL: f32 = 1e-4;

/// A device request's outcome.
type Opened = Result<(wgpu::Device, wgpu::Queue), wgpu::RequestDeviceError>;

/// The adapter and a device opened on it with `limits`, as a caller would open its own.
fn open(limits: wgpu::Limits) -> Option<(wgpu::Adapter, Opened)> {
    let instance = adapter::instance();
    let a = match adapter::choose(&instance, AdapterPreference::from_env().expect("D3F_ADAPTER")) {
        Ok(a) => a,
        Err(e) if std::env::var("D3F_REQUIRE_GPU").as_deref() == Ok("1") => panic!("no adapter: {e}"),
        Err(_) => return None,
    };
    let d = pollster::block_on(a.request_device(&wgpu::DeviceDescriptor {
        label: Some("the caller's device"),
        required_limits: limits,
        ..Default::default()
    }));
    Some((a, d))
}

#[test]
fn every_kernel_runs_on_a_callers_device_opened_with_the_required_limits() {
    let Some((adapter, device)) = open(required_limits()) else { return };
    let (device, queue) = device.expect("the adapter offers the required limits");
    // The caller's own buffer, written before and read after the engine's work on the same queue.
    let mine = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("caller"),
        size: 16,
        usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        mapped_at_creation: false,
    });
    queue.write_buffer(&mine, 0, &[7u8; 16]);
    let engine = Engine::from_wgpu(&adapter, device.clone(), queue.clone()).unwrap();
    assert!(engine.is_gpu());
    let mut rng = common::Rng::new(common::seed("shared_device"));
    let spec =
        common::SceneSpec { views: 4, width: 64, height: 48, features: Some((16, 12, 65)), masks: true, color: true };
    let frame = common::random_frame(&mut rng, spec);
    let points = common::random_points(&mut rng, &frame, 3000);
    let gpu = Field::fuse(&engine, &frame, FieldParams::default()).unwrap();
    let cpu = Field::fuse(&Engine::cpu(), &frame, FieldParams::default()).unwrap();
    let (g, c) = (gpu.query(&points, Outputs::ALL).unwrap(), cpu.query(&points, Outputs::ALL).unwrap());
    let ambiguous = |i: usize| g.valid.as_ref().unwrap()[i] != c.valid.as_ref().unwrap()[i];
    let mut compared = 0;
    for (i, (a, b)) in g.features.unwrap().chunks_exact(65).zip(c.features.unwrap().chunks_exact(65)).enumerate() {
        if ambiguous(i) {
            continue;
        }
        compared += 1;
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= ABS + REL * y.abs(), "point {i}: {x} vs {y}");
        }
    }
    assert!(compared > 2900);
    // Every pipeline (tracking's and planning's included) is built when the backend is, so a
    // limit some kernel needs would have failed above; similarity, farthest point sampling and
    // learned rollouts run here too.
    let refs: Vec<f32> = (0..3 * 65).map(|i| (i as f32 * 0.37).sin()).collect();
    let (gs, cs) = (gpu.similarity(&points, &refs).unwrap(), cpu.similarity(&points, &refs).unwrap());
    assert!(gs.iter().zip(&cs).filter(|(a, b)| (*a - *b).abs() > 5e-4).count() < 30);
    let cloud: Vec<Vec3> = points[..500].to_vec();
    assert_eq!(
        engine.farthest_point_sampling(&cloud, 20, 0).unwrap(),
        Engine::cpu().farthest_point_sampling(&cloud, 20, 0).unwrap()
    );
    let net = d3fields::plan::dynamics::LearnedPush::shipped().unwrap();
    let camera = frame.views()[0].camera;
    let pts: Vec<Vec3> = cloud[..20].to_vec();
    let targets = vec![glam::Vec2::new(30.0, 20.0); 20];
    let cost = d3fields::plan::TaskCost {
        points: &pts,
        targets: &targets,
        weights: &[1.0; 20],
        camera: &camera,
        pivot: d3fields::plan::centroid(&pts),
    };
    let problem = d3fields::plan::RolloutProblem {
        cost,
        model: d3fields::plan::dynamics::RolloutModel::Learned { max_length: 0.2, disagreement: 1.0, on_rule: None },
        horizon: 2,
        net: Some(&net.net),
    };
    let actions: Vec<f32> = (0..64 * 2 * 4).map(|i| (i as f32 * 0.61).sin() * 0.1).collect();
    let (g, _) = engine.rollout(&problem, &actions).unwrap();
    let (c, _) = Engine::cpu().rollout(&problem, &actions).unwrap();
    // As in tests/planning.rs' learned parity; a sample that swings a keypoint across the
    // camera's plane is ill-conditioned on both sides, so a few may differ more.
    let off = g.iter().zip(&c).filter(|(a, b)| (*a - *b).abs() > 0.05 + 2e-3 * b.abs()).count();
    assert!(off <= 3, "{off} of 64 learned rollout costs differ");
    let objects = engine.device_objects().unwrap().unwrap();
    assert!(objects.buffers > 0 && objects.pipelines > 0);
    drop(gpu);
    drop(engine);
    // The caller's device and queue still work, and its earlier write landed.
    let slice = mine.slice(..);
    slice.map_async(wgpu::MapMode::Read, |r| r.unwrap());
    device.poll(wgpu::PollType::wait_indefinitely()).unwrap();
    assert_eq!(&slice.get_mapped_range().unwrap()[..], &[7u8; 16]);
}

#[test]
fn a_device_with_too_small_limits_is_refused_naming_them() {
    let low = wgpu::Limits {
        max_storage_buffers_per_shader_stage: 4,
        max_compute_workgroup_storage_size: 4096,
        ..required_limits()
    };
    let Some((adapter, device)) = open(low) else { return };
    let (device, queue) = device.unwrap();
    let e = Engine::from_wgpu(&adapter, device, queue).unwrap_err().to_string();
    assert!(e.contains("max_storage_buffers_per_shader_stage needs 11, the device has 4"), "{e}");
    assert!(e.contains("max_compute_workgroup_storage_size"), "{e}");
}
