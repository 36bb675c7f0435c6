//! The `d3fields` command line: parsing and printing only; the work is in the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Args, Parser, Subcommand};
use glam::{Vec2, Vec3};

use d3fields::association;
use d3fields::correspond::{self, Source};
use d3fields::demo::{self, DemoOptions};
use d3fields::field::{BackendChoice, Field, FieldParams, Normalization, Outputs, Projection, VoxelGrid};
use d3fields::gpu::adapter;
use d3fields::keypoints::{CandidateSource, KeypointParams};
use d3fields::mesh::{self, ColorMode};
use d3fields::scene::npy::NpyArray;
use d3fields::sequence::{self, SequenceOptions};
use d3fields::tracking::{Pivot, TrackParams};
use d3fields::{output, Scene, SceneError};

#[derive(Parser)]
#[command(name = "d3fields", version, about = "D³Fields: fuse multi-view RGB-D, descriptors and masks into a 3D field")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the GPU adapters found, the one chosen and its limits.
    Info,
    /// Evaluate the field at points from an (N, 3) float32 .npy file.
    Query {
        /// The scene folder.
        scene: PathBuf,
        /// Query points, (N, 3) float32 (or float64) world coordinates.
        #[arg(long)]
        points: PathBuf,
        #[command(flatten)]
        common: Common,
        /// Print one JSON line of timings.
        #[arg(long)]
        timings: bool,
    },
    /// Evaluate the field on a voxel grid (cell-centred, x-major).
    Grid {
        /// The scene folder.
        scene: PathBuf,
        /// Lower corner x,y,z.
        #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
        lower: Vec3,
        /// Upper corner x,y,z.
        #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
        upper: Vec3,
        /// Cell size in metres.
        #[arg(long)]
        step: f32,
        #[command(flatten)]
        common: Common,
        /// Print one JSON line of timings.
        #[arg(long)]
        timings: bool,
    },
    /// Associate instance masks across views: one consistent id per object.
    Associate {
        /// The scene folder.
        scene: PathBuf,
        /// The frame number.
        #[arg(long, default_value_t = 0)]
        frame: usize,
        /// Output folder: instances.json and camera_{i}.png.
        #[arg(long)]
        out: PathBuf,
    },
    /// Track keypoints of instances over frames (initialised on the first): writes
    /// keypoints.json and, per frame, each camera image with the keypoints drawn.
    Track {
        /// The scene folder.
        scene: PathBuf,
        /// Frames A..B (inclusive; default: all).
        #[arg(long)]
        frames: Option<String>,
        /// Comma-separated labels or consistent ids (default: every instance).
        #[arg(long)]
        instances: Option<String>,
        /// Keypoints per instance (fewer when an instance has fewer candidates).
        #[arg(long, default_value_t = 100)]
        keypoints: usize,
        /// Candidates from: cloud (the instance's back-projected masked depth) or grid (the
        /// workspace at --step, coarse to fine).
        #[arg(long, default_value = "cloud")]
        candidates: String,
        /// Fine grid step for --candidates grid (metres).
        #[arg(long, default_value_t = 0.001)]
        step: f32,
        /// Adam iterations per frame.
        #[arg(long, default_value_t = 100)]
        iterations: u32,
        /// Rotate about: centroid or origin.
        #[arg(long, default_value = "centroid")]
        pivot: String,
        /// auto | gpu | cpu (default: $D3F_BACKEND, else auto).
        #[arg(long)]
        backend: Option<BackendChoice>,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Plan actions that bring an object to its pose in a goal image (sampling MPC).
    Plan {
        /// The scene folder.
        scene: PathBuf,
        /// The frame to plan from (default: the last).
        #[arg(long)]
        frame: Option<usize>,
        /// The goal folder (default: SCENE/goal).
        #[arg(long)]
        goal: Option<PathBuf>,
        /// A folder with camera_params.npy and camera_extrinsics.npy: the reference camera
        /// (default: the goal's).
        #[arg(long)]
        reference: Option<PathBuf>,
        /// The object to move: a consistent id, or a label only one instance has.
        #[arg(long)]
        object: String,
        /// pick-place | push.
        #[arg(long, default_value = "pick-place")]
        task: d3fields::plan::job::Task,
        /// Action sequences per iteration, M.
        #[arg(long, default_value_t = 1024)]
        samples: usize,
        /// Steps per sequence, T (default: 1 for pick-place, 3 for push).
        #[arg(long)]
        horizon: Option<usize>,
        /// MPC iterations, N.
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// Random seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Keypoints per instance.
        #[arg(long, default_value_t = 100)]
        keypoints: usize,
        /// auto | gpu | cpu (default: $D3F_BACKEND, else auto).
        #[arg(long)]
        backend: Option<BackendChoice>,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Extract a coloured mesh (marching cubes at level 0) and render it from every camera.
    Mesh {
        /// The scene folder.
        scene: PathBuf,
        #[command(flatten)]
        surface: SurfaceArgs,
        /// rgb | instance | pca.
        #[arg(long, default_value = "rgb")]
        color: ColorMode,
        /// PCA for --color pca: loaded from this (k, C) .npy when it exists, else fitted on
        /// the frame and saved there.
        #[arg(long)]
        pca: Option<PathBuf>,
        /// The PLY to write; renderings go beside it as <stem>_camera_<i>.png (and _goal.png).
        #[arg(long)]
        out: PathBuf,
        /// Print one JSON line of per-stage times.
        #[arg(long)]
        timings: bool,
    },
    /// Cosine similarity of a source pixel's descriptor to the field at mesh vertices.
    Correspond {
        /// The scene folder.
        scene: PathBuf,
        #[command(flatten)]
        surface: SurfaceArgs,
        /// Source view index, or 'goal'.
        #[arg(long)]
        view: Source,
        /// Source pixel u,v.
        #[arg(long, value_parser = parse_vec2)]
        pixel: Vec2,
        /// Matches to list (kept 2 cm apart).
        #[arg(long, default_value_t = 10)]
        top: usize,
        /// Output folder: heat.ply, heat_camera_<i>.png, matches.json.
        #[arg(long)]
        out: PathBuf,
    },
    /// Precision/recall of correspondences (supplement Eq. 3) over similarity thresholds.
    Pr {
        /// The scene folder.
        scene: PathBuf,
        #[command(flatten)]
        surface: SurfaceArgs,
        /// Source view index, or 'goal'.
        #[arg(long)]
        view: Source,
        /// Source pixels "u,v;u,v;..." (a point's similarity is its best over them).
        #[arg(long)]
        pixels: String,
        /// Target points, (M, 3) float32 .npy.
        #[arg(long)]
        targets: PathBuf,
        /// Points within this distance of a target are positives.
        #[arg(long, default_value_t = 0.01)]
        radius: f32,
        /// Output folder: pr.csv and pr.png.
        #[arg(long)]
        out: PathBuf,
    },
    /// The main job on the bundled scene: fuse, grid, surface point clouds.
    Demo {
        /// The scene folder.
        #[arg(long, default_value = "data/tabletop")]
        scene: PathBuf,
        /// The frame.
        #[arg(long, default_value_t = 0)]
        frame: usize,
        /// Output folder.
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Grid step in metres.
        #[arg(long, default_value_t = 0.004)]
        step: f32,
        /// auto | gpu | cpu (default: $D3F_BACKEND, else auto).
        #[arg(long)]
        backend: Option<BackendChoice>,
    },
}

#[derive(Args)]
struct SurfaceArgs {
    /// The frame number.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Grid step of the mesh in metres.
    #[arg(long, default_value_t = 0.004)]
    step: f32,
    /// auto | gpu | cpu (default: $D3F_BACKEND, else auto).
    #[arg(long)]
    backend: Option<BackendChoice>,
}

#[derive(Args)]
struct Common {
    /// The frame number.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// auto | gpu | cpu (default: $D3F_BACKEND, else auto).
    #[arg(long)]
    backend: Option<BackendChoice>,
    /// Truncation in metres (default: the scene's, else 0.02).
    #[arg(long)]
    mu: Option<f32>,
    /// Divide attributes by Σ v·w instead of Σ v.
    #[arg(long)]
    weighted: bool,
    /// Store maps as float16 on the GPU.
    #[arg(long)]
    f16: bool,
    /// Comma-separated outputs among dist,valid,features,instance,color (default: all the
    /// scene has).
    #[arg(long)]
    outputs: Option<String>,
}

fn parse_vec3(s: &str) -> Result<Vec3, String> {
    let v: Vec<f32> =
        s.split(',').map(|x| x.trim().parse::<f32>().map_err(|e| format!("'{x}': {e}"))).collect::<Result<_, _>>()?;
    match v[..] {
        [x, y, z] => Ok(Vec3::new(x, y, z)),
        _ => Err(format!("expected x,y,z, got '{s}'")),
    }
}

fn parse_vec2(s: &str) -> Result<Vec2, String> {
    let v: Vec<f32> =
        s.split(',').map(|x| x.trim().parse::<f32>().map_err(|e| format!("'{x}': {e}"))).collect::<Result<_, _>>()?;
    match v[..] {
        [x, y] => Ok(Vec2::new(x, y)),
        _ => Err(format!("expected u,v, got '{s}'")),
    }
}

fn parse_outputs(s: Option<&str>) -> Result<Outputs, String> {
    let Some(s) = s else { return Ok(Outputs::ALL) };
    let mut o = Outputs::default();
    for name in s.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        match name {
            "dist" => o.dist = true,
            "valid" => o.valid = true,
            "features" => o.features = true,
            "instance" => o.instance = true,
            "color" => o.color = true,
            other => return Err(format!("unknown output '{other}' (expected dist, valid, features, instance, color)")),
        }
    }
    Ok(o)
}

type AnyResult<T> = Result<T, Box<dyn std::error::Error + Send + Sync>>;

fn backend_choice(flag: Option<BackendChoice>) -> AnyResult<BackendChoice> {
    Ok(match flag {
        Some(b) => b,
        None => BackendChoice::from_env()?.unwrap_or_default(),
    })
}

/// Opens the scene and frame and a field with the common options; returns the load time too.
fn open(scene: &Path, common: &Common) -> AnyResult<(Scene, d3fields::Frame, Field, f64)> {
    let t = Instant::now();
    let scene = Scene::open(scene)?;
    let frame = scene.frame(common.frame)?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    // With masks, the instance field uses consistent ids across views.
    let frame = match frame.instance_channels() {
        Some(_) => association::associate_in_scene(&scene, &frame)?.apply(&frame),
        None => frame,
    };
    let params = FieldParams {
        mu: common.mu.or(scene.config().mu).unwrap_or(d3fields::field::DEFAULT_MU),
        normalization: if common.weighted { Normalization::Weighted } else { Normalization::Visible },
        store_f16: common.f16,
        ..Default::default()
    };
    let field = Field::new(backend_choice(common.backend)?, params)?;
    if let Some(note) = field.note() {
        eprintln!("warning: {note}");
    }
    Ok((scene, frame, field, load_ms))
}

/// Opens a scene's frame (associated when it has masks) in a field for surface work.
fn open_surface(path: &Path, args: &SurfaceArgs) -> AnyResult<(Scene, d3fields::Frame, Field)> {
    let scene = Scene::open(path)?;
    let frame = scene.frame(args.frame)?;
    let frame = match frame.instance_channels() {
        Some(_) => association::associate_in_scene(&scene, &frame)?.apply(&frame),
        None => frame,
    };
    let params = FieldParams { mu: scene.config().mu.unwrap_or(d3fields::field::DEFAULT_MU), ..Default::default() };
    let mut field = Field::new(backend_choice(args.backend)?, params)?;
    if let Some(note) = field.note() {
        eprintln!("warning: {note}");
    }
    field.upload(&frame)?;
    Ok((scene, frame, field))
}

fn build_mesh(scene: &Scene, field: &mut Field, args: &SurfaceArgs) -> AnyResult<mesh::Mesh> {
    let w = scene.workspace();
    let grid = VoxelGrid::new(w.min, w.max, args.step)?;
    Ok(mesh::extract(field, &grid, |_, _| {})?)
}

/// Renders the mesh from every camera (and the goal camera) beside `ply`.
fn render_all(
    scene: &Scene,
    frame: &d3fields::Frame,
    m: &mesh::Mesh,
    colors: &[[u8; 3]],
    ply: &Path,
) -> AnyResult<Vec<PathBuf>> {
    let stem = ply.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "mesh".into());
    let dir = ply.parent().unwrap_or(Path::new("."));
    let mut cameras: Vec<(String, d3fields::Camera)> =
        frame.views().iter().enumerate().map(|(i, v)| (format!("camera_{i}"), v.camera)).collect();
    if let Some(goal) = scene.goal_camera()? {
        cameras.push(("goal".into(), goal));
    }
    let mut files = Vec::new();
    for (name, cam) in cameras {
        let path = dir.join(format!("{stem}_{name}.png"));
        mesh::write_png(&path, &mesh::render::render_mesh(m, colors, &cam))?;
        files.push(path);
    }
    Ok(files)
}

fn read_points(path: &Path) -> AnyResult<Vec<Vec3>> {
    let a = NpyArray::read(path)?;
    if a.shape.len() != 2 || a.shape[1] != 3 {
        return Err(SceneError::Format {
            path: path.into(),
            problem: format!("points must have shape (N, 3), found {:?}", a.shape),
        }
        .into());
    }
    if !matches!(a.dtype, d3fields::scene::npy::DType::F32 | d3fields::scene::npy::DType::F64) {
        return Err(SceneError::Format {
            path: path.into(),
            problem: format!("points must be float32 or float64, found {:?}", a.dtype),
        }
        .into());
    }
    let v = a.to_f32();
    let points: Vec<Vec3> = v.chunks_exact(3).map(Vec3::from_slice).collect();
    if let Some(i) = points.iter().position(|p| !p.is_finite()) {
        return Err(SceneError::Format {
            path: path.into(),
            problem: format!("point {i} is {} (not finite)", points[i]),
        }
        .into());
    }
    Ok(points)
}

fn print_timings(load_ms: f64, upload_ms: f64, out: &d3fields::FieldOutput) {
    println!(
        "{{\"load_ms\": {:.3}, \"upload_ms\": {:.3}, \"fuse_ms\": {:.3}, \"readback_ms\": {:.3}}}",
        load_ms,
        upload_ms,
        out.timings.fuse.as_secs_f64() * 1e3,
        out.timings.readback.as_secs_f64() * 1e3
    );
}

fn info() -> AnyResult<()> {
    let instance = adapter::instance();
    let adapters = adapter::enumerate(&instance);
    println!("adapters found: {}", adapters.len());
    for a in &adapters {
        println!("  {}", adapter::describe(&a.get_info()));
    }
    let field = Field::new(backend_choice(None)?, FieldParams::default())?;
    println!("auto backend:   {}", field.describe());
    if let Some(note) = field.note() {
        println!("note:           {note}");
    }
    match d3fields::gpu::GpuContext::new(d3fields::gpu::AdapterPreference::from_env_or_default()) {
        Ok(ctx) => {
            let l = &ctx.limits;
            println!("gpu backend:    {}", adapter::describe(&ctx.info));
            println!("  max_storage_buffer_binding_size      {}", l.max_storage_buffer_binding_size);
            println!("  max_buffer_size                      {}", l.max_buffer_size);
            println!("  max_compute_workgroups_per_dimension {}", l.max_compute_workgroups_per_dimension);
            println!("  max_compute_invocations_per_workgroup {}", l.max_compute_invocations_per_workgroup);
            println!("  float16 map storage                  {}", if ctx.f16_maps { "yes" } else { "no" });
        }
        Err(e) => println!("gpu backend:    unavailable: {e}"),
    }
    Ok(())
}

fn run(cli: Cli) -> AnyResult<()> {
    match cli.command {
        Command::Info => info(),
        Command::Query { scene, points, common, timings } => {
            let want = parse_outputs(common.outputs.as_deref())?;
            let points = read_points(&points)?;
            let (_, frame, mut field, load_ms) = open(&scene, &common)?;
            let up = field.upload(&frame)?.upload.as_secs_f64() * 1e3;
            let want = want.available_in(field.info().expect("uploaded"));
            let out = field.query(&points, want)?;
            output::write_outputs(&common.out, &out, &[points.len()])?;
            if timings {
                print_timings(load_ms, up, &out);
            }
            Ok(())
        }
        Command::Grid { scene, lower, upper, step, common, timings } => {
            let want = parse_outputs(common.outputs.as_deref())?;
            let grid = VoxelGrid::new(lower, upper, step)?;
            let (_, frame, mut field, load_ms) = open(&scene, &common)?;
            let up = field.upload(&frame)?.upload.as_secs_f64() * 1e3;
            let want = want.available_in(field.info().expect("uploaded"));
            let bar = indicatif::ProgressBar::new(grid.len() as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} cells {eta}").expect("valid template"),
            );
            if grid.len() <= d3fields::field::GRID_SLAB_POINTS {
                bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
            }
            let out = field.query_grid(&grid, want, |done, _| bar.set_position(done as u64))?;
            bar.finish_and_clear();
            let shape = grid.shape();
            output::write_outputs(&common.out, &out, &shape)?;
            let meta = serde_json::json!({ "lower": lower.to_array(), "upper": upper.to_array(), "step": step, "shape": shape, "order": "x-major: index ix*ny*nz + iy*nz + iz, cell centres lower + step/2 + k*step" });
            d3fields::scene::npy::write_atomic(
                &common.out.join("grid.json"),
                serde_json::to_string_pretty(&meta)?.as_bytes(),
            )?;
            if timings {
                print_timings(load_ms, up, &out);
            }
            Ok(())
        }
        Command::Associate { scene, frame, out } => {
            let scene = Scene::open(&scene)?;
            let frame = scene.frame(frame)?;
            let a = association::associate_in_scene(&scene, &frame)?;
            std::fs::create_dir_all(&out).map_err(|e| SceneError::Io { path: out.clone(), source: e })?;
            let instances: Vec<serde_json::Value> = a
                .instances
                .iter()
                .map(|i| {
                    let views: serde_json::Map<String, serde_json::Value> =
                        i.views.iter().map(|(v, s)| (v.to_string(), serde_json::json!(s))).collect();
                    serde_json::json!({ "id": i.id, "label": i.label, "views": views, "voxels": i.voxels, "confidence": i.confidence })
                })
                .collect();
            let json = serde_json::to_string_pretty(&serde_json::json!({ "instances": instances }))?;
            d3fields::scene::npy::write_atomic(&out.join("instances.json"), json.as_bytes())?;
            for (i, m) in a.masks.iter().enumerate() {
                output::write_label_png(&out.join(format!("camera_{i}.png")), m.width, m.height, &m.labels)?;
            }
            for i in &a.instances {
                println!("{} {} views {:?} voxels {} confidence {:.3}", i.id, i.label, i.views, i.voxels, i.confidence);
            }
            Ok(())
        }
        Command::Plan {
            scene,
            frame,
            goal,
            reference,
            object,
            task,
            samples,
            horizon,
            iters,
            seed,
            keypoints,
            backend,
            out,
        } => {
            use d3fields::plan::{self, job};
            let scene = Scene::open(&scene)?;
            if keypoints == 0 {
                return Err("--keypoints must be at least 1".into());
            }
            let horizon = horizon.unwrap_or(if task == job::Task::Push { 3 } else { 1 });
            let mpc = plan::mpc::MpcSettings { samples, horizon, iterations: iters, seed, ..Default::default() };
            let job = job::PlanJob {
                frame,
                goal,
                reference,
                object,
                task,
                keypoints: KeypointParams { count: keypoints, ..Default::default() },
                settings: plan::PlanSettings { mpc, ..Default::default() },
            };
            let params =
                FieldParams { mu: scene.config().mu.unwrap_or(d3fields::field::DEFAULT_MU), ..Default::default() };
            let mut field = Field::new(backend_choice(backend)?, params)?;
            if let Some(note) = field.note() {
                eprintln!("warning: {note}");
            }
            let result = job::run(&scene, &mut field, &job)?;
            let files = job::write(&result, &out)?;
            let p = &result.plan;
            let inst = &result.instances[p.object];
            let t = &p.timings;
            println!("backend {}; frame {}, object {} {}", field.describe(), result.frame, inst.id, inst.label);
            println!(
                "{}: task loss {:.1} px² → {:.1} px² over {} iterations; moves {:.1} mm, turns {:.1}°",
                p.task,
                p.initial_cost,
                p.cost.last().copied().unwrap_or(f32::NAN),
                p.cost.len(),
                p.pose.t.length() * 1e3,
                p.pose.yaw.to_degrees()
            );
            for (i, a) in p.actions.iter().enumerate() {
                println!("action {i}: {a:?}");
            }
            println!(
                "time {:.1} ms: matching {:.1}, sampling {:.1}, upload {:.1}, rollouts {:.1}, readback {:.1}, update {:.1}",
                t.total.as_secs_f64() * 1e3,
                t.matching.as_secs_f64() * 1e3,
                t.mpc.sampling.as_secs_f64() * 1e3,
                t.mpc.rollout.upload.as_secs_f64() * 1e3,
                t.mpc.rollout.compute.as_secs_f64() * 1e3,
                t.mpc.rollout.readback.as_secs_f64() * 1e3,
                t.mpc.update.as_secs_f64() * 1e3
            );
            for f in files {
                println!("wrote {}", f.display());
            }
            Ok(())
        }
        Command::Track { scene, frames, instances, keypoints, candidates, step, iterations, pivot, backend, out } => {
            let scene = Scene::open(&scene)?;
            let all = scene.frames();
            let frames = match frames {
                Some(f) => sequence::parse_frames(&f)?,
                None => (all.first().copied().unwrap_or(0), all.last().copied().unwrap_or(0)),
            };
            let source = match candidates.as_str() {
                "cloud" => CandidateSource::Cloud,
                "grid" => {
                    let w = scene.config().workspace.ok_or("--candidates grid needs a workspace in scene.json")?;
                    CandidateSource::Grid { lower: w.min, upper: w.max }
                }
                other => return Err(format!("unknown --candidates '{other}' (expected cloud or grid)").into()),
            };
            let pivot = match pivot.as_str() {
                "centroid" => Pivot::Centroid,
                "origin" => Pivot::Origin,
                other => return Err(format!("unknown --pivot '{other}' (expected centroid or origin)").into()),
            };
            if keypoints == 0 {
                return Err("--keypoints must be at least 1".into());
            }
            let mut track = TrackParams { pivot, ..Default::default() };
            track.settings.iterations = iterations;
            let options = SequenceOptions {
                frames,
                instances: instances
                    .map(|s| s.split(',').map(|x| x.trim().to_string()).filter(|x| !x.is_empty()).collect())
                    .unwrap_or_default(),
                keypoints: KeypointParams { count: keypoints, step, ..Default::default() },
                source,
                track,
            };
            let params =
                FieldParams { mu: scene.config().mu.unwrap_or(d3fields::field::DEFAULT_MU), ..Default::default() };
            let mut field = Field::new(backend_choice(backend)?, params)?;
            if let Some(note) = field.note() {
                eprintln!("warning: {note}");
            }
            let seq = sequence::track(&scene, &mut field, &options)?;
            for i in &seq.instances {
                if i.keypoints.points.len() < keypoints {
                    eprintln!(
                        "warning: instance {} ({}) has {} candidates: tracking that many keypoints",
                        i.id,
                        i.label,
                        i.keypoints.points.len()
                    );
                }
            }
            let files = sequence::write(&scene, &seq, &out)?;
            println!("backend {}; initialised in {:.1} ms", field.describe(), seq.init_time.as_secs_f64() * 1e3);
            for (f, t) in seq.frames.iter().enumerate() {
                let time = if f == 0 {
                    String::new()
                } else {
                    format!(" in {:.1} ms", seq.frame_times[f - 1].as_secs_f64() * 1e3)
                };
                let states: Vec<String> = seq
                    .instances
                    .iter()
                    .map(|i| {
                        let s = &i.steps[f];
                        format!("{} {}: held {:.2}{}", i.id, i.label, s.held, if s.lost { " LOST" } else { "" })
                    })
                    .collect();
                println!("frame {t}{time}: {}", states.join("; "));
            }
            println!("wrote {} files to {}", files.len(), out.display());
            Ok(())
        }
        Command::Mesh { scene, surface, color, pca, out, timings } => {
            let t = Instant::now();
            let (scene, frame, mut field) = open_surface(&scene, &surface)?;
            let load_upload_ms = t.elapsed().as_secs_f64() * 1e3;
            let w = scene.workspace();
            let grid = VoxelGrid::new(w.min, w.max, surface.step)?;
            let t = Instant::now();
            let g = field.query_grid(&grid, Outputs::GEOMETRY, |_, _| {})?;
            let grid_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let mesh = mesh::from_grid(&grid, &g, field.params().mu);
            drop(g);
            let marching_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let projection = match (color, &pca) {
                (ColorMode::Pca, Some(path)) if path.exists() => {
                    Some(Projection::load(path, frame.feature_channels().ok_or(d3fields::FieldError::NoFeatures)?)?)
                }
                (ColorMode::Pca, path) => {
                    let p = Projection::pca(&frame, 3)?;
                    if let Some(path) = path {
                        p.save(path)?;
                    }
                    Some(p)
                }
                _ => None,
            };
            let colors = mesh::vertex_colors(&mut field, &mesh.positions, color, projection.as_ref())?;
            let colors_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            mesh::write_ply(&out, &mesh, &colors)?;
            let write_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let files = render_all(&scene, &frame, &mesh, &colors, &out)?;
            let render_ms = t.elapsed().as_secs_f64() * 1e3;
            println!("{} vertices, {} triangles -> {}", mesh.positions.len(), mesh.triangles.len(), out.display());
            for f in files {
                println!("rendered {}", f.display());
            }
            if timings {
                println!(
                    "{}",
                    serde_json::json!({ "backend": field.describe(), "cells": grid.len(), "load_upload_ms": load_upload_ms, "grid_ms": grid_ms, "marching_ms": marching_ms, "colors_ms": colors_ms, "write_ms": write_ms, "render_ms": render_ms })
                );
            }
            Ok(())
        }
        Command::Correspond { scene, surface, view, pixel, top, out } => {
            let (scene, frame, mut field) = open_surface(&scene, &surface)?;
            let query = correspond::source_descriptor(&scene, &frame, view, pixel)?;
            let mesh = build_mesh(&scene, &mut field, &surface)?;
            let f = field.query(&mesh.positions, Outputs { features: true, ..Default::default() })?;
            let sim = correspond::cosine_similarity(&query, f.features.as_deref().expect("asked"), f.feature_channels);
            std::fs::create_dir_all(&out).map_err(|e| SceneError::Io { path: out.clone(), source: e })?;
            let colors: Vec<[u8; 3]> = sim.iter().map(|&s| correspond::heat_color(s)).collect();
            mesh::write_ply(&out.join("heat.ply"), &mesh, &colors)?;
            render_all(&scene, &frame, &mesh, &colors, &out.join("heat.ply"))?;
            let matches: Vec<serde_json::Value> = correspond::top_matches(&mesh.positions, &sim, top, 0.02)
                .into_iter()
                .map(|(i, s)| serde_json::json!({ "position": mesh.positions[i].to_array(), "similarity": s }))
                .collect();
            for m in &matches {
                println!("{m}");
            }
            let json = serde_json::to_string_pretty(&serde_json::json!({ "matches": matches }))?;
            d3fields::scene::npy::write_atomic(&out.join("matches.json"), json.as_bytes())?;
            Ok(())
        }
        Command::Pr { scene, surface, view, pixels, targets, radius, out } => {
            let (scene, frame, mut field) = open_surface(&scene, &surface)?;
            let pixels: Vec<Vec2> =
                pixels.split(';').filter(|p| !p.trim().is_empty()).map(parse_vec2).collect::<Result<_, _>>()?;
            if pixels.is_empty() {
                return Err("--pixels names no pixel".into());
            }
            let targets = read_points(&targets)?;
            let queries: Vec<Vec<f32>> = pixels
                .iter()
                .map(|&p| correspond::source_descriptor(&scene, &frame, view, p))
                .collect::<Result<_, _>>()?;
            let mesh = build_mesh(&scene, &mut field, &surface)?;
            let f = field.query(&mesh.positions, Outputs { features: true, ..Default::default() })?;
            let descriptors = f.features.as_deref().expect("asked");
            let mut sim = vec![f32::NEG_INFINITY; mesh.positions.len()];
            for q in &queries {
                for (s, v) in sim.iter_mut().zip(correspond::cosine_similarity(q, descriptors, f.feature_channels)) {
                    *s = s.max(v);
                }
            }
            let positive: Vec<bool> =
                mesh.positions.iter().map(|p| targets.iter().any(|t| t.distance(*p) <= radius)).collect();
            let curve = correspond::precision_recall(&sim, &positive, &correspond::default_thresholds());
            std::fs::create_dir_all(&out).map_err(|e| SceneError::Io { path: out.clone(), source: e })?;
            let mut csv = String::from("threshold,precision,recall\n");
            for (t, p, r) in &curve.points {
                csv.push_str(&format!("{t:.3},{p:.5},{r:.5}\n"));
            }
            d3fields::scene::npy::write_atomic(&out.join("pr.csv"), csv.as_bytes())?;
            mesh::write_png(&out.join("pr.png"), &correspond::plot_pr(&curve, 400))?;
            println!(
                "{{\"auc\": {:.4}, \"positives\": {}, \"points\": {}}}",
                curve.auc,
                positive.iter().filter(|&&p| p).count(),
                positive.len()
            );
            Ok(())
        }
        Command::Demo { scene, frame, out, step, backend } => {
            let options = DemoOptions { scene, frame, out, step, backend: backend_choice(backend)? };
            let report = demo::run(&options)?;
            if let Some(note) = &report.note {
                eprintln!("warning: {note}");
            }
            print!("{report}");
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let mut msg = format!("error: {e}");
            let mut source = e.source();
            while let Some(s) = source {
                let text = s.to_string();
                if !msg.contains(&text) {
                    msg.push_str(&format!(": {text}"));
                }
                source = s.source();
            }
            eprintln!("{msg}");
            ExitCode::FAILURE
        }
    }
}
