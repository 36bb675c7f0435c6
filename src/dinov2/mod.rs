//! Pixels in: DINOv2 descriptor maps computed by the engine from colour images, as the public
//! implementation's `fusion.py` computes them with the authors' model (torch hub
//! `dinov2_vit{s,b,l,g}14[_reg]`, float32): each view resized to `(H // 10 · 14, W // 10 · 14)`
//! with PIL's bilinear filter, ImageNet mean/std, the ViT's last block's patch tokens after the
//! final LayerNorm (`x_norm_patchtokens`) as an `(H / 10) × (W / 10) × C` map.
//!
//! Weights are read, never downloaded, from a safetensors file in either layout: the authors'
//! checkpoint names (`blocks.i.attn.qkv`, `ls1.gamma`; what `python -m d3fields.tools
//! convert-dinov2 IN.pth OUT.safetensors` writes from their `.pth`) or Hugging Face's
//! `facebook/dinov2-*` names (`encoder.layer.i.attention.attention.{query,key,value}`,
//! `layer_scale1.lambda1`, with the `config.json` beside it giving the head count). A missing or
//! mismatched file is a [`Dinov2Error`] naming the file, the tensor and the shapes.
//!
//! The forward pass is the engine's vision-transformer kernel (`kernel::vit`, `shaders/vit.wgsl`
//! and its CPU twin). [`Dinov2::features`] and the other methods of [`Dinov2`] run it on the host
//! (the CPU backend: a packed AVX-512 SGEMM, or `matrixmultiply`'s on CPUs without it, over the
//! rayon pool). [`Dinov2::prepare`] puts the model on any engine ([`OnEngine`]); on a GPU engine
//! [`OnEngine::upload`] computes a frame's maps there and hands them to the fusion without
//! leaving the device. The preprocessing (PIL's resize, which must match byte for byte, and the
//! normalisation) and the positional embedding's interpolation run on the host.
//!
//! **May import:** `frame`, `goal`, `scene` (the safetensors reader), `kernel`, `engine` and
//! `field` (the model runs through the engine's kernel).

pub mod resample;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use crate::engine::{Engine, Vit, VitBatch, VitBlock, VitPrecision, VitShape, VitWeights};
use crate::field::{DescriptorSource, Field, Layers, Upload, UploadTimings};
use crate::frame::{AttributeMap, Frame};
use crate::goal::Goal;
use crate::io::safetensors::{self, Tensor};
use crate::io::FileError;
use crate::kernel::vit::PATCH_VALUES;
use crate::kernel::{FieldError, Projection};

/// ImageNet's per-channel mean (RGB), as torchvision's `Normalize` takes it.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet's per-channel standard deviation (RGB).
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];
/// The patch size of every released model.
pub const PATCH: usize = 14;
/// The model input is the image's size divided by this and times [`PATCH`]: one descriptor per
/// 10 × 10 pixels of the image.
pub const PIXELS_PER_DESCRIPTOR: usize = 10;
/// The LayerNorm epsilon of every block and of the final norm.
pub const EPS: f32 = 1e-6;

/// The command that converts the authors' checkpoint, named in errors.
pub const CONVERT: &str = "python -m d3fields.tools convert-dinov2 IN.pth OUT.safetensors";

/// The order of the colour channels the model is fed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ChannelOrder {
    /// Red, green, blue: the order the model was trained on (the default).
    #[default]
    Rgb,
    /// Blue, green, red: what the public implementation feeds it (its frames come from OpenCV),
    /// normalised with the RGB mean and deviation all the same.
    Bgr,
}

/// Why a model cannot be loaded or run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Dinov2Error {
    /// The weights file cannot be read (missing, unreadable, not safetensors, neither layout).
    #[error("{0}; the authors' .pth converts with `{CONVERT}`")]
    File(FileError),
    /// A tensor the model needs is absent.
    #[error("{}: no tensor '{tensor}' ({layout} layout); the authors' .pth converts with `{CONVERT}`", path.display())]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// The layout the file was read as.
        layout: &'static str,
    },
    /// A tensor has another shape than the model's configuration needs.
    #[error("{}: tensor '{tensor}' is {found:?}, expected {expected:?}", path.display())]
    Shape {
        /// The file.
        path: PathBuf,
        /// The tensor.
        tensor: String,
        /// Its shape.
        found: Vec<usize>,
        /// The shape needed.
        expected: Vec<usize>,
    },
    /// The configuration cannot be found or is inconsistent.
    #[error("{}: {problem}", path.display())]
    Config {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// An image the model cannot take.
    #[error("image: {0}")]
    Image(String),
    /// The engine could not run the model (a device error, a bad projection).
    #[error(transparent)]
    Engine(#[from] FieldError),
}

impl Dinov2Error {
    /// Its [`crate::ErrorKind`]: the engine's for an engine error, else the caller's input.
    pub fn kind(&self) -> crate::kernel::ErrorKind {
        match self {
            Self::Engine(e) => e.kind(),
            _ => crate::kernel::ErrorKind::Input,
        }
    }
}

/// A model's configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    /// Embedding width C (384, 768, 1024, 1536 for S, B, L, g).
    pub width: usize,
    /// Blocks.
    pub depth: usize,
    /// Attention heads.
    pub heads: usize,
    /// The MLP's hidden width.
    pub hidden: usize,
    /// Register tokens (0, or 4 for the `_reg` variants).
    pub registers: usize,
    /// The side of the trained positional-embedding grid (37 for 518-pixel training).
    pub grid: usize,
    /// Interpolation offset of the positional embedding (0.1 plain, 0 with registers).
    pub interpolate_offset: f64,
    /// Antialiased interpolation (the register variants).
    pub interpolate_antialias: bool,
}

impl Config {
    /// The shape the engine's kernel checks the weights against.
    pub fn shape(&self) -> VitShape {
        VitShape { width: self.width, heads: self.heads, hidden: self.hidden, registers: self.registers }
    }
}

/// The DINOv2 schemes of a descriptor-source value (the command line's, the simulator's and the
/// dataset job's `--features`) and the precision each holds the model at: `dinov2:PATH` float32,
/// `dinov2-f16:PATH` float16 weights and activations.
pub const FEATURE_SCHEMES: [(&str, VitPrecision); 2] =
    [("dinov2:", VitPrecision::F32), ("dinov2-f16:", VitPrecision::F16)];

/// The weights path and precision of a `dinov2:PATH` or `dinov2-f16:PATH` value
/// ([`FEATURE_SCHEMES`]), none for any other value (each application names its own others).
pub fn feature_spec(spec: &str) -> Option<(&str, VitPrecision)> {
    FEATURE_SCHEMES.iter().find_map(|(scheme, p)| spec.strip_prefix(scheme).map(|path| (path, *p)))
}

/// A DINOv2 ViT/14 with its weights, ready to run (cheap to clone: clones share the weights),
/// and the precision engines hold it at ([`Self::with_precision`]; float32 unless set).
#[derive(Debug, Clone)]
pub struct Dinov2 {
    inner: Arc<Model>,
    precision: VitPrecision,
}

/// The class token's positional embedding and a grid's.
type Positions = (Vec<f32>, Vec<f32>);

#[derive(Debug)]
struct Model {
    config: Config,
    weights: VitWeights,
    /// The trained positional embedding (`(grid² + 1) × C`: the class token's, then the grid).
    pos: Vec<f32>,
    /// The model on a CPU engine, made at the first host call.
    host: OnceLock<Arc<Vit>>,
    /// Its preparations on engines ([`Dinov2::prepare_with`]) and their precisions, held weakly:
    /// preparing again on the same engine at the same precision while one lives shares it.
    prepared: std::sync::Mutex<Vec<(VitPrecision, std::sync::Weak<Vit>)>>,
    /// The positional embedding interpolated to each grid met so far (a camera's frames all
    /// have one: it is interpolated once, not every frame).
    grids: std::sync::Mutex<BTreeMap<(usize, usize), Arc<Positions>>>,
}

/// The heads of the released models by width (head width 64).
fn heads_by_width(width: usize) -> Option<usize> {
    match width {
        384 => Some(6),
        768 => Some(12),
        1024 => Some(16),
        1536 => Some(24),
        _ => None,
    }
}

/// The two layouts' names for each tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    Authors,
    HuggingFace,
}

impl Layout {
    fn name(self) -> &'static str {
        match self {
            Self::Authors => "the authors'",
            Self::HuggingFace => "Hugging Face's",
        }
    }
}

struct Reader<'a> {
    path: &'a Path,
    tensors: BTreeMap<String, Tensor>,
    layout: Layout,
}

impl Reader<'_> {
    fn take(&mut self, name: &str, expected: &[usize]) -> Result<Vec<f32>, Dinov2Error> {
        let t = self.tensors.remove(name).ok_or_else(|| Dinov2Error::MissingTensor {
            path: self.path.to_path_buf(),
            tensor: name.to_string(),
            layout: self.layout.name(),
        })?;
        // Leading 1s (a batch axis) are shape-alike: [1, 1, C] and [C] hold the same values.
        let squeeze = |s: &[usize]| s.iter().copied().skip_while(|&d| d == 1).collect::<Vec<_>>();
        if squeeze(&t.shape) != squeeze(expected) {
            return Err(Dinov2Error::Shape {
                path: self.path.to_path_buf(),
                tensor: name.to_string(),
                found: t.shape,
                expected: expected.to_vec(),
            });
        }
        Ok(t.values)
    }

    fn pair(&mut self, name: &str, w: &[usize], b: &[usize]) -> Result<(Vec<f32>, Vec<f32>), Dinov2Error> {
        Ok((self.take(&format!("{name}.weight"), w)?, self.take(&format!("{name}.bias"), b)?))
    }
}

impl Dinov2 {
    /// Loads a model from a safetensors file in the authors' or Hugging Face's layout (see the
    /// module doc). The configuration comes from the file's metadata (`num_heads`,
    /// `num_register_tokens`, `interpolate_offset`, `interpolate_antialias`, which the
    /// conversion writes), else a `config.json` beside it (Hugging Face), else the released
    /// models' head count for the width; the rest from the tensors' shapes.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, Dinov2Error> {
        let path = path.as_ref();
        let file = |problem: String| Dinov2Error::File(FileError::format(path, problem));
        let bytes = crate::io::read(path).map_err(Dinov2Error::File)?;
        let (tensors, meta) =
            safetensors::read_with_metadata(&bytes, &path.display().to_string()).map_err(Dinov2Error::File)?;
        let layout = if tensors.contains_key("cls_token") {
            Layout::Authors
        } else if tensors.contains_key("embeddings.cls_token") {
            Layout::HuggingFace
        } else {
            return Err(file(
                "neither a DINOv2 checkpoint in the authors' layout (cls_token) nor in Hugging Face's \
                 (embeddings.cls_token)"
                    .into(),
            ));
        };
        let config = Self::read_config(path, &tensors, &meta, layout)?;
        let mut r = Reader { path, tensors, layout };
        Self::from_reader(&mut r, config)
    }

    fn read_config(
        path: &Path,
        tensors: &BTreeMap<String, Tensor>,
        meta: &BTreeMap<String, String>,
        layout: Layout,
    ) -> Result<Config, Dinov2Error> {
        let bad = |problem: String| Dinov2Error::Config { path: path.to_path_buf(), problem };
        let (cls, pos, fc1, block_prefix, registers) = match layout {
            Layout::Authors => ("cls_token", "pos_embed", "blocks.0.mlp.fc1.weight", "blocks.", "register_tokens"),
            Layout::HuggingFace => (
                "embeddings.cls_token",
                "embeddings.position_embeddings",
                "encoder.layer.0.mlp.fc1.weight",
                "encoder.layer.",
                "embeddings.register_tokens",
            ),
        };
        let width = *tensors[cls].shape.last().ok_or_else(|| bad(format!("'{cls}' has no shape")))?;
        let depth = (0..).take_while(|i| tensors.keys().any(|k| k.starts_with(&format!("{block_prefix}{i}.")))).count();
        if depth == 0 {
            return Err(bad(format!("no blocks ({block_prefix}0.…)")));
        }
        if tensors.keys().any(|k| k.contains("mlp.w12")) {
            return Err(bad("a SwiGLU MLP (ViT-g/14): only the MLP models (ViT-S, B, L/14) are run".into()));
        }
        let hidden = tensors.get(fc1).map(|t| t.shape[0]).ok_or_else(|| bad(format!("no tensor '{fc1}'")))?;
        let tokens = tensors.get(pos).map(|t| t.shape.iter().rev().nth(1).copied().unwrap_or(0)).unwrap_or(0);
        let grid = ((tokens.saturating_sub(1)) as f64).sqrt().round() as usize;
        if grid * grid + 1 != tokens {
            return Err(bad(format!("'{pos}' holds {tokens} tokens, not a square grid and a class token")));
        }
        let regs = tensors.get(registers).map(|t| t.shape.iter().rev().nth(1).copied().unwrap_or(0)).unwrap_or(0);
        // Hugging Face keeps the configuration beside the weights.
        let side: Option<serde_json::Value> = [path.with_extension("json"), path.with_file_name("config.json")]
            .iter()
            .find(|p| p.is_file())
            .and_then(|p| serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok());
        let parse = |key: &str| -> Result<Option<f64>, Dinov2Error> {
            match meta.get(key) {
                Some(v) => match v.as_str() {
                    "True" | "true" => Ok(Some(1.0)),
                    "False" | "false" => Ok(Some(0.0)),
                    v => v.parse().map(Some).map_err(|_| bad(format!("metadata {key} = {v:?} is not a number"))),
                },
                None => Ok(None),
            }
        };
        let heads = match parse("num_heads")? {
            Some(h) => h as usize,
            None => match side.as_ref().and_then(|c| c.get("num_attention_heads")?.as_u64()) {
                Some(h) => h as usize,
                None => heads_by_width(width).ok_or_else(|| {
                    bad(format!(
                        "width {width} is no released model's and neither the metadata (num_heads) nor a \
                         config.json beside it gives the head count"
                    ))
                })?,
            },
        };
        if heads == 0 || !width.is_multiple_of(heads) {
            return Err(bad(format!("{heads} heads do not divide the width {width}")));
        }
        // The hub's configurations: offset 0.1 without antialias for the plain models, offset 0
        // with antialias for the register variants.
        let offset = parse("interpolate_offset")?.unwrap_or(if regs > 0 { 0.0 } else { 0.1 });
        let antialias = parse("interpolate_antialias")?.map(|v| v != 0.0).unwrap_or(regs > 0);
        Ok(Config {
            width,
            depth,
            heads,
            hidden,
            registers: regs,
            grid,
            interpolate_offset: offset,
            interpolate_antialias: antialias,
        })
    }

    fn from_reader(r: &mut Reader<'_>, config: Config) -> Result<Self, Dinov2Error> {
        let (c, h) = (config.width, config.hidden);
        let hf = r.layout == Layout::HuggingFace;
        let n = |a: &str, b: &str| if hf { b.to_string() } else { a.to_string() };
        let patch =
            r.pair(&n("patch_embed.proj", "embeddings.patch_embeddings.projection"), &[c, 3, PATCH, PATCH], &[c])?;
        let cls = r.take(&n("cls_token", "embeddings.cls_token"), &[1, 1, c])?;
        let pos = r.take(&n("pos_embed", "embeddings.position_embeddings"), &[1, config.grid * config.grid + 1, c])?;
        let registers = if config.registers > 0 {
            r.take(&n("register_tokens", "embeddings.register_tokens"), &[1, config.registers, c])?
        } else {
            Vec::new()
        };
        let mut blocks = Vec::with_capacity(config.depth);
        for i in 0..config.depth {
            let block = if hf {
                let p = format!("encoder.layer.{i}.");
                let (qw, qb) = r.pair(&format!("{p}attention.attention.query"), &[c, c], &[c])?;
                let (kw, kb) = r.pair(&format!("{p}attention.attention.key"), &[c, c], &[c])?;
                let (vw, vb) = r.pair(&format!("{p}attention.attention.value"), &[c, c], &[c])?;
                VitBlock {
                    norm1: r.pair(&format!("{p}norm1"), &[c], &[c])?,
                    qkv: ([qw, kw, vw].concat(), [qb, kb, vb].concat()),
                    proj: r.pair(&format!("{p}attention.output.dense"), &[c, c], &[c])?,
                    ls1: r.take(&format!("{p}layer_scale1.lambda1"), &[c])?,
                    norm2: r.pair(&format!("{p}norm2"), &[c], &[c])?,
                    fc1: r.pair(&format!("{p}mlp.fc1"), &[h, c], &[h])?,
                    fc2: r.pair(&format!("{p}mlp.fc2"), &[c, h], &[c])?,
                    ls2: r.take(&format!("{p}layer_scale2.lambda1"), &[c])?,
                }
            } else {
                let p = format!("blocks.{i}.");
                VitBlock {
                    norm1: r.pair(&format!("{p}norm1"), &[c], &[c])?,
                    qkv: r.pair(&format!("{p}attn.qkv"), &[3 * c, c], &[3 * c])?,
                    proj: r.pair(&format!("{p}attn.proj"), &[c, c], &[c])?,
                    ls1: r.take(&format!("{p}ls1.gamma"), &[c])?,
                    norm2: r.pair(&format!("{p}norm2"), &[c], &[c])?,
                    fc1: r.pair(&format!("{p}mlp.fc1"), &[h, c], &[h])?,
                    fc2: r.pair(&format!("{p}mlp.fc2"), &[c, h], &[c])?,
                    ls2: r.take(&format!("{p}ls2.gamma"), &[c])?,
                }
            };
            blocks.push(block);
        }
        let norm = r.pair(&n("norm", "layernorm"), &[c], &[c])?;
        Ok(Self::assemble(config, VitWeights { shape: config.shape(), patch, cls, registers, blocks, norm }, pos))
    }

    /// A model of `config` with random weights (a seeded normal, the scale of trained ones):
    /// for benchmarks and memory figures where no checkpoint ships.
    pub fn random(config: Config, seed: u64) -> Self {
        let (c, h) = (config.width, config.hidden);
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut v = |n: usize, std: f32| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    // xorshift64*, two uniforms → one normal (Box–Muller).
                    let mut u = || {
                        state ^= state >> 12;
                        state ^= state << 25;
                        state ^= state >> 27;
                        ((state.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 40) as f32 + 0.5) / (1u64 << 24) as f32
                    };
                    let (a, b) = (u(), u());
                    (-2.0 * a.ln()).sqrt() * (std::f32::consts::TAU * b).cos() * std
                })
                .collect()
        };
        let ones = |n: usize| vec![1.0; n];
        let s = (c as f32).powf(-0.5);
        let blocks = (0..config.depth)
            .map(|_| VitBlock {
                norm1: (ones(c), vec![0.0; c]),
                qkv: (v(3 * c * c, s), v(3 * c, 0.02)),
                proj: (v(c * c, s), v(c, 0.02)),
                ls1: v(c, 0.1),
                norm2: (ones(c), vec![0.0; c]),
                fc1: (v(h * c, s), v(h, 0.02)),
                fc2: (v(c * h, (h as f32).powf(-0.5)), v(c, 0.02)),
                ls2: v(c, 0.1),
            })
            .collect();
        let patch = (v(c * PATCH_VALUES, 0.02), v(c, 0.02));
        let cls = v(c, 0.02);
        let pos = v((config.grid * config.grid + 1) * c, 0.02);
        let registers = v(config.registers * c, 0.02);
        let weights =
            VitWeights { shape: config.shape(), patch, cls, registers, blocks, norm: (ones(c), vec![0.0; c]) };
        Self::assemble(config, weights, pos)
    }

    fn assemble(config: Config, weights: VitWeights, pos: Vec<f32>) -> Self {
        Self {
            inner: Arc::new(Model {
                config,
                weights,
                pos,
                host: OnceLock::new(),
                prepared: Default::default(),
                grids: Default::default(),
            }),
            precision: VitPrecision::F32,
        }
    }

    /// The configuration of a released model: `"vits14"`, `"vitb14"`, `"vitl14"`, each with
    /// `_reg` for its 4-register variant (the hub's names without `dinov2_`). ViT-g/14, whose
    /// MLP is SwiGLU, is not run by this path.
    pub fn released(name: &str) -> Option<Config> {
        let (base, reg) = match name.strip_suffix("_reg") {
            Some(b) => (b, true),
            None => (name, false),
        };
        let (width, depth) = match base {
            "vits14" => (384, 12),
            "vitb14" => (768, 12),
            "vitl14" => (1024, 24),
            _ => return None,
        };
        Some(Config {
            width,
            depth,
            heads: heads_by_width(width)?,
            hidden: 4 * width,
            registers: if reg { 4 } else { 0 },
            grid: 37,
            interpolate_offset: if reg { 0.0 } else { 0.1 },
            interpolate_antialias: reg,
        })
    }

    /// Bytes the weights take as loaded (float32, unpacked). The host path holds a packed copy
    /// besides (about as much again, from the first host call), a GPU engine one on the device.
    pub fn weight_bytes(&self) -> usize {
        let w = &self.inner.weights;
        let pair = |p: &(Vec<f32>, Vec<f32>)| p.0.len() + p.1.len();
        let blocks: usize = w
            .blocks
            .iter()
            .map(|b| {
                pair(&b.norm1)
                    + pair(&b.qkv)
                    + pair(&b.proj)
                    + b.ls1.len()
                    + pair(&b.norm2)
                    + pair(&b.fc1)
                    + pair(&b.fc2)
                    + b.ls2.len()
            })
            .sum();
        4 * (blocks + pair(&w.patch) + w.cls.len() + w.registers.len() + pair(&w.norm) + self.inner.pos.len())
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.inner.config
    }

    /// The weights as the engine's kernel takes them (`Engine::prepare_vit`; the positional
    /// embedding is a batch's, interpolated by [`Self::batch`]).
    pub fn weights(&self) -> &VitWeights {
        &self.inner.weights
    }

    /// The model input size `(width, height)` for an image of `width × height` pixels, and the
    /// descriptor map's `(columns, rows)`.
    pub fn input_size(width: usize, height: usize) -> ((usize, usize), (usize, usize)) {
        let (gw, gh) = (width / PIXELS_PER_DESCRIPTOR, height / PIXELS_PER_DESCRIPTOR);
        ((gw * PATCH, gh * PATCH), (gw, gh))
    }

    /// The public implementation's preprocessing of an `height × width × 3` RGB image: PIL's
    /// bilinear resize to the model input, `order` applied, `/255`, ImageNet mean and deviation;
    /// a `3 × H' × W'` (channels first) tensor.
    pub fn preprocess(
        image: &[u8],
        width: usize,
        height: usize,
        order: ChannelOrder,
    ) -> Result<(Vec<f32>, usize, usize), Dinov2Error> {
        if image.len() != width * height * 3 {
            return Err(Dinov2Error::Image(format!("{} bytes are not a {width} × {height} RGB image", image.len())));
        }
        let ((iw, ih), _) = Self::input_size(width, height);
        if iw == 0 || ih == 0 {
            return Err(Dinov2Error::Image(format!(
                "{width} × {height} pixels: the model needs at least {PIXELS_PER_DESCRIPTOR} a side"
            )));
        }
        let resized = resample::resize_rgb8(image, width, height, iw, ih);
        let mut out = vec![0f32; 3 * iw * ih];
        for (i, px) in resized.chunks_exact(3).enumerate() {
            for c in 0..3 {
                let src = match order {
                    ChannelOrder::Rgb => c,
                    ChannelOrder::Bgr => 2 - c,
                };
                out[c * iw * ih + i] = (px[src] as f32 / 255.0 - MEAN[c]) / STD[c];
            }
        }
        Ok((out, iw, ih))
    }

    /// The descriptor map of one `height × width × 3` RGB image: `(height / 10) × (width / 10)
    /// × C`, the public implementation's (on the host).
    pub fn features(
        &self,
        image: &[u8],
        width: usize,
        height: usize,
        order: ChannelOrder,
    ) -> Result<AttributeMap, Dinov2Error> {
        self.host()?.features(image, width, height, order)
    }

    /// The descriptor maps of several `height × width × 3` RGB images of one size, computed as
    /// one batch on the host, with where the time went.
    pub fn features_batch(
        &self,
        images: &[&[u8]],
        width: usize,
        height: usize,
        order: ChannelOrder,
    ) -> Result<(Vec<AttributeMap>, Timings), Dinov2Error> {
        self.host()?.features_batch(images, width, height, order)
    }

    /// `frame` with every view's descriptor map computed from its colour image on the host
    /// (replacing any recorded map): the frame the public implementation fuses. Every view
    /// needs colour.
    pub fn frame_features(&self, frame: &Frame, order: ChannelOrder) -> Result<Frame, Dinov2Error> {
        self.host()?.frame_features(frame, order)
    }

    /// `goal` with its descriptor map computed from the goal image (replacing the recorded one),
    /// so it matches frames whose maps this model computed.
    pub fn goal_features(&self, goal: &Goal, order: ChannelOrder) -> Result<Goal, Dinov2Error> {
        self.host()?.goal_features(goal, order)
    }

    /// The descriptor map of a colour map as frames and goals hold it (RGB in [0, 1]).
    pub fn color_features(&self, color: &AttributeMap, order: ChannelOrder) -> Result<AttributeMap, Dinov2Error> {
        self.host()?.color_features(color, order)
    }

    /// The same model (the same weights, shared) held by engines at `precision`: what
    /// [`Self::prepare`] and every call that prepares it for an engine (a field's descriptor
    /// source, a rearrangement session, the command line's `dinov2-f16:PATH`) use. The model's
    /// own host calls ([`Self::features_batch`] and the like) stay float32.
    pub fn with_precision(&self, precision: VitPrecision) -> Self {
        Self { inner: self.inner.clone(), precision }
    }

    /// The precision engines hold the model at ([`Self::with_precision`]).
    pub fn precision(&self) -> VitPrecision {
        self.precision
    }

    /// The model on `engine` at its precision ([`Self::with_precision`]): its weights packed
    /// (CPU) or uploaded (GPU) once, for every batch and frame after.
    pub fn prepare(&self, engine: &Engine) -> Result<OnEngine, Dinov2Error> {
        self.prepare_with(engine, self.precision)
    }

    /// [`Self::prepare`] at a precision: [`VitPrecision::F16Weights`] holds the matrices as
    /// float16 (ViT-L/14's 1.2 GB of weights in 0.6 GB), [`VitPrecision::F16`] the activations
    /// between kernels too (ViT-L/14's at 4 views of 672 × 896 in 358 MB instead of 585 MB), on
    /// every engine the same rounded values. While an earlier preparation on the same engine
    /// (or a clone of it) at the same precision lives, this one shares its weights: a command
    /// that computes the goal image's map and then the frames' uploads them once.
    pub fn prepare_with(&self, engine: &Engine, precision: VitPrecision) -> Result<OnEngine, Dinov2Error> {
        // A poisoned lock only means another thread panicked: prepare afresh.
        let live = self.inner.prepared.lock().ok().and_then(|mut list| {
            list.retain(|(_, vit)| vit.strong_count() > 0);
            list.iter()
                .filter(|(p, _)| *p == precision)
                .filter_map(|(_, vit)| vit.upgrade())
                .find(|vit| vit.check_engine(engine).is_ok())
        });
        let vit = match live {
            Some(vit) => vit,
            None => {
                let vit = Arc::new(engine.prepare_vit_with(&self.inner.weights, precision)?);
                if let Ok(mut list) = self.inner.prepared.lock() {
                    list.push((precision, Arc::downgrade(&vit)));
                }
                vit
            }
        };
        Ok(OnEngine { model: self.clone(), vit })
    }

    /// The model on the CPU engine of the host path, prepared at the first call.
    fn host(&self) -> Result<OnEngine, Dinov2Error> {
        let vit = match self.inner.host.get() {
            Some(v) => v,
            None => {
                let v = Arc::new(Engine::cpu().prepare_vit(&self.inner.weights)?);
                // A racing thread's copy wins; this one is dropped.
                let _ = self.inner.host.set(v);
                self.inner.host.get().ok_or(FieldError::NoVit)?
            }
        };
        Ok(OnEngine { model: self.clone(), vit: vit.clone() })
    }

    /// [`Self::interpolate`] for a grid, computed at its first use and kept.
    fn positions(&self, rows: usize, cols: usize) -> Arc<Positions> {
        // A poisoned lock only means another thread panicked mid-insert: recompute.
        if let Some(p) = self.inner.grids.lock().ok().and_then(|g| g.get(&(rows, cols)).cloned()) {
            return p;
        }
        let p = Arc::new(self.interpolate(rows, cols));
        if let Ok(mut g) = self.inner.grids.lock() {
            g.insert((rows, cols), p.clone());
        }
        p
    }

    /// The positional embedding of the class token and of a `rows × cols` patch grid (the
    /// authors' `interpolate_pos_encoding`).
    fn interpolate(&self, rows: usize, cols: usize) -> Positions {
        let config = &self.inner.config;
        let (c, m) = (config.width, config.grid);
        let cls = self.inner.pos[..c].to_vec();
        let grid = &self.inner.pos[c..];
        if rows == m && cols == m {
            return (cls, grid.to_vec());
        }
        let off = config.interpolate_offset;
        let patch = if config.interpolate_antialias {
            resample::bicubic_antialiased(grid, (m, m, c), (rows, cols))
        } else {
            // The scale factor the authors pass (with offset 0 it is the plain size ratio).
            let scale = ((rows as f64 + off) / m as f64, (cols as f64 + off) / m as f64);
            resample::bicubic_scaled(grid, (m, m, c), (rows, cols), scale)
        };
        (cls, patch)
    }

    /// The kernel's batch of images of one size: each preprocessed, its 14 × 14 patches
    /// unfolded (channel, row, column order of the convolution's weight), and the positional
    /// embedding interpolated to the grid.
    pub fn batch(
        &self,
        images: &[&[u8]],
        width: usize,
        height: usize,
        order: ChannelOrder,
    ) -> Result<VitBatch, Dinov2Error> {
        let ((iw, ih), (cols, rows)) = Self::input_size(width, height);
        let n_patch = rows * cols;
        let mut columns = vec![0f32; images.len() * n_patch * PATCH_VALUES];
        for (v, img) in images.iter().enumerate() {
            let (x, _, _) = Self::preprocess(img, width, height, order)?;
            for py in 0..rows {
                for px in 0..cols {
                    let dst = &mut columns[((v * rows + py) * cols + px) * PATCH_VALUES..][..PATCH_VALUES];
                    for ch in 0..3 {
                        for ky in 0..PATCH {
                            let src = &x[ch * iw * ih + (py * PATCH + ky) * iw + px * PATCH..][..PATCH];
                            dst[(ch * PATCH + ky) * PATCH..][..PATCH].copy_from_slice(src);
                        }
                    }
                }
            }
        }
        let positions = self.positions(rows, cols);
        let (cls_pos, pos) = (positions.0.clone(), positions.1.clone());
        Ok(VitBatch { views: images.len(), rows, cols, columns, cls_pos, pos })
    }

    /// A frame's views as batches of one image size each, with the views each holds.
    fn frame_batches(&self, frame: &Frame, order: ChannelOrder) -> Result<Vec<(Vec<usize>, VitBatch)>, Dinov2Error> {
        let mut pixels = Vec::with_capacity(frame.views().len());
        let mut by_size: BTreeMap<(usize, usize), Vec<usize>> = BTreeMap::new();
        for (i, v) in frame.views().iter().enumerate() {
            let color = v.color.as_ref().ok_or_else(|| {
                Dinov2Error::Image(format!("view {i} has no colour image to compute descriptors from"))
            })?;
            pixels.push(rgb8(color));
            by_size.entry((color.width as usize, color.height as usize)).or_default().push(i);
        }
        by_size
            .into_iter()
            .map(|((w, h), views)| {
                let imgs: Vec<&[u8]> = views.iter().map(|&i| pixels[i].as_slice()).collect();
                Ok((views, self.batch(&imgs, w, h, order)?))
            })
            .collect()
    }
}

/// A DINOv2 model prepared on an engine ([`Dinov2::prepare`]).
#[derive(Debug)]
pub struct OnEngine {
    model: Dinov2,
    vit: Arc<Vit>,
}

impl OnEngine {
    /// The model.
    pub fn model(&self) -> &Dinov2 {
        &self.model
    }

    /// The engine it runs on.
    pub fn engine(&self) -> &Engine {
        self.vit.engine()
    }

    /// The descriptor maps of several `height × width × 3` RGB images of one size, computed as
    /// one batch on the engine and read back to the host.
    pub fn features_batch(
        &self,
        images: &[&[u8]],
        width: usize,
        height: usize,
        order: ChannelOrder,
    ) -> Result<(Vec<AttributeMap>, Timings), Dinov2Error> {
        if images.is_empty() {
            return Ok((Vec::new(), Timings::default()));
        }
        let start = std::time::Instant::now();
        let batch = self.model.batch(images, width, height, order)?;
        let prepared = start.elapsed();
        let (tokens, mut t) = self.vit.tokens(&batch)?;
        t.embed += prepared;
        t.total += prepared;
        let c = self.model.config().width;
        Ok((tokens.into_iter().map(|m| AttributeMap::new(batch.cols as u32, batch.rows as u32, c, m)).collect(), t))
    }

    /// `frame` with every view's descriptor map computed from its colour image on the engine
    /// and read back ([`Dinov2::frame_features`] on the host, at this preparation's
    /// precision). Every view needs colour.
    pub fn frame_features(&self, frame: &Frame, order: ChannelOrder) -> Result<Frame, Dinov2Error> {
        let batches = self.model.frame_batches(frame, order)?;
        Ok(crate::kernel::vit::frame_from_tokens(frame, &batches, |batch| Ok(self.vit.tokens(batch)?.0))?)
    }

    /// `goal` with its descriptor map computed from the goal image on the engine
    /// ([`Dinov2::goal_features`] on the host).
    pub fn goal_features(&self, goal: &Goal, order: ChannelOrder) -> Result<Goal, Dinov2Error> {
        let mut out = goal.clone();
        out.features = self.color_features(&goal.color, order)?;
        Ok(out)
    }

    /// The descriptor map of one `height × width × 3` RGB image, computed on the engine and
    /// read back ([`Dinov2::features`] on the host).
    pub fn features(
        &self,
        image: &[u8],
        width: usize,
        height: usize,
        order: ChannelOrder,
    ) -> Result<AttributeMap, Dinov2Error> {
        let (mut maps, _) = self.features_batch(&[image], width, height, order)?;
        maps.pop().ok_or_else(|| Dinov2Error::Image("no map computed".into()))
    }

    /// The descriptor map of a colour map as frames and goals hold it (RGB in [0, 1]),
    /// computed on the engine ([`Dinov2::color_features`] on the host).
    pub fn color_features(&self, color: &AttributeMap, order: ChannelOrder) -> Result<AttributeMap, Dinov2Error> {
        self.features(&rgb8(color), color.width as usize, color.height as usize, order)
    }

    /// A descriptor source for fields on this model's engine
    /// ([`Field::set_descriptor_source`]): every upload then computes the frame's maps with this
    /// model from its colour images, in `order`.
    pub fn source(&self, order: ChannelOrder) -> DescriptorSource {
        let model = self.model.clone();
        DescriptorSource::new(
            self.vit.clone(),
            Arc::new(move |frame: &Frame| {
                model.frame_batches(frame, order).map_err(|e| match e {
                    Dinov2Error::Engine(e) => e,
                    e => FieldError::BadVit(e.to_string()),
                })
            }),
        )
    }

    /// Uploads `frame` to `field` (on this model's engine) with every view's descriptor map
    /// computed from its colour image by this model, projected C → k first when a projection is
    /// given; every layer the frame has is taken. On a GPU engine the maps are computed into the
    /// frame's device buffers and never reach the host (the colour images go up, as they would
    /// for the maps' upload; the maps do not come down or go up again).
    pub fn upload(
        &self,
        field: &mut Field,
        frame: &Frame,
        order: ChannelOrder,
        projection: Option<&Projection>,
    ) -> Result<UploadTimings, Dinov2Error> {
        let batches = self.model.frame_batches(frame, order)?;
        Ok(field.upload_vit(frame, &Upload { projection, layers: Layers::ALL }, &self.vit, &batches)?)
    }
}

/// The 8-bit pixels of a colour map (held as 8-bit values / 255: this recovers them exactly).
fn rgb8(color: &AttributeMap) -> Vec<u8> {
    color.data.iter().map(|&c| (c * 255.0).round().clamp(0.0, 255.0) as u8).collect()
}

/// Where a forward pass's time went.
pub type Timings = crate::engine::VitTimings;

#[cfg(test)]
mod tests {
    use super::*;

    /// Every precision's name parses back to it, and each `--features` scheme gives its path
    /// and precision; other values are none.
    #[test]
    fn names_and_schemes_round_trip() {
        for (name, p) in VitPrecision::NAMED {
            assert_eq!((p.name(), VitPrecision::from_name(name)), (name, Some(p)));
        }
        assert_eq!(VitPrecision::from_name("f8"), None);
        assert_eq!(feature_spec("dinov2:a/b.st"), Some(("a/b.st", VitPrecision::F32)));
        assert_eq!(feature_spec("dinov2-f16:c.st"), Some(("c.st", VitPrecision::F16)));
        for other in ["recording", "standin", "dinov3:x", "dinov2"] {
            assert_eq!(feature_spec(other), None, "{other}");
        }
    }
}
