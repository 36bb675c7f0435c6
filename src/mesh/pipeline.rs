//! A frame to a coloured mesh, once for every caller (the command line's `mesh`, Python's
//! `Field.mesh`, the demo): extraction near the observed depth, vertex colours, the optional
//! split into one part per consistent instance with its file name, the files and renderings,
//! and the score against a reference scene's depth.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::evaluate::{self, MeshScore};
use super::{
    extract_near_depth, instance_parts, pca_projection, vertex_colors, ColorMode, Mesh, MeshPart, PcaError, Surface,
};
use crate::association::{self, AssociationError};
use crate::camera::Camera;
use crate::field::{Field, FieldError, Layers, Projection, Upload, VoxelGrid};
use crate::frame::Frame;
use crate::io::FileError;
use crate::kernel::ErrorKind;
use crate::scene::{Scene, SceneError};
use crate::workspace::Workspace;

/// What to mesh and how to colour it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshRequest {
    /// Grid step, metres (the lattice is the workspace's cells of this size).
    pub step: f32,
    /// How the vertices are coloured.
    pub color: ColorMode,
    /// Observed surfaces only, or closed.
    pub surface: Surface,
    /// Also split the mesh into one part per consistent instance and the background.
    pub instances: bool,
}

impl Default for MeshRequest {
    /// 4 mm, fused RGB, observed surfaces, no split (the command line's defaults).
    fn default() -> Self {
        Self { step: 0.004, color: ColorMode::Rgb, surface: Surface::Observed, instances: false }
    }
}

impl MeshRequest {
    /// The frame layers the colouring and the split read (the others need not be loaded or
    /// uploaded).
    pub fn layers(&self) -> Layers {
        Layers {
            features: self.color == ColorMode::Pca,
            instance: self.instances || self.color == ColorMode::Instance,
            color: self.color == ColorMode::Rgb,
        }
    }
}

/// Which PCA colours a [`ColorMode::Pca`] mesh (other colourings ignore it).
#[derive(Debug, Clone, Copy, Default)]
pub enum MeshPca<'a> {
    /// Fitted on the mesh ([`pca_projection`]).
    #[default]
    Fit,
    /// This one (a sequence's first, so colours stay consistent across its frames).
    Given(&'a Projection),
    /// Loaded from this file when it exists, else fitted and saved there.
    File(&'a Path),
}

/// A mesh with its vertex colours and, when asked for, its per-instance parts.
#[derive(Debug, Clone, PartialEq)]
pub struct ColoredMesh {
    /// The mesh.
    pub mesh: Mesh,
    /// One colour per vertex.
    pub colors: Vec<[u8; 3]>,
    /// The per-instance parts (ids ascending, 0 the background; empty unless asked for).
    pub parts: Vec<MeshPart>,
    /// The PCA that coloured it ([`ColorMode::Pca`] on a mesh with vertices; else none).
    pub pca: Option<Projection>,
    /// Cells of the grid.
    pub cells: usize,
    /// Cells evaluated (those near the observed depth).
    pub evaluated_cells: usize,
    /// Marching cubes with its field evaluations.
    pub extract_time: Duration,
    /// Colouring the mesh and its parts.
    pub color_time: Duration,
}

/// The files [`ColoredMesh::write`] wrote.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MeshFiles {
    /// The mesh's PLY.
    pub ply: PathBuf,
    /// Each part's PLY, in the order of [`ColoredMesh::parts`].
    pub parts: Vec<PathBuf>,
    /// The renderings, one per camera.
    pub renders: Vec<PathBuf>,
    /// Writing the PLYs.
    pub write_time: Duration,
    /// Rendering.
    pub render_time: Duration,
}

/// Why a mesh could not be made.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MeshError {
    /// The field failed.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// The colouring PCA could not be had.
    #[error(transparent)]
    Pca(#[from] PcaError),
    /// Reading the scene or writing a file.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// Writing a file.
    #[error(transparent)]
    Write(#[from] FileError),
    /// Associating the frame's instances.
    #[error(transparent)]
    Association(#[from] AssociationError),
}

impl MeshError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Field(e) => e.kind(),
            Self::Pca(e) => e.kind(),
            Self::Write(e) => e.kind(),
            Self::Scene(_) | Self::Association(_) => ErrorKind::Input,
        }
    }
}

/// The surface of `frame` (the frame `field` holds) on the `workspace` grid of cells of size
/// `step` ([`extract_near_depth`]); `progress(done, total)` counts evaluated cells.
pub fn extract(
    field: &Field,
    frame: &Frame,
    workspace: &Workspace,
    step: f32,
    surface: Surface,
    progress: impl FnMut(usize, usize),
) -> Result<Mesh, FieldError> {
    let grid = VoxelGrid::new(workspace.min, workspace.max, step)?;
    extract_near_depth(field, frame, &grid, surface, progress)
}

/// Meshes the frame `field` holds (`frame`, with consistent instance ids when it has masks) on
/// the `workspace` grid of the request's step, colours it (`pca` says which PCA colours
/// [`ColorMode::Pca`]) and, when asked, splits it by instance, naming each part by `labels`
/// (instance id, label). `progress(done, total)` counts evaluated cells.
pub fn build(
    field: &Field,
    frame: &Frame,
    workspace: &Workspace,
    request: &MeshRequest,
    pca: MeshPca<'_>,
    labels: &[(usize, String)],
    progress: impl FnMut(usize, usize),
) -> Result<ColoredMesh, MeshError> {
    let t = Instant::now();
    let grid = VoxelGrid::new(workspace.min, workspace.max, request.step)?;
    let mut evaluated_cells = 0;
    let mut progress = progress;
    let mesh = extract_near_depth(field, frame, &grid, request.surface, |done, total| {
        evaluated_cells = total;
        progress(done, total)
    })?;
    let extract_time = t.elapsed();
    let t = Instant::now();
    let pca = match (request.color, pca) {
        (ColorMode::Pca, _) if mesh.positions.is_empty() => None,
        (ColorMode::Pca, MeshPca::Given(p)) => Some(p.clone()),
        (ColorMode::Pca, MeshPca::Fit) => Some(pca_projection(field, &mesh.positions, None)?),
        (ColorMode::Pca, MeshPca::File(path)) => Some(pca_projection(field, &mesh.positions, Some(path))?),
        _ => None,
    };
    let colors = vertex_colors(field, &mesh.positions, request.color, pca.as_ref())?;
    let parts = match request.instances {
        false => Vec::new(),
        true => instance_parts(field, &mesh, request.color, pca.as_ref(), labels)?,
    };
    let color_time = t.elapsed();
    Ok(ColoredMesh { mesh, colors, parts, pca, cells: grid.len(), evaluated_cells, extract_time, color_time })
}

/// Frame `t` of `scene` meshed on `field`: only the layers the request needs are read and
/// uploaded, the instances are associated across views first (consistent ids, part labels),
/// then [`build`] on the scene's workspace. Returns the frame uploaded and the mesh.
pub fn mesh_scene_frame(
    scene: &Scene,
    field: &mut Field,
    t: usize,
    request: &MeshRequest,
    pca: MeshPca<'_>,
    progress: impl FnMut(usize, usize),
) -> Result<(Frame, ColoredMesh), MeshError> {
    let frame = scene.frame_with(t, request.layers())?;
    mesh_frame(scene, field, &frame, request, pca, progress)
}

/// [`mesh_scene_frame`] on a frame of `scene`'s cameras that the caller read (with descriptor
/// maps it computed from the colour images, say): associated across views, uploaded with the
/// layers the request needs, then [`build`] on the scene's workspace.
pub fn mesh_frame(
    scene: &Scene,
    field: &mut Field,
    frame: &Frame,
    request: &MeshRequest,
    pca: MeshPca<'_>,
    progress: impl FnMut(usize, usize),
) -> Result<(Frame, ColoredMesh), MeshError> {
    let layers = request.layers();
    let (association, frame) = association::consistent_frame(scene, frame)?;
    field.upload_with(&frame, &Upload { projection: None, layers })?;
    let labels: Vec<(usize, String)> =
        association.map(|a| a.instances.iter().map(|i| (i.id as usize, i.label.clone())).collect()).unwrap_or_default();
    let mesh = build(field, &frame, &scene.workspace(), request, pca, &labels, progress)?;
    Ok((frame, mesh))
}

/// Each view's camera named `camera_{i}`, then the goal camera named `goal` when there is one:
/// the cameras a mesh is rendered from.
pub fn cameras(frame: &Frame, goal: Option<Camera>) -> Vec<(String, Camera)> {
    let mut cameras: Vec<(String, Camera)> =
        frame.views().iter().enumerate().map(|(i, v)| (format!("camera_{i}"), v.camera)).collect();
    cameras.extend(goal.map(|g| ("goal".to_string(), g)));
    cameras
}

impl ColoredMesh {
    /// Writes the mesh at `ply`, each part beside it ([`MeshPart::file_name`]) and a rendering
    /// from each of `cameras` beside it (`{stem}_{name}.png`), every file atomically; the folder
    /// is created when missing.
    pub fn write(&self, ply: &Path, cameras: &[(String, Camera)]) -> Result<MeshFiles, FileError> {
        write_files(ply, &self.mesh, &self.colors, &self.parts, cameras)
    }

    /// The mesh scored against the depth of `reference` (a frame of the same cameras as
    /// `frame`, the one meshed), reference points inside `workspace`, completeness within
    /// `threshold` metres.
    pub fn score(&self, frame: &Frame, reference: &Frame, workspace: &Workspace, threshold: f32) -> MeshScore {
        let views: Vec<_> = frame.views().iter().zip(reference.views()).map(|(v, r)| (v.camera, &r.depth)).collect();
        let points = evaluate::reference_points(&views, workspace.min, workspace.max, 1);
        evaluate::score(&self.mesh, &points, threshold)
    }
}

/// [`ColoredMesh::write`] for a mesh and parts held elsewhere (the demo meshes a grid it has
/// already evaluated).
pub fn write_files(
    ply: &Path,
    mesh: &Mesh,
    colors: &[[u8; 3]],
    parts: &[MeshPart],
    cameras: &[(String, Camera)],
) -> Result<MeshFiles, FileError> {
    let stem = ply.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "mesh".into());
    let dir = ply.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    crate::io::create_dir(dir)?;
    let t = Instant::now();
    mesh.write_ply(ply, colors)?;
    let mut files = MeshFiles { ply: ply.to_path_buf(), ..Default::default() };
    for part in parts {
        let path = dir.join(part.file_name(&stem));
        part.mesh.write_ply(&path, &part.colors)?;
        files.parts.push(path);
    }
    files.write_time = t.elapsed();
    let t = Instant::now();
    for (name, cam) in cameras {
        let path = dir.join(format!("{stem}_{name}.png"));
        super::render::render_mesh(mesh, colors, cam).write_png(&path)?;
        files.renders.push(path);
    }
    files.render_time = t.elapsed();
    Ok(files)
}
