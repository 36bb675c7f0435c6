//! Writes one tracking problem of the synthetic four-object tabletop as plain `.npy` arrays, for
//! the PyTorch-autograd baseline (`benches/torch/track_autograd.py`): per view the camera (K and
//! world → camera), depth and descriptor map of frame 1, and the keypoints, their reference
//! descriptors and instance spans initialised on frame 0 by the engine. `D3F_CHANNELS`
//! (default 1024), `D3F_KEYPOINTS` per object (default 100), output folder as the argument
//! (default `out/tracking_problem`).
use d3fields::io::npy;
use d3fields::keypoints::{initialize_instances, CandidateSource, KeypointParams};
use d3fields::synthetic::tabletop::{Tabletop, TabletopSpec};
use d3fields::{Engine, Field, FieldParams};
use glam::Vec2;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::path::PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "out/tracking_problem".into()));
    std::fs::create_dir_all(&dir)?;
    let (channels, per_object) = (env("D3F_CHANNELS", 1024), env("D3F_KEYPOINTS", 100));
    let table = Tabletop::new(TabletopSpec::four_objects(channels));
    let start = TabletopSpec::four_poses();
    let mut moved = start.clone();
    moved[0].xy += Vec2::new(0.02, 0.005);
    moved[0].yaw += 0.17;
    moved[2].xy += Vec2::new(-0.015, 0.0);
    let (frame0, frame1) = (table.render(&start), table.render(&moved));
    let field = Field::fuse(&Engine::cpu(), &frame0, FieldParams::default())?;
    let kp = KeypointParams { count: per_object, ..Default::default() };
    let kps = initialize_instances(&field, &frame0, CandidateSource::Cloud, &[1, 2, 3, 4], &kp)?;
    let (mut points, mut refs, mut spans) = (Vec::new(), Vec::new(), Vec::new());
    for k in &kps {
        spans.extend([points.len() as f32 / 3.0, (points.len() / 3 + k.points.len()) as f32]);
        points.extend(k.points.iter().flat_map(|p| p.to_array()));
        refs.extend_from_slice(&k.descriptors);
    }
    let n = points.len() / 3;
    npy::write(&dir.join("points.npy"), &[n, 3], &points)?;
    npy::write(&dir.join("references.npy"), &[n, channels], &refs)?;
    npy::write(&dir.join("spans.npy"), &[kps.len(), 2], &spans)?;
    for (i, v) in frame1.views().iter().enumerate() {
        let k = v.camera.intrinsics();
        npy::write(&dir.join(format!("K_{i}.npy")), &[4], &[k.fx, k.fy, k.cx, k.cy])?;
        let m = v.camera.world_to_camera().transpose().to_cols_array();
        npy::write(&dir.join(format!("world_to_camera_{i}.npy")), &[4, 4], &m)?;
        npy::write(
            &dir.join(format!("depth_{i}.npy")),
            &[v.depth.height as usize, v.depth.width as usize],
            &v.depth.data,
        )?;
        let f = v.features.as_ref().ok_or("no features")?;
        npy::write(&dir.join(format!("features_{i}.npy")), &[f.height as usize, f.width as usize, channels], &f.data)?;
    }
    println!(
        "wrote {} keypoints of {} instances, {} views × {channels} channels to {}",
        n,
        kps.len(),
        frame1.views().len(),
        dir.display()
    );
    Ok(())
}
