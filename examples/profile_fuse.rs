//! Runs a 10⁵-point CPU field query in a loop, for profilers (`perf record`). `D3F_PROFILE_K`
//! projects the 1024-channel descriptors to k channels first.
use d3fields::rng::Rng;
use d3fields::synthetic::{random_frame, SceneSpec, WORKSPACE_HI, WORKSPACE_LO};
use d3fields::{Field, FieldOutput, FieldParams, Outputs};
use glam::Vec3;

fn main() {
    let mut rng = Rng::new(7);
    let spec =
        SceneSpec { views: 4, width: 640, height: 360, features: Some((64, 36, 1024)), masks: false, color: false };
    let frame = random_frame(&mut rng, spec);
    let pts: Vec<Vec3> =
        (0..100_000).map(|_| rng.vec3(WORKSPACE_LO, Vec3::new(WORKSPACE_HI.x, WORKSPACE_HI.y, 0.04))).collect();
    let mut field = Field::new(&d3fields::Engine::cpu(), FieldParams::default()).expect("cpu field");
    let projection = std::env::var("D3F_PROFILE_K")
        .ok()
        .and_then(|k| k.parse().ok())
        .map(|k| d3fields::Projection::pca(&frame, k).expect("pca"));
    field.upload_projected(&frame, projection.as_ref()).expect("upload");
    let mut out = FieldOutput::default();
    let want = Outputs { features: true, ..Default::default() };
    let iterations = std::env::var("D3F_PROFILE_ITERS").ok().and_then(|n| n.parse().ok()).unwrap_or(10);
    for _ in 0..iterations {
        let t = std::time::Instant::now();
        field.query_into(&pts, want, &mut out).expect("query");
        println!("{:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    }
}
