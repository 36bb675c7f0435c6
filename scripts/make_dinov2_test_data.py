#!/usr/bin/env python3
"""Makes tests/data/dinov2: small random DINOv2 models built by the authors' own code and their
outputs, the reference the engine's DINOv2 is held to (tests/dinov2.rs). Not run by CI (it needs
PyTorch and the authors' repository); its outputs are committed.

    git -C MIRROR archive HEAD dinov2 | tar -x -C SRC      # the authors' package (facebookresearch/dinov2)
    python scripts/make_dinov2_test_data.py --dinov2-src SRC [--out tests/data/dinov2]

Needs torch, numpy and Pillow. The models are the authors' `DinoVisionTransformer` with
`pretrained=False` weights (their own initialisation, then every parameter perturbed so no
layer is the identity), in the hub's two configurations: plain (interpolation offset 0.1, no
antialias) and with 4 registers (offset 0, antialias), at widths that keep the files small:
- plain_d12_w48: the full ViT-S/B depth (12 blocks), width 48, 2 heads;
- reg_d2_w96: 2 blocks of width 96, 2 heads, 4 register tokens; with the Hugging Face
  `Dinov2WithRegistersModel` names and shapes of its tensors (split query/key/value,
  `layer_scale1.lambda1`) and its config.json, from which the tests build that layout.

Inputs: the bundled scene's camera 0 colour image (640 × 360 → model input 896 × 504) and a
random 320 × 240 image (→ 448 × 336). Preprocessing is the public implementation's: PIL's
bilinear resize to (W // 10 * 14, H // 10 * 14) (what torchvision's Resize does to a PIL image;
kept as resized_*.npy), then /255 and ImageNet mean/std. Outputs are `x_norm_patchtokens` as
(h, w, C) float32.
"""

import argparse
import json
import os
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def write_safetensors(path, tensors, metadata):
    """The package's writer (python/d3fields/tools/convert.py), loaded by path so this script
    runs without the package installed."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("convert", ROOT / "python" / "d3fields" / "tools" / "convert.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.write_safetensors(path, tensors, metadata)


def hf_names(sd, depth):
    """The authors' state dict under the Hugging Face Dinov2(WithRegisters)Model names."""
    out = {
        "embeddings.cls_token": sd["cls_token"],
        "embeddings.mask_token": sd["mask_token"],
        "embeddings.position_embeddings": sd["pos_embed"],
        "embeddings.patch_embeddings.projection.weight": sd["patch_embed.proj.weight"],
        "embeddings.patch_embeddings.projection.bias": sd["patch_embed.proj.bias"],
        "layernorm.weight": sd["norm.weight"],
        "layernorm.bias": sd["norm.bias"],
    }
    if "register_tokens" in sd:
        out["embeddings.register_tokens"] = sd["register_tokens"]
    for i in range(depth):
        a, h = f"blocks.{i}.", f"encoder.layer.{i}."
        q, k, v = np.split(sd[a + "attn.qkv.weight"], 3, axis=0)
        qb, kb, vb = np.split(sd[a + "attn.qkv.bias"], 3, axis=0)
        out.update({
            h + "norm1.weight": sd[a + "norm1.weight"], h + "norm1.bias": sd[a + "norm1.bias"],
            h + "attention.attention.query.weight": q, h + "attention.attention.query.bias": qb,
            h + "attention.attention.key.weight": k, h + "attention.attention.key.bias": kb,
            h + "attention.attention.value.weight": v, h + "attention.attention.value.bias": vb,
            h + "attention.output.dense.weight": sd[a + "attn.proj.weight"],
            h + "attention.output.dense.bias": sd[a + "attn.proj.bias"],
            h + "layer_scale1.lambda1": sd[a + "ls1.gamma"],
            h + "norm2.weight": sd[a + "norm2.weight"], h + "norm2.bias": sd[a + "norm2.bias"],
            h + "mlp.fc1.weight": sd[a + "mlp.fc1.weight"], h + "mlp.fc1.bias": sd[a + "mlp.fc1.bias"],
            h + "mlp.fc2.weight": sd[a + "mlp.fc2.weight"], h + "mlp.fc2.bias": sd[a + "mlp.fc2.bias"],
            h + "layer_scale2.lambda1": sd[a + "ls2.gamma"],
        })
    return out


def preprocess(img, bgr=False):
    """The public implementation's preprocessing of an (H, W, 3) uint8 image → (3, H', W')."""
    from PIL import Image

    if bgr:
        img = img[..., ::-1]
    h, w = img.shape[:2]
    size = (w // 10 * 14, h // 10 * 14)
    r = np.asarray(Image.fromarray(np.ascontiguousarray(img)).resize(size, Image.BILINEAR), np.float32) / 255.0
    return ((r - MEAN) / STD).transpose(2, 0, 1).copy()


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--dinov2-src", required=True, help="a folder holding the authors' dinov2 package")
    p.add_argument("--out", default=str(ROOT / "tests" / "data" / "dinov2"))
    a = p.parse_args()
    os.environ.setdefault("XFORMERS_DISABLED", "1")
    sys.path.insert(0, a.dinov2_src)
    import torch
    from PIL import Image
    from dinov2.models.vision_transformer import DinoVisionTransformer, Block, MemEffAttention
    from functools import partial

    torch.manual_seed(0)
    torch.set_num_threads(1)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    images = {
        "scene": np.asarray(Image.open(ROOT / "data" / "tabletop" / "camera_0" / "color" / "0.png").convert("RGB")),
        "random": np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8),
    }
    np.save(out / "image_random.npy", images["random"])
    for name, img in images.items():
        # PIL's resize of the RGB image (the BGR one's is its channels reversed: the filter is
        # per channel); the engine's resize must equal it exactly.
        h, w = img.shape[:2]
        resized = Image.fromarray(img).resize((w // 10 * 14, h // 10 * 14), Image.BILINEAR)
        np.save(out / f"resized_{name}.npy", np.asarray(resized))

    models = {
        "plain_d12_w48": dict(embed_dim=48, depth=12, num_heads=2, num_register_tokens=0,
                              interpolate_antialias=False, interpolate_offset=0.1),
        "reg_d2_w96": dict(embed_dim=96, depth=2, num_heads=2, num_register_tokens=4,
                            interpolate_antialias=True, interpolate_offset=0.0),
    }
    cases = {
        "plain_d12_w48": [("scene", False), ("random", True)],
        "reg_d2_w96": [("scene", True), ("random", False)],
    }
    for mname, cfg in models.items():
        model = DinoVisionTransformer(img_size=518, patch_size=14, mlp_ratio=4, init_values=1.0, ffn_layer="mlp",
                                      block_chunks=0, block_fn=partial(Block, attn_class=MemEffAttention), **cfg)
        with torch.no_grad():
            for n, t in model.named_parameters():
                # Their init leaves layer scales at 1, biases at 0, cls/register tokens near 0: perturb
                # everything so each term of the forward pass shows in the output.
                t.add_(torch.randn_like(t) * (0.3 if t.dim() == 1 else 0.02))
        model.eval()
        sd = {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}
        meta = {"format": "dinov2", "patch_size": 14, "num_heads": cfg["num_heads"],
                "num_register_tokens": cfg["num_register_tokens"],
                "interpolate_antialias": cfg["interpolate_antialias"],
                "interpolate_offset": cfg["interpolate_offset"]}
        write_safetensors(out / f"{mname}.safetensors", sd, meta)
        if cfg["num_register_tokens"]:
            # The Hugging Face layout of the same weights (Dinov2WithRegistersModel's names) and its
            # config.json; the tests write the tensors under these names from the authors' file.
            (out / f"{mname}.hf_names.json").write_text(json.dumps(
                {k: list(np.asarray(v).shape) for k, v in hf_names(sd, cfg["depth"]).items()}, indent=0))
            (out / f"{mname}.hf.json").write_text(json.dumps({
                "model_type": "dinov2_with_registers", "hidden_size": cfg["embed_dim"],
                "num_attention_heads": cfg["num_heads"], "num_hidden_layers": cfg["depth"], "patch_size": 14,
                "num_register_tokens": cfg["num_register_tokens"], "layer_norm_eps": 1e-6}, indent=1))
        for iname, bgr in cases[mname]:
            x = torch.from_numpy(preprocess(images[iname], bgr))[None]
            with torch.no_grad():
                tokens = model.forward_features(x)["x_norm_patchtokens"][0].numpy()
            gh, gw = x.shape[2] // 14, x.shape[3] // 14
            np.save(out / f"out_{mname}_{iname}_{'bgr' if bgr else 'rgb'}.npy", tokens.reshape(gh, gw, -1))
            print(mname, iname, "bgr" if bgr else "rgb", tuple(x.shape), "->", (gh, gw, tokens.shape[-1]))
    total = sum(f.stat().st_size for f in out.iterdir())
    print(f"{out}: {total / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
