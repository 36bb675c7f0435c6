//! Results as pictures and arrays: the query outputs as `.npy` files ([`write_outputs`]), a
//! drawing canvas for the command line's and the demo's pictures ([`Image`]) and the colour
//! maps they use (instances, descriptors by their first components, similarity heat). The
//! files themselves are written by [`crate::io`], whole or not at all.
//!
//! **May import:** `io` (the formats), `kernel` (the query outputs), `camera`. Capabilities and
//! applications draw through here.

pub(crate) mod image;

use std::path::Path;

pub use image::Image;

use crate::io::{create_dir, npy, FileError};
use crate::kernel::FieldOutput;

/// Writes the outputs present in `out` to `dir` as `dist.npy`, `valid.npy`, `features.npy`,
/// `instance.npy` and `color.npy`, each with `shape` as the leading dimensions (`[N]` for
/// points, `[nx, ny, nz]` for a grid). Returns the files written.
pub fn write_outputs(dir: &Path, out: &FieldOutput, shape: &[usize]) -> Result<Vec<String>, FileError> {
    create_dir(dir)?;
    let with = |c: usize| shape.iter().copied().chain(std::iter::once(c)).collect::<Vec<_>>();
    let mut written = Vec::new();
    let mut put = |name: &str, f: &dyn Fn(&Path) -> Result<(), FileError>| -> Result<(), FileError> {
        f(&dir.join(name))?;
        written.push(name.to_string());
        Ok(())
    };
    if let Some(d) = &out.dist {
        put("dist.npy", &|p| npy::write(p, shape, d))?;
    }
    if let Some(v) = &out.valid {
        put("valid.npy", &|p| npy::write(p, shape, v))?;
    }
    if let Some(f) = &out.features {
        put("features.npy", &|p| npy::write(p, &with(out.feature_channels), f))?;
    }
    if let Some(i) = &out.instance {
        put("instance.npy", &|p| npy::write(p, &with(out.instance_channels), i))?;
    }
    if let Some(c) = &out.color {
        put("color.npy", &|p| npy::write(p, &with(3), c))?;
    }
    Ok(written)
}

/// An RGB colour in [0, 1] as bytes (missing channels are 0).
pub fn to_rgb8(c: &[f32]) -> [u8; 3] {
    [0, 1, 2].map(|i| (c.get(i).copied().unwrap_or(0.0).clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// A distinct colour per instance id (0, background, is grey).
pub fn instance_color(id: usize) -> [u8; 3] {
    const PALETTE: [[u8; 3]; 10] = [
        [230, 25, 75],
        [60, 180, 75],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
        [210, 245, 60],
        [250, 190, 212],
        [0, 128, 128],
    ];
    if id == 0 {
        [128, 128, 128]
    } else {
        PALETTE[(id - 1) % PALETTE.len()]
    }
}

/// Min-max normalises each of the first three components of `channels`-wide rows over all rows
/// into RGB bytes (grey where a component is constant or missing).
pub fn pca_colors(values: &[f32], channels: usize) -> Vec<[u8; 3]> {
    if channels == 0 {
        return Vec::new();
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for row in values.chunks_exact(channels) {
        for k in 0..3.min(channels) {
            lo[k] = lo[k].min(row[k]);
            hi[k] = hi[k].max(row[k]);
        }
    }
    values
        .chunks_exact(channels)
        .map(|row| {
            [0, 1, 2].map(|k| {
                if k >= channels || hi[k] <= lo[k] {
                    return 128;
                }
                ((row[k] - lo[k]) / (hi[k] - lo[k]) * 255.0).round() as u8
            })
        })
        .collect()
}

/// A heat-map colour for a similarity in [-1, 1]: dark blue through cyan and yellow to red.
pub fn heat_color(s: f32) -> [u8; 3] {
    let t = ((s + 1.0) * 0.5).clamp(0.0, 1.0);
    let stops = [[20.0, 20.0, 90.0], [0.0, 160.0, 220.0], [250.0, 220.0, 40.0], [220.0, 30.0, 20.0]];
    let x = t * 3.0;
    let i = (x.floor() as usize).min(2);
    let f = x - i as f32;
    let (a, b) = (stops[i], stops[i + 1]);
    [0, 1, 2].map(|c| (a[c] + (b[c] - a[c]) * f).round() as u8)
}
