//! Meshes of the field (SPEC §6): marching cubes over a distance grid, vertex attributes
//! re-queried from the field (fused RGB, instance, PCA of descriptors), PLY output and
//! renderings.

pub mod marching;
pub mod render;

use std::path::Path;

use glam::Vec3;

pub use marching::{marching_cubes, Mesh};

use crate::field::{Field, FieldError, FieldOutput, Outputs, Projection, VoxelGrid};
use crate::output;
use crate::scene::SceneError;

/// How mesh vertices are coloured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorMode {
    /// Fused RGB.
    Rgb,
    /// Most probable consistent instance, a colour per id (background grey).
    Instance,
    /// Descriptors projected to 3 PCA components, min-max normalised over the mesh.
    Pca,
}

impl std::str::FromStr for ColorMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "rgb" => Ok(Self::Rgb),
            "instance" => Ok(Self::Instance),
            "pca" => Ok(Self::Pca),
            other => Err(format!("unknown colour mode '{other}' (expected rgb, instance or pca)")),
        }
    }
}

/// Evaluates the distance on `grid` and extracts the level-0 surface; unseen cells count as
/// outside (at distance `mu`). The lattice is the grid's cell centres.
pub fn extract(field: &mut Field, grid: &VoxelGrid, progress: impl FnMut(usize, usize)) -> Result<Mesh, FieldError> {
    let g = field.query_grid(grid, Outputs::GEOMETRY, progress)?;
    Ok(from_grid(grid, &g, field.params().mu))
}

/// The level-0 surface of a grid query that holds `dist` and `valid` (unseen cells outside, at
/// distance `mu`).
pub fn from_grid(grid: &VoxelGrid, g: &FieldOutput, mu: f32) -> Mesh {
    let (dist, valid) = (g.dist.as_ref().expect("a grid query with dist"), g.valid.as_ref().expect("and valid"));
    let values: Vec<Option<f32>> = dist.iter().zip(valid).map(|(&d, &v)| v.then_some(d)).collect();
    marching_cubes(&values, grid.shape(), grid.point(0), grid.step(), mu)
}

/// Per-vertex colours re-queried from the field. `pca` is used for [`ColorMode::Pca`] (fit one
/// with [`Projection::pca`] or load one to keep colours consistent across frames).
pub fn vertex_colors(
    field: &mut Field,
    points: &[Vec3],
    mode: ColorMode,
    pca: Option<&Projection>,
) -> Result<Vec<[u8; 3]>, FieldError> {
    Ok(match mode {
        ColorMode::Rgb => {
            let out = field.query(points, Outputs { color: true, ..Default::default() })?;
            out.color.expect("asked").chunks_exact(3).map(output::to_rgb8).collect()
        }
        ColorMode::Instance => {
            let out = field.query(points, Outputs { instance: true, ..Default::default() })?;
            out.instance_argmax().expect("asked").into_iter().map(|(id, _)| output::instance_color(id)).collect()
        }
        ColorMode::Pca => {
            let pca = pca.ok_or(FieldError::BadProjection("PCA colouring needs a projection".into()))?;
            let out = field.query(points, Outputs { features: true, ..Default::default() })?;
            if pca.in_channels() != out.feature_channels || pca.out_channels() < 3 {
                return Err(FieldError::BadProjection(format!(
                    "a {}×{} PCA cannot colour {}-channel descriptors",
                    pca.out_channels(),
                    pca.in_channels(),
                    out.feature_channels
                )));
            }
            let projected: Vec<f32> =
                out.features.expect("asked").chunks_exact(out.feature_channels).flat_map(|f| pca.apply(f)).collect();
            crate::demo::pca_colors(&projected, pca.out_channels())
        }
    })
}

/// Encodes a binary little-endian PLY mesh: positions, normals, RGB, triangles.
pub fn encode_ply(mesh: &Mesh, colors: &[[u8; 3]]) -> Vec<u8> {
    assert_eq!(colors.len(), mesh.positions.len(), "one colour per vertex");
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by d3fields\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.positions.len(),
        mesh.triangles.len()
    );
    let mut out = Vec::with_capacity(header.len() + mesh.positions.len() * 27 + mesh.triangles.len() * 13);
    out.extend_from_slice(header.as_bytes());
    for ((p, n), c) in mesh.positions.iter().zip(&mesh.normals).zip(colors) {
        for v in p.to_array().into_iter().chain(n.to_array()) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    for t in &mesh.triangles {
        out.push(3);
        for &v in t {
            out.extend_from_slice(&(v as i32).to_le_bytes());
        }
    }
    out
}

/// Writes a PLY mesh.
pub fn write_ply(path: &Path, mesh: &Mesh, colors: &[[u8; 3]]) -> Result<(), SceneError> {
    crate::scene::npy::write_atomic(path, &encode_ply(mesh, colors))
}

/// Writes an RGB image as PNG.
pub fn write_png(path: &Path, image: &render::Image) -> Result<(), SceneError> {
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut bytes),
        &image.rgb,
        image.width,
        image.height,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| SceneError::format(path, format!("cannot encode PNG: {e}")))?;
    crate::scene::npy::write_atomic(path, &bytes)
}
