//! The `d3fields` command line: parsing and printing only; the work is in the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Args, Parser, Subcommand, ValueEnum};
use glam::{Vec2, Vec3};

use d3fields::app::demo::{self, DemoOptions};
use d3fields::app::scene_plan::{self, PlanJob};
use d3fields::app::sequence::{self, SequenceOptions};
use d3fields::association;
use d3fields::correspond::{self, Source};
use d3fields::io;
use d3fields::io::npy::{read_points, read_references};
use d3fields::keypoints::{CandidateSource, KeypointParams};
use d3fields::mesh::pipeline::MeshPca;
use d3fields::mesh::{self, ColorMode};
use d3fields::output;
use d3fields::plan::Task;
use d3fields::scene::Scene;
use d3fields::tracking::{Pivot, TrackParams};
use d3fields::Layers;
use d3fields::{BackendChoice, Engine, Field, FieldParams, Normalization, Outputs, VoxelGrid};

#[derive(Parser)]
#[command(name = "d3fields", version, about = "D³Fields: fuse multi-view RGB-D, descriptors and masks into a 3D field")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// `--backend`: which engine runs the work (default: `$D3F_BACKEND`, else auto).
#[derive(Clone, Copy, ValueEnum)]
enum BackendArg {
    /// A hardware GPU when one is found, else the CPU backend.
    Auto,
    /// The GPU backend (a hardware GPU, else the software adapter).
    Gpu,
    /// The CPU reference backend.
    Cpu,
}

/// `--color`: how mesh vertices are coloured.
#[derive(Clone, Copy, ValueEnum)]
enum ColorArg {
    /// Fused RGB.
    Rgb,
    /// Most probable consistent instance.
    Instance,
    /// Descriptors projected to 3 PCA components.
    Pca,
}

/// `--candidates`: where keypoint candidates come from.
#[derive(Clone, Copy, ValueEnum)]
enum CandidatesArg {
    /// The instance's back-projected masked depth.
    Cloud,
    /// The workspace grid at --step, coarse to fine.
    Grid,
}

/// `--pivot`: the centre of each instance's rotation.
#[derive(Clone, Copy, ValueEnum)]
enum PivotArg {
    /// The keypoints' centroid.
    Centroid,
    /// The world origin (SPEC §4's form).
    Origin,
}

/// `--task`: the dynamics to plan with.
#[derive(Clone, Copy, ValueEnum)]
enum TaskArg {
    /// Pick-and-place: `[x, y, yaw]` per action.
    PickPlace,
    /// Pushing: `[x_start, y_start, x_end, y_end]` per action.
    Push,
}

/// `--outputs`: one field output.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum OutputArg {
    /// Truncated distance.
    Dist,
    /// Seen by a view.
    Valid,
    /// Fused descriptors.
    Features,
    /// Instance probabilities.
    Instance,
    /// RGB colour.
    Color,
}

/// A value parser for a closed set of values (clap's `ValueEnum`, so `--help` lists them) whose
/// error says "unknown <noun> '<value>' (expected a, b or c)".
#[derive(Clone)]
struct Closed<E: ValueEnum + Clone + Send + Sync + 'static> {
    noun: &'static str,
    _enum: std::marker::PhantomData<E>,
}

fn closed<E: ValueEnum + Clone + Send + Sync + 'static>(noun: &'static str) -> Closed<E> {
    Closed { noun, _enum: std::marker::PhantomData }
}

impl<E: ValueEnum + Clone + Send + Sync + 'static> clap::builder::TypedValueParser for Closed<E> {
    type Value = E;

    fn parse_ref(
        &self,
        _cmd: &clap::Command,
        _arg: Option<&clap::Arg>,
        value: &std::ffi::OsStr,
    ) -> Result<E, clap::Error> {
        let text = value.to_string_lossy();
        E::from_str(&text, true).map_err(|_| {
            let names: Vec<String> = E::value_variants()
                .iter()
                .filter_map(|v| v.to_possible_value())
                .map(|p| p.get_name().to_string())
                .collect();
            let expected = match names.split_last() {
                Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
                _ => names.join(""),
            };
            clap::Error::raw(
                clap::error::ErrorKind::InvalidValue,
                format!("unknown {} '{text}' (expected {expected})\n", self.noun),
            )
        })
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = clap::builder::PossibleValue> + '_>> {
        Some(Box::new(E::value_variants().iter().filter_map(|v| v.to_possible_value())))
    }
}

#[derive(Subcommand)]
enum DynamicsCommand {
    /// Prediction errors of a learned push model and of the analytic rule on recorded push
    /// episodes: one JSON line {"learned_mm", "analytic_mm", "steps", ...} (mean keypoint error
    /// one push ahead, and `horizon` pushes ahead), with "rigid_fit_mm": the error of the
    /// recorded keypoints' own best planar motion, the floor of every model scored this way;
    /// where the episodes recorded the object's true poses, the errors against the true
    /// motion ("learned_truth_mm", "analytic_truth_mm") and tracking's own ("tracking_mm").
    Eval {
        /// The model (safetensors; the shipped one is data/dynamics/push.safetensors).
        model: PathBuf,
        /// A folder of episode_{k}.json (python -m d3fields.sim collect-push).
        episodes: PathBuf,
        /// Pushes ahead for the multi-step error.
        #[arg(long, default_value_t = 5)]
        horizon: usize,
    },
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
        /// Reference descriptors, (K, C) float32 (K ≤ 32): also write similarity.npy (N, K), the
        /// cosine of each point's fused descriptor with each, without materialising descriptors
        /// (then only dist and valid are written unless --outputs says otherwise).
        #[arg(long)]
        similarity: Option<PathBuf>,
        /// Write features.npy as float16 (N, C): half the output memory and, on a GPU, half the
        /// device-to-host traffic (summed in float32, rounded to nearest even).
        #[arg(long)]
        features_f16: bool,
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
    /// Compute every frame's descriptor maps from the colour images with DINOv2 and write the
    /// scene with them (depth, colour, masks, cameras copied; the goal image's map too).
    Features {
        /// The scene folder.
        scene: PathBuf,
        /// The model: a safetensors file in the authors' or Hugging Face's layout (convert the
        /// authors' .pth with `python -m d3fields.tools convert-dinov2 IN.pth OUT.safetensors`).
        #[arg(long)]
        model: PathBuf,
        /// Feed the images in BGR order, as the public implementation does (its frames come
        /// from OpenCV); the default is RGB, the order the model was trained on.
        #[arg(long)]
        bgr: bool,
        /// Which engine runs the model (default: $D3F_BACKEND, else auto); on a GPU engine the
        /// maps are computed there and read back to be written.
        #[arg(long, value_parser = closed::<BackendArg>("--backend"))]
        backend: Option<BackendArg>,
        /// The model's float16 weights and activations on the engine (`VitPrecision::F16`).
        #[arg(long)]
        f16_model: bool,
        /// Write the maps as float16 (`<f2`, half the files; every command reads both).
        #[arg(long)]
        f16: bool,
        /// Output scene folder.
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
        /// Where keypoint candidates come from.
        #[arg(long, default_value = "cloud", value_parser = closed::<CandidatesArg>("--candidates"))]
        candidates: CandidatesArg,
        /// Fine grid step for --candidates grid (metres).
        #[arg(long, default_value_t = 0.001)]
        step: f32,
        /// Adam iterations per frame.
        #[arg(long, default_value_t = 100)]
        iterations: u32,
        /// The centre of each instance's rotation.
        #[arg(long, default_value = "centroid", value_parser = closed::<PivotArg>("--pivot"))]
        pivot: PivotArg,
        /// Which engine runs the work (default: $D3F_BACKEND, else auto).
        #[arg(long, value_parser = closed::<BackendArg>("--backend"))]
        backend: Option<BackendArg>,
        /// Descriptor maps: `recording` (the scene's, the default) or `dinov2[-f16]:W.safetensors`
        /// (every frame's computed from its colour images by DINOv2 on the engine).
        #[arg(long, default_value = "recording")]
        features: String,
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
        /// The dynamics to plan with.
        #[arg(long, default_value = "pick-place", value_parser = closed::<TaskArg>("task"))]
        task: TaskArg,
        /// The push model: analytic (the closed-form rule), learned (the shipped model,
        /// data/dynamics/push.safetensors) or learned:PATH (a safetensors file).
        #[arg(long, default_value = "analytic")]
        dynamics: d3fields::plan::PushModel,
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
        /// Which engine runs the work (default: $D3F_BACKEND, else auto).
        #[arg(long, value_parser = closed::<BackendArg>("--backend"))]
        backend: Option<BackendArg>,
        /// Descriptor maps: `recording` (the scene's and the goal's, the default) or
        /// `dinov2[-f16]:W.safetensors` (the frames' and the goal image's computed by DINOv2 on the engine).
        #[arg(long, default_value = "recording")]
        features: String,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// One decision of a rearrangement session: observe the frames in order (association on
    /// the first, tracking after), choose the next action towards the goal, write action.json
    /// and action.png.
    Rearrange {
        /// The scene folder.
        scene: PathBuf,
        /// The goal folder (default: SCENE/goal).
        #[arg(long)]
        goal: Option<PathBuf>,
        /// Frames A..B to observe (inclusive; default: all).
        #[arg(long)]
        frames: Option<String>,
        /// The skill.
        #[arg(long, default_value = "pick-place", value_parser = closed::<TaskArg>("task"))]
        task: TaskArg,
        /// The push model: analytic, learned or learned:PATH.
        #[arg(long, default_value = "analytic")]
        dynamics: d3fields::plan::PushModel,
        /// With a learned push model that corrects the rule: an object counts as placed only when
        /// the rule's plan would leave it too, and is otherwise pushed as the rule plans.
        #[arg(long)]
        confirm_placed: bool,
        /// Look for every pushed object again in the next frame's masks, whatever tracking finds.
        #[arg(long)]
        reacquire_pushed: bool,
        /// Keypoints per object.
        #[arg(long, default_value_t = 40)]
        keypoints: usize,
        /// Action samples per MPC iteration.
        #[arg(long, default_value_t = 1024)]
        samples: usize,
        /// MPC iterations.
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// Random seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Which engine runs the work (default: $D3F_BACKEND, else auto).
        #[arg(long, value_parser = closed::<BackendArg>("--backend"))]
        backend: Option<BackendArg>,
        /// Descriptor maps: `recording` (the scene's and the goal's, the default) or
        /// `dinov2[-f16]:W.safetensors` (the frames' and the goal image's computed by DINOv2 on the engine).
        #[arg(long, default_value = "recording")]
        features: String,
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
        /// How vertices are coloured.
        #[arg(long, default_value = "rgb", value_parser = closed::<ColorArg>("--color"))]
        color: ColorArg,
        /// PCA for --color pca: loaded from this (k, C) .npy when it exists, else fitted on
        /// the frame and saved there.
        #[arg(long)]
        pca: Option<PathBuf>,
        /// The PLY to write; renderings go beside it as <stem>_camera_<i>.png (and _goal.png).
        #[arg(long)]
        out: PathBuf,
        /// Close every surface behind itself (unseen space counts as outside, about mu behind
        /// each observed surface: a watertight mesh with walls no camera saw). Default: observed
        /// surfaces only.
        #[arg(long)]
        closed: bool,
        /// Also write one PLY per consistent instance (<stem>_instance_<id>_<label>.ply, faces
        /// whole, by their vertices' most probable instance) and <stem>_background.ply.
        #[arg(long)]
        instances: bool,
        /// Score the mesh against the depth images of this scene folder's frame (same cameras,
        /// e.g. noise-free depth; the scene folder itself scores against its own depth): prints
        /// one JSON line of accuracy (vertex → nearest observed point: median, p90, mean) and
        /// completeness (observed points within 5 mm of the mesh).
        #[arg(long)]
        evaluate: Option<PathBuf>,
        /// Mesh every frame of A..B (inclusive; one upload per frame, one PCA for all, so
        /// colours stay consistent); --out is then a folder: frame_<t>.ply and its renderings.
        #[arg(long)]
        frames: Option<String>,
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
    /// Push dynamics models.
    Dynamics {
        #[command(subcommand)]
        command: DynamicsCommand,
    },
    /// The main job on the bundled scene: fuse, grid, surface point clouds, meshes, tracking,
    /// planning.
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
        /// Which engine runs the work (default: $D3F_BACKEND, else auto).
        #[arg(long, value_parser = closed::<BackendArg>("--backend"))]
        backend: Option<BackendArg>,
        /// Descriptor maps: `recording` (the scene's) or `dinov2[-f16]:W.safetensors` (computed from
        /// every colour image, the goal's too).
        #[arg(long, default_value = "recording")]
        features: String,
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
    /// Which engine runs the work (default: $D3F_BACKEND, else auto).
    #[arg(long, value_parser = closed::<BackendArg>("--backend"))]
    backend: Option<BackendArg>,
    /// Descriptor maps: `recording` (the scene's, the default) or `dinov2:W.safetensors`
    /// (computed from the colour images by DINOv2 on the engine; `dinov2-f16:W.safetensors`
    /// holds its weights and activations in float16; see docs/dinov2.md).
    #[arg(long, default_value = "recording")]
    features: String,
}

/// `--view goal` reads the goal's recorded maps: with maps computed on the fly they would not be
/// the same model's, so the pair is refused.
fn refuse_goal_with_features(surface: &SurfaceArgs, view: correspond::Source) -> AnyResult<()> {
    if surface.features != "recording" && view == correspond::Source::Goal {
        return Err(d3fields::app::AppError::Usage(
            "--view goal with --features dinov2 would compare the goal's recorded maps with computed ones: write the \
             scene (goal included) with `d3fields features` first"
                .into(),
        )
        .into());
    }
    Ok(())
}

/// The weights file `--features` names and the precision engines hold it at: none for
/// `recording`, the path of `dinov2:PATH` (float32) or `dinov2-f16:PATH` (float16 weights and
/// activations, `VitPrecision::F16`).
fn model_path(features: &str) -> AnyResult<Option<(&str, d3fields::VitPrecision)>> {
    if features == "recording" {
        return Ok(None);
    }
    match d3fields::dinov2::feature_spec(features) {
        Some(found) => Ok(Some(found)),
        None => Err(d3fields::app::AppError::Usage(format!(
            "--features {features}: expected `recording`, `dinov2:W.safetensors` or `dinov2-f16:W.safetensors`"
        ))
        .into()),
    }
}

/// The model `--features` names: none for `recording`, the DINOv2 weights of `dinov2:PATH` or
/// `dinov2-f16:PATH` at their precision.
fn model_of(features: &str) -> AnyResult<Option<d3fields::dinov2::Dinov2>> {
    Ok(match model_path(features)? {
        None => None,
        Some((path, precision)) => Some(d3fields::dinov2::Dinov2::load(path)?.with_precision(precision)),
    })
}

#[derive(Args)]
struct Common {
    /// The frame number.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Which engine runs the work (default: $D3F_BACKEND, else auto).
    #[arg(long, value_parser = closed::<BackendArg>("--backend"))]
    backend: Option<BackendArg>,
    /// Truncation in metres (default: the scene's, else 0.02).
    #[arg(long)]
    mu: Option<f32>,
    /// Divide attributes by Σ v·w instead of Σ v.
    #[arg(long)]
    weighted: bool,
    /// Store maps as float16 on the GPU.
    #[arg(long)]
    f16: bool,
    /// Comma-separated outputs (default: all the scene has).
    #[arg(long, value_delimiter = ',', value_parser = closed::<OutputArg>("output"))]
    outputs: Option<Vec<OutputArg>>,
    /// Descriptor maps: `recording` (the scene's, the default) or `dinov2:W.safetensors`
    /// (computed from the colour images by DINOv2 on the engine; `dinov2-f16:W.safetensors`
    /// holds its weights and activations in float16; see docs/dinov2.md).
    #[arg(long, default_value = "recording")]
    features: String,
}

fn parse_floats<const N: usize>(s: &str, what: &str) -> Result<[f32; N], String> {
    let v: Vec<f32> =
        s.split(',').map(|x| x.trim().parse::<f32>().map_err(|e| format!("'{x}': {e}"))).collect::<Result<_, _>>()?;
    v.try_into().map_err(|_| format!("expected {what}, got '{s}'"))
}

fn parse_vec3(s: &str) -> Result<Vec3, String> {
    parse_floats::<3>(s, "x,y,z").map(Vec3::from)
}

fn parse_vec2(s: &str) -> Result<Vec2, String> {
    parse_floats::<2>(s, "u,v").map(Vec2::from)
}

fn outputs_of(list: Option<&[OutputArg]>) -> Outputs {
    let Some(list) = list else { return Outputs::ALL };
    let has = |o: OutputArg| list.contains(&o);
    Outputs {
        dist: has(OutputArg::Dist),
        valid: has(OutputArg::Valid),
        features: has(OutputArg::Features),
        instance: has(OutputArg::Instance),
        color: has(OutputArg::Color),
    }
}

type AnyResult<T> = Result<T, Box<dyn std::error::Error + Send + Sync>>;

/// The engine for `--backend` (else `$D3F_BACKEND`, else auto), warning when it is not the one
/// asked for.
fn engine(flag: Option<BackendArg>) -> AnyResult<Engine> {
    let engine = Engine::new(backend_choice(flag)?)?;
    if let Some(note) = engine.note() {
        eprintln!("warning: {note}");
    }
    Ok(engine)
}

/// `--backend`, else `$D3F_BACKEND`, else auto.
fn backend_choice(flag: Option<BackendArg>) -> AnyResult<BackendChoice> {
    Ok(match flag {
        Some(BackendArg::Auto) => BackendChoice::Auto,
        Some(BackendArg::Gpu) => BackendChoice::Gpu,
        Some(BackendArg::Cpu) => BackendChoice::Cpu,
        None => BackendChoice::from_env()?.unwrap_or_default(),
    })
}

impl From<ColorArg> for ColorMode {
    fn from(c: ColorArg) -> Self {
        match c {
            ColorArg::Rgb => Self::Rgb,
            ColorArg::Instance => Self::Instance,
            ColorArg::Pca => Self::Pca,
        }
    }
}

impl From<TaskArg> for Task {
    fn from(t: TaskArg) -> Self {
        match t {
            TaskArg::PickPlace => Self::PickPlace,
            TaskArg::Push => Self::Push,
        }
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
fn progress(total: usize, unit: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {unit} {{eta}}"))
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// Opens the scene and its frame with consistent instance ids, and a field with the common
/// options; returns the load time too.
fn open(scene: &Path, common: &Common) -> AnyResult<(d3fields::Frame, Field, f64)> {
    let t = Instant::now();
    let scene = Scene::open(scene)?;
    let defaults = scene.field_params();
    let params = FieldParams {
        mu: common.mu.unwrap_or(defaults.mu),
        normalization: if common.weighted { Normalization::Weighted } else { Normalization::Visible },
        store_f16: common.f16,
        ..defaults
    };
    // With DINOv2 on a GPU engine the field computes the maps on the device at upload.
    let model = model_of(&common.features)?;
    let field = d3fields::app::device_field(&engine(common.backend)?, params, model.as_ref())?;
    let frame = d3fields::app::field_frame(
        &scene,
        common.frame,
        Layers::ALL,
        model.as_ref(),
        field.descriptor_source().is_some(),
    )?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let (_, frame) = association::consistent_frame(&scene, &frame)?;
    Ok((frame, field, load_ms))
}

/// Opens a scene's frame (consistent ids) in a field for surface work.
fn open_surface(path: &Path, args: &SurfaceArgs) -> AnyResult<(Scene, d3fields::Frame, Field)> {
    let scene = Scene::open(path)?;
    // With DINOv2 on a GPU engine the field computes the maps on the device at upload.
    let model = model_of(&args.features)?;
    let mut field = d3fields::app::device_field(&engine(args.backend)?, scene.field_params(), model.as_ref())?;
    let on_device = field.descriptor_source().is_some();
    let frame = d3fields::app::field_frame(&scene, args.frame, Layers::ALL, model.as_ref(), on_device)?;
    let (_, frame) = association::consistent_frame(&scene, &frame)?;
    field.upload(&frame)?;
    Ok((scene, frame, field))
}

/// The observed surface of the scene's workspace at `step`, with a progress bar.
fn build_mesh(scene: &Scene, frame: &d3fields::Frame, field: &Field, step: f32) -> AnyResult<mesh::Mesh> {
    let bar = progress(0, "cells");
    let m = mesh::pipeline::extract(field, frame, &scene.workspace(), step, mesh::Surface::Observed, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    Ok(m)
}

fn print_timings(load_ms: f64, upload_ms: f64, out: &d3fields::FieldOutput) {
    println!("{}", timings_json(load_ms, upload_ms, &out.timings, None));
}

/// `--timings`' JSON line: wall-clock phases, the device's own kernel time where the adapter
/// has timestamp queries (`kernel_ms`, else null) and the similarity query's time when one ran.
fn timings_json(load_ms: f64, upload_ms: f64, t: &d3fields::QueryTimings, similarity_ms: Option<f64>) -> String {
    let ms = |d: std::time::Duration| (d.as_secs_f64() * 1e6).round() / 1e3;
    let mut v = serde_json::json!({
        "load_ms": (load_ms * 1e3).round() / 1e3,
        "upload_ms": (upload_ms * 1e3).round() / 1e3,
        "fuse_ms": ms(t.fuse),
        "readback_ms": ms(t.readback),
        "kernel_ms": t.kernel.map(ms),
    });
    if let Some(s) = similarity_ms {
        v["similarity_ms"] = serde_json::json!((s * 1e3).round() / 1e3);
    }
    v.to_string()
}

/// What `mesh` does for each frame beyond the library's request: where the PLY goes, the
/// reference scene to score against, whether to print timings.
struct MeshJob<'a> {
    request: mesh::pipeline::MeshRequest,
    evaluate: Option<&'a Path>,
    timings: bool,
}

/// Meshes frame `t` of `scene` on `field` ([`mesh::pipeline::mesh_scene_frame`]), writes the PLY
/// at `out` with its parts and renderings, and prints what it did; returns the PCA that
/// coloured it, if one did.
fn mesh_frame(
    scene: &Scene,
    field: &mut Field,
    (t, read): (usize, &dyn Fn(usize) -> AnyResult<d3fields::Frame>),
    pca: MeshPca<'_>,
    out: &Path,
    job: &MeshJob<'_>,
) -> AnyResult<Option<d3fields::Projection>> {
    let start = Instant::now();
    let bar = progress(0, "cells");
    let frame = read(t)?;
    let (frame, m) = mesh::pipeline::mesh_frame(scene, field, &frame, &job.request, pca, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    let load_upload_ms = start.elapsed().saturating_sub(m.extract_time + m.color_time).as_secs_f64() * 1e3;
    let files = m.write(out, &mesh::pipeline::cameras(&frame, scene.goal_camera()?))?;
    for (part, path) in m.parts.iter().zip(&files.parts) {
        println!(
            "instance {}: {} vertices, {} triangles -> {}",
            part.id,
            part.mesh.positions.len(),
            part.mesh.triangles.len(),
            path.display()
        );
    }
    println!("{} vertices, {} triangles -> {}", m.mesh.positions.len(), m.mesh.triangles.len(), out.display());
    for f in &files.renders {
        println!("rendered {}", f.display());
    }
    if let Some(reference) = job.evaluate {
        let ref_frame = Scene::open(reference)?.frame(t)?;
        let s = m.score(&frame, &ref_frame, &scene.workspace(), MESH_SCORE_THRESHOLD);
        println!(
            "{}",
            serde_json::json!({ "frame": t, "vertices": s.vertices, "reference_points": s.reference_points, "accuracy_median_m": s.accuracy_median, "accuracy_p90_m": s.accuracy_p90, "accuracy_mean_m": s.accuracy_mean, "completeness": s.completeness, "threshold_m": s.threshold })
        );
    }
    if job.timings {
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        println!(
            "{}",
            serde_json::json!({ "frame": t, "backend": field.describe(), "cells": m.cells, "evaluated_cells": m.evaluated_cells, "load_upload_ms": load_upload_ms, "mesh_ms": ms(m.extract_time), "colors_ms": ms(m.color_time), "write_ms": ms(files.write_time), "render_ms": ms(files.render_time) })
        );
    }
    Ok(m.pca)
}

/// `mesh --evaluate`'s completeness threshold: observed points within 5 mm of the mesh.
const MESH_SCORE_THRESHOLD: f32 = 0.005;

fn info() -> AnyResult<()> {
    let report = d3fields::device_report();
    println!("adapters found: {}", report.adapters.len());
    for a in &report.adapters {
        println!("  {a}");
    }
    let auto = engine(None)?;
    println!("auto backend:   {}", auto.describe());
    if let Some(note) = auto.note() {
        println!("note:           {note}");
    }
    match report.gpu {
        Ok(g) => {
            println!("gpu backend:    {}", g.adapter);
            println!("  max_storage_buffer_binding_size      {}", g.max_storage_buffer_binding_size);
            println!("  max_buffer_size                      {}", g.max_buffer_size);
            println!("  max_compute_workgroups_per_dimension {}", g.max_compute_workgroups_per_dimension);
            println!("  max_compute_invocations_per_workgroup {}", g.max_compute_invocations_per_workgroup);
            println!("  float16 map storage                  {}", if g.f16_maps { "yes" } else { "no" });
        }
        Err(e) => println!("gpu backend:    unavailable: {e}"),
    }
    Ok(())
}

fn run(cli: Cli) -> AnyResult<()> {
    match cli.command {
        Command::Info => info(),
        Command::Query { scene, points, common, similarity, features_f16, timings } => {
            let refs = similarity.as_deref().map(read_references).transpose()?;
            let want = match (&refs, common.outputs.as_deref()) {
                (Some(_), None) => Outputs::GEOMETRY,
                (_, names) => outputs_of(names),
            };
            let points = read_points(&points)?;
            let (frame, mut field, load_ms) = open(&scene, &common)?;
            let up = field.upload(&frame)?.upload.as_secs_f64() * 1e3;
            let want = field.info().map_or(want, |i| want.available_in(i));
            let sim = match &refs {
                Some((values, k)) => {
                    let start = std::time::Instant::now();
                    let s = field.similarity(&points, values)?;
                    Some((s, *k, start.elapsed().as_secs_f64() * 1e3))
                }
                None => None,
            };
            // Float16 descriptors come from their own query; the other outputs from the usual one.
            let half = (features_f16 && want.features).then(|| field.query_features_f16(&points)).transpose()?;
            let rest = Outputs { features: want.features && half.is_none(), ..want };
            let mut out = if rest == Outputs::default() {
                d3fields::FieldOutput { len: points.len(), ..Default::default() }
            } else {
                field.query(&points, rest)?
            };
            output::write_outputs(&common.out, &out, &[points.len()])?;
            if let Some((h, t)) = &half {
                let c = field.info().and_then(|i| i.feature_channels).unwrap_or(0);
                io::npy::write(&common.out.join("features.npy"), &[points.len(), c], h)?;
                out.timings += *t;
            }
            if let Some((s, k, _)) = &sim {
                io::npy::write(&common.out.join("similarity.npy"), &[points.len(), *k], s)?;
            }
            if timings {
                println!("{}", timings_json(load_ms, up, &out.timings, sim.as_ref().map(|s| s.2)));
            }
            Ok(())
        }
        Command::Grid { scene, lower, upper, step, common, timings } => {
            let want = outputs_of(common.outputs.as_deref());
            let grid = VoxelGrid::new(lower, upper, step)?;
            let (frame, mut field, load_ms) = open(&scene, &common)?;
            let up = field.upload(&frame)?.upload.as_secs_f64() * 1e3;
            let want = field.info().map_or(want, |i| want.available_in(i));
            let bar = progress(grid.len(), "cells");
            let out = field.query_grid(&grid, want, |done, _| bar.set_position(done as u64))?;
            bar.finish_and_clear();
            let shape = grid.shape();
            output::write_outputs(&common.out, &out, &shape)?;
            let meta = serde_json::json!({ "lower": lower.to_array(), "upper": upper.to_array(), "step": step, "shape": shape, "order": "x-major: index ix*ny*nz + iy*nz + iz, cell centres lower + step/2 + k*step" });
            io::write_json(&common.out.join("grid.json"), &meta)?;
            if timings {
                print_timings(load_ms, up, &out);
            }
            Ok(())
        }
        Command::Features { scene, model, bgr, backend, f16_model, f16, out } => {
            let precision = if f16_model { d3fields::VitPrecision::F16 } else { d3fields::VitPrecision::F32 };
            let model = d3fields::dinov2::Dinov2::load(&model)?.with_precision(precision);
            let engine = engine(backend)?;
            let order = if bgr { d3fields::dinov2::ChannelOrder::Bgr } else { d3fields::dinov2::ChannelOrder::Rgb };
            let on = model.prepare(&engine)?;
            let run = d3fields::app::features::write_features(&scene, &on, order, f16, &out)?;
            println!(
                "{} frames × {} views: {}-channel {} maps in {:.0} ms a frame ({}){}; scene written to {}",
                run.frames,
                run.views,
                run.channels,
                if f16 { "float16" } else { "float32" },
                run.per_frame.as_secs_f64() * 1e3,
                engine.describe(),
                if run.goal { ", and the goal image's" } else { "" },
                out.display()
            );
            Ok(())
        }
        Command::Associate { scene, frame, out } => {
            let scene = Scene::open(&scene)?;
            let frame = scene.frame(frame)?;
            let a = association::associate_in_scene(&scene, &frame)?;
            io::create_dir(&out)?;
            io::write_json(&out.join("instances.json"), &a.to_json())?;
            for (i, m) in a.masks.iter().enumerate() {
                d3fields::io::png::write_gray8(&out.join(format!("camera_{i}.png")), m.width, m.height, &m.labels)?;
            }
            for i in &a.instances {
                println!("{} {} views {:?} voxels {} confidence {:.3}", i.id, i.label, i.views, i.voxels, i.confidence);
            }
            Ok(())
        }
        Command::Rearrange {
            scene,
            goal,
            frames,
            task,
            dynamics,
            confirm_placed,
            reacquire_pushed,
            keypoints,
            samples,
            iters,
            seed,
            backend,
            features,
            out,
        } => {
            let model = model_of(&features)?;
            use d3fields::app::rearrange;
            use d3fields::rearrange::RearrangeSettings;
            let scene = Scene::open(&scene)?;
            let goal = match &goal {
                Some(dir) => d3fields::Goal::open(dir)?,
                None => scene.require_goal()?,
            };
            let ts = match &frames {
                None => scene.frames().to_vec(),
                Some(range) => {
                    let (first, last) = sequence::parse_frames(range)?;
                    sequence::frames_in(&scene, first, last)?
                }
            };
            let mut settings = RearrangeSettings {
                task: task.into(),
                push_model: dynamics,
                workspace: scene.workspace(),
                field: scene.field_params(),
                ..Default::default()
            };
            settings.keypoints.count = keypoints;
            settings.plan.mpc.samples = samples;
            settings.plan.mpc.iterations = iters;
            settings.plan.mpc.seed = seed;
            settings.policy.confirm_placed = confirm_placed;
            settings.policy.reacquire_pushed = reacquire_pushed;
            let engine = engine(backend)?;
            let bar = progress(ts.len(), "frames");
            let run = rearrange::run_with(&scene, &engine, goal, &ts, settings, model.as_ref(), |k| {
                bar.set_position(k as u64)
            })?;
            bar.finish_and_clear();
            let files = rearrange::write(&run, &out)?;
            let d = &run.decision;
            println!("backend {}; observed frames {:?}", engine.describe(), run.frames);
            for c in &d.candidates {
                println!(
                    "{} {}: goal cost {:.1} px², plan moves it {:.1} cm, turns it {:.0}°: {}",
                    c.id,
                    c.label,
                    c.goal_cost,
                    c.moved_m * 100.0,
                    c.turned_deg,
                    c.status.name()
                );
            }
            println!(
                "action {}: {}{}",
                d.id,
                d.action.kind(),
                d.action.object().map_or(String::new(), |o| format!(" object {o}"))
            );
            println!("because {}", d.reason);
            let observe: Vec<String> =
                run.observe_times.iter().map(|t| format!("{:.0}", t.as_secs_f64() * 1e3)).collect();
            println!("time: observations {} ms, decision {:.0} ms", observe.join(", "), d.time.as_secs_f64() * 1e3);
            for f in files {
                println!("wrote {}", f.display());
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
            dynamics,
            samples,
            horizon,
            iters,
            seed,
            keypoints,
            backend,
            features,
            out,
        } => {
            use d3fields::plan;
            let model = model_of(&features)?;
            let scene = Scene::open(&scene)?;
            let task = Task::from(task);
            let horizon = horizon.unwrap_or(task.default_horizon());
            let mpc = plan::mpc::MpcSettings { samples, horizon, iterations: iters, seed, ..Default::default() };
            let job = PlanJob {
                frame,
                goal,
                reference,
                object,
                task,
                push_model: dynamics,
                keypoints: KeypointParams { count: keypoints, ..Default::default() },
                settings: plan::PlanSettings { mpc, ..Default::default() },
            };
            let engine = engine(backend)?;
            let bar = progress(scene_plan::STAGES, "stages");
            let result =
                scene_plan::run_with(&scene, &engine, &job, model.as_ref(), |done| bar.set_position(done as u64))?;
            bar.finish_and_clear();
            let files = scene_plan::write(&result, &out)?;
            let p = &result.plan;
            let inst = &result.instances[p.object];
            let t = &p.timings;
            println!("backend {}; frame {}, object {} {}", engine.describe(), result.frame, inst.id, inst.label);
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
                "time {:.1} ms: matching {:.1}, sampling {:.1}, upload {:.1}, rollouts {:.1}{}, readback {:.1}, update {:.1}; {} host round trips",
                t.total.as_secs_f64() * 1e3,
                t.matching.as_secs_f64() * 1e3,
                t.mpc.sampling.as_secs_f64() * 1e3,
                t.mpc.rollout.upload.as_secs_f64() * 1e3,
                t.mpc.rollout.compute.as_secs_f64() * 1e3,
                t.mpc.rollout.kernel.map_or(String::new(), |k| format!(" (kernels {:.1})", k.as_secs_f64() * 1e3)),
                t.mpc.rollout.readback.as_secs_f64() * 1e3,
                t.mpc.update.as_secs_f64() * 1e3,
                t.mpc.round_trips
            );
            for f in files {
                println!("wrote {}", f.display());
            }
            Ok(())
        }
        Command::Track {
            scene,
            frames,
            instances,
            keypoints,
            candidates,
            step,
            iterations,
            pivot,
            backend,
            features,
            out,
        } => {
            let model = model_of(&features)?;
            let scene = Scene::open(&scene)?;
            let all = scene.frames();
            let frames = match frames {
                Some(f) => sequence::parse_frames(&f)?,
                None => (all.first().copied().unwrap_or(0), all.last().copied().unwrap_or(0)),
            };
            let source = match candidates {
                CandidatesArg::Cloud => CandidateSource::Cloud,
                CandidatesArg::Grid => {
                    let w = scene.config().workspace.ok_or("--candidates grid needs a workspace in scene.json")?;
                    CandidateSource::Grid { lower: w.min, upper: w.max }
                }
            };
            let pivot = match pivot {
                PivotArg::Centroid => Pivot::Centroid,
                PivotArg::Origin => Pivot::Origin,
            };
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
            let engine = engine(backend)?;
            let bar = progress(0, "frames");
            let seq = sequence::track_with(&scene, &engine, &options, model.as_ref(), |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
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
            println!("backend {}; initialised in {:.1} ms", engine.describe(), seq.init_time.as_secs_f64() * 1e3);
            for (f, t) in seq.frames.iter().enumerate() {
                let time = match f.checked_sub(1).and_then(|i| seq.frame_times.get(i)) {
                    Some(d) => format!(" in {:.1} ms", d.as_secs_f64() * 1e3),
                    None => String::new(),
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
        Command::Mesh { scene, surface, color, pca, out, closed, instances, evaluate, frames, timings } => {
            let scene = Scene::open(&scene)?;
            let engine = engine(surface.backend)?;
            let request = mesh::pipeline::MeshRequest {
                step: surface.step,
                color: color.into(),
                surface: if closed { mesh::Surface::Closed } else { mesh::Surface::Observed },
                instances,
            };
            let job = MeshJob { request, evaluate: evaluate.as_deref(), timings };
            let ts = match &frames {
                None => vec![surface.frame],
                Some(range) => {
                    let (first, last) = sequence::parse_frames(range)?;
                    let ts = sequence::frames_in(&scene, first, last)?;
                    io::create_dir(&out)?;
                    ts
                }
            };
            // Descriptor maps are read or computed only when the colouring uses them (PCA); with
            // DINOv2 on a GPU engine the field computes them on the device at upload.
            let model = match request.color {
                ColorMode::Pca => model_of(&surface.features)?,
                _ => model_path(&surface.features).map(|_| None)?,
            };
            let mut field = d3fields::app::device_field(&engine, scene.field_params(), model.as_ref())?;
            let on_device = field.descriptor_source().is_some();
            let read = |t: usize| -> AnyResult<d3fields::Frame> {
                Ok(d3fields::app::field_frame(&scene, t, request.layers(), model.as_ref(), on_device)?)
            };
            // One PCA for the whole sequence: loaded, or fitted on the first frame's mesh.
            let first = match pca.as_deref() {
                Some(p) => MeshPca::File(p),
                None => MeshPca::Fit,
            };
            if frames.is_none() {
                return mesh_frame(&scene, &mut field, (ts[0], &read), first, &out, &job).map(drop);
            }
            let bar = progress(ts.len(), "frames");
            let mut projection = None;
            for (i, &t) in ts.iter().enumerate() {
                let which = projection.as_ref().map_or(first, MeshPca::Given);
                let ply = out.join(format!("frame_{t}.ply"));
                let used = mesh_frame(&scene, &mut field, (t, &read), which, &ply, &job)?;
                projection = projection.or(used);
                bar.set_position(i as u64 + 1);
            }
            bar.finish_and_clear();
            Ok(())
        }
        Command::Correspond { scene, surface, view, pixel, top, out } => {
            refuse_goal_with_features(&surface, view)?;
            let (scene, frame, field) = open_surface(&scene, &surface)?;
            let query = correspond::source_descriptor(&scene, &frame, &field, view, pixel)?;
            let mesh = build_mesh(&scene, &frame, &field, surface.step)?;
            // The heat map: the similarity query (descriptors fused and reduced, never written).
            let sim = field.similarity(&mesh.positions, &query)?;
            io::create_dir(&out)?;
            let colors: Vec<[u8; 3]> = sim.iter().map(|&s| output::heat_color(s)).collect();
            let cameras = mesh::pipeline::cameras(&frame, scene.goal_camera()?);
            mesh::pipeline::write_files(&out.join("heat.ply"), &mesh, &colors, &[], &cameras)?;
            let matches: Vec<serde_json::Value> = correspond::top_matches(&mesh.positions, &sim, top, 0.02)
                .into_iter()
                .map(|(i, s)| serde_json::json!({ "position": mesh.positions[i].to_array(), "similarity": s }))
                .collect();
            for m in &matches {
                println!("{m}");
            }
            io::write_json(&out.join("matches.json"), &serde_json::json!({ "matches": matches }))?;
            Ok(())
        }
        Command::Pr { scene, surface, view, pixels, targets, radius, out } => {
            refuse_goal_with_features(&surface, view)?;
            let (scene, frame, field) = open_surface(&scene, &surface)?;
            let pixels: Vec<Vec2> =
                pixels.split(';').filter(|p| !p.trim().is_empty()).map(parse_vec2).collect::<Result<_, _>>()?;
            if pixels.is_empty() {
                return Err("--pixels names no pixel".into());
            }
            let targets = read_points(&targets)?;
            let queries = correspond::source_descriptors(&scene, &frame, &field, view, &pixels)?;
            let mesh = build_mesh(&scene, &frame, &field, surface.step)?;
            let f = field.query(&mesh.positions, Outputs::FEATURES)?;
            let sim =
                correspond::best_similarity(&queries, f.features.as_deref().unwrap_or_default(), f.feature_channels);
            let positive = correspond::positives(&mesh.positions, &targets, radius);
            let curve = correspond::precision_recall(&sim, &positive, &correspond::default_thresholds());
            curve.write(&out)?;
            println!(
                "{{\"auc\": {:.4}, \"positives\": {}, \"points\": {}}}",
                curve.auc,
                positive.iter().filter(|&&p| p).count(),
                positive.len()
            );
            Ok(())
        }
        Command::Dynamics { command: DynamicsCommand::Eval { model, episodes, horizon } } => {
            use d3fields::plan::dynamics::{prediction_errors_by_object, LearnedPush, PredictionError, Push};
            let learned = LearnedPush::open(&model)?;
            let episodes = d3fields::scene::episodes::PushEpisode::read_dir(&episodes)?;
            let (l, learned_by) = prediction_errors_by_object(&learned, &episodes, horizon);
            let (a, analytic_by) = prediction_errors_by_object(&Push::default(), &episodes, horizon);
            // The errors of the learned model `l` and the rule `a` on one set of episodes, mm.
            let errors = |l: &PredictionError, a: &PredictionError| {
                let mm = |m: f64| (m * 1e4).round() / 10.0;
                serde_json::json!({"learned_mm": mm(l.one_step), "analytic_mm": mm(a.one_step), "steps": l.steps,
                    "learned_multi_mm": mm(l.multi_step), "analytic_multi_mm": mm(a.multi_step),
                    "rigid_fit_mm": mm(l.fit_one_step), "rigid_fit_multi_mm": mm(l.fit_multi_step),
                    "truth_steps": l.truth_steps, "learned_truth_mm": mm(l.truth_one_step),
                    "analytic_truth_mm": mm(a.truth_one_step), "tracking_mm": mm(l.tracking_one_step)})
            };
            let by_object: serde_json::Map<String, serde_json::Value> =
                learned_by.iter().zip(&analytic_by).map(|((label, l), (_, a))| (label.clone(), errors(l, a))).collect();
            let mut all = errors(&l, &a);
            all["horizon"] = horizon.into();
            all["windows"] = l.windows.into();
            all["by_object"] = by_object.into();
            println!("{all}");
            Ok(())
        }
        Command::Demo { scene, frame, out, step, backend, features } => {
            let choice = backend_choice(backend)?;
            let (features, precision) = match model_path(&features)? {
                Some((path, precision)) => (Some(PathBuf::from(path)), precision),
                None => (None, d3fields::VitPrecision::F32),
            };
            let options = DemoOptions { scene, frame, out, step, backend: choice, features, precision };
            let report = demo::run(&options)?;
            if let Some(note) = &report.note {
                eprintln!("warning: {note}");
            }
            print!("{report}");
            Ok(())
        }
    }
}

/// Mesa's device-select layer (an implicit Vulkan layer of `mesa-vulkan-drivers`) connects to
/// a display to rank GPUs and prints "error: XDG_RUNTIME_DIR is invalid or not set" where there
/// is none. The engine chooses its adapter itself and needs no display, so the layer is turned
/// off (its own switch, `NODEVICE_SELECT=1`) unless the user set that variable. Called first
/// thing in `main`, before any thread exists.
fn quiet_device_select() {
    if std::env::var_os("NODEVICE_SELECT").is_none() {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

fn main() -> ExitCode {
    quiet_device_select();
    // Before any thread exists: SIGINT/SIGTERM remove the partial outputs and exit.
    d3fields::app::interrupt::install();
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
