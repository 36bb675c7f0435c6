//! Dense voxel grids (SPEC §2): cell-centred points `lower + s/2 + k·s` per axis, in x-major
//! order (index `ix·ny·nz + iy·nz + iz`).

use glam::Vec3;

use super::FieldError;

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
