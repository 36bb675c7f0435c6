//! Host mirrors of the WGSL structs. Each must match its shader struct field for field; the
//! test below checks size and alignment against naga's own layout of the shaders.

use bytemuck::{Pod, Zeroable};

use crate::camera::Camera;

/// Must match `Camera` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuCamera {
    /// Rows of `[R | t]`.
    pub rows: [[f32; 4]; 3],
    /// `[fx, fy, cx, cy]`.
    pub intrinsics: [f32; 4],
    /// Image width, height, offset of the view's depth in the depth buffer, unused.
    pub size: [u32; 4],
}

impl GpuCamera {
    /// The mirror of `camera`, its depth starting at `depth_offset`.
    pub fn new(camera: &Camera, depth_offset: u32) -> Self {
        Self {
            rows: camera.rows().map(|r| r.to_array()),
            intrinsics: camera.intrinsics().to_array(),
            size: [camera.width(), camera.height(), depth_offset, 0],
        }
    }
}

/// Must match `GeometryParams` in `shaders/fuse.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GeometryParams {
    /// Points in this chunk.
    pub n_points: u32,
    /// Views.
    pub n_views: u32,
    /// Truncation.
    pub mu: f32,
    /// Denominator epsilon.
    pub eps: f32,
    /// Distance of unseen points.
    pub far: f32,
    /// 1 for the `Σ v w` denominator.
    pub normalized: u32,
    /// Padding.
    pub pad: [u32; 2],
}

/// Must match `AttributeParams` in `shaders/fuse.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct AttributeParams {
    /// Points in this chunk.
    pub n_points: u32,
    /// Views (the tap record stride).
    pub n_views: u32,
    /// Channel pairs per cell.
    pub pairs: u32,
    /// First view of this map group.
    pub view_begin: u32,
    /// One past its last view.
    pub view_end: u32,
    /// 1 to add to the output (every group after the first).
    pub accumulate: u32,
    /// Threads per dispatch row.
    pub row_threads: u32,
    /// Padding.
    pub pad: u32,
}

/// Must match `MapMeta` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct MapMeta {
    /// Cells per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// First pair of the map in its group buffer.
    pub offset: u32,
    /// Padding.
    pub pad: u32,
}

/// Must match `TapSet` in `shaders/fuse.wgsl` (written and read by the device only; mirrored for
/// its size).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct TapSet {
    /// Cell offsets in pairs.
    pub index: [u32; 4],
    /// Coefficient-scaled bilinear weights.
    pub weight: [f32; 4],
}

/// Must match `FpsParams` in `shaders/fps.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct FpsParams {
    /// Candidates.
    pub n: u32,
    /// Picks.
    pub k: u32,
    /// First pick.
    pub start: u32,
    /// Padding.
    pub pad: u32,
}

/// Must match `ProjectParams` in `shaders/project_maps.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct ProjectParams {
    /// Cells in this chunk.
    pub n_cells: u32,
    /// C.
    pub in_channels: u32,
    /// k.
    pub out_channels: u32,
    /// k rounded up to even.
    pub out_stride: u32,
    /// Threads per dispatch row.
    pub row_threads: u32,
    /// Padding.
    pub pad: [u32; 3],
}

/// Must match `TrackParams` in `shaders/track.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct TrackParams {
    /// Keypoints.
    pub n_points: u32,
    /// Views.
    pub n_views: u32,
    /// Instances.
    pub n_instances: u32,
    /// Channel pairs per cell and reference row.
    pub pairs: u32,
    /// Truncation.
    pub mu: f32,
    /// Denominator epsilon.
    pub eps: f32,
    /// Distance of unseen points.
    pub far: f32,
    /// 1 for the `Σ v w` denominator.
    pub normalized: u32,
    /// 1 when the maps are float16 pairs.
    pub f16_maps: u32,
    /// Workgroups per dispatch row of `keypoint_terms`.
    pub row_groups: u32,
    /// Free-space weight.
    pub free_weight: f32,
    /// Regulariser weight.
    pub regularizer: f32,
    /// Adam learning rate.
    pub learning_rate: f32,
    /// Adam β₁.
    pub beta1: f32,
    /// Adam β₂.
    pub beta2: f32,
    /// Adam ε.
    pub epsilon: f32,
}

/// Must match `Span` in `shaders/track.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuSpan {
    /// First keypoint.
    pub begin: u32,
    /// One past the last.
    pub end: u32,
    /// Padding.
    pub pad: [u32; 2],
    /// Rotation centre (w unused).
    pub pivot: [f32; 4],
}

/// Must match `MotionState` in `shaders/track.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuMotion {
    /// Translation.
    pub t: [f32; 4],
    /// Rotation vector.
    pub omega: [f32; 4],
    /// Best translation so far; `w` is its loss.
    pub best_t: [f32; 4],
    /// Best rotation so far.
    pub best_omega: [f32; 4],
    /// First moment of t; `w` counts steps.
    pub m_t: [f32; 4],
    /// First moment of ω.
    pub m_omega: [f32; 4],
    /// Second moment of t.
    pub v_t: [f32; 4],
    /// Second moment of ω.
    pub v_omega: [f32; 4],
}

/// Must match `Term` in `shaders/track.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuTerm {
    /// Moved point, descriptor distance.
    pub point_desc: [f32; 4],
    /// ∂/∂t, free-space term.
    pub grad_t_free: [f32; 4],
    /// ∂/∂ω, cosine.
    pub grad_omega_cosine: [f32; 4],
    /// Views that see the point.
    pub views: u32,
    /// Padding.
    pub pad: [u32; 3],
}

/// Must match `RolloutParams` in `shaders/rollout.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct RolloutParams {
    /// Keypoints.
    pub n_points: u32,
    /// Action sequences.
    pub n_samples: u32,
    /// Steps per sequence.
    pub horizon: u32,
    /// Numbers per action.
    pub action_dim: u32,
    /// 0 pick-and-place, 1 push.
    pub model: u32,
    /// Workgroups per dispatch row.
    pub row_groups: u32,
    /// Longest push.
    pub max_length: f32,
    /// Half the pusher's width.
    pub half_width: f32,
    /// Squared radius of gyration about the pivot.
    pub gyration: f32,
    /// Padding.
    pub pad: [u32; 3],
    /// Pivot xyz, `1 / Σ weights` in w.
    pub pivot: [f32; 4],
    /// The reference camera.
    pub camera: GpuCamera,
}

/// Must match `MatchParams` in `shaders/goal_match.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct MatchParams {
    /// Keypoint descriptors in this dispatch.
    pub n_queries: u32,
    /// Goal instances.
    pub n_groups: u32,
    /// Channels.
    pub channels: u32,
    /// Map width.
    pub map_width: u32,
    /// The whole map's height.
    pub map_height: u32,
    /// Goal image width.
    pub image_width: u32,
    /// Goal image height.
    pub image_height: u32,
    /// Soft-argmax window radius, cells.
    pub radius: u32,
    /// Soft-argmax temperature.
    pub temperature: f32,
    /// Workgroups per dispatch row.
    pub row_groups: u32,
    /// First bound map row.
    pub row_offset: u32,
    /// Bound rows.
    pub bound_rows: u32,
    /// First owned cell, within the bound rows.
    pub cell_begin: u32,
    /// One past the last owned cell.
    pub cell_end: u32,
    /// Padding.
    pub pad: [u32; 2],
}

/// Must match `Match` in `shaders/goal_match.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuMatch {
    /// Best cosine.
    pub cosine: f32,
    /// Its cell.
    pub cell: u32,
    /// Refined pixel.
    pub pixel: [f32; 2],
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::shaders::STRUCT_LAYOUTS;

    fn check<T>(shader: &str, name: &str) {
        let layout = STRUCT_LAYOUTS
            .iter()
            .find(|l| l.shader == shader && l.name == name)
            .unwrap_or_else(|| panic!("shaders/{shader}.wgsl declares no struct {name}"));
        assert_eq!(std::mem::size_of::<T>(), layout.size as usize, "size of {name} differs from shaders/{shader}.wgsl");
        assert!((layout.align as usize).is_multiple_of(std::mem::align_of::<T>()), "alignment of {name}");
    }

    #[test]
    fn host_mirrors_match_shader_layouts() {
        check::<GpuCamera>("fuse", "Camera");
        check::<GpuCamera>("project_maps", "Camera");
        check::<GeometryParams>("fuse", "GeometryParams");
        check::<AttributeParams>("fuse", "AttributeParams");
        check::<MapMeta>("fuse", "MapMeta");
        check::<TapSet>("fuse", "TapSet");
        check::<ProjectParams>("project_maps", "ProjectParams");
        check::<FpsParams>("fps", "FpsParams");
        check::<GpuCamera>("track", "Camera");
        check::<MapMeta>("track", "MapMeta");
        check::<TrackParams>("track", "TrackParams");
        check::<GpuSpan>("track", "Span");
        check::<GpuMotion>("track", "MotionState");
        check::<GpuTerm>("track", "Term");
        check::<GpuCamera>("rollout", "Camera");
        check::<RolloutParams>("rollout", "RolloutParams");
        check::<MatchParams>("goal_match", "MatchParams");
        check::<GpuMatch>("goal_match", "Match");
    }
}
