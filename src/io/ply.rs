//! Binary little-endian PLY: point clouds with RGB, and triangle meshes with normals and RGB,
//! readable by common mesh tools (Open3D, MeshLab, Blender).

use std::path::Path;

use glam::Vec3;

use super::{write_atomic, FileError};

/// Why a PLY cannot be encoded: parallel arrays of different lengths, or a face naming a
/// vertex that does not exist.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum PlyError {
    /// Per-vertex arrays of different lengths.
    #[error("{what}: {found} values for {vertices} vertices")]
    Length {
        /// Which array.
        what: &'static str,
        /// Its length.
        found: usize,
        /// Vertices.
        vertices: usize,
    },
    /// A face with an index past the vertices.
    #[error("face {face} names vertex {index}, but there are {vertices} vertices")]
    Index {
        /// The face.
        face: usize,
        /// The index.
        index: u32,
        /// Vertices.
        vertices: usize,
    },
}

/// Encodes a point cloud with per-point RGB.
pub fn encode_points(points: &[Vec3], colors: &[[u8; 3]]) -> Result<Vec<u8>, PlyError> {
    if colors.len() != points.len() {
        return Err(PlyError::Length { what: "colours", found: colors.len(), vertices: points.len() });
    }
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
    Ok(out)
}

/// Encodes a triangle mesh: positions, normals, RGB, faces.
pub fn encode_mesh(
    positions: &[Vec3],
    normals: &[Vec3],
    colors: &[[u8; 3]],
    triangles: &[[u32; 3]],
) -> Result<Vec<u8>, PlyError> {
    let n = positions.len();
    if normals.len() != n {
        return Err(PlyError::Length { what: "normals", found: normals.len(), vertices: n });
    }
    if colors.len() != n {
        return Err(PlyError::Length { what: "colours", found: colors.len(), vertices: n });
    }
    for (face, t) in triangles.iter().enumerate() {
        if let Some(&index) = t.iter().find(|&&i| i as usize >= n) {
            return Err(PlyError::Index { face, index, vertices: n });
        }
    }
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by d3fields\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        n,
        triangles.len()
    );
    let mut out = Vec::with_capacity(header.len() + n * 27 + triangles.len() * 13);
    out.extend_from_slice(header.as_bytes());
    for ((p, nrm), c) in positions.iter().zip(normals).zip(colors) {
        for v in p.to_array().into_iter().chain(nrm.to_array()) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    for t in triangles {
        out.push(3);
        for &v in t {
            out.extend_from_slice(&(v as i32).to_le_bytes());
        }
    }
    Ok(out)
}

/// Writes a point cloud (atomically).
pub fn write_points(path: &Path, points: &[Vec3], colors: &[[u8; 3]]) -> Result<(), FileError> {
    let bytes = encode_points(points, colors).map_err(|e| FileError::format(path, e.to_string()))?;
    write_atomic(path, &bytes)
}

/// Writes a triangle mesh (atomically).
pub fn write_mesh(
    path: &Path,
    positions: &[Vec3],
    normals: &[Vec3],
    colors: &[[u8; 3]],
    triangles: &[[u32; 3]],
) -> Result<(), FileError> {
    let bytes =
        encode_mesh(positions, normals, colors, triangles).map_err(|e| FileError::format(path, e.to_string()))?;
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mismatched_inputs_are_errors_not_panics() {
        let p = [Vec3::ZERO, Vec3::X];
        assert!(matches!(encode_points(&p, &[[0; 3]]), Err(PlyError::Length { .. })));
        assert!(encode_points(&p, &[[0; 3]; 2]).is_ok());
        let n = [Vec3::Z; 2];
        assert!(matches!(encode_mesh(&p, &n, &[[0; 3]; 2], &[[0, 1, 2]]), Err(PlyError::Index { index: 2, .. })));
        assert!(matches!(encode_mesh(&p, &n[..1], &[[0; 3]; 2], &[]), Err(PlyError::Length { .. })));
        assert!(encode_mesh(&p, &n, &[[0; 3]; 2], &[[0, 1, 1]]).is_ok());
    }
}
