//! Dense voxel grids (SPEC §2): cell-centred points `lower + s/2 + k·s` per axis, in x-major
//! order (index `ix·ny·nz + iy·nz + iz`).

use glam::{IVec3, Vec2, Vec3};

use super::FieldError;
use crate::frame::Frame;

/// The farthest a point with `|r| < mu` in some view (a point near the surface that view sees)
/// can lie from that view's back-projected depth pixel: `mu` along the longest pixel ray
/// (camera z to ray length) plus the footprint of half a pixel diagonal at the deepest reading.
pub fn depth_reach(frame: &Frame, mu: f32) -> f32 {
    frame
        .views()
        .iter()
        .map(|v| {
            let k = v.camera.intrinsics();
            let (w, h) = (v.camera.width() as f32, v.camera.height() as f32);
            let corner = |u: f32, y: f32| Vec2::new((u - k.cx) / k.fx, (y - k.cy) / k.fy).length_squared();
            let ray = (1.0
                + [corner(0.0, 0.0), corner(w, 0.0), corner(0.0, h), corner(w, h)].into_iter().fold(0.0, f32::max))
            .sqrt();
            let deepest = v.depth.data.iter().copied().fold(0.0f32, f32::max);
            mu * ray + deepest * 0.5 * std::f32::consts::SQRT_2 / k.fx.min(k.fy)
        })
        .fold(0.0, f32::max)
        * 1.01
}

/// A box sampled at cell centres with a uniform step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    lower: Vec3,
    step: f32,
    shape: [usize; 3],
}

impl VoxelGrid {
    /// The grid covering `[lower, upper]` with cells of size `step`; each axis has
    /// `ceil((upper − lower) / step)` cells (a partial last cell is kept, a sliver below 1e-4 of a
    /// step is not).
    pub fn new(lower: Vec3, upper: Vec3, step: f32) -> Result<Self, FieldError> {
        if !(lower.is_finite() && upper.is_finite() && step.is_finite() && step > 0.0) {
            return Err(FieldError::BadGrid(format!(
                "lower {lower}, upper {upper} and step {step} must be finite, step positive"
            )));
        }
        if !lower.cmplt(upper).all() {
            return Err(FieldError::BadGrid(format!("lower {lower} must be below upper {upper} on every axis")));
        }
        let extent = (upper - lower) / step;
        let mut shape = [0usize; 3];
        for (s, e) in shape.iter_mut().zip(extent.to_array()) {
            let n = (e - 1e-4).ceil().max(1.0);
            if n > 1e9 {
                return Err(FieldError::BadGrid(format!("{e} cells along one axis is beyond any memory")));
            }
            *s = n as usize;
        }
        if shape.iter().try_fold(1usize, |a, &n| a.checked_mul(n)).is_none() {
            return Err(FieldError::BadGrid("cell count overflows".into()));
        }
        Ok(Self { lower, step, shape })
    }

    /// Cells per axis `[nx, ny, nz]`.
    pub fn shape(&self) -> [usize; 3] {
        self.shape
    }

    /// Total number of cells.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Always false: a grid has at least one cell.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The step.
    pub fn step(&self) -> f32 {
        self.step
    }

    /// The lower corner.
    pub fn lower(&self) -> Vec3 {
        self.lower
    }

    /// Centre of the cell with flat index `i`.
    pub fn point(&self, i: usize) -> Vec3 {
        let [_, ny, nz] = self.shape;
        let (ix, rest) = (i / (ny * nz), i % (ny * nz));
        let (iy, iz) = (rest / nz, rest % nz);
        self.lower + self.step * (Vec3::new(ix as f32, iy as f32, iz as f32) + 0.5)
    }

    /// The flat indices of every cell of the blocks of `refine³` cells (from the lower corner)
    /// whose cells can lie within `distance` of a back-projected depth pixel of `frame`, in block
    /// order: a conservative superset (blocks whose centre is farther than `distance` plus the
    /// block's half-diagonal from every depth point are left out; the test dilates an occupancy
    /// of depth points by a cube, a superset of the ball).
    pub fn cells_near_depth(&self, frame: &Frame, distance: f32, refine: usize) -> Vec<usize> {
        let [nx, ny, nz] = self.shape;
        let r = refine.max(1);
        let voxel = self.step * r as f32;
        let h = 0.5 * 3f32.sqrt() * voxel;
        let lower = self.lower;
        let upper = lower + Vec3::new(nx as f32, ny as f32, nz as f32) * self.step;
        let dims = IVec3::new(nx.div_ceil(r) as i32, ny.div_ceil(r) as i32, nz.div_ceil(r) as i32);
        let radius = ((distance + h) / voxel).ceil() as i32 + 1;
        let index = |c: IVec3| ((c.x * dims.y + c.y) * dims.z + c.z) as usize;
        let mut occupied = vec![false; (dims.x * dims.y * dims.z) as usize];
        let pad = (radius as f32) * voxel;
        for v in frame.views() {
            let w = v.camera.width() as usize;
            for (i, &d) in v.depth.data.iter().enumerate() {
                if d <= 0.0 {
                    continue;
                }
                let p = v.camera.back_project(Vec2::new((i % w) as f32, (i / w) as f32), d);
                if !(p.cmpge(lower - pad).all() && p.cmple(upper + pad).all()) {
                    continue;
                }
                // Mark the voxel, clamped into the grid: dilation below covers what lies outside.
                let c = ((p - lower) / voxel).floor().as_ivec3();
                let clamped = c.clamp(IVec3::ZERO, dims - 1);
                if (c - clamped).abs().max_element() <= radius {
                    occupied[index(clamped)] = true;
                }
            }
        }
        let dilate = |src: &[bool], axis: usize| -> Vec<bool> {
            let mut out = vec![false; src.len()];
            for x in 0..dims.x {
                for y in 0..dims.y {
                    for z in 0..dims.z {
                        let c = IVec3::new(x, y, z);
                        if !src[index(c)] {
                            continue;
                        }
                        for o in -radius..=radius {
                            let mut q = c;
                            q[axis] += o;
                            if q[axis] >= 0 && q[axis] < dims[axis] {
                                out[index(q)] = true;
                            }
                        }
                    }
                }
            }
            out
        };
        let near = dilate(&dilate(&dilate(&occupied, 0), 1), 2);
        let mut cells = Vec::new();
        for bx in 0..dims.x as usize {
            for by in 0..dims.y as usize {
                for bz in 0..dims.z as usize {
                    if !near[index(IVec3::new(bx as i32, by as i32, bz as i32))] {
                        continue;
                    }
                    for ix in bx * r..((bx + 1) * r).min(nx) {
                        for iy in by * r..((by + 1) * r).min(ny) {
                            for iz in bz * r..((bz + 1) * r).min(nz) {
                                cells.push((ix * ny + iy) * nz + iz);
                            }
                        }
                    }
                }
            }
        }
        cells
    }

    /// Centres of the cells with flat indices in `range`.
    pub fn points(&self, range: std::ops::Range<usize>) -> Vec<Vec3> {
        range.map(|i| self.point(i)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_centres_in_x_major_order() {
        let g = VoxelGrid::new(Vec3::ZERO, Vec3::new(0.3, 0.2, 0.1), 0.1).unwrap();
        assert_eq!(g.shape(), [3, 2, 1]);
        assert!((g.point(0) - Vec3::splat(0.05)).length() < 1e-6);
        // index ix·ny·nz + iy·nz + iz
        assert!((g.point(1) - Vec3::new(0.05, 0.15, 0.05)).length() < 1e-6);
        assert!((g.point(2) - Vec3::new(0.15, 0.05, 0.05)).length() < 1e-6);
        assert!(VoxelGrid::new(Vec3::ZERO, Vec3::ONE, 0.0).is_err());
        assert!(VoxelGrid::new(Vec3::ONE, Vec3::ZERO, 0.1).is_err());
    }
}
