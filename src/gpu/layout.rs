//! Host mirrors of the WGSL structs. Each must match its shader struct member for member (same
//! names, same offsets and sizes); the test below checks every member against naga's own layout
//! of the shaders.

use bytemuck::{Pod, Zeroable};

use crate::camera::Camera;

/// Must match `Camera` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuCamera {
    /// Row 0 of `[R | t]`.
    pub(crate) row0: [f32; 4],
    /// Row 1 of `[R | t]`.
    pub(crate) row1: [f32; 4],
    /// Row 2 of `[R | t]`.
    pub(crate) row2: [f32; 4],
    /// `[fx, fy, cx, cy]`.
    pub(crate) intrinsics: [f32; 4],
    /// Image width, height, offset of the view's depth in the depth buffer, unused.
    pub(crate) size: [u32; 4],
}

impl GpuCamera {
    /// The mirror of `camera`, its depth starting at `depth_offset`.
    pub(crate) fn new(camera: &Camera, depth_offset: u32) -> Self {
        let [row0, row1, row2] = camera.rows().map(|r| r.to_array());
        Self {
            row0,
            row1,
            row2,
            intrinsics: camera.intrinsics().to_array(),
            size: [camera.width(), camera.height(), depth_offset, 0],
        }
    }
}

/// Must match `GeometryParams` in `shaders/fuse.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GeometryParams {
    /// Points in this chunk.
    pub(crate) n_points: u32,
    /// Views.
    pub(crate) n_views: u32,
    /// Truncation.
    pub(crate) mu: f32,
    /// Denominator epsilon.
    pub(crate) eps: f32,
    /// Distance of unseen points.
    pub(crate) far: f32,
    /// 1 for the `Σ v w` denominator.
    pub(crate) normalized: u32,
    /// Padding.
    pub(crate) _pad0: u32,
    /// Padding.
    pub(crate) _pad1: u32,
}

/// Must match `AttributeParams` in `shaders/fuse.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct AttributeParams {
    /// Points in this chunk.
    pub(crate) n_points: u32,
    /// Views (the tap record stride).
    pub(crate) n_views: u32,
    /// Channel pairs per cell.
    pub(crate) pairs: u32,
    /// First view of this map group.
    pub(crate) view_begin: u32,
    /// One past its last view.
    pub(crate) view_end: u32,
    /// 1 to add to the output (every group after the first).
    pub(crate) accumulate: u32,
    /// Threads per dispatch row (similarity: workgroups per row).
    pub(crate) row_threads: u32,
    /// References of a similarity query.
    pub(crate) n_refs: u32,
}

/// Must match `MapMeta` in `shaders/common.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct MapMeta {
    /// Cells per row.
    pub(crate) width: u32,
    /// Rows.
    pub(crate) height: u32,
    /// First pair of the map in its group buffer.
    pub(crate) offset: u32,
    /// Padding.
    pub(crate) _pad0: u32,
}

/// Must match `TapSet` in `shaders/fuse.wgsl` (written and read by the device only; mirrored for
/// its size).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct TapSet {
    /// Cell offsets in pairs.
    pub(crate) index: [u32; 4],
    /// Coefficient-scaled bilinear weights.
    pub(crate) weight: [f32; 4],
}

/// Must match `FpsParams` in `shaders/fps.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct FpsParams {
    /// Candidates.
    pub(crate) n: u32,
    /// Picks.
    pub(crate) k: u32,
    /// First pick.
    pub(crate) start: u32,
    /// Workgroups of `fps_init` and `fps_update`.
    pub(crate) groups: u32,
    /// Picks per dispatch of the one-workgroup `fps`.
    pub(crate) per_dispatch: u32,
    pub(crate) _pad0: u32,
    pub(crate) _pad1: u32,
    pub(crate) _pad2: u32,
}

/// Must match `PileParams` in `shaders/pile.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct PileParams {
    /// Particles.
    pub(crate) n_particles: u32,
    /// Goal particles.
    pub(crate) n_goal: u32,
    /// Pushes per sequence.
    pub(crate) horizon: u32,
    /// Samples in the batch.
    pub(crate) n_samples: u32,
    /// Longest push, metres.
    pub(crate) max_length: f32,
    /// Half the pusher's width, metres.
    pub(crate) half_width: f32,
    /// Workgroups per row of the dispatch.
    pub(crate) row_groups: u32,
    /// 0: the sweep; 1: the learned model (weights in the `net` buffer).
    pub(crate) learned: u32,
}

/// Must match `VitParams` in `shaders/vit.wgsl` (one struct for its four entry points; each
/// member's use is stated there).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable, Default)]
pub(crate) struct VitParams {
    /// Rows (gemm, layer norm, assemble); tokens per view (attention).
    pub(crate) m: u32,
    /// Output columns (gemm); the width (the others).
    pub(crate) n: u32,
    /// The inner size (gemm); a head's width (attention).
    pub(crate) k: u32,
    /// The gemm's epilogue (0 bias, 1 GELU, 2 residual with layer scale).
    pub(crate) mode: u32,
    /// Layer norm: output rows per view; assemble: tokens per view.
    pub(crate) per_view: u32,
    /// Layer norm: input tokens per view.
    pub(crate) in_tokens: u32,
    /// Layer norm: tokens skipped per input view; assemble: head tokens.
    pub(crate) skip: u32,
    /// Layer norm: the first output element.
    pub(crate) out_offset: u32,
    /// Workgroups or threads per dispatch row.
    pub(crate) row_threads: u32,
    /// Layer norm: the input view of its first output row.
    pub(crate) first_view: u32,
    /// Attention: 1/√(head width).
    pub(crate) scale: f32,
    /// Attention: the first key of this dispatch's range.
    pub(crate) key_begin: u32,
    /// Attention: the end of this dispatch's range of keys.
    pub(crate) key_end: u32,
    /// Gemm: 1 for a float16 weight.
    pub(crate) half: u32,
    /// 1 when `src` holds float16 pairs.
    pub(crate) src_half: u32,
    /// 1 when `dst` takes float16 pairs.
    pub(crate) dst_half: u32,
}

/// Must match `ProjectParams` in `shaders/project_maps.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct ProjectParams {
    /// Cells in this chunk.
    pub(crate) n_cells: u32,
    /// C.
    pub(crate) in_channels: u32,
    /// k.
    pub(crate) out_channels: u32,
    /// k rounded up to even.
    pub(crate) out_stride: u32,
    /// Threads per dispatch row.
    pub(crate) row_threads: u32,
    /// Padding.
    pub(crate) _pad0: u32,
    /// Padding.
    pub(crate) _pad1: u32,
    /// Padding.
    pub(crate) _pad2: u32,
}

/// Must match `TrackParams` in `shaders/track.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct TrackParams {
    /// Keypoints.
    pub(crate) n_points: u32,
    /// Views.
    pub(crate) n_views: u32,
    /// Instances.
    pub(crate) n_instances: u32,
    /// Channel pairs per cell and reference row.
    pub(crate) pairs: u32,
    /// Truncation.
    pub(crate) mu: f32,
    /// Denominator epsilon.
    pub(crate) eps: f32,
    /// Distance of unseen points.
    pub(crate) far: f32,
    /// 1 for the `Σ v w` denominator.
    pub(crate) normalized: u32,
    /// 1 when the maps are float16 pairs.
    pub(crate) f16_maps: u32,
    /// Workgroups per dispatch row of `keypoint_terms`.
    pub(crate) row_groups: u32,
    /// Free-space weight.
    pub(crate) free_weight: f32,
    /// Regulariser weight.
    pub(crate) regularizer: f32,
    /// Adam learning rate.
    pub(crate) learning_rate: f32,
    /// Adam β₁.
    pub(crate) beta1: f32,
    /// Adam β₂.
    pub(crate) beta2: f32,
    /// Adam ε.
    pub(crate) epsilon: f32,
    /// Early-stop tolerance.
    pub(crate) tolerance: f32,
    /// Early-stop patience (0: never).
    pub(crate) patience: u32,
    /// Padding.
    pub(crate) _pad0: u32,
    /// Padding.
    pub(crate) _pad1: u32,
}

/// Must match `Span` in `shaders/track.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuSpan {
    /// First keypoint.
    pub(crate) begin: u32,
    /// One past the last.
    pub(crate) end: u32,
    /// Padding.
    pub(crate) _pad0: u32,
    /// Padding.
    pub(crate) _pad1: u32,
    /// Rotation centre (w unused).
    pub(crate) pivot: [f32; 4],
}

/// Must match `MotionState` in `shaders/track.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuMotion {
    /// Translation.
    pub(crate) t: [f32; 4],
    /// Rotation vector.
    pub(crate) omega: [f32; 4],
    /// Best translation so far; `w` is its loss.
    pub(crate) best_t: [f32; 4],
    /// Best rotation so far.
    pub(crate) best_omega: [f32; 4],
    /// First moment of t; `w` counts steps.
    pub(crate) m_t: [f32; 4],
    /// First moment of ω.
    pub(crate) m_omega: [f32; 4],
    /// Second moment of t.
    pub(crate) v_t: [f32; 4],
    /// Second moment of ω.
    pub(crate) v_omega: [f32; 4],
}

/// Must match `Term` in `shaders/track.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuTerm {
    /// Moved point, descriptor distance.
    pub(crate) point_desc: [f32; 4],
    /// ∂/∂t, free-space term.
    pub(crate) grad_t_free: [f32; 4],
    /// ∂/∂ω, cosine.
    pub(crate) grad_omega_cosine: [f32; 4],
    /// Views that see the point.
    pub(crate) views: u32,
    /// Padding.
    pub(crate) _pad0: u32,
    /// Padding.
    pub(crate) _pad1: u32,
    /// Padding.
    pub(crate) _pad2: u32,
}

/// Must match `MpcParams` in `shaders/mpc.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct MpcParams {
    /// Samples per iteration.
    pub(crate) samples: u32,
    /// Numbers per sequence.
    pub(crate) per: u32,
    /// Numbers per action.
    pub(crate) action_dim: u32,
    /// Iterations.
    pub(crate) iterations: u32,
    /// β.
    pub(crate) smoothing: f32,
    /// √(1 − β²).
    pub(crate) fresh: f32,
    /// 1: MPPI, 0: the best sample.
    pub(crate) mppi: u32,
    /// λ.
    pub(crate) temperature: f32,
}

/// Must match `RolloutParams` in `shaders/rollout.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct RolloutParams {
    /// Keypoints.
    pub(crate) n_points: u32,
    /// Action sequences.
    pub(crate) n_samples: u32,
    /// Steps per sequence.
    pub(crate) horizon: u32,
    /// Numbers per action.
    pub(crate) action_dim: u32,
    /// 0 pick-and-place, 1 push, 2 learned push.
    pub(crate) model: u32,
    /// Workgroups per dispatch row.
    pub(crate) row_groups: u32,
    /// Longest push.
    pub(crate) max_length: f32,
    /// Half the pusher's width.
    pub(crate) half_width: f32,
    /// Squared radius of gyration about the pivot.
    pub(crate) gyration: f32,
    /// The learned model's ensemble members (1 otherwise).
    pub(crate) members: u32,
    /// The weight of their disagreement in the cost.
    pub(crate) disagreement: f32,
    /// 1: the learned model corrects the analytic push (with `half_width`); 2: the same, only
    /// on pushes the rule says meet the object from `clearance` ahead; 0: it predicts the whole
    /// motion.
    pub(crate) on_rule: u32,
    /// With `on_rule` 2: the least distance ahead of the start of the rule's contact, metres.
    pub(crate) clearance: f32,
    pub(crate) _pad0: u32,
    pub(crate) _pad1: u32,
    pub(crate) _pad2: u32,
    /// Pivot xyz, `1 / Σ weights` in w.
    pub(crate) pivot: [f32; 4],
    /// The reference camera.
    pub(crate) camera: GpuCamera,
}

/// Must match `MatchParams` in `shaders/goal_match.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct MatchParams {
    /// Keypoint descriptors in this dispatch.
    pub(crate) n_queries: u32,
    /// Goal instances.
    pub(crate) n_groups: u32,
    /// Channels.
    pub(crate) channels: u32,
    /// Map width.
    pub(crate) map_width: u32,
    /// The whole map's height.
    pub(crate) map_height: u32,
    /// Goal image width.
    pub(crate) image_width: u32,
    /// Goal image height.
    pub(crate) image_height: u32,
    /// Soft-argmax window radius, cells.
    pub(crate) radius: u32,
    /// Soft-argmax temperature.
    pub(crate) temperature: f32,
    /// Workgroups per dispatch row.
    pub(crate) row_groups: u32,
    /// First bound map row.
    pub(crate) row_offset: u32,
    /// Bound rows.
    pub(crate) bound_rows: u32,
    /// First owned cell, within the bound rows.
    pub(crate) cell_begin: u32,
    /// One past the last owned cell.
    pub(crate) cell_end: u32,
    /// 1: the kernel reads the channel-major copy (`GoalMapLayout::ChannelMajor`).
    pub(crate) channel_major: u32,
    /// Padding.
    pub(crate) _pad1: u32,
}

/// Must match `Match` in `shaders/goal_match.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuMatch {
    /// Best cosine.
    pub(crate) cosine: f32,
    /// Its cell.
    pub(crate) cell: u32,
    /// Refined pixel.
    pub(crate) pixel: [f32; 2],
}

/// Must match `GraspParams` in `shaders/grasp.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GraspParams {
    /// Candidates in the dispatch.
    pub(crate) n_candidates: u32,
    /// Views.
    pub(crate) n_views: u32,
    /// Workgroups per dispatch row.
    pub(crate) row_groups: u32,
    /// Padding.
    pub(crate) _pad0: u32,
    /// Truncation.
    pub(crate) mu: f32,
    /// The fusion denominators' epsilon.
    pub(crate) eps: f32,
    /// Distance of unseen points.
    pub(crate) far: f32,
    /// Half the gripper's opening.
    pub(crate) half_opening: f32,
    /// Central-difference step of the contact normals.
    pub(crate) normal_step: f32,
    /// Free-space margin.
    pub(crate) seen_free: f32,
    /// Where along the approach the closing line is.
    pub(crate) line_depth: f32,
    /// Padding.
    pub(crate) _pad3: u32,
}

/// Must match `GraspPose` in `shaders/grasp.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuGraspPose {
    /// Grasp centre (xyz).
    pub(crate) centre: [f32; 4],
    /// Closing direction (xyz).
    pub(crate) closing: [f32; 4],
    /// Approach direction (xyz).
    pub(crate) approach: [f32; 4],
}

/// Must match `GraspScore` in `shaders/grasp.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuGraspScore {
    /// `GraspCode`.
    pub(crate) code: u32,
    /// Contact on the −x side.
    pub(crate) contact_a: f32,
    /// Contact on the +x side.
    pub(crate) contact_b: f32,
    /// Antipodality at contact a.
    pub(crate) cos_a: f32,
    /// Antipodality at contact b.
    pub(crate) cos_b: f32,
    /// Smallest distance over the fingers and palm.
    pub(crate) clearance: f32,
    /// The contact normals' mean component along the gripper's y.
    pub(crate) normal_side: f32,
    /// ...and along its approach.
    pub(crate) normal_approach: f32,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::shaders::STRUCT_LAYOUTS;

    /// A host struct's members: name, offset and size.
    macro_rules! members {
        ($t:ty { $($f:ident),* $(,)? }) => {
            [$((stringify!($f), std::mem::offset_of!($t, $f), size_of_member(|s: &$t| &s.$f))),*]
        };
    }

    fn size_of_member<T, F>(_: impl Fn(&T) -> &F) -> usize {
        std::mem::size_of::<F>()
    }

    /// Checks a host mirror against the struct `name` of `shaders/{shader}.wgsl`: the same
    /// size, and every shader member present on the host under its name at its offset with its
    /// size, and nothing else.
    fn check<T>(shader: &str, name: &str, host: &[(&str, usize, usize)]) -> Result<(), String> {
        let layout = STRUCT_LAYOUTS
            .iter()
            .find(|l| l.shader == shader && l.name == name)
            .ok_or_else(|| format!("shaders/{shader}.wgsl declares no struct {name}"))?;
        if std::mem::size_of::<T>() != layout.size as usize {
            return Err(format!("{name}: host size {} != shader size {}", std::mem::size_of::<T>(), layout.size));
        }
        if host.len() != layout.members.len() {
            return Err(format!("{name}: {} host members, {} in the shader", host.len(), layout.members.len()));
        }
        for m in layout.members {
            let &(_, offset, size) = host
                .iter()
                .find(|(n, _, _)| *n == m.name)
                .ok_or_else(|| format!("{name}.{}: no host member of that name", m.name))?;
            if (offset, size) != (m.offset as usize, m.size as usize) {
                return Err(format!(
                    "{name}.{}: host offset {offset} size {size}, shader offset {} size {}",
                    m.name, m.offset, m.size
                ));
            }
        }
        Ok(())
    }

    #[test]
    fn host_mirrors_match_shader_layouts_member_by_member() {
        let camera = members!(GpuCamera { row0, row1, row2, intrinsics, size });
        let map_meta = members!(MapMeta { width, height, offset, _pad0 });
        let results = [
            check::<GpuCamera>("common", "Camera", &camera),
            check::<GpuCamera>("fuse", "Camera", &camera),
            check::<GpuCamera>("track", "Camera", &camera),
            check::<GpuCamera>("rollout", "Camera", &camera),
            check::<MapMeta>("common", "MapMeta", &map_meta),
            check::<MapMeta>("track", "MapMeta", &map_meta),
            check::<GeometryParams>(
                "fuse",
                "GeometryParams",
                &members!(GeometryParams { n_points, n_views, mu, eps, far, normalized, _pad0, _pad1 }),
            ),
            check::<AttributeParams>(
                "fuse",
                "AttributeParams",
                &members!(AttributeParams {
                    n_points,
                    n_views,
                    pairs,
                    view_begin,
                    view_end,
                    accumulate,
                    row_threads,
                    n_refs
                }),
            ),
            check::<TapSet>("fuse", "TapSet", &members!(TapSet { index, weight })),
            check::<ProjectParams>(
                "project_maps",
                "ProjectParams",
                &members!(ProjectParams {
                    n_cells,
                    in_channels,
                    out_channels,
                    out_stride,
                    row_threads,
                    _pad0,
                    _pad1,
                    _pad2
                }),
            ),
            check::<VitParams>(
                "vit",
                "VitParams",
                &members!(VitParams {
                    m,
                    n,
                    k,
                    mode,
                    per_view,
                    in_tokens,
                    skip,
                    out_offset,
                    row_threads,
                    first_view,
                    scale,
                    key_begin,
                    key_end,
                    half,
                    src_half,
                    dst_half
                }),
            ),
            check::<PileParams>(
                "pile",
                "PileParams",
                &members!(PileParams {
                    n_particles,
                    n_goal,
                    horizon,
                    n_samples,
                    max_length,
                    half_width,
                    row_groups,
                    learned
                }),
            ),
            check::<FpsParams>(
                "fps",
                "FpsParams",
                &members!(FpsParams { n, k, start, groups, per_dispatch, _pad0, _pad1, _pad2 }),
            ),
            check::<TrackParams>(
                "track",
                "TrackParams",
                &members!(TrackParams {
                    n_points,
                    n_views,
                    n_instances,
                    pairs,
                    mu,
                    eps,
                    far,
                    normalized,
                    f16_maps,
                    row_groups,
                    free_weight,
                    regularizer,
                    learning_rate,
                    beta1,
                    beta2,
                    epsilon,
                    tolerance,
                    patience,
                    _pad0,
                    _pad1
                }),
            ),
            check::<GpuSpan>("track", "Span", &members!(GpuSpan { begin, end, _pad0, _pad1, pivot })),
            check::<GpuMotion>(
                "track",
                "MotionState",
                &members!(GpuMotion { t, omega, best_t, best_omega, m_t, m_omega, v_t, v_omega }),
            ),
            check::<GpuTerm>(
                "track",
                "Term",
                &members!(GpuTerm { point_desc, grad_t_free, grad_omega_cosine, views, _pad0, _pad1, _pad2 }),
            ),
            check::<RolloutParams>(
                "rollout",
                "RolloutParams",
                &members!(RolloutParams {
                    n_points,
                    n_samples,
                    horizon,
                    action_dim,
                    model,
                    row_groups,
                    max_length,
                    half_width,
                    gyration,
                    members,
                    disagreement,
                    on_rule,
                    clearance,
                    _pad0,
                    _pad1,
                    _pad2,
                    pivot,
                    camera
                }),
            ),
            check::<MatchParams>(
                "goal_match",
                "MatchParams",
                &members!(MatchParams {
                    n_queries,
                    n_groups,
                    channels,
                    map_width,
                    map_height,
                    image_width,
                    image_height,
                    radius,
                    temperature,
                    row_groups,
                    row_offset,
                    bound_rows,
                    cell_begin,
                    cell_end,
                    channel_major,
                    _pad1
                }),
            ),
            check::<GpuMatch>("goal_match", "Match", &members!(GpuMatch { cosine, cell, pixel })),
            check::<GraspParams>(
                "grasp",
                "GraspParams",
                &members!(GraspParams {
                    n_candidates,
                    n_views,
                    row_groups,
                    _pad0,
                    mu,
                    eps,
                    far,
                    half_opening,
                    normal_step,
                    seen_free,
                    line_depth,
                    _pad3
                }),
            ),
            check::<GpuGraspPose>("grasp", "GraspPose", &members!(GpuGraspPose { centre, closing, approach })),
            check::<GpuGraspScore>(
                "grasp",
                "GraspScore",
                &members!(GpuGraspScore {
                    code,
                    contact_a,
                    contact_b,
                    cos_a,
                    cos_b,
                    clearance,
                    normal_side,
                    normal_approach
                }),
            ),
            check::<MpcParams>(
                "mpc",
                "MpcParams",
                &members!(MpcParams { samples, per, action_dim, iterations, smoothing, fresh, mppi, temperature }),
            ),
        ];
        let failures: Vec<String> = results.into_iter().filter_map(Result::err).collect();
        assert!(failures.is_empty(), "host mirrors differ from the shaders:\n{}", failures.join("\n"));
    }

    /// Two same-typed members swapped on the host: same size and alignment, so only a member
    /// check catches it.
    #[test]
    fn a_swapped_mirror_fails_the_check() {
        #[repr(C)]
        struct Swapped {
            height: u32,
            width: u32,
            offset: u32,
            _pad0: u32,
        }
        let e = check::<Swapped>("common", "MapMeta", &members!(Swapped { height, width, offset, _pad0 })).unwrap_err();
        assert!(e.contains("MapMeta.width"), "{e}");
        #[repr(C)]
        struct Renamed {
            width: u32,
            height: u32,
            first: u32,
            _pad0: u32,
        }
        assert!(check::<Renamed>("common", "MapMeta", &members!(Renamed { width, height, first, _pad0 })).is_err());
    }
}
