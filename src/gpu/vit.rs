//! Host side of `shaders/vit.wgsl`: a vision transformer's weights uploaded once
//! ([`GpuVit`]), and a batch's whole forward pass recorded as one submission per pass of views
//! (patch product, token assembly, every block's seven dispatches, the final norm), its output
//! written where the caller says: a readback buffer, or a frame's descriptor-map buffers, so that
//! the maps the fusion reads never leave the device.
//!
//! A batch is split into passes of as many views as keep every activation within one storage
//! binding (the MLP's hidden activations, `views · tokens × hidden` values, are the largest:
//! 50 MB a view for ViT-L/14 at 672 × 896, 25 MB as float16 pairs with
//! [`VitPrecision::F16`], which stores every activation that only feeds another kernel so).

use wgpu::util::DeviceExt;

use super::common::{dispatch_2d, entry, f16_pair, GpuContext, Scratch};
use super::layout::VitParams;
use super::shaders::{Pipeline, VIT};
use crate::kernel::vit::{head_tokens, VitBatch, VitPrecision, VitShape, VitWeights, PATCH_VALUES};
use crate::kernel::GpuError;

/// The widest head the attention kernel holds in registers (`HEAD4` vec4s in the shader).
const HEAD_MAX: usize = 64;
/// The gemm's output tile (`TILE`).
const TILE: u32 = 64;
/// Queries per attention workgroup (`QUERIES`).
const QUERIES: u32 = 64;
/// Keys per attention dispatch: the shader's loops then stay far below the ~65 000 iterations
/// per invocation after which lavapipe stops a loop (8 blocks of 32 keys).
const KEYS_PER_DISPATCH: u32 = 256;

/// The gemm epilogues (`VitParams.mode`).
const PLAIN: u32 = 0;
const GELU: u32 = 1;
const RESIDUAL: u32 = 2;

/// The four pipelines.
#[derive(Debug)]
pub(crate) struct VitKernel {
    gemm: Pipeline,
    layer_norm: Pipeline,
    attention: Pipeline,
    assemble: Pipeline,
}

#[derive(Debug)]
struct Linear {
    w: wgpu::Buffer,
    b: wgpu::Buffer,
}

/// The two weight bindings of a gemm (`weight`, `weight_h`): the matrix in the one its
/// precision reads, a dummy in the other.
fn weight_bindings<'a>(vit: &'a GpuVit, l: &'a Linear) -> (&'a wgpu::Buffer, &'a wgpu::Buffer) {
    if vit.half {
        (&vit.dummy, &l.w)
    } else {
        (&l.w, &vit.dummy)
    }
}

#[derive(Debug)]
struct Block {
    norm1: Linear,
    qkv: Linear,
    proj: Linear,
    ls1: wgpu::Buffer,
    norm2: Linear,
    fc1: Linear,
    fc2: Linear,
    ls2: wgpu::Buffer,
}

/// A model's weights on the device.
#[derive(Debug)]
pub(crate) struct GpuVit {
    shape: VitShape,
    patch: Linear,
    cls: Vec<f32>,
    registers: Vec<f32>,
    blocks: Vec<Block>,
    norm: Linear,
    /// Whether the matrices are float16 pairs ([`VitPrecision::f16_weights`]).
    half: bool,
    /// Whether the activations between kernels are float16 pairs
    /// ([`VitPrecision::f16_activations`]).
    half_act: bool,
    /// A 4-byte buffer for the gemm's unused weight binding.
    dummy: wgpu::Buffer,
    bytes: u64,
}

impl GpuVit {
    /// The model's shape.
    pub(crate) fn shape(&self) -> &VitShape {
        &self.shape
    }

    /// Bytes of device memory the weights take.
    pub(crate) fn bytes(&self) -> u64 {
        self.bytes
    }
}

/// Where the final norm writes one view's `patches × C` tokens: a buffer, the offset of its
/// first value, and whether the values are float16 pairs (a float16 map set) or float32.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Destination<'a> {
    /// The buffer (storage usage).
    pub(crate) buffer: &'a wgpu::Buffer,
    /// Offset in values (float32, or float16 where `half`; even there).
    pub(crate) offset: u64,
    /// Whether the buffer holds float16 pairs.
    pub(crate) half: bool,
}

/// One dispatch's bindings: the shader's `src`, `weight`, `bias`, `gamma`, `dst`, each where the
/// entry point reads it.
struct Binds<'a> {
    src: &'a wgpu::Buffer,
    weight: Option<&'a wgpu::Buffer>,
    bias: Option<&'a wgpu::Buffer>,
    gamma: Option<&'a wgpu::Buffer>,
    dst: &'a wgpu::Buffer,
    state: Option<&'a wgpu::Buffer>,
    weight_h: Option<&'a wgpu::Buffer>,
}

/// Uploads weights, counting their bytes.
struct Uploader<'a> {
    ctx: &'a GpuContext,
    bytes: u64,
    /// Matrices as float16 pairs.
    half: bool,
}

impl Uploader<'_> {
    fn buffer<T: bytemuck::Pod>(&mut self, label: &'static str, v: &[T]) -> Result<wgpu::Buffer, GpuError> {
        let bytes = std::mem::size_of_val(v) as u64;
        self.ctx.check_binding(label, bytes)?;
        self.bytes += bytes;
        Ok(init(self.ctx, label, v, wgpu::BufferUsages::STORAGE))
    }

    fn linear(&mut self, label: &'static str, (w, b): &(Vec<f32>, Vec<f32>)) -> Result<Linear, GpuError> {
        Ok(Linear { w: self.buffer(label, w)?, b: self.buffer(label, b)? })
    }

    /// A product's weight (float16 pairs when the uploader is half) and bias.
    fn matrix(&mut self, label: &'static str, wb: &(Vec<f32>, Vec<f32>)) -> Result<Linear, GpuError> {
        if !self.half {
            return self.linear(label, wb);
        }
        let words: Vec<u32> = wb.0.chunks_exact(2).map(|p| f16_pair(p[0], p[1])).collect();
        Ok(Linear { w: self.buffer(label, &words)?, b: self.buffer(label, &wb.1)? })
    }
}

/// Bytes a value of a float16-able activation takes on the device.
fn act_bytes(vit: &GpuVit) -> u64 {
    if vit.half_act {
        2
    } else {
        4
    }
}

/// A buffer holding `v` (4 zero bytes when empty: a binding cannot be empty).
fn init<T: bytemuck::Pod>(ctx: &GpuContext, label: &'static str, v: &[T], usage: wgpu::BufferUsages) -> wgpu::Buffer {
    ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: if v.is_empty() { &[0; 4] } else { bytemuck::cast_slice(v) },
        usage,
    })
}

/// Records one dispatch: its pipeline, its parameters' slot, bindings and workgroups.
type Record<'r> = dyn FnMut(usize, usize, Binds<'_>, (u32, u32, u32)) + 'r;

/// A recorded dispatch.
struct Dispatch {
    pipeline: usize,
    bind: wgpu::BindGroup,
    groups: (u32, u32, u32),
}

impl VitKernel {
    /// Builds the pipelines.
    pub(crate) fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let [gemm, layer_norm, attention, assemble] =
            VIT.pipelines(&ctx.device, ["gemm", "layer_norm", "attention", "assemble"])?;
        Ok(Self { gemm, layer_norm, attention, assemble })
    }

    /// Uploads checked weights at `precision` (float16 matrices need `unpack2x16float` and an
    /// even width and hidden width, so that no float16 pair straddles two rows). A model whose
    /// heads are wider than 64 is refused: the attention kernel holds a head in registers.
    pub(crate) fn prepare(
        &self,
        ctx: &GpuContext,
        w: &VitWeights,
        precision: VitPrecision,
    ) -> Result<GpuVit, GpuError> {
        let unsupported = |message: String| GpuError::Unsupported { what: "the vision transformer", message };
        let hd = w.shape.head_dim();
        if hd > HEAD_MAX || !hd.is_multiple_of(4) {
            return Err(unsupported(format!(
                "heads of width {hd} (the attention kernel holds a multiple of 4, at most {HEAD_MAX})"
            )));
        }
        let half = precision.f16_weights();
        if half && !ctx.f16_maps {
            return Err(unsupported("float16 weights need unpack2x16float, which this adapter lacks".into()));
        }
        if half && !(w.shape.width.is_multiple_of(2) && w.shape.hidden.is_multiple_of(2)) {
            return Err(unsupported(format!(
                "float16 weights and activations of a width {} and hidden width {}: both must be even",
                w.shape.width, w.shape.hidden
            )));
        }
        ctx.scoped("uploading the vision transformer", || {
            let mut up = Uploader { ctx, bytes: 0, half };
            let patch = up.matrix("vit patch embedding", &w.patch)?;
            let norm = up.linear("vit final norm", &w.norm)?;
            let mut blocks = Vec::with_capacity(w.blocks.len());
            for b in &w.blocks {
                blocks.push(Block {
                    norm1: up.linear("vit norm1", &b.norm1)?,
                    qkv: up.matrix("vit qkv", &b.qkv)?,
                    proj: up.matrix("vit proj", &b.proj)?,
                    ls1: up.buffer("vit ls1", &b.ls1)?,
                    norm2: up.linear("vit norm2", &b.norm2)?,
                    fc1: up.matrix("vit fc1", &b.fc1)?,
                    fc2: up.matrix("vit fc2", &b.fc2)?,
                    ls2: up.buffer("vit ls2", &b.ls2)?,
                });
            }
            Ok(GpuVit {
                shape: w.shape,
                patch,
                cls: w.cls.clone(),
                registers: w.registers.clone(),
                blocks,
                norm,
                half,
                half_act: precision.f16_activations(),
                dummy: init(ctx, "vit dummy weight", &[0.0f32], wgpu::BufferUsages::STORAGE),
                bytes: up.bytes,
            })
        })
    }

    /// Views per pass: as many as keep every activation buffer within one binding (at least
    /// one; an error when one view does not fit).
    fn views_per_pass(ctx: &GpuContext, vit: &GpuVit, batch: &VitBatch) -> Result<usize, GpuError> {
        let shape = &vit.shape;
        let tokens = shape.tokens(batch.patches()) as u64;
        // Bytes per token of the widest buffer: the float16-able activations, the float32
        // tokens, patches and attention state.
        let act = (3 * shape.width).max(shape.hidden) as u64 * act_bytes(vit);
        let f32s = shape.width.max(PATCH_VALUES).max(shape.heads * (shape.head_dim() + 2)) as u64 * 4;
        let per_view = tokens * act.max(f32s);
        ctx.check_binding("a vision transformer activation of one view", per_view)?;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        // The gemm's rows are tiles of 64 in one dimension of the dispatch.
        let by_dispatch = (max_dim * TILE as u64 / tokens).max(1);
        // Attention's views are the third dimension of its dispatch.
        Ok(((ctx.max_binding() / per_view).min(by_dispatch).min(max_dim) as usize).clamp(1, batch.views))
    }

    /// Records and submits `batch`'s forward pass against `vit`, view `v`'s tokens after the
    /// final norm written at `dests[v]`. Returns without waiting (the caller maps or waits).
    pub(crate) fn run(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        vit: &GpuVit,
        batch: &VitBatch,
        dests: &[Destination<'_>],
    ) -> Result<(), GpuError> {
        assert_eq!(dests.len(), batch.views, "one destination per view");
        let per_pass = Self::views_per_pass(ctx, vit, batch)?;
        ctx.scoped("running the vision transformer", || {
            let mut first = 0;
            while first < batch.views {
                let views = per_pass.min(batch.views - first);
                self.pass(ctx, scratch, vit, batch, first..first + views, &dests[first..first + views])?;
                first += views;
            }
            Ok(())
        })
    }

    /// One pass over views `range` of the batch.
    fn pass(
        &self,
        ctx: &GpuContext,
        scratch: &mut Scratch,
        vit: &GpuVit,
        batch: &VitBatch,
        range: std::ops::Range<usize>,
        dests: &[Destination<'_>],
    ) -> Result<(), GpuError> {
        let (first, views) = (range.start, range.len());
        let VitShape { width: c, heads, hidden, registers } = vit.shape;
        let n_patch = batch.patches();
        let tokens = vit.shape.tokens(n_patch);
        let all = (views * tokens) as u32;
        let rows_p = (views * n_patch) as u32;
        let (c32, hd) = (c as u32, vit.shape.head_dim() as u32);
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension as u64;
        use wgpu::BufferUsages as U;
        let f32s = |scratch: &mut Scratch, label, n: usize| scratch.get(ctx, label, n as u64 * 4, U::STORAGE);
        // The activations between kernels, float32 or float16 pairs (an even count: widths are
        // even wherever they are float16).
        let act =
            |scratch: &mut Scratch, label, n: usize| scratch.get(ctx, label, n as u64 * act_bytes(vit), U::STORAGE);
        let h = f32s(scratch, "vit tokens", views * tokens * c);
        let y = act(scratch, "vit normed", views * tokens * c);
        let qkv = act(scratch, "vit qkv", views * tokens * 3 * c);
        let att = act(scratch, "vit attention", views * tokens * c);
        let mid = act(scratch, "vit hidden", views * tokens * hidden);
        // Attention's running state between its dispatches: per query and head, 2 + d floats.
        let state = f32s(scratch, "vit attention state", views * tokens * heads * (vit.shape.head_dim() + 2));
        if dests.iter().any(|d| d.offset + (n_patch * c) as u64 > u32::MAX as u64) {
            return Err(GpuError::Unsupported {
                what: "the vision transformer",
                message: "a destination offset past 2³² floats".into(),
            });
        }
        // The batch's inputs into the scratch pool (written, not created, each pass).
        let input = |scratch: &mut Scratch, label, v: &[f32]| {
            let buffer = scratch.get(ctx, label, v.len() as u64 * 4, U::STORAGE | U::COPY_DST);
            ctx.queue.write_buffer(&buffer, 0, bytemuck::cast_slice(v));
            buffer
        };
        let columns = &batch.columns[first * n_patch * PATCH_VALUES..][..views * n_patch * PATCH_VALUES];
        let columns = input(scratch, "vit patches", columns);
        let head = input(scratch, "vit head tokens", &head_tokens(&vit.cls, &vit.registers, &batch.cls_pos));
        let pos = input(scratch, "vit positions", &batch.pos);
        // Every dispatch's parameters in one uniform buffer, a slot each: `params` returns the
        // slot.
        let mut slots: Vec<VitParams> = Vec::new();
        let mut params = |p: VitParams| {
            slots.push(p);
            slots.len() - 1
        };
        let half = vit.half as u32;
        // `src_half`/`dst_half` of a kernel reading or writing a float16-able activation.
        let a = vit.half_act as u32;
        let rows_2d = |rows: u32| dispatch_2d(rows as u64, 1, max_dim);
        let (lx, ly) = rows_2d(all);
        let block_norm = params(VitParams {
            m: all,
            n: c32,
            per_view: tokens as u32,
            in_tokens: tokens as u32,
            row_threads: lx as u32,
            dst_half: a,
            ..Default::default()
        });
        let mut gemm_params = |m: u32, n: u32, k: u32, mode: u32, src_half: u32| {
            // The residual adds into the float32 tokens.
            let dst_half = if mode == RESIDUAL { 0 } else { a };
            params(VitParams { m, n, k, mode, half, src_half, dst_half, ..Default::default() })
        };
        let patch_p = gemm_params(rows_p, c32, PATCH_VALUES as u32, PLAIN, 0);
        let qkv_p = gemm_params(all, 3 * c32, c32, PLAIN, a);
        let proj_p = gemm_params(all, c32, c32, RESIDUAL, a);
        let fc1_p = gemm_params(all, hidden as u32, c32, GELU, a);
        let fc2_p = gemm_params(all, c32, hidden as u32, RESIDUAL, a);
        let (ax, ay) = dispatch_2d(all as u64 * c as u64, 64, max_dim);
        let assemble_p = params(VitParams {
            m: all,
            n: c32,
            per_view: tokens as u32,
            skip: (1 + registers) as u32,
            row_threads: (ax * 64) as u32,
            src_half: a,
            ..Default::default()
        });
        let attention_p: Vec<usize> = (0..(tokens as u32).div_ceil(KEYS_PER_DISPATCH))
            .map(|i| {
                params(VitParams {
                    m: tokens as u32,
                    n: c32,
                    k: hd,
                    scale: (hd as f32).powf(-0.5),
                    key_begin: i * KEYS_PER_DISPATCH,
                    key_end: (i + 1) * KEYS_PER_DISPATCH,
                    src_half: a,
                    dst_half: a,
                    ..Default::default()
                })
            })
            .collect();
        let (fx, fy) = rows_2d(n_patch as u32);
        let final_p: Vec<usize> = dests
            .iter()
            .enumerate()
            .map(|(v, d)| {
                params(VitParams {
                    m: n_patch as u32,
                    n: c32,
                    per_view: n_patch as u32,
                    in_tokens: tokens as u32,
                    skip: (1 + registers) as u32,
                    out_offset: d.offset as u32,
                    row_threads: fx as u32,
                    first_view: v as u32,
                    dst_half: d.half as u32,
                    ..Default::default()
                })
            })
            .collect();
        let size = std::mem::size_of::<VitParams>() as u64;
        let slot = size.next_multiple_of(ctx.limits.min_uniform_buffer_offset_alignment as u64);
        let mut bytes = vec![0u8; slots.len() * slot as usize];
        for (i, p) in slots.iter().enumerate() {
            bytes[i * slot as usize..][..size as usize].copy_from_slice(bytemuck::bytes_of(p));
        }
        let uniforms = scratch.get(ctx, "vit params", bytes.len() as u64, U::UNIFORM | U::COPY_DST);
        ctx.queue.write_buffer(&uniforms, 0, &bytes);
        let tiles = |m: u32, n: u32| (n.div_ceil(TILE), m.div_ceil(TILE), 1);
        let mut list: Vec<Dispatch> = Vec::new();
        let mut push = |pipeline: usize, p: usize, b: Binds<'_>, groups: (u32, u32, u32)| {
            let pl = [&self.gemm, &self.layer_norm, &self.attention, &self.assemble][pipeline];
            let params = wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &uniforms,
                    offset: p as u64 * slot,
                    size: std::num::NonZeroU64::new(size),
                }),
            };
            let mut entries = vec![params, entry(1, b.src)];
            for (i, buf) in [(2, b.weight), (3, b.bias), (4, b.gamma)] {
                if let Some(buf) = buf {
                    entries.push(entry(i, buf));
                }
            }
            entries.push(entry(5, b.dst));
            if let Some(state) = b.state {
                entries.push(entry(6, state));
            }
            if let Some(weight_h) = b.weight_h {
                entries.push(entry(7, weight_h));
            }
            let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("vit"),
                layout: &pl.get_bind_group_layout(0),
                entries: &entries,
            });
            list.push(Dispatch { pipeline, bind, groups });
        };
        let (gemm, norm, attention, assemble) = (0, 1, 2, 3);
        // A product `dst (rows × n) = src · wᵀ + b` with its epilogue (the layer scale `gamma`
        // for the residual), and a LayerNorm over every token.
        let product = |push: &mut Record<'_>,
                       p: usize,
                       src: &wgpu::Buffer,
                       l: &Linear,
                       gamma: Option<&wgpu::Buffer>,
                       dst: &wgpu::Buffer,
                       (rows, n): (u32, u32)| {
            let (weight, weight_h) = weight_bindings(vit, l);
            let binds = Binds {
                src,
                weight: Some(weight),
                bias: Some(&l.b),
                gamma: gamma.or(Some(&l.b)),
                dst,
                state: None,
                weight_h: Some(weight_h),
            };
            push(gemm, p, binds, tiles(rows, n));
        };
        let normed = |push: &mut Record<'_>, l: &Linear| {
            let binds = Binds {
                src: &h,
                weight: Some(&l.w),
                bias: Some(&l.b),
                gamma: None,
                dst: &y,
                state: None,
                weight_h: None,
            };
            push(norm, block_norm, binds, (lx as u32, ly as u32, 1));
        };
        // Patch embedding into `y` (free until the first block), then the tokens.
        product(&mut push, patch_p, &columns, &vit.patch, None, &y, (rows_p, c32));
        push(
            assemble,
            assemble_p,
            Binds { src: &y, weight: Some(&head), bias: Some(&pos), gamma: None, dst: &h, state: None, weight_h: None },
            (ax as u32, ay as u32, 1),
        );
        for blk in &vit.blocks {
            normed(&mut push, &blk.norm1);
            product(&mut push, qkv_p, &y, &blk.qkv, None, &qkv, (all, 3 * c32));
            for &p in &attention_p {
                let binds = Binds {
                    src: &qkv,
                    weight: None,
                    bias: None,
                    gamma: None,
                    dst: &att,
                    state: Some(&state),
                    weight_h: None,
                };
                push(attention, p, binds, ((tokens as u32).div_ceil(QUERIES), heads as u32, views as u32));
            }
            product(&mut push, proj_p, &att, &blk.proj, Some(&blk.ls1), &h, (all, c32));
            normed(&mut push, &blk.norm2);
            product(&mut push, fc1_p, &y, &blk.fc1, None, &mid, (all, hidden as u32));
            product(&mut push, fc2_p, &mid, &blk.fc2, Some(&blk.ls2), &h, (all, c32));
        }
        for (d, &p) in dests.iter().zip(&final_p) {
            let binds = Binds {
                src: &h,
                weight: Some(&vit.norm.w),
                bias: Some(&vit.norm.b),
                gamma: None,
                dst: d.buffer,
                state: None,
                weight_h: None,
            };
            push(norm, p, binds, (fx as u32, fy as u32, 1));
        }
        let pipelines = [&self.gemm, &self.layer_norm, &self.attention, &self.assemble];
        let mut encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("vit") });
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            for d in &list {
                pass.set_pipeline(pipelines[d.pipeline]);
                pass.set_bind_group(0, &d.bind, &[]);
                pass.dispatch_workgroups(d.groups.0, d.groups.1, d.groups.2);
            }
        }
        ctx.queue.submit([encoder.finish()]);
        Ok(())
    }
}
