//! CPU twin of `shaders/fuse.wgsl`: the fusion rule of SPEC §2, one point at a time.
//!
//! [`geometry`] is the shader's `geometry` entry point (distance, validity and per-view tap
//! records); [`accumulate`] is `attributes_*` for one point's whole row. The channel loop is
//! contiguous so it vectorises; on x86-64 with AVX2 and FMA it is compiled for them and chosen at
//! run time.

use glam::{Vec2, Vec3, Vec4};

use super::common::{map_coord, nearest_index, to_camera, to_pixel, MIN_DEPTH};
use crate::field::{FieldParams, Normalization, EPS};

/// One view as the fusion loops read it.
#[derive(Debug, Clone)]
pub struct ViewData {
    /// Rows of `[R | t]`.
    pub rows: [Vec4; 3],
    /// `[fx, fy, cx, cy]`.
    pub intrinsics: [f32; 4],
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Depth in metres, 0 = no reading.
    pub depth: Vec<f32>,
}

/// One view's map of an attribute set.
#[derive(Debug, Clone)]
pub struct MapData {
    /// Cells per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `(row · width + column) · channels + channel`.
    pub data: Vec<f32>,
}

/// The per-view record `geometry` leaves for the attribute pass: the pixel and the coefficient
/// `v_i·w_i / denominator` (0 when the view does not see the point).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TapRecord {
    /// Pixel (u, v), unrounded.
    pub uv: Vec2,
    /// Weight of this view's attributes.
    pub coef: f32,
}

/// Distance and validity of `x`, filling one tap record per view.
pub fn geometry(x: Vec3, views: &[ViewData], params: &FieldParams, taps: &mut [TapRecord]) -> (f32, bool) {
    let mu = params.mu;
    let (mut sum_v, mut sum_vw, mut sum_vd) = (0.0f32, 0.0f32, 0.0f32);
    for (view, record) in views.iter().zip(taps.iter_mut()) {
        *record = TapRecord::default();
        let p = to_camera(&view.rows, x);
        if p.z > MIN_DEPTH {
            let uv = to_pixel(view.intrinsics, p);
            let d = nearest_index(uv, view.width, view.height).map_or(0.0, |i| view.depth[i]);
            let r = d - p.z;
            if d > 0.0 && r > -mu {
                let w = ((mu - r.abs()).min(0.0) / mu).exp();
                sum_v += 1.0;
                sum_vw += w;
                sum_vd += r.clamp(-mu, mu);
                *record = TapRecord { uv, coef: w };
            }
        }
    }
    if sum_v == 0.0 {
        return (params.far, false);
    }
    let denom = match params.normalization {
        Normalization::Visible => sum_v + EPS,
        Normalization::Weighted => sum_vw + EPS,
    };
    taps.iter_mut().for_each(|t| t.coef /= denom);
    (sum_vd / (sum_v + EPS), true)
}

/// The four bilinear taps of one view: cell indices (`None` outside the map) and weights scaled
/// by the view's coefficient.
#[inline]
pub fn view_taps(record: &TapRecord, view: &ViewData, map: &MapData) -> [(Option<usize>, f32); 4] {
    let c = map_coord(record.uv, (view.width, view.height), (map.width, map.height));
    let c0 = c.floor();
    let f = c - c0;
    let (x0, y0) = (c0.x as i64, c0.y as i64);
    let corners = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
    let weights = [(1.0 - f.x) * (1.0 - f.y), f.x * (1.0 - f.y), (1.0 - f.x) * f.y, f.x * f.y];
    let (w, h) = (map.width as i64, map.height as i64);
    let mut out = [(None, 0.0); 4];
    for (k, &(x, y)) in corners.iter().enumerate() {
        if x >= 0 && y >= 0 && x < w && y < h {
            out[k] = (Some((y * w + x) as usize), record.coef * weights[k]);
        }
    }
    out
}

/// The fused attribute row of one point: `row = Σ_i Σ_taps coef·w·A_i[tap]`, zero where no view
/// sees it. `row` is `channels` long.
pub fn accumulate(taps: &[TapRecord], views: &[ViewData], maps: &[MapData], row: &mut [f32]) {
    row.fill(0.0);
    let c = row.len();
    for ((record, view), map) in taps.iter().zip(views).zip(maps) {
        if record.coef == 0.0 {
            continue;
        }
        let t = view_taps(record, view, map);
        if let [(Some(a), wa), (Some(b), wb), (Some(cc), wc), (Some(d), wd)] = t {
            let cell = |i: usize| &map.data[i * c..(i + 1) * c];
            axpy4(row, [wa, wb, wc, wd], [cell(a), cell(b), cell(cc), cell(d)]);
        } else {
            for (index, w) in t {
                if let Some(i) = index {
                    axpy4(row, [w, 0.0, 0.0, 0.0], [&map.data[i * c..(i + 1) * c]; 4]);
                }
            }
        }
    }
}

/// `y += w0·x0 + w1·x1 + w2·x2 + w3·x3`, summed left to right like the shader's sequential taps.
#[inline]
fn axpy4(y: &mut [f32], w: [f32; 4], x: [&[f32]; 4]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            unsafe { axpy4_avx2(y, w, x) };
            return;
        }
    }
    axpy4_portable(y, w, x);
}

#[inline(always)]
fn axpy4_portable(y: &mut [f32], w: [f32; 4], x: [&[f32]; 4]) {
    let n = y.len();
    let (x0, x1, x2, x3) = (&x[0][..n], &x[1][..n], &x[2][..n], &x[3][..n]);
    for i in 0..n {
        y[i] = y[i] + w[0] * x0[i] + w[1] * x1[i] + w[2] * x2[i] + w[3] * x3[i];
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn axpy4_avx2(y: &mut [f32], w: [f32; 4], x: [&[f32]; 4]) {
    axpy4_portable(y, w, x)
}

/// Whether `x` lies within `margin` of a discontinuity of the fusion rule in some view: a
/// nearest-pixel rounding edge (in pixels), the visibility edge `r = −mu` or the depth edge
/// `z = MIN_DEPTH` (in metres). Two correct implementations may disagree there by one ulp of
/// the projection, so parity tests compare such points separately.
pub fn near_discontinuity(
    x: Vec3,
    views: &[ViewData],
    params: &FieldParams,
    pixel_margin: f32,
    metric_margin: f32,
) -> bool {
    views.iter().any(|view| {
        let p = to_camera(&view.rows, x);
        if (p.z - MIN_DEPTH).abs() < metric_margin {
            return true;
        }
        if p.z <= MIN_DEPTH {
            return false;
        }
        let uv = to_pixel(view.intrinsics, p);
        let frac = (uv + 0.5) - (uv + 0.5).floor();
        let near_edge = |f: f32| f < pixel_margin || f > 1.0 - pixel_margin;
        if near_edge(frac.x) || near_edge(frac.y) {
            return true;
        }
        match nearest_index(uv, view.width, view.height) {
            Some(i) if view.depth[i] > 0.0 => ((view.depth[i] - p.z) + params.mu).abs() < metric_margin,
            _ => false,
        }
    })
}
