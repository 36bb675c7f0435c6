//! Contract of `shaders/common.wgsl`: the camera model and pixel conventions of SPEC §1–2 that
//! every kernel, both backends and the capabilities share. Written to be read side by side with
//! the shader.

use glam::{Vec2, Vec3, Vec4};

pub(crate) use crate::camera::MIN_DEPTH;
use crate::frame::AttributeMap;

/// Camera coordinates of a world point: `p_i = row_i · (x, 1)`.
#[inline]
pub(crate) fn to_camera(rows: &[Vec4; 3], x: Vec3) -> Vec3 {
    let h = x.extend(1.0);
    Vec3::new(rows[0].dot(h), rows[1].dot(h), rows[2].dot(h))
}

/// Pixel (u, v) of a camera-space point with `z > MIN_DEPTH`; `intrinsics` is `[fx, fy, cx, cy]`.
#[inline]
pub(crate) fn to_pixel(intrinsics: [f32; 4], p: Vec3) -> Vec2 {
    let [fx, fy, cx, cy] = intrinsics;
    Vec2::new(fx * p.x / p.z + cx, fy * p.y / p.z + cy)
}

/// Nearest pixel index of (u, v) in a `width × height` image, `None` outside. Rounds half up
/// (`floor(u + 0.5)`), the same as the shader.
#[inline]
pub(crate) fn nearest_index(uv: Vec2, width: u32, height: u32) -> Option<usize> {
    let c = (uv + 0.5).floor();
    if !(c.x >= 0.0 && c.y >= 0.0 && c.x < width as f32 && c.y < height as f32) {
        return None;
    }
    Some(c.y as usize * width as usize + c.x as usize)
}

/// Corner-aligned map coordinate of image pixel (u, v): pixel 0 ↔ cell 0, pixel W−1 ↔ cell
/// W_m−1.
#[inline]
pub(crate) fn map_coord(uv: Vec2, image: (u32, u32), map: (u32, u32)) -> Vec2 {
    let num = Vec2::new(map.0 as f32 - 1.0, map.1 as f32 - 1.0);
    let den = Vec2::new(image.0 as f32 - 1.0, image.1 as f32 - 1.0).max(Vec2::ONE);
    uv * num / den
}

/// Image pixel of map cell `cell`: the inverse of [`map_coord`].
#[inline]
pub(crate) fn map_pixel(cell: Vec2, image: (u32, u32), map: (u32, u32)) -> Vec2 {
    let num = Vec2::new(image.0 as f32 - 1.0, image.1 as f32 - 1.0);
    let den = Vec2::new(map.0 as f32 - 1.0, map.1 as f32 - 1.0).max(Vec2::ONE);
    cell * num / den
}

/// The four bilinear taps of map coordinate `c` in a `width × height` map, zero-padded: per
/// corner (x0,y0), (x0+1,y0), (x0,y0+1), (x0+1,y0+1) its cell index (`None` outside the map)
/// and its bilinear weight.
#[inline]
pub(crate) fn bilinear_taps(c: Vec2, width: u32, height: u32) -> [(Option<usize>, f32); 4] {
    let c0 = c.floor();
    let f = c - c0;
    let (x0, y0) = (c0.x as i64, c0.y as i64);
    let corners = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
    let weights = [(1.0 - f.x) * (1.0 - f.y), f.x * (1.0 - f.y), (1.0 - f.x) * f.y, f.x * f.y];
    let (w, h) = (width as i64, height as i64);
    let mut out = [(None, 0.0); 4];
    for (k, &(x, y)) in corners.iter().enumerate() {
        out[k].1 = weights[k];
        if x >= 0 && y >= 0 && x < w && y < h {
            out[k].0 = Some((y * w + x) as usize);
        }
    }
    out
}

/// The taps of the bilinear sample of a `map`-sized attribute map of an `image`-sized view at
/// image pixel `uv`: [`map_coord`], then [`bilinear_taps`], taps outside the map or of zero
/// weight left out, in tap order. Summing `w · cell` over them in this order, from zero, is the
/// sample every backend gives ([`sample_map_into`] for a map in host memory).
pub(crate) fn pixel_taps(uv: Vec2, image: (u32, u32), map: (u32, u32)) -> Vec<(usize, f32)> {
    bilinear_taps(map_coord(uv, image, map), map.0, map.1)
        .into_iter()
        .filter_map(|(cell, w)| cell.filter(|_| w != 0.0).map(|i| (i, w)))
        .collect()
}

/// `Σ w · cell` over `taps` (each a cell's `c` values and its weight), in order from zero: a
/// [`pixel_taps`] sample from cells wherever they were read.
pub(crate) fn sum_taps<'a>(taps: impl IntoIterator<Item = (&'a [f32], f32)>, c: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; c];
    for (cell, w) in taps {
        out.iter_mut().zip(cell).for_each(|(o, &v)| *o += w * v);
    }
    out
}

/// Adds the bilinear sample of `map` (the attribute map of an `image`-sized view) at image pixel
/// `uv` into `out` (`map.channels` wide): [`map_coord`], then [`bilinear_taps`], taps of zero
/// weight skipped. The host-side sampling of a map at a pixel, for every caller.
pub(crate) fn sample_map_into(map: &AttributeMap, image: (u32, u32), uv: Vec2, out: &mut [f32]) {
    let c = map.channels;
    for (i, w) in pixel_taps(uv, image, (map.width, map.height)) {
        out.iter_mut().zip(&map.data[i * c..(i + 1) * c]).for_each(|(o, &v)| *o += w * v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_and_borders() {
        assert_eq!(nearest_index(Vec2::new(-0.5, 0.0), 4, 3), Some(0));
        assert_eq!(nearest_index(Vec2::new(-0.51, 0.0), 4, 3), None);
        assert_eq!(nearest_index(Vec2::new(3.49, 2.49), 4, 3), Some(11));
        assert_eq!(nearest_index(Vec2::new(3.5, 0.0), 4, 3), None);
        assert_eq!(nearest_index(Vec2::new(1.5, 0.5), 4, 3), Some(4 + 2));
        assert_eq!(nearest_index(Vec2::new(f32::NAN, 0.0), 4, 3), None);
        let c = map_coord(Vec2::new(639.0, 359.0), (640, 360), (64, 36));
        assert!((c - Vec2::new(63.0, 35.0)).length() < 1e-4);
    }

    #[test]
    fn bilinear_taps_sum_to_one_inside_and_pad_outside() {
        let taps = bilinear_taps(Vec2::new(1.25, 0.5), 4, 3);
        assert!((taps.iter().map(|t| t.1).sum::<f32>() - 1.0).abs() < 1e-6);
        assert_eq!(taps[0].0, Some(1));
        let edge = bilinear_taps(Vec2::new(3.5, 2.5), 4, 3);
        assert_eq!(edge.iter().filter(|t| t.0.is_some()).count(), 1);
    }
}
