//! Meshes of the field (SPEC §6): marching cubes over a distance grid, vertex attributes
//! re-queried from the field (fused RGB, instance, PCA of descriptors), PLY output and
//! renderings.
//!
//! [`pipeline`] is the whole job, frame to coloured (and optionally split and scored) mesh and
//! its files, that the command line, the bindings and the demo share.
//!
//! **May import:** `field` (queries), `kernel`, `output` (PLY, colour maps), `scene` (the scene
//! a frame comes from, its workspace), `association` (consistent ids before a split), `frame`,
//! `camera`.

pub mod evaluate;
pub(crate) mod marching;
pub mod pipeline;
pub mod render;

use std::path::Path;

use glam::Vec3;

pub use marching::{marching_cubes, LatticeError, Mesh, Unseen};
pub(crate) use pipeline::MeshError;

use crate::field::grid::depth_reach;
use crate::field::{Field, FieldError, FieldOutput, Outputs, Projection, VoxelGrid, GRID_SLAB_POINTS};
use crate::frame::Frame;
use crate::io;
use crate::kernel::ErrorKind;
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
    type Err = crate::kernel::ParseError;
    fn from_str(s: &str) -> Result<Self, crate::kernel::ParseError> {
        match s {
            "rgb" => Ok(Self::Rgb),
            "instance" => Ok(Self::Instance),
            "pca" => Ok(Self::Pca),
            other => Err(crate::kernel::ParseError {
                what: "colour mode",
                value: other.to_string(),
                expected: "rgb, instance or pca",
            }),
        }
    }
}

/// What a mesh does where the cameras saw nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Surface {
    /// Observed surfaces only: no face from a cube with an unseen corner (SPEC §6, as TSDF
    /// meshers do).
    #[default]
    Observed,
    /// Watertight: unseen space counts as outside at distance `mu`, so each surface closes about
    /// `mu` behind itself (the table becomes a slab, objects get back walls no camera saw).
    Closed,
}

impl Surface {
    /// The marching-cubes rule for a field of truncation `mu`.
    pub fn unseen(self, mu: f32) -> Unseen {
        match self {
            Self::Observed => Unseen::Skip,
            Self::Closed => Unseen::Outside(mu),
        }
    }
}

/// Evaluates the distance on `grid` and extracts the level-0 surface (`surface` says what
/// happens where nothing was seen). The lattice is the grid's cell centres.
pub fn extract(
    field: &Field,
    grid: &VoxelGrid,
    surface: Surface,
    progress: impl FnMut(usize, usize),
) -> Result<Mesh, FieldError> {
    let g = field.query_grid(grid, Outputs::GEOMETRY, progress)?;
    from_grid(grid, &g, surface.unseen(field.params().mu))
}

/// As [`extract`], evaluating the field only at the cells that can matter: cells of `grid`
/// within [`depth_reach`] of a back-projected depth pixel of `frame` (the frame the field
/// fused), dilated by a cube diagonal. The mesh is the same as [`extract`]'s: a face needs a
/// corner with `d < 0`, which needs a view with `−mu < r < 0` (SPEC §2), so every corner of a
/// cube with a face lies in the evaluated set; the others are left unseen and no cube made of
/// them alone has a face in either [`Surface`]. `progress(done, total)` counts evaluated cells.
pub fn extract_near_depth(
    field: &Field,
    frame: &Frame,
    grid: &VoxelGrid,
    surface: Surface,
    mut progress: impl FnMut(usize, usize),
) -> Result<Mesh, FieldError> {
    let mu = field.params().mu;
    let reach = depth_reach(frame, mu) + 3f32.sqrt() * grid.step();
    let cells = grid.cells_near_depth(frame, reach, NEAR_BLOCK);
    let mut values: Vec<Option<f32>> = vec![None; grid.len()];
    let mut done = 0;
    for chunk in cells.chunks(GRID_SLAB_POINTS) {
        let points: Vec<Vec3> = chunk.iter().map(|&i| grid.point(i)).collect();
        let out = field.query(&points, Outputs::GEOMETRY)?;
        let (Some(dist), Some(valid)) = (out.dist.as_ref(), out.valid.as_ref()) else {
            return Err(FieldError::Unavailable("dist and valid", "a mesh needs a query with both"));
        };
        for ((&i, &d), &v) in chunk.iter().zip(dist).zip(valid) {
            values[i] = v.then_some(d);
        }
        done += chunk.len();
        progress(done, cells.len());
    }
    marching_cubes(&values, grid.shape(), grid.point(0), grid.step(), surface.unseen(mu))
        .map_err(|e| FieldError::BadGrid(e.to_string()))
}

/// Blocks of `NEAR_BLOCK³` cells decide which cells [`extract_near_depth`] evaluates: small
/// blocks hug the surfaces (the dilation is at least a block), large ones make the selection
/// cheaper. At 4 mm on the bundled scene 1 and 2 measured alike (1 evaluates fewer cells but
/// selects them more slowly), 4 slower (README, meshes).
const NEAR_BLOCK: usize = 2;

/// The level-0 surface of a grid query that holds `dist` and `valid` for every cell of `grid`;
/// an error when it does not.
pub fn from_grid(grid: &VoxelGrid, g: &FieldOutput, unseen: Unseen) -> Result<Mesh, FieldError> {
    let (Some(dist), Some(valid)) = (g.dist.as_ref(), g.valid.as_ref()) else {
        return Err(FieldError::Unavailable("dist and valid", "a mesh needs a grid query with both"));
    };
    if dist.len() != grid.len() || valid.len() != grid.len() {
        return Err(FieldError::BadGrid(format!(
            "a grid query of {} points for a grid of {} cells",
            dist.len().min(valid.len()),
            grid.len()
        )));
    }
    let values: Vec<Option<f32>> = dist.iter().zip(valid).map(|(&d, &v)| v.then_some(d)).collect();
    marching_cubes(&values, grid.shape(), grid.point(0), grid.step(), unseen)
        .map_err(|e| FieldError::BadGrid(e.to_string()))
}

/// Mesh vertices a colouring PCA is fitted on, at most (a deterministic stride sample beyond):
/// their descriptors are the only ones read back for the fit.
pub const PCA_VERTICES: usize = 4096;

/// The PCA that colours a mesh's descriptors for [`ColorMode::Pca`], the one rule every command
/// and binding uses: loaded from `path` when that file exists (so colours stay consistent across
/// frames), else fitted on the fused descriptors `field` gives at the mesh's `vertices` (at most
/// [`PCA_VERTICES`] of them; 3 components) and saved to `path` when one is given. The fit reads
/// the field, not the frame, so it works wherever the field's maps live: maps a model computed
/// on a GPU stay there, and only the sample's descriptors come back.
pub fn pca_projection(field: &Field, vertices: &[Vec3], path: Option<&Path>) -> Result<Projection, PcaError> {
    let c = field.info().and_then(|i| i.feature_channels).ok_or(FieldError::NoFeatures)?;
    match path {
        Some(p) if p.exists() => Ok(Projection::load(p, c)?),
        _ => {
            let stride = vertices.len().div_ceil(PCA_VERTICES).max(1);
            let sample: Vec<Vec3> = vertices.iter().step_by(stride).copied().collect();
            let rows = field.query(&sample, Outputs::FEATURES)?.features.unwrap_or_default();
            let pca = Projection::pca_of_rows(rows, c, 3.min(c))?;
            if let Some(p) = path {
                pca.save(p)?;
            }
            Ok(pca)
        }
    }
}

/// Why a colouring PCA could not be had.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PcaError {
    /// The fit failed (no descriptors).
    #[error(transparent)]
    Field(#[from] FieldError),
    /// The file could not be read or written.
    #[error(transparent)]
    File(#[from] SceneError),
    /// The file could not be written.
    #[error(transparent)]
    Write(#[from] io::FileError),
}

impl PcaError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Field(e) => e.kind(),
            _ => ErrorKind::Input,
        }
    }
}

/// Per-vertex colours re-queried from the field. `pca` is used for [`ColorMode::Pca`] (see
/// [`pca_projection`]).
pub fn vertex_colors(
    field: &Field,
    points: &[Vec3],
    mode: ColorMode,
    pca: Option<&Projection>,
) -> Result<Vec<[u8; 3]>, FieldError> {
    if points.is_empty() {
        return Ok(Vec::new());
    }
    Ok(match mode {
        ColorMode::Rgb => {
            let out = field.query(points, Outputs::COLOR)?;
            out.color.unwrap_or_default().chunks_exact(3).map(output::to_rgb8).collect()
        }
        ColorMode::Instance => {
            let out = field.query(points, Outputs::INSTANCE)?;
            out.instance_argmax().unwrap_or_default().into_iter().map(|(id, _)| output::instance_color(id)).collect()
        }
        ColorMode::Pca => {
            let pca = pca.ok_or(FieldError::BadProjection("PCA colouring needs a projection".into()))?;
            let out = field.query(points, Outputs::FEATURES)?;
            if pca.in_channels() != out.feature_channels || pca.out_channels() < 3 {
                return Err(FieldError::BadProjection(format!(
                    "a {}×{} PCA cannot colour {}-channel descriptors",
                    pca.out_channels(),
                    pca.in_channels(),
                    out.feature_channels
                )));
            }
            let projected = pca.apply_rows(&out.features.unwrap_or_default())?;
            output::pca_colors(&projected, pca.out_channels())
        }
    })
}

/// One consistent instance's part of a mesh (or the background's), coloured.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshPart {
    /// The consistent instance id (0: background).
    pub id: usize,
    /// Its label, when the association named it.
    pub label: Option<String>,
    /// Its faces, with their vertices re-indexed.
    pub mesh: Mesh,
    /// One colour per vertex of `mesh`.
    pub colors: Vec<[u8; 3]>,
}

impl MeshPart {
    /// Its file name beside a mesh whose file stem is `stem`: `{stem}_background.ply`,
    /// `{stem}_instance_{id}_{label}.ply`, or `{stem}_instance_{id}.ply` without a label.
    pub fn file_name(&self, stem: &str) -> String {
        match (self.id, &self.label) {
            (0, _) => format!("{stem}_background.ply"),
            (id, Some(label)) => format!("{stem}_instance_{id}_{label}.ply"),
            (id, None) => format!("{stem}_instance_{id}.ply"),
        }
    }
}

/// `mesh` split into one coloured part per consistent instance and the background:
/// [`vertex_instances`], [`split_by_instance`], then [`vertex_colors`] of each part (ids
/// ascending, 0 the background), each named by `labels` (instance id, label), as `mesh
/// --instances` and Python's `field.mesh(instances=True)` give them.
pub fn instance_parts(
    field: &Field,
    mesh: &Mesh,
    mode: ColorMode,
    pca: Option<&Projection>,
    labels: &[(usize, String)],
) -> Result<Vec<MeshPart>, FieldError> {
    let owners = vertex_instances(field, &mesh.positions)?;
    split_by_instance(mesh, &owners)?
        .into_iter()
        .map(|(id, part)| {
            let colors = vertex_colors(field, &part.positions, mode, pca)?;
            let label = labels.iter().find(|(i, _)| *i == id).map(|(_, l)| l.clone());
            Ok(MeshPart { id, label, mesh: part, colors })
        })
        .collect()
}

/// Each vertex's most probable consistent instance (0: background), re-queried from the field.
pub fn vertex_instances(field: &Field, points: &[Vec3]) -> Result<Vec<usize>, FieldError> {
    let out = field.query(points, Outputs::INSTANCE)?;
    Ok(out.instance_argmax().unwrap_or_default().into_iter().map(|(id, _)| id).collect())
}

/// The mesh split by instance: per instance id that owns a face (0: background, in id order), the
/// faces most of whose vertices have that id in `labels` (a face is kept whole; when its three
/// vertices differ it goes to its first vertex's), with their vertices re-indexed. An error
/// when `labels` is not one per vertex.
pub fn split_by_instance(mesh: &Mesh, labels: &[usize]) -> Result<Vec<(usize, Mesh)>, FieldError> {
    if labels.len() != mesh.positions.len() {
        return Err(FieldError::BadGrid(format!(
            "{} instance labels for {} vertices",
            labels.len(),
            mesh.positions.len()
        )));
    }
    let mut parts: std::collections::BTreeMap<usize, (Mesh, Vec<u32>)> = std::collections::BTreeMap::new();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|v| labels[v as usize]);
        let owner = if b == c { b } else { a };
        let (part, map) = parts.entry(owner).or_insert_with(|| (Mesh::default(), vec![u32::MAX; labels.len()]));
        let tri = t.map(|v| {
            let slot = &mut map[v as usize];
            if *slot == u32::MAX {
                part.positions.push(mesh.positions[v as usize]);
                part.normals.push(mesh.normals[v as usize]);
                *slot = (part.positions.len() - 1) as u32;
            }
            *slot
        });
        part.triangles.push(tri);
    }
    Ok(parts.into_iter().map(|(id, (m, _))| (id, m)).collect())
}

impl Mesh {
    /// Writes the mesh with per-vertex `colors` as binary PLY (atomically).
    pub fn write_ply(&self, path: &Path, colors: &[[u8; 3]]) -> Result<(), io::FileError> {
        io::ply::write_mesh(path, &self.positions, &self.normals, colors, &self.triangles)
    }
}
