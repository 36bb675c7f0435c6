//! CPU twin of `shaders/project_maps.wgsl`: `out[cell][j] = Σ_c P[j][c] · map[cell][c]`.

use rayon::prelude::*;

use crate::kernel::project_maps::Projection;

/// Projects a row-major `cells × C` map to `cells × k`.
pub(crate) fn project(map: &[f32], projection: &Projection) -> Vec<f32> {
    let (c, k) = (projection.in_channels(), projection.out_channels());
    let mut out = vec![0.0f32; map.len() / c * k];
    out.par_chunks_mut(k * 64).zip(map.par_chunks(c * 64)).for_each(|(out, cells)| {
        for (o, cell) in out.chunks_exact_mut(k).zip(cells.chunks_exact(c)) {
            for (v, row) in o.iter_mut().zip(projection.matrix().chunks_exact(c)) {
                let mut acc = 0.0f32;
                for i in 0..c {
                    acc += cell[i] * row[i];
                }
                *v = acc;
            }
        }
    });
    out
}
