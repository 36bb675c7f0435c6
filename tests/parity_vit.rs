//! `shaders/vit.wgsl` against its CPU twin and against the authors' model: the GPU engine's
//! DINOv2 maps on the committed PyTorch fixtures, on fresh random models and images at sizes
//! spanning many workgroups (tokens over several query blocks and key blocks, products with
//! edge tiles, heads of 64 and narrower, registers, batches split over passes), and a frame
//! whose maps the device computes fused as the same maps uploaded from the host.

mod common;

use std::path::{Path, PathBuf};

use common::{assert_close, engines, gpu_backend, random_frame, random_points, seed, Rng, SceneSpec};
use d3fields::dinov2::{ChannelOrder, Config, Dinov2, Dinov2Error};
use d3fields::gpu::GpuOptions;
use d3fields::io::npy::NpyArray;
use d3fields::{Engine, Field, FieldError, FieldParams, Layers, Outputs, Projection, Upload, VitPrecision};

/// GPU tokens against the CPU twin's, after a few blocks and the final LayerNorm (outputs
/// O(1)): the device sums its products in another order (64 × 64 tiles of 16-deep slices
/// against the packed SGEMM's), computes the softmax online (rescaled per block of 32 keys) and
/// its `exp` within a few ulps (Vulkan's bound for `exp` is 3 + 2|x| ulp). Measured on lavapipe:
/// at most 3e-6; 30× that without hiding a wrong term (a missing layer scale, a register token
/// in the wrong place or one key block dropped move outputs by O(0.1)).
const GPU_TOLERANCE: f32 = 1e-4;
/// The same against PyTorch on the committed fixtures (the CPU path's own bound there).
const TORCH_TOLERANCE: f32 = 1e-4;
/// Fused descriptors of device-computed maps against the host-computed ones: the maps differ
/// by at most `GPU_TOLERANCE`, and fusion is a convex combination of bilinear taps of them.
const FUSED_TOLERANCE: f32 = 2e-4;
/// ... with both stored as float16 maps: a map value the two paths compute one float32 rounding
/// apart can round to neighbouring float16 values (a step of 2⁻¹¹ relative, 2·10⁻³ at these
/// maps' largest values, about 4), and the fusion blends such steps (measured: 8.0e-4 on
/// lavapipe).
const FUSED_F16_TOLERANCE: f32 = 4e-3;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/dinov2").join(name)
}

/// The GPU engines (on every adapter found; none when there is none and the GPU is optional).
fn gpu_engines() -> Vec<(String, Engine)> {
    engines().into_iter().filter(|(_, e)| e.is_gpu()).collect()
}

fn worst(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max)
}

fn random_image(rng: &mut Rng, w: usize, h: usize) -> Vec<u8> {
    (0..w * h * 3).map(|_| rng.below(256) as u8).collect()
}

#[test]
fn device_maps_equal_the_authors_model() {
    let cases = [
        ("plain_d12_w48", "random", ChannelOrder::Bgr, "bgr"),
        ("reg_d2_w96", "random", ChannelOrder::Rgb, "rgb"),
        ("reg_d2_w96", "scene", ChannelOrder::Bgr, "bgr"),
    ];
    let engines = gpu_engines();
    for (name, engine) in &engines {
        for (model, image, order, o) in cases {
            let m = Dinov2::load(data(&format!("{model}.safetensors"))).unwrap();
            let (img, w, h) = if image == "scene" {
                let img = image::open(common::bundled_scene().join("camera_0/color/0.png")).unwrap().to_rgb8();
                let (w, h) = img.dimensions();
                (img.into_raw(), w as usize, h as usize)
            } else {
                let a = NpyArray::read(&data("image_random.npy")).unwrap();
                (a.to_f32().into_iter().map(|v| v as u8).collect(), a.shape[1], a.shape[0])
            };
            let on = m.prepare(engine).unwrap();
            let (maps, _) = on.features_batch(&[&img], w, h, order).unwrap();
            let want = NpyArray::read(&data(&format!("out_{model}_{image}_{o}.npy"))).unwrap().to_f32();
            let d = worst(&maps[0].data, &want);
            eprintln!("{name}: {model} {image} {o}: max |Δ| {d:.2e} against PyTorch");
            assert!(d <= TORCH_TOLERANCE, "{name}: {model} {image} {o}: max |Δ| {d}");
        }
    }
}

/// A random model of a width, heads, depth and registers (hidden 4× the width).
fn model(rng: &mut Rng, width: usize, heads: usize, depth: usize, registers: usize) -> Dinov2 {
    model_with_hidden(rng, width, heads, depth, registers, 4 * width)
}

/// [`model`] with another hidden width.
fn model_with_hidden(
    rng: &mut Rng,
    width: usize,
    heads: usize,
    depth: usize,
    registers: usize,
    hidden: usize,
) -> Dinov2 {
    let config = Config {
        width,
        depth,
        heads,
        hidden,
        registers,
        grid: 5,
        interpolate_offset: if registers > 0 { 0.0 } else { 0.1 },
        interpolate_antialias: registers > 0,
    };
    Dinov2::random(config, rng.below(1 << 30) as u64)
}

#[test]
fn gpu_tokens_match_the_cpu_twin_on_random_models() {
    let mut rng = Rng::new(seed("vit parity"));
    let (Some(mut gpu), Some(plain)) = (gpu_backend(), gpu_backend()) else { return };
    // A binding cap of 1 MB: the batches of five views below run in passes of two views, two,
    // then one (an activation of one 170 × 90 view is 154 tokens × 588 floats = 362 KB).
    gpu.set_options(GpuOptions { binding_limit: Some(1 << 20), ..GpuOptions::default() });
    let (capped, plain) = (Engine::from_gpu(gpu), Engine::from_gpu(plain));
    // (width, heads, depth, registers, image width, height, views): heads of 64 and of 24, 32;
    // 61 and 65 tokens (one query block and one over), 154 and 232 (several query and key
    // blocks), 773 (13 query blocks, the keys over 4 dispatches); widths 48 and 96 leave edge
    // tiles in every product; 128 fills them.
    // The last has an odd hidden width: the MLP's first product ends in half a column pair.
    for (width, heads, depth, registers, w, h, views, hidden) in [
        (128, 2, 2, 0, 100, 60, 3, 512),
        (96, 4, 2, 4, 100, 60, 2, 384),
        (48, 2, 3, 0, 170, 90, 5, 192),
        (96, 3, 1, 4, 290, 80, 5, 384),
        (64, 2, 1, 4, 320, 240, 1, 256),
        (48, 2, 2, 0, 100, 60, 2, 101),
    ] {
        let m = model_with_hidden(&mut rng, width, heads, depth, registers, hidden);
        let images: Vec<Vec<u8>> = (0..views).map(|_| random_image(&mut rng, w, h)).collect();
        let refs: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
        let order = if rng.below(2) == 0 { ChannelOrder::Rgb } else { ChannelOrder::Bgr };
        let (cpu, _) = m.features_batch(&refs, w, h, order).unwrap();
        let on = m.prepare(if views > 1 { &capped } else { &plain }).unwrap();
        let (got, _) = on.features_batch(&refs, w, h, order).unwrap();
        assert_eq!(got.len(), views);
        for (v, (g, c)) in got.iter().zip(&cpu).enumerate() {
            assert_eq!((g.width, g.height, g.channels), (c.width, c.height, c.channels));
            let what = format!("width {width}, {heads} heads, {registers} registers, {w} × {h}, view {v}");
            let d = worst(&g.data, &c.data);
            eprintln!("{what}: max |Δ| {d:.2e}");
            assert!(d <= GPU_TOLERANCE, "{what}: max |Δ| {d}");
        }
    }
}

/// Float16 matrices on the GPU against the CPU twin holding the same rounded values: the same
/// sums in another order, as above.
const F16_TWIN_TOLERANCE: f32 = 1e-4;
/// ... and against the float32 model: what rounding the matrices to float16 (relative 2⁻¹¹)
/// costs after a few blocks and the final norm (measured: at most 1.1e-3 on these random models).
const F16_TOLERANCE: f32 = 1e-2;

/// Float16 activations too (`VitPrecision::F16`) against the twin rounding the same
/// activations: where the GPU's float32 sum and the twin's (another order) fall either side of
/// a float16 rounding boundary, the stored values are a float16 step apart (relative 2⁻¹¹), and
/// such steps flow on through the blocks (measured: at most 1.2e-3 on these random models, whose
/// maps reach about 4: a float16 step there is 2e-3).
const F16_ACT_TWIN_TOLERANCE: f32 = 5e-3;
/// ... and against the float32 model (measured: at most 1.7e-3, the twin's own 1.7e-3).
const F16_ACT_TOLERANCE: f32 = 1e-2;

#[test]
fn float16_weights_give_the_twins_maps_and_nearly_the_float32_ones() {
    let mut rng = Rng::new(seed("vit f16"));
    let Some(gpu) = gpu_backend() else { return };
    let engine = Engine::from_gpu(gpu);
    // The second model's 232 tokens span several query and key blocks, and its width 96 leaves
    // edge tiles in every product.
    for (width, heads, depth, registers, w, h) in [(64, 2, 2, 4, 170, 90), (96, 4, 3, 0, 290, 80)] {
        let m = model(&mut rng, width, heads, depth, registers);
        let images: Vec<Vec<u8>> = (0..2).map(|_| random_image(&mut rng, w, h)).collect();
        let refs: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
        let run =
            |engine: &Engine, p| m.prepare_with(engine, p).unwrap().features_batch(&refs, w, h, ChannelOrder::Rgb);
        let (cpu32, _) = run(&Engine::cpu(), VitPrecision::F32).unwrap();
        for (precision, twin_tolerance, tolerance) in [
            (VitPrecision::F16Weights, F16_TWIN_TOLERANCE, F16_TOLERANCE),
            (VitPrecision::F16, F16_ACT_TWIN_TOLERANCE, F16_ACT_TOLERANCE),
        ] {
            let (gpu16, _) = run(&engine, precision).unwrap();
            let (cpu16, _) = run(&Engine::cpu(), precision).unwrap();
            for v in 0..2 {
                let what = format!("{precision:?}, width {width}, view {v}");
                let (twin, full) = (worst(&gpu16[v].data, &cpu16[v].data), worst(&gpu16[v].data, &cpu32[v].data));
                let own = worst(&cpu16[v].data, &cpu32[v].data);
                eprintln!("{what}: max |Δ| {twin:.2e} against the twin, {full:.2e} (twin {own:.2e}) against float32");
                assert!(twin <= twin_tolerance, "{what}: {twin} against the twin");
                assert!(full <= tolerance && full > 0.0, "{what}: {full} against float32");
            }
        }
    }
    // Float16 activations fit a view into a binding its float32 ones do not: width 256 (hidden
    // 1024), 351 tokens, its widest activation the hidden layer (351 × 1024 × 4 B = 1.44 MB, in
    // float16 0.72 MB, below the 351 × 588 × 4 B = 0.83 MB of its float32 patches). Under a
    // 1.2 MB cap (its largest float32 weight is 1.05 MB) float32 is a typed error and float16
    // runs a view a pass, giving what it gives uncapped.
    let m = model(&mut rng, 256, 4, 1, 0);
    let (w, h) = (250, 140);
    let images: Vec<Vec<u8>> = (0..2).map(|_| random_image(&mut rng, w, h)).collect();
    let refs: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
    let Some(mut capped) = gpu_backend() else { return };
    capped.set_options(GpuOptions { binding_limit: Some(1200 << 10), ..GpuOptions::default() });
    let capped = Engine::from_gpu(capped);
    let run = |engine: &Engine, p| m.prepare_with(engine, p).unwrap().features_batch(&refs, w, h, ChannelOrder::Rgb);
    let err = run(&capped, VitPrecision::F32).unwrap_err();
    assert!(err.to_string().contains("activation of one view"), "{err}");
    let (split, _) = run(&capped, VitPrecision::F16).unwrap();
    let (whole, _) = run(&engine, VitPrecision::F16).unwrap();
    assert!(split.iter().zip(&whole).all(|(a, b)| a.data == b.data), "a view a pass gives the batch's maps");
    // Float16 pairs need even widths on the GPU: an odd hidden width is a typed error there
    // (float32 runs it, `gpu_tokens_match_the_cpu_twin_on_random_models`).
    let odd = model_with_hidden(&mut rng, 48, 2, 1, 0, 101);
    for precision in [VitPrecision::F16Weights, VitPrecision::F16] {
        let err = odd.prepare_with(&engine, precision).unwrap_err();
        assert!(err.to_string().contains("hidden width 101: both must be even"), "{precision:?}: {err}");
    }
}

#[test]
fn a_frame_whose_maps_the_device_computes_fuses_as_host_maps_do() {
    let mut rng = Rng::new(seed("vit frame"));
    let m = model(&mut rng, 64, 2, 2, 4);
    let spec = SceneSpec { views: 3, width: 120, height: 80, features: None, masks: true, color: true };
    let frame = random_frame(&mut rng, spec);
    let points = random_points(&mut rng, &frame, 3000);
    let host = m.frame_features(&frame, ChannelOrder::Rgb).unwrap();
    let projection = Projection::new(5, 64, (0..5 * 64).map(|_| rng.range(-0.3, 0.3)).collect()).unwrap();
    for (name, engine) in engines() {
        let on = m.prepare(&engine).unwrap();
        // Float32 maps, and float16 ones where the field stores maps so (`store_f16`): the
        // device's maps then are float16 too, rounded as the final norm writes them.
        for (p, store_f16) in [(None, false), (Some(&projection), false), (None, true), (Some(&projection), true)] {
            let params = FieldParams { store_f16, ..FieldParams::default() };
            let mut want = Field::new(&engine, params).unwrap();
            want.upload_projected(&host, p).unwrap();
            let mut got = Field::new(&engine, params).unwrap();
            on.upload(&mut got, &frame, ChannelOrder::Rgb, p).unwrap();
            let what = format!("{name}, projection {}, store_f16 {store_f16}", p.is_some());
            assert_eq!(got.info(), want.info(), "{what}");
            assert_eq!(got.storage().unwrap(), want.storage().unwrap(), "{what}: the maps take what host maps take");
            let (a, b) = (got.query(&points, Outputs::ALL).unwrap(), want.query(&points, Outputs::ALL).unwrap());
            assert_eq!(a.valid, b.valid, "{what}");
            assert_eq!(a.dist, b.dist, "{what}: the distance does not depend on the maps");
            let c = a.feature_channels;
            assert!(c == p.map_or(64, |p| p.out_channels()), "{what}: {c} channels");
            let (fa, fb) = (a.features.as_ref().unwrap(), b.features.as_ref().unwrap());
            let tolerance = if store_f16 && p.is_none() { FUSED_F16_TOLERANCE } else { FUSED_TOLERANCE };
            assert_close(&what, fa, fb, c, &[], tolerance, 0.0);
            assert_eq!(a.instance, b.instance, "{what}");
        }
        // A field with the model as its descriptor source computes the maps at every upload,
        // whichever layers the uploader asks for (tracking's step asks for the maps alone).
        let mut sourced = Field::new(&engine, FieldParams::default()).unwrap();
        sourced.set_descriptor_source(Some(on.source(ChannelOrder::Rgb))).unwrap();
        sourced.upload_with(&frame, &Upload { projection: None, layers: Layers::FEATURES }).unwrap();
        let mut want = Field::new(&engine, FieldParams::default()).unwrap();
        want.upload_with(&host, &Upload { projection: None, layers: Layers::FEATURES }).unwrap();
        assert_eq!(sourced.info(), want.info(), "{name}");
        let want_features = Outputs::FEATURES;
        let (a, b) = (sourced.query(&points, want_features).unwrap(), want.query(&points, want_features).unwrap());
        let what = format!("{name}, descriptor source");
        assert_close(&what, a.features.as_ref().unwrap(), b.features.as_ref().unwrap(), 64, &[], FUSED_TOLERANCE, 0.0);
        // A source prepared on another engine is refused.
        let other = m.prepare(&Engine::cpu()).unwrap();
        assert!(sourced.set_descriptor_source(Some(other.source(ChannelOrder::Rgb))).is_err(), "{name}");
    }
}

#[test]
fn bad_batches_and_models_are_typed_errors() {
    let mut rng = Rng::new(seed("vit errors"));
    let m = model(&mut rng, 64, 2, 1, 0);
    let spec = SceneSpec { views: 2, width: 60, height: 40, features: None, masks: false, color: true };
    let frame = random_frame(&mut rng, spec);
    let cpu = Engine::cpu();
    let on = m.prepare(&cpu).unwrap();
    // A field of the model's engine (a clone of it) takes the frame; one of any other engine,
    // the CPU's included, refuses it.
    let mut field = Field::new(&cpu.clone(), FieldParams::default()).unwrap();
    on.upload(&mut field, &frame, ChannelOrder::Rgb, None).unwrap();
    for (name, engine) in engines() {
        let mut field = Field::new(&engine, FieldParams::default()).unwrap();
        let e = on.upload(&mut field, &frame, ChannelOrder::Rgb, None);
        assert!(matches!(e, Err(Dinov2Error::Engine(FieldError::BadVit(_)))), "{name}: {e:?}");
    }
    // A projection of the wrong width.
    let mut field = Field::new(&cpu, FieldParams::default()).unwrap();
    let p = Projection::new(3, 32, vec![0.1; 96]).unwrap();
    let e = on.upload(&mut field, &frame, ChannelOrder::Rgb, Some(&p)).unwrap_err();
    assert!(matches!(e, Dinov2Error::Engine(FieldError::BadProjection(_))), "{e}");
    // A view without colour.
    let spec = SceneSpec { views: 2, width: 60, height: 40, features: None, masks: false, color: false };
    let e = on.upload(&mut field, &random_frame(&mut rng, spec), ChannelOrder::Rgb, None).unwrap_err();
    assert!(matches!(e, Dinov2Error::Image(_)), "{e}");
    // Heads wider than the attention kernel holds are refused on a GPU, run on the CPU.
    let wide = model(&mut rng, 128, 1, 1, 0);
    for (name, engine) in engines() {
        let r = wide.prepare(&engine);
        if engine.is_gpu() {
            let e = r.unwrap_err().to_string();
            assert!(e.contains("heads of width 128"), "{name}: {e}");
        } else {
            r.unwrap();
        }
    }
}

/// Preparing a model again on the same GPU engine (or a clone) at the same precision while an
/// earlier preparation lives shares its weights (`Dinov2::prepare_with`): no new buffers.
/// Another precision uploads its own.
#[test]
fn a_live_preparation_is_shared_not_uploaded_again() {
    let mut rng = Rng::new(seed("vit shared preparation"));
    let Some(gpu) = gpu_backend() else { return };
    let engine = Engine::from_gpu(gpu);
    let m = model(&mut rng, 64, 2, 2, 0);
    let bytes = |e: &Engine| e.device_objects().unwrap().unwrap().buffer_bytes;
    let before = bytes(&engine);
    let first = m.prepare(&engine).unwrap();
    let one = bytes(&engine);
    assert!(one > before, "the first preparation uploads the weights");
    let again = m.prepare(&engine.clone()).unwrap();
    assert_eq!(bytes(&engine), one, "a second preparation while the first lives shares it");
    let half = m.prepare_with(&engine, VitPrecision::F16Weights).unwrap();
    assert!(bytes(&engine) > one, "another precision uploads its own");
    // Both preparations run the one model.
    let img = random_image(&mut rng, 100, 60);
    let (a, _) = first.features_batch(&[&img], 100, 60, ChannelOrder::Rgb).unwrap();
    let (b, _) = again.features_batch(&[&img], 100, 60, ChannelOrder::Rgb).unwrap();
    assert_eq!(a[0].data, b[0].data);
    drop(half);
}
