//! Cold against warm output memory: a one-shot query (`Field::query`, fresh output vectors each
//! call, as the CLI and a plain Python `field.query` do) against `Field::query_into` reusing
//! its buffers, 10⁵ points × 4 views × 1024 channels on the CPU backend (`D3F_BACKEND=gpu` for
//! the GPU). Prints the median of `D3F_ITERS` (default 7) calls of each.
use d3fields::rng::Rng;
use d3fields::synthetic::{random_frame, SceneSpec, WORKSPACE_HI, WORKSPACE_LO};
use d3fields::{BackendChoice, Engine, Field, FieldOutput, FieldParams, Outputs};
use glam::Vec3;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut rng = Rng::new(7);
    let spec =
        SceneSpec { views: 4, width: 640, height: 360, features: Some((64, 36, 1024)), masks: false, color: false };
    let frame = random_frame(&mut rng, spec);
    let pts: Vec<Vec3> =
        (0..100_000).map(|_| rng.vec3(WORKSPACE_LO, Vec3::new(WORKSPACE_HI.x, WORKSPACE_HI.y, 0.04))).collect();
    let backend: BackendChoice = std::env::var("D3F_BACKEND").unwrap_or_else(|_| "cpu".into()).parse()?;
    let field = Field::fuse(&Engine::new(backend)?, &frame, FieldParams::default())?;
    let iters = std::env::var("D3F_ITERS").ok().and_then(|n| n.parse().ok()).unwrap_or(7);
    let want = Outputs::FEATURES;
    let ms = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3;
    let mut out = FieldOutput::default();
    field.query_into(&pts, want, &mut out)?;
    let (mut cold, mut warm) = (Vec::new(), Vec::new());
    for _ in 0..iters {
        let t = std::time::Instant::now();
        let fresh = field.query(&pts, want)?;
        cold.push(ms(t));
        drop(fresh);
        let t = std::time::Instant::now();
        field.query_into(&pts, want, &mut out)?;
        warm.push(ms(t));
    }
    println!("{}: cold (fresh outputs) {:.1} ms, warm (reused) {:.1} ms", field.describe(), median(cold), median(warm));
    Ok(())
}
