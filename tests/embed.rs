//! Device-resident queries (`Field::query_on_device`): `examples/embed.rs`'s caller kernel over
//! the field's outputs in the caller's buffers equals the host path; the outputs themselves equal
//! the host path's bit for bit over many chunks, at offsets, with the padded layout; the
//! ordering contract (a later submission may overwrite the points); typed errors for buffers that
//! do not suit and for the CPU backend.

mod common;

#[path = "../examples/embed.rs"]
mod embed;

use d3fields::gpu::{DeviceQuery, DeviceSlice};
use d3fields::wgpu::{self, util::DeviceExt};
use d3fields::Engine;
use d3fields::{Field, FieldParams, Outputs};
use d3fields::{FieldError, GpuError};
use glam::Vec3;

/// The caller kernel's cosine and the host's, both float32 sums over ≤ 65 channels in the same
/// order; the device may fuse multiply-adds, a few ulps of the sums.
const SEMANTIC_TOL: f32 = 1e-5;

fn scene(rng: &mut common::Rng, channels: usize) -> d3fields::Frame {
    let spec = common::SceneSpec {
        views: 4,
        width: 64,
        height: 48,
        features: Some((16, 12, channels)),
        masks: true,
        color: true,
    };
    common::random_frame(rng, spec)
}

#[test]
fn a_callers_kernel_over_device_resident_outputs_equals_the_host_path() {
    if common::gpu_backend().is_none() {
        return;
    }
    let mut rng = common::Rng::new(common::seed("embed"));
    // An odd width (a pad column per row), points over many chunks (700 per chunk).
    let frame = scene(&mut rng, 65);
    let points = common::random_points(&mut rng, &frame, 5000);
    let reference: Vec<f32> = (0..65).map(|_| rng.range(-1.0, 1.0)).collect();
    let r = embed::run(&frame, &points, &reference, Some(700)).expect("the device path runs");
    assert!(r.outputs_identical, "device-resident outputs differ from the host path's");
    assert!(r.near > 100, "too few points near a surface ({}) for the check to mean much", r.near);
    let mut nonzero = 0;
    for (i, (a, b)) in r.semantic.iter().zip(&r.semantic_host).enumerate() {
        assert!((a - b).abs() <= SEMANTIC_TOL, "point {i}: caller kernel {a} vs host {b}");
        nonzero += (*b != 0.0) as usize;
    }
    assert!(nonzero > 100);
}

/// A GPU engine with its device and queue (`None`: no adapter, the test skips).
fn engine() -> Option<(Engine, wgpu::Device, wgpu::Queue)> {
    let mut backend = common::gpu_backend()?;
    backend.set_options(d3fields::gpu::GpuOptions { max_chunk_points: Some(333), ..Default::default() });
    let (device, queue) = (backend.device().clone(), backend.queue().clone());
    Some((Engine::with_backend(Box::new(backend)), device, queue))
}

fn read(device: &wgpu::Device, queue: &wgpu::Queue, src: &wgpu::Buffer) -> Vec<u8> {
    let staging = device.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: src.size(),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut encoder = device.create_command_encoder(&Default::default());
    encoder.copy_buffer_to_buffer(src, 0, &staging, 0, Some(src.size()));
    let index = queue.submit([encoder.finish()]);
    staging.map_async(wgpu::MapMode::Read, .., |r| r.expect("map"));
    device.poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None }).expect("poll");
    staging.get_mapped_range(..).expect("mapped").to_vec()
}

fn padded(points: &[Vec3]) -> Vec<[f32; 4]> {
    points.iter().map(|p| [p.x, p.y, p.z, 0.0]).collect()
}

#[test]
fn later_submissions_may_overwrite_the_points_and_outputs_land_at_their_offsets() {
    let Some((engine, device, queue)) = engine() else { return };
    let mut rng = common::Rng::new(common::seed("embed ordering"));
    let frame = scene(&mut rng, 8);
    let field = Field::fuse(&engine, &frame, FieldParams::default()).unwrap();
    let layout = field.device_layout().unwrap();
    let m = field.info().unwrap().instance_channels.unwrap() as u64;
    assert_eq!((layout.features, layout.instance, layout.color), (Some(32), Some(m.div_ceil(2) * 8), Some(16)));
    let a = common::random_points(&mut rng, &frame, 1000);
    let b = common::random_points(&mut rng, &frame, 1000);
    use wgpu::BufferUsages as U;
    let points = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: None,
        contents: bytemuck::cast_slice(&padded(&a)),
        usage: U::COPY_SRC | U::COPY_DST,
    });
    // Two result sets in one buffer each: the first query at offset 0 (after a 64-byte header
    // that must stay untouched), the second after it.
    let header = 64u64;
    let n = a.len() as u64;
    let make = |per: u64| {
        let buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: header + 2 * n * per,
            usage: U::COPY_DST | U::COPY_SRC,
            mapped_at_creation: false,
        });
        queue.write_buffer(&buf, 0, &[0xABu8; 64]);
        buf
    };
    let (dist, color) = (make(4), make(16));
    let at = |buf, k: u64, per: u64| DeviceSlice { buffer: buf, offset: header + k * n * per };
    let q = |k| DeviceQuery {
        dist: Some(at(&dist, k, 4)),
        color: Some(at(&color, k, 16)),
        ..DeviceQuery::new(&points, a.len())
    };
    field.query_on_device(&q(0)).unwrap();
    // Overwriting the points right after the call is allowed: the write lands after the query.
    queue.write_buffer(&points, 0, bytemuck::cast_slice(&padded(&b)));
    field.query_on_device(&q(1)).unwrap();
    let (dist_bytes, color_bytes) = (read(&device, &queue, &dist), read(&device, &queue, &color));
    assert!(dist_bytes[..64].iter().chain(&color_bytes[..64]).all(|&x| x == 0xAB), "the header was overwritten");
    let dist_dev: &[f32] = bytemuck::cast_slice(&dist_bytes[64..]);
    let color_dev: &[f32] = bytemuck::cast_slice(&color_bytes[64..]);
    let want = Outputs { dist: true, color: true, ..Default::default() };
    for (k, pts) in [&a, &b].into_iter().enumerate() {
        let host = field.query(pts, want).unwrap();
        let range = k * pts.len()..(k + 1) * pts.len();
        assert_eq!(&dist_dev[range.clone()], host.dist.as_deref().unwrap(), "query {k}: distances");
        let colors: Vec<f32> = color_dev[range.start * 4..range.end * 4]
            .chunks_exact(4)
            .flat_map(|c| {
                assert_eq!(c[3], 0.0, "the colour pad column");
                c[..3].to_vec()
            })
            .collect();
        assert_eq!(colors, host.color.unwrap(), "query {k}: colours");
    }
    // No points: nothing to do, still a submission index.
    field.query_on_device(&DeviceQuery::new(&points, 0)).unwrap();
    // Non-finite points are not checked on this path: they must not disturb the others (the
    // kernels' reads stay in bounds) and get a written flag (unseen on lavapipe; WGSL lets a
    // device assume no NaN, so only 0 or 1 is promised).
    let mut odd = padded(&a[..8]);
    odd[1] = [f32::NAN, 0.0, 0.0, 0.0];
    odd[4] = [f32::INFINITY, f32::NEG_INFINITY, 1.0, 0.0];
    queue.write_buffer(&points, 0, bytemuck::cast_slice(&odd));
    let valid = device.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: 32,
        usage: U::COPY_DST | U::COPY_SRC,
        mapped_at_creation: false,
    });
    let q = DeviceQuery {
        valid: Some(DeviceSlice::new(&valid)),
        dist: Some(at(&dist, 0, 4)),
        ..DeviceQuery::new(&points, 8)
    };
    field.query_on_device(&q).unwrap();
    let flags: Vec<u32> = bytemuck::pod_collect_to_vec(&read(&device, &queue, &valid));
    let host = field.query(&a[..8], Outputs::GEOMETRY).unwrap();
    for i in [0, 2, 3, 5, 6, 7] {
        assert_eq!(flags[i] == 1, host.valid.as_ref().unwrap()[i], "point {i}");
    }
    assert!(flags[1] <= 1 && flags[4] <= 1, "non-finite points' flags {} and {}", flags[1], flags[4]);
}

#[test]
fn buffers_that_do_not_suit_and_the_cpu_backend_are_typed_errors() {
    let mut rng = common::Rng::new(common::seed("embed errors"));
    let frame = scene(&mut rng, 8);
    let Some((engine, device, _queue)) = engine() else { return };
    let field = Field::fuse(&engine, &frame, FieldParams::default()).unwrap();
    use wgpu::BufferUsages as U;
    let buf = |size, usage| {
        device.create_buffer(&wgpu::BufferDescriptor { label: None, size, usage, mapped_at_creation: false })
    };
    let points = buf(1600, U::COPY_SRC);
    let caller = |e: FieldError| match e {
        FieldError::Gpu(GpuError::CallerBuffer { what, message }) => format!("{what}: {message}"),
        other => panic!("expected a caller-buffer error, got {other}"),
    };
    // Points without COPY_SRC.
    let no_src = buf(1600, U::STORAGE);
    let e = caller(field.query_on_device(&DeviceQuery::new(&no_src, 100)).unwrap_err());
    assert!(e.starts_with("points: needs"), "{e}");
    // More points than the buffer holds.
    let e = caller(field.query_on_device(&DeviceQuery::new(&points, 101)).unwrap_err());
    assert!(e.contains("do not fit"), "{e}");
    // An output without COPY_DST, one too small, one at a misaligned offset.
    let out = buf(400, U::COPY_SRC);
    let q = DeviceQuery { dist: Some(DeviceSlice::new(&out)), ..DeviceQuery::new(&points, 100) };
    assert!(caller(field.query_on_device(&q).unwrap_err()).starts_with("dist: needs"));
    let small = buf(396, U::COPY_DST);
    let q = DeviceQuery { valid: Some(DeviceSlice::new(&small)), ..DeviceQuery::new(&points, 100) };
    assert!(caller(field.query_on_device(&q).unwrap_err()).contains("do not fit"));
    let big = buf(4096, U::COPY_DST);
    let q = DeviceQuery { dist: Some(DeviceSlice { buffer: &big, offset: 2 }), ..DeviceQuery::new(&points, 100) };
    assert!(caller(field.query_on_device(&q).unwrap_err()).contains("multiple of 4"));
    // An output the frame does not have.
    let plain = common::random_frame(
        &mut rng,
        common::SceneSpec { views: 2, width: 32, height: 24, features: None, masks: false, color: false },
    );
    let bare = Field::fuse(&engine, &plain, FieldParams::default()).unwrap();
    let q = DeviceQuery { features: Some(DeviceSlice::new(&big)), ..DeviceQuery::new(&points, 10) };
    assert!(caller(bare.query_on_device(&q).unwrap_err()).contains("no features"));
    // The CPU backend has no device.
    let cpu = Field::fuse(&Engine::cpu(), &frame, FieldParams::default()).unwrap();
    match cpu.query_on_device(&DeviceQuery::new(&points, 10)) {
        Err(FieldError::Gpu(GpuError::Unsupported { .. })) => {}
        other => panic!("expected Unsupported on the CPU backend, got {other:?}"),
    }
    // The field still works after every refusal.
    assert!(field.query(&[Vec3::ZERO], Outputs::ALL).is_ok());
}
