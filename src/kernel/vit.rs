//! Contract of `shaders/vit.wgsl`: a DINOv2-style vision transformer's forward pass (patch
//! embedding as a product, class and register tokens, blocks of LayerNorm, multi-head
//! attention, layer scale and a GELU MLP, the final LayerNorm), from preprocessed patches to
//! the patch tokens after the final norm (`x_norm_patchtokens`).
//!
//! What the model is (its configuration, the weights files, the preprocessing, the positional
//! embedding's interpolation) is `dinov2`'s business; this contract takes the weights as plain
//! row-major tensors ([`VitWeights`], PyTorch's `Linear` layout `n × k`) and a batch of views of
//! one size whose patches are already unfolded and whose positional embedding is already
//! interpolated to the batch's grid ([`VitBatch`]). A backend prepares the weights once (the CPU
//! packs them for its matrix kernel, the GPU uploads them) and runs batches against them.

use std::time::Duration;

use super::error::FieldError;

/// The LayerNorm epsilon of every block and of the final norm.
pub(crate) const EPS: f32 = 1e-6;
/// Values per unfolded patch: 3 channels × 14 × 14 (channel, row, column order).
pub const PATCH_VALUES: usize = 3 * 14 * 14;

/// The shape of a model: what the weights must agree with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VitShape {
    /// Embedding width C.
    pub width: usize,
    /// Attention heads (they divide C).
    pub heads: usize,
    /// The MLP's hidden width.
    pub hidden: usize,
    /// Register tokens after the class token.
    pub registers: usize,
}

impl VitShape {
    /// Width of one head.
    pub fn head_dim(&self) -> usize {
        self.width / self.heads
    }

    /// Tokens of one view of `patches` patches: the class token, the registers, the patches.
    pub fn tokens(&self, patches: usize) -> usize {
        1 + self.registers + patches
    }
}

/// One block's weights (PyTorch layouts: a `Linear`'s weight is `n × k` row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct VitBlock {
    /// `norm1` weight and bias (C each).
    pub norm1: (Vec<f32>, Vec<f32>),
    /// The fused query, key, value projection: `3C × C` and `3C`.
    pub qkv: (Vec<f32>, Vec<f32>),
    /// The attention output projection: `C × C` and `C`.
    pub proj: (Vec<f32>, Vec<f32>),
    /// Layer scale after attention (C).
    pub ls1: Vec<f32>,
    /// `norm2` weight and bias (C each).
    pub norm2: (Vec<f32>, Vec<f32>),
    /// The MLP's first layer: `hidden × C` and `hidden`.
    pub fc1: (Vec<f32>, Vec<f32>),
    /// The MLP's second layer: `C × hidden` and `C`.
    pub fc2: (Vec<f32>, Vec<f32>),
    /// Layer scale after the MLP (C).
    pub ls2: Vec<f32>,
}

/// A model's weights.
#[derive(Debug, Clone, PartialEq)]
pub struct VitWeights {
    /// The shape.
    pub shape: VitShape,
    /// The patch embedding as a product: `C × 588` (the convolution's weight, flattened) and C.
    pub patch: (Vec<f32>, Vec<f32>),
    /// The class token (C).
    pub cls: Vec<f32>,
    /// The register tokens (`registers × C`).
    pub registers: Vec<f32>,
    /// The blocks.
    pub blocks: Vec<VitBlock>,
    /// The final norm's weight and bias (C each).
    pub norm: (Vec<f32>, Vec<f32>),
}

/// A batch of views of one size.
#[derive(Debug, Clone, PartialEq)]
pub struct VitBatch {
    /// Views in the batch.
    pub views: usize,
    /// Rows of the patch grid (the descriptor map's height).
    pub rows: usize,
    /// Columns of the patch grid (the descriptor map's width).
    pub cols: usize,
    /// The unfolded patches: `views · patches × PATCH_VALUES`, row-major, views then patches
    /// in the grid's row-major order.
    pub columns: Vec<f32>,
    /// The class token's positional embedding (C).
    pub cls_pos: Vec<f32>,
    /// The patches' positional embedding at this grid (`patches × C`).
    pub pos: Vec<f32>,
}

/// Where a forward pass's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VitTimings {
    /// Patch embedding and positional embedding (with its interpolation).
    pub embed: Duration,
    /// Every block's attention half (norm, qkv, attention, projection, residual).
    pub attention: Duration,
    /// Every block's MLP half (norm, fc1, GELU, fc2, residual).
    pub mlp: Duration,
    /// The final LayerNorm.
    pub norm: Duration,
    /// The whole pass (on a GPU, from recording to the tokens on the host; the parts are not
    /// timed there).
    pub total: Duration,
}

/// How a backend holds a model's weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VitPrecision {
    /// Float32 throughout (the authors' precision).
    #[default]
    F32,
    /// The matrices (patch embedding, q/k/v, projection, MLP) held as float16, half their
    /// memory; biases, norms, layer scales and every activation stay float32, and the products
    /// accumulate in float32. The CPU twin rounds the same matrices to float16 values, so both
    /// backends compute with the same weights.
    F16Weights,
    /// [`Self::F16Weights`], and the activations between kernels held as float16 too (the
    /// normed tokens, q/k/v, attention's output, the MLP's hidden layer, the patch embedding):
    /// about half the activations' memory. The residual stream, attention's running state and
    /// the output maps stay float32, and all arithmetic is float32. The CPU twin rounds the
    /// same activations to float16 values where the GPU stores them.
    F16,
}

impl VitPrecision {
    /// Every precision with its name (`"f32"`, `"f16_weights"`, `"f16"`: the Python API's).
    pub const NAMED: [(&'static str, Self); 3] =
        [("f32", Self::F32), ("f16_weights", Self::F16Weights), ("f16", Self::F16)];

    /// The precision's name ([`Self::NAMED`]).
    pub fn name(self) -> &'static str {
        Self::NAMED.iter().find(|(_, p)| *p == self).map_or("f32", |(n, _)| n)
    }

    /// The precision of a name ([`Self::NAMED`]), none for another.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::NAMED.iter().find(|(n, _)| *n == name).map(|(_, p)| *p)
    }

    /// Whether the matrices are float16.
    pub fn f16_weights(self) -> bool {
        matches!(self, Self::F16Weights | Self::F16)
    }

    /// Whether the activations between kernels are float16.
    pub fn f16_activations(self) -> bool {
        self == Self::F16
    }
}

/// Which prepared model a batch runs against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct VitKey(pub u64);

fn bad(message: String) -> FieldError {
    FieldError::BadVit(message)
}

fn len(what: &str, v: &[f32], want: usize) -> Result<(), FieldError> {
    if v.len() != want {
        return Err(bad(format!("{what} holds {} values, the shape needs {want}", v.len())));
    }
    Ok(())
}

impl VitWeights {
    /// The weights with every matrix rounded to the nearest float16 value (what
    /// [`VitPrecision::F16Weights`] holds).
    pub fn rounded_to_f16(&self) -> Self {
        let round =
            |(w, b): &(Vec<f32>, Vec<f32>)| (w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect(), b.clone());
        let mut out = self.clone();
        out.patch = round(&self.patch);
        for (o, b) in out.blocks.iter_mut().zip(&self.blocks) {
            o.qkv = round(&b.qkv);
            o.proj = round(&b.proj);
            o.fc1 = round(&b.fc1);
            o.fc2 = round(&b.fc2);
        }
        out
    }

    /// Checks every tensor against the shape.
    pub fn check(&self) -> Result<(), FieldError> {
        let VitShape { width: c, heads, hidden: h, registers } = self.shape;
        if c == 0 || heads == 0 || !c.is_multiple_of(heads) || h == 0 {
            return Err(bad(format!("{heads} heads of a width {c} (hidden {h})")));
        }
        len("the patch weight", &self.patch.0, c * PATCH_VALUES)?;
        len("the patch bias", &self.patch.1, c)?;
        len("the class token", &self.cls, c)?;
        len("the register tokens", &self.registers, registers * c)?;
        len("the final norm weight", &self.norm.0, c)?;
        len("the final norm bias", &self.norm.1, c)?;
        for (i, b) in self.blocks.iter().enumerate() {
            let named = |t: &str| format!("block {i}'s {t}");
            for (t, v, n) in [
                ("norm1 weight", &b.norm1.0, c),
                ("norm1 bias", &b.norm1.1, c),
                ("qkv weight", &b.qkv.0, 3 * c * c),
                ("qkv bias", &b.qkv.1, 3 * c),
                ("proj weight", &b.proj.0, c * c),
                ("proj bias", &b.proj.1, c),
                ("ls1", &b.ls1, c),
                ("norm2 weight", &b.norm2.0, c),
                ("norm2 bias", &b.norm2.1, c),
                ("fc1 weight", &b.fc1.0, h * c),
                ("fc1 bias", &b.fc1.1, h),
                ("fc2 weight", &b.fc2.0, c * h),
                ("fc2 bias", &b.fc2.1, c),
                ("ls2", &b.ls2, c),
            ] {
                len(&named(t), v, n)?;
            }
        }
        Ok(())
    }
}

impl VitBatch {
    /// Patches per view.
    pub fn patches(&self) -> usize {
        self.rows * self.cols
    }

    /// Checks the batch against a model's shape.
    pub fn check(&self, shape: &VitShape) -> Result<(), FieldError> {
        if self.views == 0 || self.patches() == 0 {
            return Err(bad(format!("{} views of {} × {} patches", self.views, self.rows, self.cols)));
        }
        len("the unfolded patches", &self.columns, self.views * self.patches() * PATCH_VALUES)?;
        len("the class token's positional embedding", &self.cls_pos, shape.width)?;
        len("the positional embedding", &self.pos, self.patches() * shape.width)?;
        if self.columns.iter().any(|v| !v.is_finite()) {
            return Err(bad("the unfolded patches hold non-finite values".into()));
        }
        Ok(())
    }
}

/// The first `1 + registers` tokens of every view: the class token with its positional
/// embedding, then the registers (which have none).
pub(crate) fn head_tokens(cls: &[f32], registers: &[f32], cls_pos: &[f32]) -> Vec<f32> {
    let mut head: Vec<f32> = cls.iter().zip(cls_pos).map(|(a, b)| a + b).collect();
    head.extend_from_slice(registers);
    head
}

/// `frame` with each view's descriptor map replaced by the patch tokens `tokens` gives for the
/// batch holding it (`batches` cover every view once; any map the frame holds is replaced).
pub(crate) fn frame_from_tokens(
    frame: &crate::frame::Frame,
    batches: &[(Vec<usize>, VitBatch)],
    mut tokens: impl FnMut(&VitBatch) -> Result<Vec<Vec<f32>>, FieldError>,
) -> Result<crate::frame::Frame, FieldError> {
    let mut maps = vec![None; frame.views().len()];
    for (views, batch) in batches {
        for (&v, t) in views.iter().zip(tokens(batch)?) {
            let channels = t.len() / batch.patches();
            maps[v] = Some(crate::frame::AttributeMap::new(batch.cols as u32, batch.rows as u32, channels, t));
        }
    }
    let views = frame
        .views()
        .iter()
        .zip(maps)
        .enumerate()
        .map(|(i, (v, m))| {
            let mut view = v.clone();
            view.features = Some(m.ok_or_else(|| bad(format!("no batch holds view {i}")))?);
            Ok(view)
        })
        .collect::<Result<Vec<_>, FieldError>>()?;
    crate::frame::Frame::new(views).map_err(|e| bad(e.to_string()))
}
