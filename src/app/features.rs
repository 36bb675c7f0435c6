//! `d3fields features`: a copy of a scene whose descriptor maps are computed from its colour
//! images by DINOv2 (the goal image's too), in the layout the engine reads, so every other
//! command runs on it unchanged.

use std::path::Path;
use std::time::{Duration, Instant};

use crate::dinov2::{ChannelOrder, OnEngine};
use crate::field::Layers;
use crate::frame::AttributeMap;
use crate::io;
use crate::scene::Scene;

use super::AppError;

/// What a run wrote.
#[derive(Debug, Clone)]
pub struct FeaturesRun {
    /// Frames processed.
    pub frames: usize,
    /// Views per frame.
    pub views: usize,
    /// Descriptor channels of the maps written.
    pub channels: usize,
    /// Whether the goal image's map was written too.
    pub goal: bool,
    /// The model's time per frame (all views).
    pub per_frame: Duration,
}

fn copy(src: &Path, dst: &Path) -> Result<(), AppError> {
    if let Some(dir) = dst.parent() {
        io::create_dir(dir)?;
    }
    std::fs::copy(src, dst).map_err(|e| AppError::File(io::FileError::io(dst, e)))?;
    Ok(())
}

/// Every file of `dir` (one level) except those under `skip` names, copied to `out`.
fn copy_dir(dir: &Path, out: &Path, skip: &[&str]) -> Result<(), AppError> {
    let entries = std::fs::read_dir(dir).map_err(|e| io::FileError::io(dir, e))?;
    for e in entries {
        let e = e.map_err(|e| io::FileError::io(dir, e))?;
        let name = e.file_name();
        if skip.iter().any(|s| name.to_str() == Some(s)) {
            continue;
        }
        let path = e.path();
        if path.is_dir() {
            copy_dir(&path, &out.join(&name), &[])?;
        } else {
            copy(&path, &out.join(&name))?;
        }
    }
    Ok(())
}

/// Writes to `out` the scene at `scene` with every frame's descriptor maps computed by `model`
/// on its engine from the colour images (fed in `order`): depth, colour, masks and cameras
/// copied, `features/T.npy` (H/10, W/10, C) written (float16 with `f16`, rounded to nearest,
/// else float32), `scene.json`'s `feature_dim` set. The scene is built beside `out` and renamed
/// into place whole (replacing an `out` there before), so a failed or interrupted run leaves no
/// half scene.
pub fn write_features(
    scene: &Path,
    model: &OnEngine,
    order: ChannelOrder,
    f16: bool,
    out: &Path,
) -> Result<FeaturesRun, AppError> {
    let name = out.file_name().and_then(|n| n.to_str()).unwrap_or("scene");
    let partial = out.with_file_name(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&partial);
    let result = write_into(scene, model, order, f16, &partial);
    match result {
        Ok(run) => {
            if out.exists() {
                std::fs::remove_dir_all(out).map_err(|e| io::FileError::io(out, e))?;
            }
            std::fs::rename(&partial, out).map_err(|e| io::FileError::io(out, e))?;
            Ok(run)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            Err(e)
        }
    }
}

/// A descriptor map as the scene layout stores it: `(h, w, C)` float32 (or float16 with
/// `f16`), its folder created.
fn write_map(path: &Path, m: &AttributeMap, f16: bool) -> Result<(), AppError> {
    if let Some(dir) = path.parent() {
        io::create_dir(dir)?;
    }
    let shape = [m.height as usize, m.width as usize, m.channels];
    if f16 {
        let half: Vec<half::f16> = m.data.iter().map(|&v| half::f16::from_f32(v)).collect();
        return Ok(io::npy::write(path, &shape, &half)?);
    }
    Ok(io::npy::write(path, &shape, &m.data)?)
}

fn write_into(
    scene: &Path,
    model: &OnEngine,
    order: ChannelOrder,
    f16: bool,
    out: &Path,
) -> Result<FeaturesRun, AppError> {
    let s = Scene::open(scene)?;
    if s.frames().is_empty() {
        return Err(AppError::Usage(format!("{}: the scene has no frames", scene.display())));
    }
    io::create_dir(out)?;
    let channels = model.model().config().width;
    // scene.json, with the descriptor width the new maps have.
    let config = scene.join("scene.json");
    if config.is_file() {
        let mut v: serde_json::Value = io::read_json(&config)?;
        if let Some(o) = v.as_object_mut() {
            o.insert("feature_dim".into(), channels.into());
            o.insert("note".into(), "descriptor maps computed by `d3fields features` (DINOv2)".into());
        }
        io::write_json(&out.join("scene.json"), &v)?;
    }
    if scene.join("truth.json").is_file() {
        copy(&scene.join("truth.json"), &out.join("truth.json"))?;
    }
    let mut spent = Duration::ZERO;
    for i in 0..s.camera_count() {
        let name = format!("camera_{i}");
        copy_dir(&scene.join(&name), &out.join(&name), &["features"])?;
    }
    // The model needs the colour images only (the recorded maps are replaced, masks copied).
    let colour = Layers { features: false, instance: false, color: true };
    for &t in s.frames() {
        let frame = s.frame_with(t, colour)?;
        let start = Instant::now();
        let seen = model.frame_features(&frame, order)?;
        spent += start.elapsed();
        for (i, v) in seen.views().iter().enumerate() {
            let m = v.features.as_ref().ok_or_else(|| AppError::Usage(format!("view {i}: no map computed")))?;
            write_map(&out.join(format!("camera_{i}/features/{t}.npy")), m, f16)?;
        }
    }
    let goal = scene.join("goal");
    let has_goal = goal.join("color/0.png").is_file();
    if goal.is_dir() {
        copy_dir(&goal, &out.join("goal"), &["features"])?;
    }
    if has_goal {
        let m = model.color_features(&crate::scene::read_color(&goal.join("color/0.png"))?, order)?;
        write_map(&out.join("goal/features/0.npy"), &m, f16)?;
    }
    Ok(FeaturesRun {
        frames: s.frames().len(),
        views: s.camera_count(),
        channels,
        goal: has_goal,
        per_frame: spent / s.frames().len() as u32,
    })
}
