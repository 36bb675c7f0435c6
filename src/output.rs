//! Writing results: `.npy` arrays of query outputs and PLY point clouds, each written whole or
//! not at all (through a temporary file and a rename).

use std::path::Path;

use glam::Vec3;

use crate::field::FieldOutput;
use crate::scene::{npy, SceneError};

/// Writes the outputs present in `out` to `dir` as `dist.npy`, `valid.npy`, `features.npy`,
/// `instance.npy` and `color.npy`, each with `shape` as the leading dimensions (`[N]` for
/// points, `[nx, ny, nz]` for a grid). Returns the files written.
pub fn write_outputs(dir: &Path, out: &FieldOutput, shape: &[usize]) -> Result<Vec<String>, SceneError> {
    std::fs::create_dir_all(dir).map_err(|e| SceneError::io(dir, e))?;
    let with = |c: usize| shape.iter().copied().chain(std::iter::once(c)).collect::<Vec<_>>();
    let mut written = Vec::new();
    let mut put = |name: &str, f: &dyn Fn(&Path) -> Result<(), SceneError>| -> Result<(), SceneError> {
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

/// Encodes a binary little-endian PLY point cloud with per-vertex RGB.
pub fn encode_ply(points: &[Vec3], colors: &[[u8; 3]]) -> Vec<u8> {
    assert_eq!(points.len(), colors.len(), "one colour per point");
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by d3fields\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    let mut out = Vec::with_capacity(header.len() + points.len() * 15);
    out.extend_from_slice(header.as_bytes());
    for (p, c) in points.iter().zip(colors) {
        for v in p.to_array() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    out
}

/// Writes a PLY point cloud to `path`.
pub fn write_ply(path: &Path, points: &[Vec3], colors: &[[u8; 3]]) -> Result<(), SceneError> {
    npy::write_atomic(path, &encode_ply(points, colors))
}

/// An RGB colour in [0, 1] as bytes.
pub fn to_rgb8(c: &[f32]) -> [u8; 3] {
    [0, 1, 2].map(|i| (c[i].clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// Writes an 8-bit label image as PNG (through a temporary file).
pub fn write_label_png(path: &Path, width: u32, height: u32, labels: &[u8]) -> Result<(), SceneError> {
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut bytes),
        labels,
        width,
        height,
        image::ExtendedColorType::L8,
    )
    .map_err(|e| SceneError::format(path, format!("cannot encode PNG: {e}")))?;
    npy::write_atomic(path, &bytes)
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
