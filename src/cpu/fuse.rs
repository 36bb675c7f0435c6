//! CPU twin of `shaders/fuse.wgsl`: the fusion rule of SPEC §2, one point at a time.
//!
//! [`geometry`] is the shader's `geometry` entry point (distance, validity and per-view tap
//! records); [`accumulate`] is `attributes_*` for one point's whole row. The channel loop is
//! contiguous so it vectorises; on x86-64 with AVX2 it is compiled for AVX2 and chosen at run
//! time (FMA is not enabled: the sums round as separate multiplies and adds).

use glam::{Vec2, Vec3};

use super::common::{reading, MapData, ViewData};
use crate::kernel::common::{bilinear_taps, map_coord, nearest_index, to_camera, to_pixel, MIN_DEPTH};
use crate::kernel::fuse::{FieldParams, Normalization, EPS};

/// The per-view record `geometry` leaves for the attribute pass: the pixel and the coefficient
/// `v_i·w_i / denominator` (0 when the view does not see the point).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct TapRecord {
    /// Pixel (u, v), unrounded.
    pub uv: Vec2,
    /// Weight of this view's attributes.
    pub coef: f32,
}

/// Distance and validity of `x`, filling one tap record per view.
#[inline]
pub(crate) fn geometry(x: Vec3, views: &[ViewData], params: &FieldParams, taps: &mut [TapRecord]) -> (f32, bool) {
    let mu = params.mu;
    let (mut sum_v, mut sum_vw, mut sum_vd) = (0.0f32, 0.0f32, 0.0f32);
    for (view, record) in views.iter().zip(taps.iter_mut()) {
        *record = TapRecord::default();
        if let Some((_, uv, r)) = reading(view, x, mu) {
            let w = ((mu - r.abs()).min(0.0) / mu).exp();
            sum_v += 1.0;
            sum_vw += w;
            sum_vd += r.clamp(-mu, mu);
            *record = TapRecord { uv, coef: w };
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
pub(crate) fn view_taps(record: &TapRecord, view: &ViewData, map: &MapData) -> [(Option<usize>, f32); 4] {
    let c = map_coord(record.uv, (view.width, view.height), (map.width, map.height));
    bilinear_taps(c, map.width, map.height).map(|(index, w)| match index {
        Some(i) => (Some(i), record.coef * w),
        None => (None, 0.0),
    })
}

/// The fused attribute row of one point: `row = Σ_i Σ_taps coef·w·A_i[tap]`, zero where no view
/// sees it. `row` is `channels` long; `scratch` holds the tap list between calls.
///
/// All taps of all views are summed in one pass over the channels, in the shader's order (view
/// by view, tap by tap), so the row is written once.
#[inline]
pub(crate) fn accumulate<'m>(
    taps: &[TapRecord],
    views: &[ViewData],
    maps: &'m [MapData],
    row: &mut [f32],
    scratch: &mut Vec<(f32, &'m [f32])>,
) {
    let c = row.len();
    scratch.clear();
    for ((record, view), map) in taps.iter().zip(views).zip(maps) {
        if record.coef == 0.0 {
            continue;
        }
        for (index, w) in view_taps(record, view, map) {
            if let Some(i) = index {
                scratch.push((w, &map.data[i * c..(i + 1) * c]));
            }
        }
    }
    weighted_sum(row, scratch);
}

/// Channels per block of [`weighted_sum`]: eight AVX registers of accumulators.
const BLOCK: usize = 64;

/// `out[c] = Σ_k w_k · rows_k[c]`, summed left to right.
#[inline]
fn weighted_sum(out: &mut [f32], rows: &[(f32, &[f32])]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { weighted_sum_avx2(out, rows) };
            return;
        }
    }
    weighted_sum_portable(out, rows);
}

#[inline(always)]
fn weighted_sum_portable(out: &mut [f32], rows: &[(f32, &[f32])]) {
    for (b, o) in out.chunks_mut(BLOCK).enumerate() {
        let base = b * BLOCK;
        let mut acc = [0.0f32; BLOCK];
        if o.len() == BLOCK {
            for &(w, row) in rows {
                let r: &[f32; BLOCK] = row[base..base + BLOCK].try_into().expect("block");
                for k in 0..BLOCK {
                    acc[k] += w * r[k];
                }
            }
        } else {
            for &(w, row) in rows {
                for (a, &x) in acc.iter_mut().zip(&row[base..base + o.len()]) {
                    *a += w * x;
                }
            }
        }
        o.copy_from_slice(&acc[..o.len()]);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn weighted_sum_avx2(out: &mut [f32], rows: &[(f32, &[f32])]) {
    weighted_sum_portable(out, rows)
}

/// Whether `x` lies within `margin` of a discontinuity of the fusion rule in some view: a
/// nearest-pixel rounding edge (in pixels), the visibility edge `r = −mu` or the depth edge
/// `z = MIN_DEPTH` (in metres). Two correct implementations may disagree there by one ulp of
/// the projection, so parity tests compare such points separately.
#[cfg_attr(
    not(feature = "internals"),
    allow(dead_code, unreachable_pub, reason = "public to the parity tests through `internals`")
)]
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
