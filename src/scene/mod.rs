//! Scenes on disk (SPEC §7): the public pipeline's layout (camera parameters, extrinsics,
//! colour, depth) plus the extensions (descriptor maps, instance masks). Loading validates
//! everything and every error names the file and the problem.
//!
//! ```text
//! SCENE/scene.json                          optional: workspace, mu, queries, depth_unit_m
//! SCENE/camera_{i}/camera_params.npy        [fx, fy, cx, cy]
//! SCENE/camera_{i}/camera_extrinsics.npy    4×4 world → camera
//! SCENE/camera_{i}/color/{t}.png            8-bit colour
//! SCENE/camera_{i}/depth/{t}.png            16-bit, millimetres, 0 = no reading
//! SCENE/camera_{i}/features/{t}.npy         (h, w, C) float16 or float32
//! SCENE/camera_{i}/masks/{t}.png + {t}.json instance labels and their detections
//! ```
//! `SCENE/goal/` is read by [`Scene::goal`] ([`Goal`]); `truth.json` by [`truth::Truth`].
//!
//! **May import:** `camera`, `frame` (what it builds) and `kernel` (fusion parameters).

pub mod episodes;
pub mod truth;

use std::path::{Path, PathBuf};

use glam::Vec3;
use serde::Deserialize;

use crate::camera::{Camera, GeometryError, Intrinsics};
use crate::frame::{AttributeMap, DepthImage, Frame, FrameError, InstanceMask, MaskInstance, View};
use crate::goal::Goal;
use crate::io::npy::{DType, NpyArray};
use crate::io::{png, FileError};
use crate::kernel::fuse::{FieldParams, Layers, DEFAULT_MU};
use crate::workspace::{Workspace, DEFAULT_WORKSPACE};

/// Why a scene could not be loaded; each variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SceneError {
    /// A file could not be read, or its content is malformed.
    #[error(transparent)]
    File(#[from] FileError),
    /// A camera description is invalid.
    #[error("{}: {source}", path.display())]
    Geometry {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: GeometryError,
    },
    /// The views are inconsistent with each other.
    #[error("{}: {source}", path.display())]
    Frame {
        /// The file of the offending view.
        path: PathBuf,
        /// What is wrong.
        source: FrameError,
    },
    /// The folder has no `camera_0`.
    #[error("{}: no camera_0/ folder: a scene needs at least one camera", path.display())]
    NoCameras {
        /// The scene folder.
        path: PathBuf,
    },
    /// The requested frame is not in every camera.
    #[error("{}: frame {t} has no depth image in every camera (frames found: {available:?})", path.display())]
    NoFrame {
        /// The scene folder.
        path: PathBuf,
        /// The requested frame.
        t: usize,
        /// Frames present in every camera.
        available: Vec<usize>,
    },
    /// Some camera lacks a frame another camera has (a recording with a view missing).
    #[error(
        "{}: {} (camera, frame) depth images are missing while other cameras have the frame, first camera_{}/depth/{}.png",
        path.display(), missing.len(), missing[0].0, missing[0].1
    )]
    MissingViews {
        /// The scene folder.
        path: PathBuf,
        /// Each (camera, frame) missing; never empty.
        missing: Vec<(usize, usize)>,
    },
}

impl SceneError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::File(FileError::io(path, source))
    }

    /// A missing file or folder, saying what it is needed for.
    pub fn not_found(path: &Path, what: &str) -> Self {
        Self::File(FileError::not_found(path, what))
    }

    /// A content error in `path`.
    pub fn format(path: &Path, problem: impl Into<String>) -> Self {
        Self::File(FileError::format(path, problem))
    }
}

/// The optional `scene.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    /// The workspace box.
    pub workspace: Option<Workspace>,
    /// Truncation distance suggested for this scene.
    pub mu: Option<f32>,
    /// Text queries (object labels) in their preferred order.
    pub queries: Vec<String>,
    /// Metres per depth unit (default 0.001: millimetres).
    pub depth_unit_m: f32,
    /// The camera count the recording declares (`cameras`); when given, a missing
    /// `camera_i/` folder is an error rather than a scene with fewer views.
    pub cameras: Option<usize>,
}

#[derive(Deserialize)]
struct RawConfig {
    workspace: Option<RawWorkspace>,
    mu: Option<f32>,
    #[serde(default)]
    queries: Vec<String>,
    depth_unit_m: Option<f32>,
    cameras: Option<usize>,
}

#[derive(Deserialize)]
struct RawWorkspace {
    min: [f32; 3],
    max: [f32; 3],
}

#[derive(Deserialize)]
struct RawMaskJson {
    instances: Vec<RawInstance>,
}

#[derive(Deserialize)]
struct RawInstance {
    id: u32,
    label: String,
    confidence: f32,
}

/// A scene folder: its cameras and the frames present in all of them. Images are read per
/// frame by [`Scene::frame`].
#[derive(Debug, Clone)]
pub struct Scene {
    root: PathBuf,
    config: SceneConfig,
    cameras: Vec<(Intrinsics, [[f64; 4]; 4])>,
    frames: Vec<usize>,
    /// (camera, frame) pairs where another camera has the frame and this one does not.
    missing: Vec<(usize, usize)>,
}

impl Scene {
    /// Opens a scene folder: reads `scene.json` if present and every camera's parameters, and
    /// lists the frames that every camera has a depth image for.
    pub fn open(root: impl AsRef<Path>) -> Result<Self, SceneError> {
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            return Err(SceneError::not_found(&root, "scene folder not found"));
        }
        let config = read_config(&root.join("scene.json"))?;
        let mut cameras = Vec::new();
        while root.join(format!("camera_{}", cameras.len())).is_dir() {
            cameras.push(read_camera(&root.join(format!("camera_{}", cameras.len())))?);
        }
        if cameras.is_empty() {
            return Err(SceneError::NoCameras { path: root });
        }
        if let Some(n) = config.cameras.filter(|&n| n != cameras.len()) {
            return Err(SceneError::format(
                &root.join("scene.json"),
                if n > cameras.len() {
                    format!("declares {n} cameras but camera_{} is missing", cameras.len())
                } else {
                    format!("declares {n} cameras but {} camera folders were found", cameras.len())
                },
            ));
        }
        let mut per_camera = Vec::with_capacity(cameras.len());
        for i in 0..cameras.len() {
            let dir = root.join(format!("camera_{i}/depth"));
            let mut ts: Vec<usize> = match std::fs::read_dir(&dir) {
                Ok(entries) => entries
                    .filter_map(|e| e.ok())
                    .filter_map(|e| e.file_name().to_str()?.strip_suffix(".png")?.parse().ok())
                    .collect(),
                Err(e) => return Err(SceneError::io(&dir, e)),
            };
            ts.sort_unstable();
            per_camera.push(ts);
        }
        let mut all: Vec<usize> = per_camera.iter().flatten().copied().collect();
        all.sort_unstable();
        all.dedup();
        let (mut frames, mut missing) = (Vec::new(), Vec::new());
        for &t in &all {
            let lacking: Vec<usize> =
                (0..cameras.len()).filter(|&i| per_camera[i].binary_search(&t).is_err()).collect();
            if lacking.is_empty() {
                frames.push(t);
            }
            missing.extend(lacking.into_iter().map(|i| (i, t)));
        }
        missing.sort_unstable();
        Ok(Self { root, config, cameras, frames, missing })
    }

    /// The scene folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The `scene.json` settings (defaults when absent).
    pub fn config(&self) -> &SceneConfig {
        &self.config
    }

    /// Fusion parameters for this scene: the defaults with `scene.json`'s `mu` when it gives one
    /// (the one rule every command, the demo and the bindings use).
    pub fn field_params(&self) -> FieldParams {
        FieldParams { mu: self.config.mu.unwrap_or(DEFAULT_MU), ..FieldParams::default() }
    }

    /// The scene's goal folder (`SCENE/goal`), or an error naming it when there is none.
    pub fn require_goal(&self) -> Result<Goal, SceneError> {
        self.goal()?.ok_or_else(|| SceneError::not_found(&self.root.join("goal"), "the scene has no goal folder"))
    }

    /// The last frame, or an error when the scene has none.
    pub fn last_frame(&self) -> Result<usize, SceneError> {
        self.frames.last().copied().ok_or_else(|| SceneError::NoFrame {
            path: self.root.clone(),
            t: 0,
            available: Vec::new(),
        })
    }

    /// The workspace: `scene.json`'s, else [`DEFAULT_WORKSPACE`].
    pub fn workspace(&self) -> Workspace {
        self.config.workspace.unwrap_or(DEFAULT_WORKSPACE)
    }

    /// Number of cameras.
    pub fn camera_count(&self) -> usize {
        self.cameras.len()
    }

    /// Frames present in every camera, ascending.
    pub fn frames(&self) -> &[usize] {
        &self.frames
    }

    /// The (camera, frame) depth images missing where another camera has the frame, ascending
    /// (such frames are left out of [`Self::frames`]).
    pub fn missing_views(&self) -> &[(usize, usize)] {
        &self.missing
    }

    /// An error naming the missing views when any camera lacks a frame another has: for jobs
    /// that must process every recorded frame rather than the ones all cameras share.
    pub fn require_complete(&self) -> Result<(), SceneError> {
        if self.missing.is_empty() {
            Ok(())
        } else {
            Err(SceneError::MissingViews { path: self.root.clone(), missing: self.missing.clone() })
        }
    }

    /// Loads frame `t` of every camera. Colour, descriptors and masks are read when present;
    /// they must be present in every camera or in none.
    pub fn frame(&self, t: usize) -> Result<Frame, SceneError> {
        self.frame_with(t, Layers::ALL)
    }

    /// Loads frame `t` with depth and only the attribute `layers` asked for (the others are not
    /// read, so an RGB mesh of a 1024-channel scene never decodes its descriptor maps). A layer
    /// asked for but absent is absent from the frame, as with [`Scene::frame`].
    pub fn frame_with(&self, t: usize, layers: Layers) -> Result<Frame, SceneError> {
        if self.frames.binary_search(&t).is_err() {
            return Err(SceneError::NoFrame { path: self.root.clone(), t, available: self.frames.clone() });
        }
        let views = (0..self.cameras.len()).map(|i| self.load_view(i, t, layers)).collect::<Result<Vec<_>, _>>()?;
        Frame::new(views).map_err(|source| {
            let path = match &source {
                FrameError::FeatureWidthMismatch { view, .. } => self.file(*view, "features", t, "npy"),
                FrameError::MissingLayer { view, what, .. } => match *what {
                    "a colour image" => self.file(*view, "color", t, "png"),
                    "a descriptor map" => self.file(*view, "features", t, "npy"),
                    _ => self.file(*view, "masks", t, "png"),
                },
                FrameError::SizeMismatch { view, what, .. }
                | FrameError::BadMap { view, what, .. }
                | FrameError::BadLength { view, what, .. }
                | FrameError::NonFinite { view, what, .. } => match *what {
                    "colour image" => self.file(*view, "color", t, "png"),
                    "descriptor map" => self.file(*view, "features", t, "npy"),
                    "instance mask" => self.file(*view, "masks", t, "png"),
                    _ => self.file(*view, "depth", t, "png"),
                },
                _ => self.root.clone(),
            };
            SceneError::Frame { path, source }
        })
    }

    /// The goal's reference camera (`goal/camera_params.npy`, `goal/camera_extrinsics.npy`,
    /// sized by `goal/color/0.png`), when the scene has one.
    pub fn goal_camera(&self) -> Result<Option<Camera>, SceneError> {
        let dir = self.root.join("goal");
        if !dir.join("camera_params.npy").exists() {
            return Ok(None);
        }
        read_goal_camera(&dir).map(Some)
    }

    /// The goal image's descriptor map (`goal/features/0.npy`), when the scene has one.
    pub fn goal_features(&self) -> Result<Option<AttributeMap>, SceneError> {
        let path = self.root.join("goal/features/0.npy");
        path.exists().then(|| read_features(&path)).transpose()
    }

    /// The scene's goal folder (`SCENE/goal`), when it has one.
    pub fn goal(&self) -> Result<Option<Goal>, SceneError> {
        let dir = self.root.join("goal");
        dir.is_dir().then(|| Goal::open(&dir)).transpose()
    }

    fn file(&self, view: usize, kind: &str, t: usize, ext: &str) -> PathBuf {
        self.root.join(format!("camera_{view}/{kind}/{t}.{ext}"))
    }

    fn load_view(&self, i: usize, t: usize, layers: Layers) -> Result<View, SceneError> {
        let depth_path = self.file(i, "depth", t, "png");
        let depth = read_depth(&depth_path, self.config.depth_unit_m)?;
        let (intr, extr) = self.cameras[i];
        let extr_path = self.root.join(format!("camera_{i}/camera_extrinsics.npy"));
        let camera = Camera::new(intr, extr, depth.width, depth.height)
            .map_err(|source| SceneError::Geometry { path: extr_path, source })?;
        let color_path = self.file(i, "color", t, "png");
        let color = (layers.color && color_path.exists()).then(|| read_color(&color_path)).transpose()?;
        let features_path = self.file(i, "features", t, "npy");
        let features =
            (layers.features && features_path.exists()).then(|| read_features(&features_path)).transpose()?;
        let mask_path = self.file(i, "masks", t, "png");
        let mask = (layers.instance && mask_path.exists())
            .then(|| read_mask(&mask_path, &self.file(i, "masks", t, "json"), (depth.width, depth.height)))
            .transpose()?;
        Ok(View { camera, depth, color, features, mask })
    }
}

impl Goal {
    /// Reads and validates a goal folder.
    pub fn open(dir: &Path) -> Result<Self, SceneError> {
        if !dir.is_dir() {
            return Err(SceneError::not_found(dir, "goal folder not found"));
        }
        let camera = read_goal_camera(dir)?;
        let color = read_color(&dir.join("color/0.png"))?;
        let features_path = dir.join("features/0.npy");
        if !features_path.exists() {
            return Err(SceneError::not_found(&features_path, "the goal needs a descriptor map"));
        }
        let features = read_features(&features_path)?;
        let mask_path = dir.join("masks/0.png");
        let mask = mask_path
            .exists()
            .then(|| read_mask(&mask_path, &dir.join("masks/0.json"), (camera.width(), camera.height())))
            .transpose()?;
        Ok(Self { dir: dir.to_path_buf(), camera, color, features, mask })
    }
}

/// A goal folder's camera, sized by its `color/0.png`.
fn read_goal_camera(dir: &Path) -> Result<Camera, SceneError> {
    let (intr, extr) = read_camera(dir)?;
    let color = dir.join("color/0.png");
    let (w, h) = png::dimensions(&color)?;
    Camera::new(intr, extr, w, h)
        .map_err(|source| SceneError::Geometry { path: dir.join("camera_extrinsics.npy"), source })
}

/// Reads a reference camera from `dir` (`camera_params.npy`, `camera_extrinsics.npy`) with the
/// given image size: a user-given camera for planning.
pub fn read_reference_camera(dir: &Path, size: (u32, u32)) -> Result<Camera, SceneError> {
    let (intr, extr) = read_camera(dir)?;
    Camera::new(intr, extr, size.0, size.1)
        .map_err(|source| SceneError::Geometry { path: dir.join("camera_extrinsics.npy"), source })
}

fn read_config(path: &Path) -> Result<SceneConfig, SceneError> {
    let mut config = SceneConfig { workspace: None, mu: None, queries: Vec::new(), depth_unit_m: 0.001, cameras: None };
    if !path.exists() {
        return Ok(config);
    }
    let raw: RawConfig = crate::io::read_json(path)?;
    if let Some(w) = raw.workspace {
        let (min, max) = (Vec3::from(w.min), Vec3::from(w.max));
        if !(min.is_finite() && max.is_finite() && min.cmplt(max).all()) {
            return Err(SceneError::format(path, format!("workspace min {min} must be below max {max} on every axis")));
        }
        config.workspace = Some(Workspace { min, max });
    }
    if let Some(mu) = raw.mu {
        if !(mu.is_finite() && mu > 0.0) {
            return Err(SceneError::format(path, format!("mu = {mu} must be positive")));
        }
        config.mu = Some(mu);
    }
    if let Some(unit) = raw.depth_unit_m {
        if !(unit.is_finite() && unit > 0.0) {
            return Err(SceneError::format(path, format!("depth_unit_m = {unit} must be positive")));
        }
        config.depth_unit_m = unit;
    }
    config.queries = raw.queries;
    config.cameras = raw.cameras;
    Ok(config)
}

/// Reads and validates `dir/camera_params.npy` and `dir/camera_extrinsics.npy` (the pose is
/// checked now; the image size per frame).
fn read_camera(dir: &Path) -> Result<(Intrinsics, [[f64; 4]; 4]), SceneError> {
    let params_path = dir.join("camera_params.npy");
    let p = read_array(&params_path, &[4])?;
    let intr = Intrinsics::new([p[0], p[1], p[2], p[3]])
        .map_err(|source| SceneError::Geometry { path: params_path, source })?;
    let extr_path = dir.join("camera_extrinsics.npy");
    let e = read_array(&extr_path, &[4, 4])?;
    let extr = [0, 1, 2, 3].map(|r| [0, 1, 2, 3].map(|c| e[r * 4 + c]));
    Camera::new(intr, extr, 1, 1).map_err(|source| SceneError::Geometry { path: extr_path, source })?;
    Ok((intr, extr))
}

/// Reads a float `.npy` of exactly `shape`, all values finite.
fn read_array(path: &Path, shape: &[usize]) -> Result<Vec<f64>, SceneError> {
    let a = NpyArray::read(path)?;
    if a.shape != shape {
        return Err(SceneError::format(path, format!("shape {:?}, expected {:?}", a.shape, shape)));
    }
    Ok(a.to_f64())
}

fn read_depth(path: &Path, unit: f32) -> Result<DepthImage, SceneError> {
    let img = png::read_gray16(path, "depth")?;
    Ok(DepthImage::new(img.width, img.height, img.data.into_iter().map(|d| d as f32 * unit).collect()))
}

/// An 8-bit RGB (or RGBA) PNG as an RGB map in [0, 1], as every colour image of a scene is read.
pub fn read_color(path: &Path) -> Result<AttributeMap, SceneError> {
    let img = png::read_rgb8(path, "colour")?;
    let data = img.data.into_iter().map(|c| c as f32 / 255.0).collect();
    Ok(AttributeMap { width: img.width, height: img.height, channels: 3, data })
}

fn read_features(path: &Path) -> Result<AttributeMap, SceneError> {
    let a = NpyArray::read(path)?;
    if a.shape.len() != 3 {
        return Err(SceneError::format(path, format!("descriptor map shape {:?}, expected (h, w, C)", a.shape)));
    }
    if !matches!(a.dtype, DType::F16 | DType::F32) {
        return Err(SceneError::format(
            path,
            format!("descriptor map dtype {:?}, expected float16 or float32", a.dtype),
        ));
    }
    let (h, w, c) = (a.shape[0], a.shape[1], a.shape[2]);
    if h == 0 || w == 0 || c == 0 || h > u32::MAX as usize || w > u32::MAX as usize {
        return Err(SceneError::format(path, format!("descriptor map shape {:?} is empty or too large", a.shape)));
    }
    Ok(AttributeMap { width: w as u32, height: h as u32, channels: c, data: a.to_f32().into() })
}

fn read_mask(png: &Path, json: &Path, depth_size: (u32, u32)) -> Result<InstanceMask, SceneError> {
    let img = png::read_gray8(png, "instance mask")?;
    let (width, height) = (img.width, img.height);
    if (width, height) != depth_size {
        return Err(SceneError::format(
            png,
            format!("instance mask is {width}×{height} but the depth image is {}×{}", depth_size.0, depth_size.1),
        ));
    }
    let raw: RawMaskJson = crate::io::read_json(json)?;
    let mut instances = Vec::with_capacity(raw.instances.len());
    for inst in raw.instances {
        if inst.id == 0 || inst.id > 255 {
            return Err(SceneError::format(
                json,
                format!("instance id {} must be in 1..=255 (0 is background)", inst.id),
            ));
        }
        if !(0.0..=1.0).contains(&inst.confidence) {
            return Err(SceneError::format(
                json,
                format!("instance {} has confidence {} outside [0, 1]", inst.id, inst.confidence),
            ));
        }
        if instances.iter().any(|i: &MaskInstance| i.id as u32 == inst.id) {
            return Err(SceneError::format(json, format!("instance id {} is listed twice", inst.id)));
        }
        instances.push(MaskInstance { id: inst.id as u8, label: inst.label, confidence: inst.confidence });
    }
    let mask = InstanceMask { width, height, labels: img.data, instances };
    mask.check().map_err(|e| SceneError::format(json, format!("{e} ({})", png.display())))?;
    Ok(mask)
}
