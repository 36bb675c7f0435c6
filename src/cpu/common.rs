//! CPU side of `shaders/common.wgsl`: a view and an attribute map as the CPU loops read them,
//! and what one view reads for a point (SPEC §2). The conventions themselves (projection,
//! nearest pixel, map coordinates) are the kernel contract's, `kernel::common`.

use glam::{Vec2, Vec3, Vec4};

use crate::frame::Shared;
use crate::kernel::common::{nearest_index, to_camera, to_pixel, MIN_DEPTH};

/// One view as the fusion loops read it.
#[derive(Debug, Clone)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct ViewData {
    /// Rows of `[R | t]`.
    pub rows: [Vec4; 3],
    /// `[fx, fy, cx, cy]`.
    pub intrinsics: [f32; 4],
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Depth in metres, 0 = no reading (the frame's own buffer, shared).
    pub depth: Shared<f32>,
}

/// One view's map of an attribute set.
#[derive(Debug, Clone)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct MapData {
    /// Cells per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `(row · width + column) · channels + channel` (the frame's own buffer when unprojected).
    pub data: Shared<f32>,
}

/// What `view` reads for `x` when it sees it (SPEC §2: camera depth above `MIN_DEPTH`, a
/// positive nearest-pixel depth `d`, `r = d − z > −mu`): the camera point, the pixel and `r`.
#[inline]
pub(crate) fn reading(view: &ViewData, x: Vec3, mu: f32) -> Option<(Vec3, Vec2, f32)> {
    let p = to_camera(&view.rows, x);
    if p.z <= MIN_DEPTH {
        return None;
    }
    let uv = to_pixel(view.intrinsics, p);
    let d = nearest_index(uv, view.width, view.height).map_or(0.0, |i| view.depth[i]);
    let r = d - p.z;
    (d > 0.0 && r > -mu).then_some((p, uv, r))
}
