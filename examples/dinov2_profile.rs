//! Profiling aid (not a test): ViT-S/14 with random weights on 4 views of 336 × 448, the
//! engine's host path, three runs with the per-part breakdown.
//!
//!     cargo run --release --example dinov2_profile [vits14|vitb14|vitl14] [VIEWS]

use d3fields::dinov2::{ChannelOrder, Dinov2};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map(String::as_str).unwrap_or("vits14");
    let views: usize = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(4);
    let model = Dinov2::random(Dinov2::released(name).expect("vits14, vitb14 or vitl14"), 1);
    // 320 × 240 images: a 448 × 336 model input.
    let img: Vec<u8> = (0..320 * 240 * 3).map(|i| ((i * 7919) % 255) as u8).collect();
    let imgs: Vec<&[u8]> = (0..views).map(|_| img.as_slice()).collect();
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let (_, parts) = model.features_batch(&imgs, 320, 240, ChannelOrder::Rgb).expect("a forward pass");
        println!("{name}, {views} views: {:?} ({parts:?})", t.elapsed());
    }
}
