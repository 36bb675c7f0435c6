//! A soak run (not a test): tracks the synthetic four-object tabletop for `D3F_FRAMES` frames
//! (default 1000; the objects slide back and forth over `D3F_CYCLE` rendered poses, default 20,
//! so the frames stay in memory once) and then makes `D3F_QUERIES` (default 10 000) upload +
//! query calls of 1000 points, printing resident memory (`/proc/self/statm`, Linux) after
//! setup, at the middle and at the end of each phase, and the peak, with the GPU backend's live
//! buffers, their bytes, bind groups and pipelines (wgpu's counters). `D3F_BACKEND` cpu or gpu,
//! `D3F_CHANNELS` (default 1024). `cargo run --release --example soak`.
use std::time::Instant;

use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use d3fields::synthetic::tabletop::{TablePose, Tabletop, TabletopSpec};
use d3fields::tracking::{TrackParams, Tracker};
use d3fields::{BackendChoice, Engine, Field, FieldParams, Outputs};
use glam::{Vec2, Vec3};

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Resident and peak memory in MiB (0 where /proc is not available).
fn memory() -> (f64, f64) {
    let page = 4096.0 / (1 << 20) as f64;
    let rss = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<f64>().ok())
        .map_or(0.0, |p| p * page);
    let peak = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:"))?.split_whitespace().nth(1)?.parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0);
    (rss, peak)
}

fn report(what: &str, start: Instant, engine: &Engine) {
    let (rss, peak) = memory();
    // Live GPU buffers and their bytes (wgpu's counters); none on the CPU backend.
    let objects = match engine.device_objects() {
        Ok(Some(o)) => format!(
            "; GPU: {} buffers ({:.1} MiB), {} bind groups, {} pipelines",
            o.buffers,
            o.buffer_bytes as f64 / (1 << 20) as f64,
            o.bind_groups,
            o.pipelines
        ),
        _ => String::new(),
    };
    println!(
        "{what:>28}: resident {rss:7.1} MiB (peak {peak:7.1}) at {:6.1} s{objects}",
        start.elapsed().as_secs_f64()
    );
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let channels = env("D3F_CHANNELS", 1024usize);
    let frames = env("D3F_FRAMES", 1000usize);
    let cycle = env("D3F_CYCLE", 20usize).max(2);
    let queries = env("D3F_QUERIES", 10_000usize);
    let backend: BackendChoice = std::env::var("D3F_BACKEND").unwrap_or_else(|_| "cpu".into()).parse()?;
    let start = Instant::now();
    let table = Tabletop::new(TabletopSpec::four_objects(channels));
    let base = TabletopSpec::four_poses();
    let poses = |k: usize| -> Vec<TablePose> {
        let mut p = base.clone();
        p[0].xy += Vec2::new(0.01, 0.0025) * k as f32;
        p[0].yaw += 0.05 * k as f32;
        p[2].xy += Vec2::new(-0.008, 0.0) * k as f32;
        p
    };
    let rendered: Vec<_> = (0..cycle).map(|k| table.render(&poses(k))).collect();
    // Back and forth: 0, 1, …, cycle−1, cycle−2, …, 1, 0, 1, …
    let pose_of = |t: usize| {
        let period = 2 * (cycle - 1);
        let k = t % period;
        if k < cycle {
            k
        } else {
            period - k
        }
    };
    let engine = Engine::new(backend)?;
    let mut field = Field::fuse(&engine, &rendered[0], FieldParams::default())?;
    let ids: Vec<usize> = (1..=table.spec().objects.len()).collect();
    let kp = KeypointParams { count: 100, ..Default::default() };
    let kps = initialize_instances(&field, &rendered[0], CandidateSource::Cloud, &ids, &kp)?;
    let mut tracker = Tracker::new(&rendered[0], kps, TrackParams::default())?;
    println!(
        "{}: {frames} frames of 4 × 100 keypoints × {channels} channels, then {queries} queries",
        engine.describe()
    );
    report("after setup", start, &engine);
    let mut lost = 0;
    for t in 1..frames {
        let steps = tracker.step(&mut field, &rendered[pose_of(t)])?;
        lost += steps.iter().filter(|s| s.lost).count();
        if t == frames / 2 {
            report(&format!("tracking, frame {t}"), start, &engine);
        }
    }
    report(&format!("tracking, frame {}", frames - 1), start, &engine);
    let points: Vec<Vec3> = (0..1000).map(|i| Vec3::new(-0.2 + 0.0004 * i as f32, 0.05, 0.02)).collect();
    let mut checksum = 0.0f64;
    for q in 0..queries {
        field.upload(&rendered[q % cycle])?;
        let out = field.query(&points, Outputs::ALL)?;
        checksum += out.dist.as_ref().map_or(0.0, |d| d[q % d.len()] as f64);
        if q == queries / 2 {
            report(&format!("upload + query, call {q}"), start, &engine);
        }
    }
    report(&format!("upload + query, call {queries}"), start, &engine);
    println!("objects lost over the run: {lost}; query checksum {checksum:.3}");
    Ok(())
}
