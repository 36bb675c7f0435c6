// A DINOv2-style vision transformer's forward pass (`kernel::vit`), from unfolded patches to
// the patch tokens after the final LayerNorm. CPU twin: `src/cpu/vit/mod.rs`.
//
// Four entry points, recorded by the host in one submission per batch of views (no host round
// trip between blocks):
// - `gemm`: `dst (m × n) = src (m × k) · weightᵀ + bias` (PyTorch's `Linear`, weight `n × k`)
//   with an epilogue: plain, GELU (the MLP's first layer), or the residual with layer scale
//   (`dst += gamma ⊙ (…)`, attention's projection and the MLP's second layer). A 16 × 16
//   workgroup computes a 64 × 64 tile of the output, 4 × 4 values a thread, over 16-deep slices
//   of k held in workgroup memory: each value loaded from device memory is used 64 times. A
//   thread's outputs are 16 rows apart and in two column pairs 32 apart, so consecutive threads
//   of a row write consecutive pairs (coalesced stores) and a float16 pair is one thread's.
// - `attention`: softmax(q kᵀ / √d) v per view, head and block of 64 queries, one query per
//   thread, keys and values streamed through workgroup memory 32 at a time with the softmax
//   computed online (running maximum and sum, the accumulator rescaled per block of keys): the
//   `tokens²` scores are never stored, so a 3 073-token ViT-L/14 view needs no 600 MB scores
//   buffer. Each key and value loaded is read by all 64 queries of the workgroup.
// - `layer_norm`: one workgroup per row (a tree reduction for the mean, then for the biased
//   variance), with a row mapping that lets the final norm skip each view's class and register
//   tokens and write straight into a frame's descriptor-map buffer at any offset.
// - `assemble`: the token matrix of each view: the class token (with its positional embedding)
//   and the registers, then the embedded patches plus their positional embedding.
//
// Activations are float32, or (`VitPrecision::F16`) float16 pairs wherever a kernel's output
// only feeds another kernel: the normed tokens, q/k/v, attention's output, the MLP's hidden
// layer and the patch embedding. The residual stream (the tokens), attention's running state
// and the final norm's maps stay float32, and all arithmetic is float32: float16 storage needs
// only `pack2x16float`/`unpack2x16float`, not the `shader-f16` extension.
//
// A head is held as vec4s (released models have heads of exactly 64: 16 of them), its loops run
// to that constant (narrower heads are zero-padded or guarded) so that a driver unrolls them and
// the per-thread arrays stay in registers instead of memory indexed per thread. Attention
// over many tokens is split over dispatches of at most 256 keys each, every query's running
// maximum, sum and output kept in `state` between them: lavapipe stops a loop after about
// 65 000 iterations of one invocation (counting an inner loop's iterations over all of the
// outer loop's), and on a hardware GPU it bounds one dispatch's time; the state costs 2 + d
// floats per query per 256 keys read, against 2 · 256 · d multiply-adds.

// Host mirror: `gpu::layout::VitParams`.
struct VitParams {
    // Rows (gemm, layer norm, assemble); tokens per view (attention).
    m: u32,
    // Output columns (gemm); the width C (layer norm, assemble, attention).
    n: u32,
    // The inner size (gemm); a head's width (attention).
    k: u32,
    // The gemm's epilogue: 0 bias, 1 bias then GELU, 2 residual `dst += gamma ⊙ (acc + bias)`.
    mode: u32,
    // Layer norm: rows per view of its output; assemble: tokens per view.
    per_view: u32,
    // Layer norm: tokens per view of its input.
    in_tokens: u32,
    // Layer norm: tokens skipped at the start of each input view; assemble: head tokens.
    skip: u32,
    // Layer norm: the first output element.
    out_offset: u32,
    // Workgroups (layer norm) or threads (assemble) per dispatch row.
    row_threads: u32,
    // Layer norm: the input view its first output row comes from.
    first_view: u32,
    // Attention: 1/√(head width).
    scale: f32,
    // Attention: the keys `[key_begin, key_end)` this dispatch folds into each query's state.
    key_begin: u32,
    key_end: u32,
    // Gemm: 1 when the weight is float16 pairs (`weight_h`), else float32 (`weight`).
    half: u32,
    // 1 when `src` holds float16 pairs (gemm, attention, assemble), else float32.
    src_half: u32,
    // 1 when `dst` takes float16 pairs (gemm without the residual, block norms, attention).
    dst_half: u32,
}

@group(0) @binding(0) var<uniform> p: VitParams;
// gemm: the left operand; layer norm: its input; attention: the `[q | k | v]` rows; assemble:
// the embedded patches. Activations are words: float32 values (bitcast), or float16 pairs
// where `src_half` (or, for `dst`, `dst_half`) says so, two consecutive values in a word;
// only `load`, `load4`, `store` and `store2` touch them.
@group(0) @binding(1) var<storage, read> src: array<u32>;
// gemm: the weight (`n × k`); layer norm: its weight; assemble: the head tokens.
@group(0) @binding(2) var<storage, read> weight: array<f32>;
// gemm: the bias; layer norm: its bias; assemble: the positional embedding of the patches.
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// gemm, mode 2: the layer scale.
@group(0) @binding(4) var<storage, read> gamma: array<f32>;
@group(0) @binding(5) var<storage, read_write> dst: array<u32>;
// Attention: each query's running maximum, sum and output between dispatches.
@group(0) @binding(6) var<storage, read_write> state: array<f32>;
// Gemm with `half`: the weight as float16 pairs, two consecutive k of a row in each word (k is
// even, so no pair straddles rows); the unused one of `weight` and `weight_h` is a dummy.
@group(0) @binding(7) var<storage, read> weight_h: array<u32>;

const TILE: u32 = 64u;
const DEPTH: u32 = 16u;
const LN_WG: u32 = 64u;
const QUERIES: u32 = 64u;
const KEYS: u32 = 32u;
const HEAD4: u32 = 16u;
const EPS: f32 = 1e-6;
const NEG_BIG: f32 = -3.0e38;

// Value `at` of `src`.
fn load(at: u32) -> f32 {
    if p.src_half == 1u {
        let pair = unpack2x16float(src[at >> 1u]);
        return select(pair.x, pair.y, (at & 1u) == 1u);
    }
    return bitcast<f32>(src[at]);
}

// Values `at .. at + 4` of `src` (`at` a multiple of 4).
fn load4(at: u32) -> vec4<f32> {
    if p.src_half == 1u {
        let w = at >> 1u;
        return vec4(unpack2x16float(src[w]), unpack2x16float(src[w + 1u]));
    }
    return bitcast<vec4<f32>>(vec4(src[at], src[at + 1u], src[at + 2u], src[at + 3u]));
}

// Value `at` of a float32 `dst`.
fn store(at: u32, v: f32) {
    dst[at] = bitcast<u32>(v);
}

// Values `at`, `at + 1` of `dst` (`at` even where `dst_half`), rounded to float16 there.
fn store2(at: u32, v: vec2<f32>) {
    if p.dst_half == 1u {
        dst[at >> 1u] = pack2x16float(v);
    } else {
        dst[at] = bitcast<u32>(v.x);
        dst[at + 1u] = bitcast<u32>(v.y);
    }
}

// A 16-deep slice of k of the tile's 64 rows of `src` and 64 rows of `weight`, k-major.
var<workgroup> tile_a: array<f32, 1024>;
var<workgroup> tile_w: array<f32, 1024>;

// erf as the CPU twin computes it (Abramowitz and Stegun 7.1.26, absolute error < 1.5e-7).
fn erf(x: f32) -> f32 {
    let a = abs(x);
    let t = 1.0 / (0.3275911 * a + 1.0);
    let r = (((1.061405429 * t - 1.453152027) * t + 1.421413741) * t - 0.284496736) * t + 0.254829592;
    let y = 1.0 - r * t * exp(-x * x);
    return select(y, -y, x < 0.0);
}

@compute @workgroup_size(16, 16)
fn gemm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row0 = wg.y * TILE;
    let col0 = wg.x * TILE;
    let t = lid.y * 16u + lid.x;
    // Row i of the thread's 4 × 4 outputs: rows 16 apart, columns in two adjacent pairs 32
    // apart (2·lid.x, 2·lid.x + 1, then 32 further), so a float16 pair is one thread's.
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += DEPTH) {
        for (var i = 0u; i < 4u; i++) {
            // Consecutive threads load consecutive k of one row.
            let e = t + i * 256u;
            let r = e / DEPTH;
            let kk = e % DEPTH;
            let kg = k0 + kk;
            var av = 0.0;
            if row0 + r < p.m && kg < p.k {
                av = load((row0 + r) * p.k + kg);
            }
            tile_a[kk * TILE + r] = av;
            var wv = 0.0;
            if col0 + r < p.n && kg < p.k {
                let at = (col0 + r) * p.k + kg;
                if p.half == 1u {
                    let pair = unpack2x16float(weight_h[at / 2u]);
                    wv = select(pair.x, pair.y, (at & 1u) == 1u);
                } else {
                    wv = weight[at];
                }
            }
            tile_w[kk * TILE + r] = wv;
        }
        workgroupBarrier();
        // No loops inside a step of k: vector operations (lavapipe stops a loop after ~65 000
        // iterations of one invocation, counting inner loops' iterations across outer ones).
        for (var kk = 0u; kk < DEPTH; kk++) {
            let at = kk * TILE;
            let c2 = at + 2u * lid.x;
            let w4 = vec4(tile_w[c2], tile_w[c2 + 1u], tile_w[c2 + 32u], tile_w[c2 + 33u]);
            acc[0] = fma(vec4(tile_a[at + lid.y]), w4, acc[0]);
            acc[1] = fma(vec4(tile_a[at + lid.y + 16u]), w4, acc[1]);
            acc[2] = fma(vec4(tile_a[at + lid.y + 32u]), w4, acc[2]);
            acc[3] = fma(vec4(tile_a[at + lid.y + 48u]), w4, acc[3]);
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + lid.y + 16u * i;
        for (var j = 0u; j < 2u; j++) {
            let col = col0 + 2u * lid.x + 32u * j;
            if row < p.m && col < p.n {
                // The pair's second column exists unless n is odd (never with float16 pairs).
                let both = col + 1u < p.n;
                var b1 = 0.0;
                if both {
                    b1 = bias[col + 1u];
                }
                var v = vec2(acc[i][2u * j], acc[i][2u * j + 1u]) + vec2(bias[col], b1);
                let at = row * p.n + col;
                if p.mode == 2u {
                    store(at, bitcast<f32>(dst[at]) + gamma[col] * v.x);
                    if both {
                        store(at + 1u, bitcast<f32>(dst[at + 1u]) + gamma[col + 1u] * v.y);
                    }
                    continue;
                }
                if p.mode == 1u {
                    v = 0.5 * v * (1.0 + vec2(erf(v.x * 0.70710678118654752), erf(v.y * 0.70710678118654752)));
                }
                if both {
                    store2(at, v);
                } else {
                    store(at, v.x);
                }
            }
        }
    }
}

var<workgroup> partial: array<f32, LN_WG>;

// The sum of every thread's `v` over the workgroup, in `partial[0]` (then a barrier).
fn workgroup_sum(li: u32, v: f32) -> f32 {
    partial[li] = v;
    workgroupBarrier();
    for (var s = LN_WG / 2u; s > 0u; s >>= 1u) {
        if li < s {
            partial[li] += partial[li + s];
        }
        workgroupBarrier();
    }
    let total = partial[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(64)
fn layer_norm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let r = wg.y * p.row_threads + wg.x;
    if r >= p.m {
        return;
    }
    let c = p.n;
    let view = r / p.per_view;
    let base = ((p.first_view + view) * p.in_tokens + p.skip + (r - view * p.per_view)) * c;
    var s = 0.0;
    for (var j = li; j < c; j += LN_WG) {
        s += load(base + j);
    }
    let mean = workgroup_sum(li, s) / f32(c);
    var q = 0.0;
    for (var j = li; j < c; j += LN_WG) {
        let d = load(base + j) - mean;
        q += d * d;
    }
    let inv = 1.0 / sqrt(workgroup_sum(li, q) / f32(c) + EPS);
    let out = p.out_offset + r * c;
    if p.dst_half == 1u {
        // Float16 pairs (c is even): a pair a thread.
        for (var j = 2u * li; j < c; j += 2u * LN_WG) {
            let x = vec2(load(base + j), load(base + j + 1u));
            store2(out + j, (x - mean) * inv * vec2(weight[j], weight[j + 1u]) + vec2(bias[j], bias[j + 1u]));
        }
    } else {
        for (var j = li; j < c; j += LN_WG) {
            store(out + j, (load(base + j) - mean) * inv * weight[j] + bias[j]);
        }
    }
}

var<workgroup> keys: array<vec4<f32>, 512>;
var<workgroup> values: array<vec4<f32>, 512>;

@compute @workgroup_size(64)
fn attention(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let tokens = p.m;
    let dim = p.n;
    // A head's width in vec4s (the host checks it is a multiple of 4, at most 64).
    let hd4 = p.k / 4u;
    let stride = 3u * dim;
    let query = wg.x * QUERIES + li;
    let live = query < tokens;
    let first = wg.z * tokens;
    let col = wg.y * p.k;
    // Each query's running state between this dispatch's range of keys and the next one's:
    // the maximum, the sum, then the unnormalised output (`p.k` floats).
    let state_at = ((first + query) * (dim / p.k) + wg.y) * (p.k + 2u);
    var q: array<vec4<f32>, HEAD4>;
    var acc: array<vec4<f32>, HEAD4>;
    var run_max = NEG_BIG;
    var run_sum = 0.0;
    if live {
        for (var d = 0u; d < HEAD4; d++) {
            if d < hd4 {
                q[d] = load4((first + query) * stride + col + 4u * d) * p.scale;
            }
        }
        if p.key_begin > 0u {
            run_max = state[state_at];
            run_sum = state[state_at + 1u];
            for (var d = 0u; d < HEAD4; d++) {
                if d < hd4 {
                    let at = state_at + 2u + 4u * d;
                    acc[d] = vec4(state[at], state[at + 1u], state[at + 2u], state[at + 3u]);
                }
            }
        }
    }
    let key_end = min(p.key_end, tokens);
    for (var k0 = p.key_begin; k0 < key_end; k0 += KEYS) {
        for (var e = li; e < KEYS * HEAD4; e += QUERIES) {
            let j = e / HEAD4;
            let d = e - j * HEAD4;
            var kv = vec4(0.0);
            var vv = vec4(0.0);
            if k0 + j < key_end && d < hd4 {
                let at = (first + k0 + j) * stride + col + 4u * d;
                kv = load4(at + dim);
                vv = load4(at + 2u * dim);
            }
            keys[e] = kv;
            values[e] = vv;
        }
        workgroupBarrier();
        let count = min(KEYS, key_end - k0);
        var s: array<f32, KEYS>;
        var block_max = NEG_BIG;
        for (var j = 0u; j < count; j++) {
            var dot4 = vec4(0.0);
            // Keys past the head's width are zero: the whole vec4 row is summed.
            for (var d = 0u; d < HEAD4; d++) {
                dot4 = fma(q[d], keys[j * HEAD4 + d], dot4);
            }
            s[j] = dot4.x + dot4.y + dot4.z + dot4.w;
            block_max = max(block_max, s[j]);
        }
        let new_max = max(run_max, block_max);
        let rescale = exp(run_max - new_max);
        run_sum *= rescale;
        for (var d = 0u; d < HEAD4; d++) {
            acc[d] *= rescale;
        }
        for (var j = 0u; j < count; j++) {
            let w = exp(s[j] - new_max);
            run_sum += w;
            for (var d = 0u; d < HEAD4; d++) {
                acc[d] = fma(vec4(w), values[j * HEAD4 + d], acc[d]);
            }
        }
        run_max = new_max;
        workgroupBarrier();
    }
    if live {
        if key_end < tokens {
            state[state_at] = run_max;
            state[state_at + 1u] = run_sum;
            for (var d = 0u; d < HEAD4; d++) {
                if d < hd4 {
                    let at = state_at + 2u + 4u * d;
                    state[at] = acc[d].x;
                    state[at + 1u] = acc[d].y;
                    state[at + 2u] = acc[d].z;
                    state[at + 3u] = acc[d].w;
                }
            }
        } else {
            let inv = 1.0 / run_sum;
            for (var d = 0u; d < HEAD4; d++) {
                if d < hd4 {
                    let at = (first + query) * dim + col + 4u * d;
                    let o = acc[d] * inv;
                    store2(at, o.xy);
                    store2(at + 2u, o.zw);
                }
            }
        }
    }
}

@compute @workgroup_size(64)
fn assemble(@builtin(global_invocation_id) gid: vec3<u32>) {
    let flat = gid.y * p.row_threads + gid.x;
    let c = p.n;
    if flat >= p.m * c {
        return;
    }
    let row = flat / c;
    let j = flat - row * c;
    let tokens = p.per_view;
    let view = row / tokens;
    let t = row - view * tokens;
    if t < p.skip {
        store(flat, weight[t * c + j]);
    } else {
        let cell = t - p.skip;
        store(flat, load((view * (tokens - p.skip) + cell) * c + j) + bias[cell * c + j]);
    }
}
