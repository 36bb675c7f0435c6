//! DINOv2 against the authors' code: small random models built with their
//! `DinoVisionTransformer` (tests/data/dinov2, made by scripts/make_dinov2_test_data.py) at
//! full depth (12 blocks) and with registers, on the bundled scene's colour image (640 × 360 →
//! a 896 × 504 input, a 64 × 36 map) and a random 320 × 240 one, both channel orders; PIL's
//! resize bit for bit; both weight layouts; typed errors for missing and mismatched files.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use d3fields::dinov2::{ChannelOrder, Dinov2, Dinov2Error};
use d3fields::io::npy::NpyArray;
use d3fields::io::safetensors;

/// The engine's float32 forward pass against PyTorch's, after up to 12 blocks and a LayerNorm
/// (outputs O(1)): the products are summed in other orders (packed SGEMM against PyTorch's
/// BLAS, a row-blocked softmax against its fused attention). Measured: at most 4.1e-6, so 25×
/// that leaves room for other CPUs' vector widths without hiding a wrong term (a missing layer
/// scale or a misplaced register token moves outputs by O(0.1)).
const TOKEN_TOLERANCE: f32 = 1e-4;
/// ... and the mean absolute difference (measured ≤ 4e-7).
const MEAN_TOLERANCE: f32 = 1e-5;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/dinov2").join(name)
}

fn u8_image(a: &NpyArray) -> Vec<u8> {
    a.to_f32().into_iter().map(|v| v as u8).collect()
}

/// (pixels, width, height) of the two test images.
fn image(name: &str) -> (Vec<u8>, usize, usize) {
    if name == "scene" {
        let path = common::bundled_scene().join("camera_0/color/0.png");
        let img = image::open(path).unwrap().to_rgb8();
        let (w, h) = img.dimensions();
        (img.into_raw(), w as usize, h as usize)
    } else {
        let a = NpyArray::read(&data("image_random.npy")).unwrap();
        (u8_image(&a), a.shape[1], a.shape[0])
    }
}

#[test]
fn the_resize_is_pils_bit_for_bit() {
    for name in ["scene", "random"] {
        let (img, w, h) = image(name);
        let want = NpyArray::read(&data(&format!("resized_{name}.npy"))).unwrap();
        let ((iw, ih), _) = Dinov2::input_size(w, h);
        assert_eq!(want.shape, vec![ih, iw, 3], "{name}");
        let got = d3fields::dinov2::resample::resize_rgb8(&img, w, h, iw, ih);
        let want = u8_image(&want);
        let wrong = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(wrong, 0, "{name}: {wrong} of {} bytes differ from PIL's", want.len());
    }
}

fn compare(what: &str, got: &[f32], want: &NpyArray) {
    let want = want.to_f32();
    assert_eq!(got.len(), want.len(), "{what}: sizes");
    let (mut worst, mut sum) = (0f32, 0f64);
    for (a, b) in got.iter().zip(&want) {
        let d = (a - b).abs();
        worst = worst.max(d);
        sum += d as f64;
    }
    let mean = (sum / want.len() as f64) as f32;
    eprintln!("{what}: max |Δ| {worst:.2e}, mean {mean:.2e}");
    assert!(worst <= TOKEN_TOLERANCE && mean <= MEAN_TOLERANCE, "{what}: max |Δ| {worst}, mean {mean}");
}

#[test]
fn maps_equal_the_authors_model() {
    for (model, cases) in [
        ("plain_d12_w48", [("scene", ChannelOrder::Rgb), ("random", ChannelOrder::Bgr)]),
        ("reg_d2_w96", [("scene", ChannelOrder::Bgr), ("random", ChannelOrder::Rgb)]),
    ] {
        let m = Dinov2::load(data(&format!("{model}.safetensors"))).unwrap();
        for (name, order) in cases {
            let (img, w, h) = image(name);
            let map = m.features(&img, w, h, order).unwrap();
            let o = if order == ChannelOrder::Rgb { "rgb" } else { "bgr" };
            let want = NpyArray::read(&data(&format!("out_{model}_{name}_{o}.npy"))).unwrap();
            assert_eq!(
                vec![map.height as usize, map.width as usize, map.channels],
                want.shape,
                "{model} {name}: the map is (H/10, W/10, C)"
            );
            compare(&format!("{model} {name} {o}"), &map.data, &want);
        }
    }
}

/// The authors' names → Hugging Face's (written here, apart from the library's reader).
fn to_hf(authors: &BTreeMap<String, safetensors::Tensor>, depth: usize) -> BTreeMap<String, safetensors::Tensor> {
    let mut out = BTreeMap::new();
    let mut put = |name: &str, t: safetensors::Tensor| {
        out.insert(name.to_string(), t);
    };
    for (a, h) in [
        ("cls_token", "embeddings.cls_token"),
        ("mask_token", "embeddings.mask_token"),
        ("pos_embed", "embeddings.position_embeddings"),
        ("register_tokens", "embeddings.register_tokens"),
        ("patch_embed.proj.weight", "embeddings.patch_embeddings.projection.weight"),
        ("patch_embed.proj.bias", "embeddings.patch_embeddings.projection.bias"),
        ("norm.weight", "layernorm.weight"),
        ("norm.bias", "layernorm.bias"),
    ] {
        put(h, authors[a].clone());
    }
    for i in 0..depth {
        let (a, h) = (format!("blocks.{i}."), format!("encoder.layer.{i}."));
        for (x, y) in [
            ("norm1", "norm1"),
            ("norm2", "norm2"),
            ("attn.proj", "attention.output.dense"),
            ("mlp.fc1", "mlp.fc1"),
            ("mlp.fc2", "mlp.fc2"),
        ] {
            for p in ["weight", "bias"] {
                put(&format!("{h}{y}.{p}"), authors[&format!("{a}{x}.{p}")].clone());
            }
        }
        put(&format!("{h}layer_scale1.lambda1"), authors[&format!("{a}ls1.gamma")].clone());
        put(&format!("{h}layer_scale2.lambda1"), authors[&format!("{a}ls2.gamma")].clone());
        for p in ["weight", "bias"] {
            let t = &authors[&format!("{a}attn.qkv.{p}")];
            let part = t.values.len() / 3;
            for (j, n) in ["query", "key", "value"].iter().enumerate() {
                let mut shape = t.shape.clone();
                shape[0] /= 3;
                put(
                    &format!("{h}attention.attention.{n}.{p}"),
                    safetensors::Tensor { shape, values: t.values[j * part..(j + 1) * part].to_vec() },
                );
            }
        }
    }
    out
}

#[test]
fn the_hugging_face_layout_gives_the_same_maps() {
    let dir = common::TempDir::new("dinov2-hf");
    let bytes = std::fs::read(data("reg_d2_w96.safetensors")).unwrap();
    let authors = safetensors::read(&bytes, "reg").unwrap();
    let hf = to_hf(&authors, 2);
    // Every name and shape the script recorded from the Hugging Face layout.
    let names: BTreeMap<String, Vec<usize>> =
        serde_json::from_str(&std::fs::read_to_string(data("reg_d2_w96.hf_names.json")).unwrap()).unwrap();
    let mine: BTreeMap<String, Vec<usize>> = hf.iter().map(|(k, t)| (k.clone(), t.shape.clone())).collect();
    assert_eq!(mine, names);
    let path = dir.path().join("model.safetensors");
    std::fs::write(&path, safetensors::write(&hf)).unwrap();
    std::fs::copy(data("reg_d2_w96.hf.json"), dir.path().join("config.json")).unwrap();
    let a = Dinov2::load(data("reg_d2_w96.safetensors")).unwrap();
    let b = Dinov2::load(&path).unwrap();
    assert_eq!(a.config(), b.config());
    let (img, w, h) = image("random");
    let (ma, mb) =
        (a.features(&img, w, h, ChannelOrder::Rgb).unwrap(), b.features(&img, w, h, ChannelOrder::Rgb).unwrap());
    assert_eq!(ma.data, mb.data, "the same weights under other names give the same map");
    // Without config.json the head count falls back to the released widths, which 96 is not.
    std::fs::remove_file(dir.path().join("config.json")).unwrap();
    let e = Dinov2::load(&path).unwrap_err();
    assert!(e.to_string().contains("head count"), "{e}");
}

#[test]
fn missing_and_mismatched_files_are_named() {
    let e = Dinov2::load("no/such/dinov2_vitl14.safetensors").unwrap_err();
    assert!(matches!(e, Dinov2Error::File { .. }), "{e}");
    assert!(e.to_string().contains("no/such/dinov2_vitl14.safetensors"), "{e}");
    assert!(e.to_string().contains("convert-dinov2"), "{e}");

    let dir = common::TempDir::new("dinov2-bad");
    let bytes = std::fs::read(data("plain_d12_w48.safetensors")).unwrap();
    let (tensors, meta) = safetensors::read_with_metadata(&bytes, "plain").unwrap();
    let write = |name: &str, t: &BTreeMap<String, safetensors::Tensor>| {
        let p = dir.path().join(name);
        std::fs::write(&p, safetensors::write_with_metadata(t, &meta)).unwrap();
        p
    };
    let mut missing = tensors.clone();
    missing.remove("blocks.7.mlp.fc2.weight");
    let e = Dinov2::load(write("missing.safetensors", &missing)).unwrap_err();
    assert!(matches!(&e, Dinov2Error::MissingTensor { tensor, .. } if tensor == "blocks.7.mlp.fc2.weight"), "{e}");
    let mut wrong = tensors.clone();
    let t = wrong.get_mut("blocks.3.attn.proj.weight").unwrap();
    t.shape = vec![24, 96];
    let e = Dinov2::load(write("wrong.safetensors", &wrong)).unwrap_err();
    assert!(e.to_string().contains("'blocks.3.attn.proj.weight' is [24, 96], expected [48, 48]"), "{e}");
    std::fs::write(dir.path().join("junk.safetensors"), b"not a model").unwrap();
    let e = Dinov2::load(dir.path().join("junk.safetensors")).unwrap_err();
    assert!(matches!(e, Dinov2Error::File { .. }), "{e}");
    let e = Dinov2::load(data("plain_d12_w48.safetensors")).unwrap().features(&[0; 10], 9, 9, ChannelOrder::Rgb);
    assert!(matches!(e, Err(Dinov2Error::Image(_))));
}
