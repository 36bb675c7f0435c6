//! The two resamplings the public pipeline does around the model, reproduced bit for bit where
//! the reference is integer and to float32 rounding where it is float:
//! - the image resize: PIL's `Image.resize(size, BILINEAR)` on an 8-bit RGB image (what
//!   torchvision's `Resize` does to a PIL image), a separable triangle filter widened by the
//!   scale when shrinking, coefficients in 22-bit fixed point, rows first, each pass rounded and
//!   clamped to 8 bits (Pillow's `Resample.c`);
//! - the positional embedding's bicubic interpolation from the 37 × 37 grid
//!   (`torch.nn.functional.interpolate(mode="bicubic")`): the plain models give a scale factor
//!   with the authors' +0.1 offset and no antialias (Keys' cubic, a = −0.75, indices clamped at
//!   the border, the coordinate mapped with the inverse of the given scale); the register variants
//!   give the output size with antialias (a separable a = −0.5 cubic widened by the scale when
//!   shrinking, normalised weights: PyTorch's port of PIL's filter).

/// Pillow's fixed-point precision for 8-bit images: 32 − 8 − 2 bits.
const PRECISION_BITS: u32 = 22;

/// Per output index: the first input index, and the weights of it and the following inputs.
struct Taps {
    first: Vec<usize>,
    weights: Vec<Vec<f64>>,
}

/// Pillow's `precompute_coeffs` for a filter of `support` (1 for bilinear, 2 for bicubic) and
/// `filter`; also PyTorch's antialiased weights, which are the same computation.
fn taps(input: usize, output: usize, support: f64, filter: impl Fn(f64) -> f64) -> Taps {
    let scale = input as f64 / output as f64;
    let filterscale = scale.max(1.0);
    let support = support * filterscale;
    let ss = 1.0 / filterscale;
    let mut t = Taps { first: Vec::with_capacity(output), weights: Vec::with_capacity(output) };
    for xx in 0..output {
        let center = (xx as f64 + 0.5) * scale;
        // C's (int) truncates towards zero; a negative start is then clamped to 0 either way.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(input as i64).max(xmin as i64) as usize;
        let mut w: Vec<f64> = (xmin..xmax).map(|x| filter((x as f64 - center + 0.5) * ss)).collect();
        let total: f64 = w.iter().sum();
        if total != 0.0 {
            w.iter_mut().for_each(|v| *v /= total);
        }
        t.first.push(xmin);
        t.weights.push(w);
    }
    t
}

fn bilinear(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        1.0 - x
    } else {
        0.0
    }
}

/// The 22-bit integer coefficients Pillow rounds its weights to (away from zero at half).
fn fixed(t: &Taps) -> Vec<Vec<i64>> {
    let one = (1u64 << PRECISION_BITS) as f64;
    t.weights
        .iter()
        .map(|w| w.iter().map(|&v| if v < 0.0 { (-0.5 + v * one) as i64 } else { (0.5 + v * one) as i64 }).collect())
        .collect()
}

fn clip8(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// PIL's bilinear resize of a `height × width × 3` 8-bit image to `out_h × out_w` (rows of
/// the image first, then columns, as Pillow does).
pub fn resize_rgb8(image: &[u8], width: usize, height: usize, out_w: usize, out_h: usize) -> Vec<u8> {
    let half = 1i64 << (PRECISION_BITS - 1);
    let hz = taps(width, out_w, 1.0, bilinear);
    let vt = taps(height, out_h, 1.0, bilinear);
    let (kh, kv) = (fixed(&hz), fixed(&vt));
    // Horizontal pass over every input row (Pillow limits it to the rows the vertical pass
    // reads; the others are never used, so the result is the same).
    let mut temp = vec![0u8; height * out_w * 3];
    if out_w == width {
        temp.copy_from_slice(image);
    } else {
        for y in 0..height {
            let row = &image[y * width * 3..(y + 1) * width * 3];
            for x in 0..out_w {
                for c in 0..3 {
                    let mut ss = half;
                    for (j, &k) in kh[x].iter().enumerate() {
                        ss += row[(hz.first[x] + j) * 3 + c] as i64 * k;
                    }
                    temp[(y * out_w + x) * 3 + c] = clip8(ss);
                }
            }
        }
    }
    if out_h == height {
        return temp;
    }
    let mut out = vec![0u8; out_h * out_w * 3];
    for y in 0..out_h {
        for x in 0..out_w {
            for c in 0..3 {
                let mut ss = half;
                for (j, &k) in kv[y].iter().enumerate() {
                    ss += temp[((vt.first[y] + j) * out_w + x) * 3 + c] as i64 * k;
                }
                out[(y * out_w + x) * 3 + c] = clip8(ss);
            }
        }
    }
    out
}

/// Keys' cubic convolution weights of the four taps around fraction `t` (PyTorch's
/// `get_cubic_upsample_coefficients`, a = −0.75).
fn cubic_coefficients(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let c1 = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t)]
}

/// A `rows × cols × dim` grid (row-major, channels last) interpolated bicubically to
/// `out_rows × out_cols` with PyTorch's plain bicubic given scale factors `scale` (rows, cols):
/// the source coordinate is `(dst + 0.5) / scale − 0.5`, not clamped, its four taps clamped to
/// the grid; each output is four row interpolations combined down the column.
pub fn bicubic_scaled(
    grid: &[f32],
    (rows, cols, dim): (usize, usize, usize),
    (out_rows, out_cols): (usize, usize),
    scale: (f64, f64),
) -> Vec<f32> {
    // PyTorch computes 1 / scale in double and the coordinates in float.
    let (sy, sx) = ((1.0 / scale.0) as f32, (1.0 / scale.1) as f32);
    let at = |r: i64, c: i64| {
        let (r, c) = (r.clamp(0, rows as i64 - 1) as usize, c.clamp(0, cols as i64 - 1) as usize);
        &grid[(r * cols + c) * dim..(r * cols + c + 1) * dim]
    };
    let mut out = vec![0f32; out_rows * out_cols * dim];
    for oy in 0..out_rows {
        let ry = sy * (oy as f32 + 0.5) - 0.5;
        let iy = ry.floor();
        let wy = cubic_coefficients(ry - iy);
        for ox in 0..out_cols {
            let rx = sx * (ox as f32 + 0.5) - 0.5;
            let ix = rx.floor();
            let wx = cubic_coefficients(rx - ix);
            let o = &mut out[(oy * out_cols + ox) * dim..(oy * out_cols + ox + 1) * dim];
            for (d, v) in o.iter_mut().enumerate() {
                let mut rows4 = [0f32; 4];
                for (k, r) in rows4.iter_mut().enumerate() {
                    let y = iy as i64 - 1 + k as i64;
                    let p = |j: i64| at(y, ix as i64 - 1 + j)[d];
                    *r = p(0) * wx[0] + p(1) * wx[1] + p(2) * wx[2] + p(3) * wx[3];
                }
                *v = rows4[0] * wy[0] + rows4[1] * wy[1] + rows4[2] * wy[2] + rows4[3] * wy[3];
            }
        }
    }
    out
}

/// The antialiased cubic PyTorch uses with `antialias=True` (PIL's bicubic, a = −0.5).
fn aa_cubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// A `rows × cols × dim` grid resized to `out_rows × out_cols` with PyTorch's antialiased
/// bicubic (given output size): separable, columns first, then rows.
pub fn bicubic_antialiased(
    grid: &[f32],
    (rows, cols, dim): (usize, usize, usize),
    (out_rows, out_cols): (usize, usize),
) -> Vec<f32> {
    let hz = taps(cols, out_cols, 2.0, aa_cubic);
    let vt = taps(rows, out_rows, 2.0, aa_cubic);
    let mut temp = vec![0f32; rows * out_cols * dim];
    for r in 0..rows {
        for x in 0..out_cols {
            let o = &mut temp[(r * out_cols + x) * dim..(r * out_cols + x + 1) * dim];
            for (j, &w) in hz.weights[x].iter().enumerate() {
                let src = &grid[(r * cols + hz.first[x] + j) * dim..][..dim];
                let w = w as f32;
                o.iter_mut().zip(src).for_each(|(v, s)| *v += s * w);
            }
        }
    }
    let mut out = vec![0f32; out_rows * out_cols * dim];
    for y in 0..out_rows {
        for x in 0..out_cols {
            let o = &mut out[(y * out_cols + x) * dim..(y * out_cols + x + 1) * dim];
            for (j, &w) in vt.weights[y].iter().enumerate() {
                let src = &temp[((vt.first[y] + j) * out_cols + x) * dim..][..dim];
                let w = w as f32;
                o.iter_mut().zip(src).for_each(|(v, s)| *v += s * w);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_identity_and_constants_stay_constant() {
        let img: Vec<u8> = (0..5 * 4 * 3).map(|i| (i * 37 % 256) as u8).collect();
        assert_eq!(resize_rgb8(&img, 5, 4, 5, 4), img);
        let flat = vec![77u8; 6 * 3 * 3];
        assert!(resize_rgb8(&flat, 6, 3, 11, 7).iter().all(|&v| v == 77));
        let g = vec![0.25f32; 3 * 3 * 2];
        for v in bicubic_scaled(&g, (3, 3, 2), (4, 5), (4.1 / 3.0, 5.1 / 3.0)) {
            assert!((v - 0.25).abs() < 1e-6);
        }
        for v in bicubic_antialiased(&g, (3, 3, 2), (2, 5)) {
            assert!((v - 0.25).abs() < 1e-6);
        }
    }
}
