//! Profiling aid (not a test): ViT-S/14 with random weights on 4 views of 336 × 448, the
//! engine's host path, three runs with the per-part breakdown.
//!
//!     cargo run --release --example dinov2_profile [vits14|vitb14|vitl14] [VIEWS]

use d3fields::dinov2::Dinov2;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map(String::as_str).unwrap_or("vits14");
    let views: usize = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(4);
    let model = Dinov2::random(Dinov2::released(name).expect("vits14, vitb14 or vitl14"), 1);
    let x: Vec<f32> = (0..3 * 336 * 448).map(|i| ((i * 7919) % 255) as f32 / 128.0 - 1.0).collect();
    let xs: Vec<&[f32]> = (0..views).map(|_| x.as_slice()).collect();
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let (_, parts) = model.batch_tokens_timed(&xs, 448, 336);
        println!("{name}, {views} views: {:?} ({parts:?})", t.elapsed());
    }
}
