//! Embedding the engine in a caller's wgpu pipeline: the caller opens its own device, builds the
//! engine on it (`Engine::from_wgpu`), keeps its query points in its own buffer, has the field
//! write distance, validity and descriptors into its own buffers (`Field::query_on_device`, no
//! host round trip), and runs a WGSL kernel of its own over them on the same queue: a "semantic
//! channel" per point, the cosine of the fused descriptor with a reference descriptor where the
//! point is seen and within the truncation band (|dist| < mu), else 0, as policies built on D³Fields take as
//! input. The result is read back once and checked against the host path (`Field::query` and
//! the same formula on the CPU).
//!
//!     cargo run --release --example embed [SCENE] [POINTS]
//!
//! SCENE defaults to the bundled `data/tabletop` (frame 0), POINTS to 100 000 (a grid over the
//! scene's workspace). `tests/embed.rs` runs [`run`] on random frames.

use std::error::Error;

use d3fields::gpu::{adapter, required_limits};
use d3fields::gpu::{DeviceQuery, DeviceSlice};
use d3fields::wgpu::{self, util::DeviceExt};
use d3fields::AdapterPreference;
use d3fields::{Engine, Frame};
use d3fields::{Field, FieldParams, Outputs};
use glam::Vec3;

/// The caller's kernel: one thread per point over the field's outputs in their device layout.
const SEMANTIC_WGSL: &str = r#"
struct Params { n_points: u32, channels: u32, row_stride: u32, mu: f32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> dist: array<f32>;
@group(0) @binding(2) var<storage, read> valid: array<u32>;
@group(0) @binding(3) var<storage, read> features: array<f32>;
@group(0) @binding(4) var<storage, read> reference: array<f32>;
@group(0) @binding(5) var<storage, read_write> semantic: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if i >= params.n_points { return; }
    var s = 0.0;
    if valid[i] == 1u && abs(dist[i]) < params.mu {
        var dot = 0.0;
        var nf = 0.0;
        var nr = 0.0;
        let row = i * params.row_stride;
        for (var c = 0u; c < params.channels; c++) {
            let f = features[row + c];
            let r = reference[c];
            dot += f * r;
            nf += f * f;
            nr += r * r;
        }
        if nf > 0.0 && nr > 0.0 { s = dot / sqrt(nf * nr); }
    }
    semantic[i] = s;
}
"#;

/// The semantic channel computed on the host from host-path outputs (the kernel's formula).
pub(crate) fn semantic_host(dist: &[f32], valid: &[bool], features: &[f32], reference: &[f32], mu: f32) -> Vec<f32> {
    let c = reference.len();
    let nr: f32 = reference.iter().map(|r| r * r).sum();
    (0..dist.len())
        .map(|i| {
            if !valid[i] || dist[i].abs() >= mu {
                return 0.0;
            }
            let row = &features[i * c..(i + 1) * c];
            let dot: f32 = row.iter().zip(reference).map(|(f, r)| f * r).sum();
            let nf: f32 = row.iter().map(|f| f * f).sum();
            if nf > 0.0 && nr > 0.0 {
                dot / (nf * nr).sqrt()
            } else {
                0.0
            }
        })
        .collect()
}

/// What one run found.
#[derive(Debug)]
pub(crate) struct Report {
    /// The adapter.
    pub(crate) adapter: String,
    /// Points queried.
    pub(crate) points: usize,
    /// Points seen and within the truncation band (where the semantic channel is computed).
    pub(crate) near: usize,
    /// The caller kernel's output read back.
    pub(crate) semantic: Vec<f32>,
    /// The same from the host path.
    pub(crate) semantic_host: Vec<f32>,
    /// Whether the device-resident dist, valid and descriptors equal the host path's bit for
    /// bit (same kernels, same device).
    pub(crate) outputs_identical: bool,
    /// Query plus caller kernel, submitted back to back, waited for once (ms).
    pub(crate) device_ms: f64,
    /// The host-path query (ms).
    pub(crate) host_ms: f64,
}

/// Opens a device as a caller would (the engine's required limits), builds the engine on it,
/// and runs the device path and the host path on `frame` at `points` with a reference
/// descriptor `reference` (the frame's descriptor width). `max_chunk_points` caps the query's
/// chunks (to exercise many).
pub(crate) fn run(
    frame: &Frame,
    points: &[Vec3],
    reference: &[f32],
    max_chunk_points: Option<usize>,
) -> Result<Report, Box<dyn Error>> {
    let instance = adapter::instance();
    let gpu = adapter::choose(&instance, AdapterPreference::from_env()?)?;
    let (device, queue) = pollster::block_on(gpu.request_device(&wgpu::DeviceDescriptor {
        label: Some("the caller's device"),
        required_limits: required_limits(),
        ..Default::default()
    }))?;
    let mut backend = d3fields::gpu::GpuBackend::from_device(&gpu, device.clone(), queue.clone())?;
    backend.set_options(d3fields::gpu::GpuOptions { max_chunk_points, ..Default::default() });
    let engine = Engine::with_backend(Box::new(backend));
    let field = Field::fuse(&engine, frame, FieldParams::default())?;
    let layout = field.device_layout()?;
    let channels = field.info().and_then(|i| i.feature_channels).ok_or("the frame has no descriptors")?;
    if reference.len() != channels {
        return Err(format!("the reference has {} channels, the field {channels}", reference.len()).into());
    }
    let stride = layout.features.expect("descriptors") / 4;
    let n = points.len();

    // The caller's buffers.
    use wgpu::BufferUsages as U;
    let padded: Vec<[f32; 4]> = points.iter().map(|p| [p.x, p.y, p.z, 1.0]).collect();
    let init = |label, contents: &[u8], usage| {
        device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents, usage })
    };
    let points_buf = init("my points", bytemuck::cast_slice(&padded), U::STORAGE | U::COPY_SRC);
    let buffer = |label, bytes: u64, usage| {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4),
            usage,
            mapped_at_creation: false,
        })
    };
    let out = U::STORAGE | U::COPY_DST | U::COPY_SRC;
    let dist = buffer("my dist", n as u64 * layout.dist, out);
    let valid = buffer("my valid", n as u64 * layout.valid, out);
    let features = buffer("my features", n as u64 * layout.features.expect("descriptors"), out);
    let semantic = buffer("my semantic", n as u64 * 4, U::STORAGE | U::COPY_SRC);
    let reference_buf = init("my reference", bytemuck::cast_slice(reference), U::STORAGE);
    let mu = field.params().mu;
    let params: [u32; 4] = [n as u32, channels as u32, stride as u32, mu.to_bits()];
    let params_buf = init("my params", bytemuck::cast_slice(&params), U::UNIFORM);
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("semantic"),
        source: wgpu::ShaderSource::Wgsl(SEMANTIC_WGSL.into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some("semantic"),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("semantic"),
        layout: &pipeline.get_bind_group_layout(0),
        entries: [&params_buf, &dist, &valid, &features, &reference_buf, &semantic]
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() })
            .collect::<Vec<_>>()
            .as_slice(),
    });

    let t = std::time::Instant::now();
    let query = DeviceQuery {
        dist: Some(DeviceSlice::new(&dist)),
        valid: Some(DeviceSlice::new(&valid)),
        features: Some(DeviceSlice::new(&features)),
        ..DeviceQuery::new(&points_buf, n)
    };
    field.query_on_device(&query)?;
    // The caller's kernel, submitted after the query on the same queue: it sees the outputs.
    let mut encoder = device.create_command_encoder(&Default::default());
    {
        let mut pass = encoder.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind, &[]);
        pass.dispatch_workgroups((n as u32).div_ceil(64).max(1), 1, 1);
    }
    let read = |src: &wgpu::Buffer, encoder: &mut wgpu::CommandEncoder| {
        let staging = buffer("my staging", src.size(), U::MAP_READ | U::COPY_DST);
        encoder.copy_buffer_to_buffer(src, 0, &staging, 0, Some(src.size()));
        staging
    };
    let staged: Vec<wgpu::Buffer> = [&semantic, &dist, &valid, &features].map(|b| read(b, &mut encoder)).into();
    let index = queue.submit([encoder.finish()]);
    for s in &staged {
        s.map_async(wgpu::MapMode::Read, .., |r| r.expect("map"));
    }
    device.poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None })?;
    let device_ms = t.elapsed().as_secs_f64() * 1e3;
    let floats = |b: &wgpu::Buffer| b.get_mapped_range(..).map(|v| bytemuck::cast_slice::<u8, f32>(&v).to_vec());
    let (semantic_dev, dist_dev, features_dev) = (floats(&staged[0])?, floats(&staged[1])?, floats(&staged[3])?);
    let valid_dev: Vec<u32> = staged[2].get_mapped_range(..).map(|v| bytemuck::cast_slice(&v).to_vec())?;

    let t = std::time::Instant::now();
    let host = field.query(points, Outputs { dist: true, valid: true, features: true, ..Default::default() })?;
    let host_ms = t.elapsed().as_secs_f64() * 1e3;
    let (hd, hv, hf) = (host.dist.unwrap(), host.valid.unwrap(), host.features.unwrap());
    let rows_equal = (0..n).all(|i| {
        let row = &features_dev[i * stride as usize..][..stride as usize];
        row[..channels].iter().zip(&hf[i * channels..(i + 1) * channels]).all(|(a, b)| a.to_bits() == b.to_bits())
            && row[channels..].iter().all(|&p| p == 0.0)
    });
    let outputs_identical = rows_equal
        && dist_dev[..n].iter().zip(&hd).all(|(a, b)| a.to_bits() == b.to_bits())
        && valid_dev[..n].iter().zip(&hv).all(|(&a, &b)| a == b as u32);
    let near = (0..n).filter(|&i| hv[i] && hd[i].abs() < mu).count();
    Ok(Report {
        adapter: engine.describe().to_string(),
        points: n,
        near,
        semantic: semantic_dev[..n].to_vec(),
        semantic_host: semantic_host(&hd, &hv, &hf, reference, mu),
        outputs_identical,
        device_ms,
        host_ms,
    })
}

#[cfg_attr(test, allow(dead_code, reason = "tests/embed.rs includes this file for `run`"))]
fn main() -> Result<(), Box<dyn Error>> {
    let mut args = std::env::args().skip(1);
    let root = args.next().unwrap_or_else(|| "data/tabletop".into());
    let count: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(100_000);
    let scene = d3fields::scene::Scene::open(&root)?;
    let frame = scene.frame(scene.frames()[0])?;
    let ws = scene.workspace();
    // A grid over the workspace, about `count` points.
    let side = (count as f64).cbrt().ceil() as usize;
    let points: Vec<Vec3> = (0..side * side * side)
        .take(count)
        .map(|i| {
            let (x, y, z) = (i % side, (i / side) % side, i / (side * side));
            let f = |k: usize| (k as f32 + 0.5) / side as f32;
            ws.min + (ws.max - ws.min) * Vec3::new(f(x), f(y), f(z))
        })
        .collect();
    // The reference: the descriptor of the first view's centre cell.
    let map = frame.views()[0].features.as_ref().ok_or("the scene has no descriptors")?;
    let cell = (map.height / 2 * map.width + map.width / 2) as usize;
    let reference = map.data[cell * map.channels..(cell + 1) * map.channels].to_vec();
    let r = run(&frame, &points, &reference, None)?;
    let worst = r.semantic.iter().zip(&r.semantic_host).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    println!("adapter: {}", r.adapter);
    println!("points: {} ({} seen and within mu of a surface)", r.points, r.near);
    println!("device-resident outputs equal the host path's: {}", r.outputs_identical);
    println!("semantic channel: largest difference from the host path {worst:.2e}");
    println!("device path (query + own kernel, one wait): {:.1} ms; host query: {:.1} ms", r.device_ms, r.host_ms);
    if !r.outputs_identical || worst > 1e-4 {
        return Err("the device path disagrees with the host path".into());
    }
    Ok(())
}
