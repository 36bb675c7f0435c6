//! Applications: the end-to-end runs on a scene folder that the command line, the demo and the
//! Python package share: [`demo`] (the main job), [`sequence`] (tracking a scene's frames,
//! `d3fields track`), [`scene_plan`] (planning from a scene and its goal, `d3fields plan`),
//! [`rearrange`] (one decision of a rearrangement session on a recording, `d3fields rearrange`).
//! They compose library calls and write files; logic a library user would need lives below.
//!
//! **May import:** anything in the library. Nothing imports this but the binaries and bindings.

pub mod demo;
pub mod features;
pub mod interrupt;
pub mod rearrange;
pub mod scene_plan;
pub mod sequence;

use std::path::PathBuf;

use crate::association::AssociationError;
use crate::correspond::CorrespondError;
use crate::field::FieldError;
use crate::kernel::ErrorKind;
use crate::keypoints::KeypointError;
use crate::mesh::{MeshError, PcaError};
use crate::plan::PlanError;
use crate::scene::SceneError;
use crate::tracking::TrackError;

/// Why an application run failed: any layer's typed error, or a problem with what the run was
/// asked to do.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AppError {
    /// Reading a scene (its files, or views that do not fit together).
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// Reading or writing a file.
    #[error(transparent)]
    File(#[from] crate::io::FileError),
    /// The engine or a field.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// Instance association.
    #[error(transparent)]
    Association(#[from] AssociationError),
    /// Keypoint initialisation.
    #[error(transparent)]
    Keypoints(#[from] KeypointError),
    /// Tracking.
    #[error(transparent)]
    Track(#[from] TrackError),
    /// Planning.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// A correspondence query.
    #[error(transparent)]
    Correspond(#[from] CorrespondError),
    /// A mesh colouring PCA.
    #[error(transparent)]
    Pca(#[from] PcaError),
    /// A mesh.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// A rearrangement session.
    #[error(transparent)]
    Rearrange(#[from] crate::rearrange::RearrangeError),
    /// The DINOv2 model (its file, or an image it cannot take).
    #[error(transparent)]
    Dinov2(#[from] crate::dinov2::Dinov2Error),
    /// Frames asked for that the scene does not have.
    #[error("frames {first}..{last} are not in the scene {} (it has frames {available:?})", scene.display())]
    Frames {
        /// The scene folder.
        scene: PathBuf,
        /// First frame asked for.
        first: usize,
        /// Last frame asked for.
        last: usize,
        /// Frames the scene has.
        available: Vec<usize>,
    },
    /// A frame without a layer the run needs.
    #[error("frame {frame} of {} {problem}", scene.display())]
    Missing {
        /// The scene folder.
        scene: PathBuf,
        /// The frame.
        frame: usize,
        /// What is missing, as a phrase ("has no instance masks to initialise keypoints from").
        problem: &'static str,
    },
    /// Options that do not go together.
    #[error("{0}")]
    Usage(String),
    /// A frame failed mid-sequence.
    #[error("frame {frame}: {source}")]
    AtFrame {
        /// The frame.
        frame: usize,
        /// What failed.
        source: Box<AppError>,
    },
}

impl AppError {
    /// Its [`ErrorKind`].
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Field(e) => e.kind(),
            Self::Keypoints(e) => e.kind(),
            Self::Track(e) => e.kind(),
            Self::Plan(e) => e.kind(),
            Self::Pca(e) => e.kind(),
            Self::Mesh(e) => e.kind(),
            Self::Rearrange(e) => e.kind(),
            Self::Dinov2(e) => e.kind(),
            Self::AtFrame { source, .. } => source.kind(),
            _ => ErrorKind::Input,
        }
    }
}

/// A field on `engine`, whose uploads compute the descriptor maps with `model` (DINOv2, RGB
/// order) on the device when the engine is a GPU one and a model is given (on the CPU backend
/// [`scene_frame`] computes them on the host, which is the same work). Load its frames with
/// [`field_frame`].
pub fn device_field(
    engine: &crate::engine::Engine,
    params: crate::field::FieldParams,
    model: Option<&crate::dinov2::Dinov2>,
) -> Result<crate::field::Field, AppError> {
    let mut field = crate::field::Field::new(engine, params)?;
    if let Some(on) = prepared_on_gpu(engine, model)? {
        field.set_descriptor_source(Some(on.source(crate::dinov2::ChannelOrder::Rgb)))?;
    }
    Ok(field)
}

/// `model` prepared on `engine` when it is a GPU engine (the maps computed there never reach
/// the host), else none: the CPU backend's maps are computed on the host, the same work.
pub fn prepared_on_gpu(
    engine: &crate::engine::Engine,
    model: Option<&crate::dinov2::Dinov2>,
) -> Result<Option<crate::dinov2::OnEngine>, AppError> {
    Ok(model.filter(|_| engine.is_gpu()).map(|m| m.prepare(engine)).transpose()?)
}

/// `goal` with its descriptor map computed by `model` (DINOv2, RGB order) when one is given:
/// by `on` (its [`prepared_on_gpu`] preparation: on the device, at the model's precision, as
/// the frames' maps are; read back, since the goal matching takes it from the host), else on
/// the host.
pub fn goal_with_maps(
    goal: crate::goal::Goal,
    model: Option<&crate::dinov2::Dinov2>,
    on: Option<&crate::dinov2::OnEngine>,
) -> Result<crate::goal::Goal, AppError> {
    let order = crate::dinov2::ChannelOrder::Rgb;
    Ok(match (on, model) {
        (Some(on), _) => on.goal_features(&goal, order)?,
        (None, Some(m)) => m.goal_features(&goal, order)?,
        (None, None) => goal,
    })
}

/// Frame `t` for a field that computes its maps (`on_device`: [`device_field`] with a source):
/// without descriptor maps but with colour; else [`scene_frame`]'s.
pub fn field_frame(
    scene: &crate::scene::Scene,
    t: usize,
    layers: crate::field::Layers,
    model: Option<&crate::dinov2::Dinov2>,
    on_device: bool,
) -> Result<crate::frame::Frame, AppError> {
    if on_device && layers.features {
        return Ok(scene.frame_with(t, crate::field::Layers { features: false, color: true, ..layers })?);
    }
    scene_frame(scene, t, layers, model)
}

/// Frame `t` of `scene` with the `layers` asked for, its descriptor maps computed from the
/// colour images by `model` (DINOv2, RGB order) when one is given, and then the recorded maps
/// are not decoded at all; else the recording's. The one frame reader of every run that takes
/// `--features` (on the host; [`field_frame`] for a field that computes them).
pub fn scene_frame(
    scene: &crate::scene::Scene,
    t: usize,
    layers: crate::field::Layers,
    model: Option<&crate::dinov2::Dinov2>,
) -> Result<crate::frame::Frame, AppError> {
    Ok(match model {
        Some(m) if layers.features => {
            let frame = scene.frame_with(t, crate::field::Layers { features: false, color: true, ..layers })?;
            m.frame_features(&frame, crate::dinov2::ChannelOrder::Rgb)?
        }
        _ => scene.frame_with(t, layers)?,
    })
}
