//! Tracking a scene's frame sequence end to end, what `d3fields track` and the demo run:
//! association and keypoint initialisation on the first frame, then the [`Tracker`] frame by
//! frame; writers for `keypoints.json` and the per-frame camera images with keypoints drawn.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::association;
use crate::field::Field;
use crate::keypoints::{initialize_instances, CandidateSource, KeypointParams, Keypoints};
use crate::mesh::render::Image;
use crate::output::{instance_color, to_rgb8};
use crate::scene::{Scene, SceneError};
use crate::tracking::{InstanceStep, TrackParams, Tracker};

/// Errors of a sequence run: any layer's.
pub type SequenceError = Box<dyn std::error::Error + Send + Sync>;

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
pub fn parse_frames(s: &str) -> Result<(usize, usize), String> {
    let parse = |x: &str| x.trim().parse::<usize>().map_err(|e| format!("frame '{x}': {e}"));
    match s.split_once("..") {
        Some((a, b)) => Ok((parse(a)?, parse(b)?)),
        None => parse(s).map(|a| (a, a)),
    }
}

/// Tracks `scene` on `field`.
pub fn track(scene: &Scene, field: &mut Field, options: &SequenceOptions) -> Result<Sequence, SequenceError> {
    let (first, last) = options.frames;
    let available = scene.frames();
    let frames: Vec<usize> = available.iter().copied().filter(|&t| t >= first && t <= last).collect();
    if first > last || !available.contains(&first) || !available.contains(&last) {
        return Err(format!(
            "frames {first}..{last} are not in the scene {} (it has frames {:?})",
            scene.root().display(),
            available
        )
        .into());
    }
    let t0 = Instant::now();
    let frame = scene.frame(first)?;
    if frame.instance_channels().is_none() {
        return Err(format!(
            "frame {first} of {} has no instance masks to initialise keypoints from",
            scene.root().display()
        )
        .into());
    }
    let a = association::associate_in_scene(scene, &frame)?;
    let frame = a.apply(&frame);
    field.upload(&frame)?;
    let mut chosen = Vec::new();
    for want in &options.instances {
        let hits: Vec<_> =
            a.instances.iter().filter(|i| i.label == *want || want.parse::<u8>().ok() == Some(i.id)).collect();
        if hits.is_empty() {
            let known: Vec<String> = a.instances.iter().map(|i| format!("{} {}", i.id, i.label)).collect();
            return Err(
                format!("no instance '{want}' on frame {first}; the instances are: {}", known.join(", ")).into()
            );
        }
        for h in hits {
            if !chosen.iter().any(|c: &&association::AssociatedInstance| c.id == h.id) {
                chosen.push(h);
            }
        }
    }
    if options.instances.is_empty() {
        chosen = a.instances.iter().collect();
    }
    if chosen.is_empty() {
        return Err(format!("frame {first} has no instances to track").into());
    }
    let ids: Vec<usize> = chosen.iter().map(|i| i.id as usize).collect();
    let kps = initialize_instances(field, &frame, options.source, &ids, &options.keypoints)?;
    let mut tracker = Tracker::new(&frame, kps.clone(), options.track)?;
    let first_steps = tracker.evaluate(field)?;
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
    for &t in &frames[1..] {
        let next = scene.frame(t)?;
        let start = Instant::now();
        let steps = tracker.step(field, &next).map_err(|e| format!("frame {t}: {e}"))?;
        frame_times.push(start.elapsed());
        for (inst, step) in instances.iter_mut().zip(steps) {
            inst.steps.push(step);
        }
    }
    Ok(Sequence { frames, instances, init_time, frame_times })
}

/// Writes `dir/keypoints.json` (`{"instances": [{"id", "label", "frames": [[[x, y, z], ...],
/// ...], "confidence": [[...], ...], "lost": [...]}], "frames": [...]}`) and, per frame and
/// camera, `dir/frame_{t}_camera_{i}.png`: the colour image (grey without one) with each
/// instance's keypoints as discs in its colour (hollow when lost). Returns the files.
pub fn write(scene: &Scene, seq: &Sequence, dir: &Path) -> Result<Vec<PathBuf>, SequenceError> {
    std::fs::create_dir_all(dir).map_err(|e| SceneError::io(dir, e))?;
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
    crate::scene::npy::write_atomic(&path, serde_json::to_string_pretty(&json)?.as_bytes())?;
    let mut files = vec![path];
    for (f, &t) in seq.frames.iter().enumerate() {
        let frame = scene.frame(t)?;
        for (v, view) in frame.views().iter().enumerate() {
            let (w, h) = (view.camera.width(), view.camera.height());
            let mut image = match &view.color {
                Some(c) if c.width == w && c.height == h => {
                    Image { width: w, height: h, rgb: c.data.chunks_exact(3).flat_map(to_rgb8).collect() }
                }
                _ => Image::filled(w, h, [128, 128, 128]),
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
            crate::mesh::write_png(&path, &image)?;
            files.push(path);
        }
    }
    Ok(files)
}
