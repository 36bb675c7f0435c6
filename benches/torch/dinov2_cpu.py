"""DINOv2 on the CPU (not a test): the engine's host forward pass against PyTorch running the
authors' own model, same random weights, float32, the same number of threads, 4 views.

    pip install -r benches/torch/requirements.txt pillow && pip install .   # d3fields
    git -C MIRROR archive HEAD dinov2 | tar -x -C SRC                       # facebookresearch/dinov2
    python benches/torch/dinov2_cpu.py --dinov2-src SRC [--arch vit_small] [--depth N] \
        [--size 336x448] [--threads 2]

Prints the median of 3 runs of each (after a warm-up), both breakdowns (patch embedding,
attention halves, MLP halves, final norm; PyTorch's from one more run with hooks) and the
largest difference between the two maps.
"""

import argparse
import importlib.util
import os
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--dinov2-src", required=True)
    p.add_argument("--arch", default="vit_small", choices=["vit_small", "vit_base", "vit_large"])
    p.add_argument("--depth", type=int, help="fewer blocks than the architecture's (ViT-L at reduced depth)")
    p.add_argument("--size", default="336x448", help="model input HxW (multiples of 14)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--views", type=int, default=4)
    a = p.parse_args()
    os.environ.setdefault("XFORMERS_DISABLED", "1")
    os.environ["RAYON_NUM_THREADS"] = str(a.threads)
    sys.path.insert(0, a.dinov2_src)
    import torch

    import d3fields
    from dinov2.models import vision_transformer as vits

    spec = importlib.util.spec_from_file_location("mk", ROOT / "scripts" / "make_dinov2_test_data.py")
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    from functools import partial

    width, depth, heads = {"vit_small": (384, 12, 6), "vit_base": (768, 12, 12), "vit_large": (1024, 24, 16)}[a.arch]
    model = vits.DinoVisionTransformer(
        patch_size=14, img_size=518, init_values=1.0, block_chunks=0, embed_dim=width, depth=a.depth or depth,
        num_heads=heads, mlp_ratio=4, block_fn=partial(vits.Block, attn_class=vits.MemEffAttention)).eval()
    sd = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    ih, iw = (int(v) for v in a.size.split("x"))
    h, w = ih // 14 * 10, iw // 14 * 10
    images = [np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8) for i in range(a.views)]
    x = torch.from_numpy(np.stack([mk.preprocess(img) for img in images]))
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "model.safetensors"
        mk.write_safetensors(path, sd, {"num_heads": model.num_heads, "num_register_tokens": 0,
                                        "interpolate_antialias": False, "interpolate_offset": 0.1})
        engine_model = d3fields.Dinov2(str(path))

    def run_torch():
        with torch.no_grad():
            return model.forward_features(x)["x_norm_patchtokens"].numpy()

    def run_engine():
        maps, t = engine_model.features_batch(images, timings=True)
        return maps, [t]

    run_torch()
    run_engine()
    tt, te, parts = [], [], []
    for _ in range(3):
        t0 = time.perf_counter()
        ref = run_torch()
        tt.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        maps, p_ = run_engine()
        te.append(time.perf_counter() - t0)
        parts.append(p_)
    gh, gw = ih // 14, iw // 14
    diff = max(float(np.abs(m.reshape(gh * gw, -1) - ref[i]).max()) for i, m in enumerate(maps))
    depth = a.depth or len(model.blocks)
    print(f"{a.arch} depth {depth}, {a.views} views at {ih}x{iw} ({gh * gw} patches), {a.threads} threads, "
          f"torch {torch.__version__}")
    print(f"PyTorch: {statistics.median(tt) * 1e3:.0f} ms; engine: {statistics.median(te) * 1e3:.0f} ms "
          f"(engine / PyTorch {statistics.median(te) / statistics.median(tt):.2f}); max |diff| {diff:.2e}")
    last = parts[-1]
    theirs = torch_breakdown(model, run_torch)
    for k in ("embed", "attention", "mlp", "norm"):
        print(f"  {k}: engine {sum(t[k] for t in last) * 1e3:.1f} ms, PyTorch {theirs[k] * 1e3:.1f} ms")


def torch_breakdown(model, run):
    """PyTorch's time in the same parts as the engine's breakdown, from one more run with
    hooks (not the timed runs): embed (up to the first block), attention (each block's first
    half: norm1 to the residual), mlp (norm2 to the block's end), norm (after the last block)."""
    marks = []

    def mark(name):
        return lambda *_: marks.append((name, time.perf_counter()))

    handles = []
    for b in model.blocks:
        handles.append(b.register_forward_pre_hook(mark("attention")))
        handles.append(b.norm2.register_forward_pre_hook(mark("mlp")))
    handles.append(model.blocks[-1].register_forward_hook(mark("norm")))
    t0 = time.perf_counter()
    run()
    end = time.perf_counter()
    for h in handles:
        h.remove()
    out = {"embed": marks[0][1] - t0, "attention": 0.0, "mlp": 0.0, "norm": end - marks[-1][1]}
    for (name, t), (_, t_next) in zip(marks, marks[1:]):
        out[name] += t_next - t
    return out


if __name__ == "__main__":
    main()
