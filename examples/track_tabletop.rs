//! Tracks the synthetic four-object tabletop (`synthetic::tabletop`) over a few frames and prints,
//! per frame, the tracking time (upload included) and the keypoint error against the true
//! motion. `D3F_CHANNELS` (default 1024), `D3F_KEYPOINTS` (per object, default 100),
//! `D3F_BACKEND` (cpu, gpu; default cpu), `D3F_FRAMES` (default 4).
use std::time::Instant;

use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use d3fields::synthetic::tabletop::{TablePose, Tabletop, TabletopSpec};
use d3fields::tracking::{TrackParams, Tracker};
use d3fields::{BackendChoice, Engine, Field, FieldParams};
use glam::Vec2;

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let channels = env("D3F_CHANNELS", 1024usize);
    let per_object = env("D3F_KEYPOINTS", 100usize);
    let frames = env("D3F_FRAMES", 4usize);
    let backend: BackendChoice = std::env::var("D3F_BACKEND").unwrap_or_else(|_| "cpu".into()).parse()?;
    let table = Tabletop::new(TabletopSpec::four_objects(channels));
    let start = TabletopSpec::four_poses();
    // Object 0 slides 2 cm and turns 10° a frame; object 2 slides 1.5 cm; the others stay.
    let poses = |t: usize| -> Vec<TablePose> {
        let mut p = start.clone();
        p[0].xy += Vec2::new(0.02, 0.005) * t as f32;
        p[0].yaw += 0.17 * t as f32;
        p[2].xy += Vec2::new(-0.015, 0.0) * t as f32;
        p
    };
    let t0 = Instant::now();
    let rendered: Vec<_> = (0..frames).map(|t| table.render(&poses(t))).collect();
    eprintln!("rendered {frames} frames of {channels} channels in {:.0} ms", t0.elapsed().as_secs_f64() * 1e3);
    let engine = Engine::new(backend)?;
    let mut field = Field::fuse(&engine, &rendered[0], FieldParams::default())?;
    // D3F_PCA=k: track in a k-component PCA space of the first frame's descriptors.
    let pca = match env("D3F_PCA", 0usize) {
        0 => None,
        k => Some(d3fields::Projection::pca(&rendered[0], k)?),
    };
    if let Some(p) = &pca {
        field.upload_projected(&rendered[0], Some(p))?;
    }
    let ids: Vec<usize> = (1..=table.spec().objects.len()).collect();
    let kp = KeypointParams { count: per_object, ..Default::default() };
    let kps = initialize_instances(&field, &rendered[0], CandidateSource::Cloud, &ids, &kp)?;
    let mut params = TrackParams { warm_start: env("D3F_WARM", 0u8) == 1, ..TrackParams::default() };
    params.settings.patience = env("D3F_PATIENCE", 0u32);
    params.settings.tolerance = env("D3F_TOL", 0.0f32);
    params.settings.iterations = env("D3F_ITERS", 100u32);
    let mut tracker = Tracker::new(&rendered[0], kps.clone(), params)?;
    if let Some(p) = pca {
        tracker = tracker.with_projection(p);
    }
    println!("{} on {} objects × {per_object} keypoints × {channels} channels", engine.describe(), ids.len());
    for (t, frame) in rendered.iter().enumerate().skip(1) {
        let s = Instant::now();
        let steps = tracker.step(&mut field, frame)?;
        let ms = s.elapsed().as_secs_f64() * 1e3;
        let errors: Vec<String> = steps
            .iter()
            .enumerate()
            .map(|(o, step)| {
                let (p0, pt) = (poses(0)[o], poses(t)[o]);
                let err: f32 = kps[o]
                    .points
                    .iter()
                    .zip(&step.points)
                    .map(|(&x0, &x)| (pt.to_world(p0.to_local(x0)) - x).length())
                    .sum::<f32>()
                    / step.points.len() as f32;
                let best = step.loss.iter().copied().fold(f32::INFINITY, f32::min);
                format!("{:.2}{} (loss {:.4} → {best:.4})", err * 1e3, if step.lost { "L" } else { "" }, step.loss[0])
            })
            .collect();
        let tm = tracker.timings();
        let f = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        println!(
            "frame {t}: {ms:.1} ms (upload {:.1}, compute {:.1} = terms {:.1} + cache {:.1} + adam {:.1}; gpu upload {:.1}, readback {:.1}); mean keypoint error per object (mm): {}",
            f(tm.upload),
            f(tm.solve.compute),
            f(tm.solve.terms),
            f(tm.solve.cache),
            f(tm.solve.adam),
            f(tm.solve.upload),
            f(tm.solve.readback),
            errors.join(" ")
        );
    }
    Ok(())
}
