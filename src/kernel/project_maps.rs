//! Contract of `shaders/project_maps.wgsl`: a linear projection of descriptors, C → k, applied
//! to the descriptor maps before fusion (`out[cell][j] = Σ_c P[j][c] · map[cell][c]`).
//!
//! Fusion is linear in the attribute maps (SPEC §2, step 8), so fusing `P·A_i` equals `P`
//! applied to the fused descriptors: a caller who needs 3 or 64 channels does not pay for 1024.
//! The map is purely linear (no offset): an offset would not commute with fusion, whose weights
//! do not sum to one. Fitting one (PCA) and saving or loading it is the field's business
//! (`field::projection`).

use super::error::FieldError;

/// A `k × C` row-major matrix applied to every descriptor.
#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    out_channels: usize,
    in_channels: usize,
    matrix: Vec<f32>,
}

impl Projection {
    /// A user-given `k × C` row-major matrix.
    pub fn new(out_channels: usize, in_channels: usize, matrix: Vec<f32>) -> Result<Self, FieldError> {
        if out_channels == 0 || in_channels == 0 || Some(matrix.len()) != out_channels.checked_mul(in_channels) {
            return Err(FieldError::BadProjection(format!(
                "a {out_channels}×{in_channels} projection needs {} values, got {}",
                out_channels.saturating_mul(in_channels),
                matrix.len()
            )));
        }
        if matrix.iter().any(|v| !v.is_finite()) {
            return Err(FieldError::BadProjection("projection matrix has non-finite values".into()));
        }
        Ok(Self { out_channels, in_channels, matrix })
    }

    /// Output channels k.
    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// Input channels C.
    pub fn in_channels(&self) -> usize {
        self.in_channels
    }

    /// The row-major `k × C` matrix.
    pub fn matrix(&self) -> &[f32] {
        &self.matrix
    }

    /// `P·f` for one descriptor of C values.
    pub fn apply(&self, f: &[f32]) -> Result<Vec<f32>, FieldError> {
        self.apply_rows(f)
    }

    /// `P·f` for each of the C-wide rows of `rows` (`n × C` row-major in, `n × k` out).
    pub fn apply_rows(&self, rows: &[f32]) -> Result<Vec<f32>, FieldError> {
        let c = self.in_channels;
        if !rows.len().is_multiple_of(c) {
            return Err(FieldError::BadProjection(format!(
                "{} values are not rows of the projection's {c} input channels",
                rows.len()
            )));
        }
        Ok(rows
            .chunks_exact(c)
            .flat_map(|f| self.matrix.chunks_exact(c).map(move |row| row.iter().zip(f).map(|(a, b)| a * b).sum()))
            .collect())
    }
}
