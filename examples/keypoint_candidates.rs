//! Times keypoint candidate search on the bundled scene's full workspace at 1 mm: dense versus
//! coarse to fine (`cargo run --release --example keypoint_candidates`).
use std::time::Instant;

use d3fields::association::{associate, query_labels, AssociationParams};
use d3fields::keypoints::{candidates, candidates_dense, KeypointParams};
use d3fields::scene::Scene;
use d3fields::{BackendChoice, Field, FieldParams};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let scene = Scene::open("data/tabletop")?;
    let frame = scene.frame(0)?;
    let ws = scene.config().workspace.ok_or("no workspace")?;
    let a =
        associate(&frame, &query_labels(&scene, &frame), &AssociationParams { workspace: ws, ..Default::default() })?;
    let frame = a.apply(&frame).unwrap();
    let mut field = Field::new(&d3fields::Engine::new(BackendChoice::Auto).expect("engine"), FieldParams::default())?;
    field.upload(&frame)?;
    let params = KeypointParams::default();
    let t = Instant::now();
    let (fast, fraction) = candidates(&field, &frame, ws.min, ws.max, &params)?;
    let coarse = t.elapsed();
    println!("coarse to fine: {:.2} s, {:.1} % of the fine cells evaluated", coarse.as_secs_f64(), fraction * 100.0);
    if std::env::args().any(|a| a == "--dense") {
        let t = Instant::now();
        let dense = candidates_dense(&field, ws.min, ws.max, &params)?;
        let d = t.elapsed();
        println!(
            "dense: {:.2} s; speed-up {:.1}x; equal: {}",
            d.as_secs_f64(),
            d.as_secs_f64() / coarse.as_secs_f64(),
            dense == fast
        );
    }
    println!("candidates per instance: {:?}", fast.iter().map(Vec::len).collect::<Vec<_>>());
    Ok(())
}
