//! Tracking a scene's frame sequence end to end, what `d3fields track` and the demo run:
//! association and keypoint initialisation on the first frame, then the [`Tracker`] frame by
//! frame; writers for `keypoints.json` and the per-frame camera images with keypoints drawn.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::AppError;
use crate::association;
use crate::field::{Engine, Field};
use crate::io;
use crate::keypoints::{initialize_instances, CandidateSource, KeypointParams, Keypoints};
use crate::output::{instance_color, Image};
use crate::scene::Scene;
use crate::tracking::{InstanceStep, TrackParams, Tracker};

/// What to track.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceOptions {
    /// First and last frame (inclusive); the first initialises.
    pub frames: (usize, usize),
    /// Instances to track, by label or consistent id; all when empty.
    pub instances: Vec<String>,
    /// Keypoint initialisation.
    pub keypoints: KeypointParams,
    /// Where candidates come from.
    pub source: CandidateSource,
    /// Tracking.
    pub track: TrackParams,
}

/// One tracked instance over the sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackedInstance {
    /// Consistent id on the first frame.
    pub id: usize,
    /// Label.
    pub label: String,
    /// Mask ids per view on the first frame (for ground truth lookups).
    pub views: std::collections::BTreeMap<usize, u8>,
    /// Its keypoints and references.
    pub keypoints: Keypoints,
    /// Per frame (the first included): the keypoints' results.
    pub steps: Vec<InstanceStep>,
}

/// A tracked sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// The frame numbers.
    pub frames: Vec<usize>,
    /// The instances.
    pub instances: Vec<TrackedInstance>,
    /// Time to initialise (association, candidates, FPS, references).
    pub init_time: Duration,
    /// Time per tracked frame (upload and optimisation), after the first.
    pub frame_times: Vec<Duration>,
}

/// Parses `A..B` (inclusive) or a single frame.
pub fn parse_frames(s: &str) -> Result<(usize, usize), AppError> {
    let parse =
        |x: &str| x.trim().parse::<usize>().map_err(|e| AppError::Usage(format!("--frames {s}: frame '{x}': {e}")));
    match s.split_once("..") {
        Some((a, b)) => Ok((parse(a)?, parse(b)?)),
        None => parse(s).map(|a| (a, a)),
    }
}

/// The scene's frames in `first..=last`: an [`AppError::Frames`] when `first > last` or the
/// scene lacks either end.
pub fn frames_in(scene: &Scene, first: usize, last: usize) -> Result<Vec<usize>, AppError> {
    let available = scene.frames();
    if first > last || !available.contains(&first) || !available.contains(&last) {
        return Err(AppError::Frames { scene: scene.root().to_path_buf(), first, last, available: available.to_vec() });
    }
    Ok(available.iter().copied().filter(|&t| t >= first && t <= last).collect())
}

/// Tracks `scene` on `engine` (one field, the scene's fusion parameters), calling
/// `progress(done, total)` after each frame.
pub fn track(
    scene: &Scene,
    engine: &Engine,
    options: &SequenceOptions,
    progress: impl FnMut(usize, usize),
) -> Result<Sequence, AppError> {
    track_with(scene, engine, options, None, progress)
}

/// [`track`] with every frame's descriptor maps computed from its colour images by `model`
/// (DINOv2) instead of the recorded ones: on a GPU engine on the device, never reaching the
/// host ([`super::device_field`]).
pub fn track_with(
    scene: &Scene,
    engine: &Engine,
    options: &SequenceOptions,
    model: Option<&crate::dinov2::Dinov2>,
    mut progress: impl FnMut(usize, usize),
) -> Result<Sequence, AppError> {
    let mut field = super::device_field(engine, scene.field_params(), model)?;
    let load = |t: usize, field: &Field| -> Result<crate::frame::Frame, AppError> {
        super::field_frame(scene, t, crate::field::Layers::ALL, model, field.descriptor_source().is_some())
    };
    let (first, last) = options.frames;
    let frames = frames_in(scene, first, last)?;
    let t0 = Instant::now();
    let frame = load(first, &field)?;
    let missing = |problem| AppError::Missing { scene: scene.root().to_path_buf(), frame: first, problem };
    if frame.instance_channels().is_none() {
        return Err(missing("has no instance masks to initialise keypoints from"));
    }
    let a = association::associate_in_scene(scene, &frame)?;
    let frame = a.apply(&frame)?;
    field.upload(&frame)?;
    let chosen = a.select(&options.instances)?;
    if chosen.is_empty() {
        return Err(missing("has no instances to track"));
    }
    let ids: Vec<usize> = chosen.iter().map(|i| i.id as usize).collect();
    let kps = initialize_instances(&field, &frame, options.source, &ids, &options.keypoints)?;
    let mut tracker = Tracker::new(&frame, kps.clone(), options.track)?;
    let first_steps = tracker.evaluate(&field)?;
    progress(1, frames.len());
    let init_time = t0.elapsed();
    let mut instances: Vec<TrackedInstance> = chosen
        .iter()
        .zip(kps)
        .zip(first_steps)
        .map(|((i, k), s)| TrackedInstance {
            id: i.id as usize,
            label: i.label.clone(),
            views: i.views.clone(),
            keypoints: k,
            steps: vec![s],
        })
        .collect();
    let mut frame_times = Vec::new();
    for (done, &t) in frames.iter().enumerate().skip(1) {
        let next = load(t, &field)?;
        let start = Instant::now();
        let steps =
            tracker.step(&mut field, &next).map_err(|e| AppError::AtFrame { frame: t, source: Box::new(e.into()) })?;
        frame_times.push(start.elapsed());
        for (inst, step) in instances.iter_mut().zip(steps) {
            inst.steps.push(step);
        }
        progress(done + 1, frames.len());
    }
    Ok(Sequence { frames, instances, init_time, frame_times })
}

/// Writes `dir/keypoints.json` (`{"instances": [{"id", "label", "frames": [[[x, y, z], ...],
/// ...], "confidence": [[...], ...], "lost": [...]}], "frames": [...]}`) and, per frame and
/// camera, `dir/frame_{t}_camera_{i}.png`: the colour image (grey without one) with each
/// instance's keypoints as discs in its colour (hollow when lost). Returns the files.
pub fn write(scene: &Scene, seq: &Sequence, dir: &Path) -> Result<Vec<PathBuf>, AppError> {
    io::create_dir(dir)?;
    let round = |v: f32| (v as f64 * 1e6).round() / 1e6;
    let instances: Vec<serde_json::Value> = seq
        .instances
        .iter()
        .map(|i| {
            serde_json::json!({
                "id": i.id,
                "label": i.label,
                "frames": i.steps.iter().map(|s| s.points.iter().map(|p| [round(p.x), round(p.y), round(p.z)]).collect::<Vec<_>>()).collect::<Vec<_>>(),
                "confidence": i.steps.iter().map(|s| s.confidence.iter().map(|&c| round(c)).collect::<Vec<_>>()).collect::<Vec<_>>(),
                "lost": i.steps.iter().map(|s| s.lost).collect::<Vec<_>>(),
            })
        })
        .collect();
    let json = serde_json::json!({ "frames": seq.frames, "instances": instances });
    let path = dir.join("keypoints.json");
    io::write_json(&path, &json)?;
    let mut files = vec![path];
    for (f, &t) in seq.frames.iter().enumerate() {
        let frame = scene.frame(t)?;
        for (v, view) in frame.views().iter().enumerate() {
            let (w, h) = (view.camera.width(), view.camera.height());
            let mut image = match &view.color {
                Some(c) => Image::from_unit_rgb(w, h, &c.data),
                None => Image::filled(w, h, [128, 128, 128]),
            };
            for inst in &seq.instances {
                let step = &inst.steps[f];
                let color = instance_color(inst.id);
                for p in &step.points {
                    if let Some((uv, _)) = view.camera.project(*p) {
                        image.disc(uv, 3.0, [0, 0, 0]);
                        image.disc(uv, 2.0, if step.lost { [0, 0, 0] } else { color });
                    }
                }
            }
            let path = dir.join(format!("frame_{t}_camera_{v}.png"));
            image.write_png(&path)?;
            files.push(path);
        }
    }
    Ok(files)
}
