"""Converting the DINOv2 authors' checkpoints (`dinov2_vit*14[_reg4]_pretrain.pth`) to the
safetensors file the engine reads (`d3fields.Dinov2`, Rust `dinov2::Dinov2::load`): the same
tensor names and float32 values, with the configuration the names do not carry written into the
file's metadata (heads, register tokens, the positional embedding's interpolation).

Needs PyTorch only to read the pickle (`torch.load(weights_only=True)`); the engine never does.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Dict, Mapping

import numpy as np

#: Attention heads of the released models by width (head width 64).
HEADS = {384: 6, 768: 12, 1024: 16, 1536: 24}
#: Prefixes training checkpoints put before the backbone's names.
PREFIXES = ("teacher.backbone.", "student.backbone.", "backbone.", "module.")


class ConvertError(ValueError):
    """A checkpoint that cannot be converted (the message names the file and the problem)."""


def write_safetensors(path, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, object]) -> None:
    """A safetensors file of float32 tensors with string metadata, written through a temporary
    file and a rename."""
    header, blobs, offset = {}, [], 0
    for name, a in tensors.items():
        a = np.ascontiguousarray(a, dtype="<f4")
        header[name] = {"dtype": "F32", "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        blobs.append(a.tobytes())
        offset += a.nbytes
    header["__metadata__"] = {k: str(v) for k, v in metadata.items()}
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)
    tmp.replace(path)


def dinov2_metadata(sd: Mapping[str, np.ndarray], heads: int | None = None) -> Dict[str, object]:
    """The configuration of an authors'-layout state dict: heads (the released models' by
    width unless given), register tokens, and the hub's interpolation for that variant."""
    if "cls_token" not in sd or "pos_embed" not in sd:
        raise ConvertError("not a DINOv2 backbone in the authors' layout (no cls_token / pos_embed)")
    width = int(sd["cls_token"].shape[-1])
    if heads is None:
        if width not in HEADS:
            raise ConvertError(f"width {width} is no released model's: give --heads")
        heads = HEADS[width]
    registers = int(sd["register_tokens"].shape[1]) if "register_tokens" in sd else 0
    if any(".mlp.w12." in k for k in sd):
        raise ConvertError("a SwiGLU MLP (ViT-g/14): the engine runs the MLP models (ViT-S, B, L/14)")
    return {
        "format": "dinov2",
        "patch_size": 14,
        "num_heads": heads,
        "num_register_tokens": registers,
        "interpolate_antialias": registers > 0,
        "interpolate_offset": 0.0 if registers else 0.1,
    }


def convert_dinov2(src, dst, heads: int | None = None) -> Dict[str, object]:
    """Converts the authors' `.pth` at `src` to `dst` (safetensors); returns the metadata."""
    try:
        import torch
    except ImportError as e:
        raise ConvertError(f"reading {src} needs PyTorch (pip install torch): {e}") from e
    try:
        obj = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for a bad pickle
        raise ConvertError(f"{src}: not a PyTorch checkpoint torch.load can read ({e})") from e
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        obj = obj["model"]
    if not isinstance(obj, dict):
        raise ConvertError(f"{src}: holds a {type(obj).__name__}, not a state dict")
    sd = {}
    for k, v in obj.items():
        for p in PREFIXES:
            if k.startswith(p):
                k = k[len(p):]
                break
        if hasattr(v, "detach"):
            sd[k] = v.detach().float().cpu().numpy()
    try:
        meta = dinov2_metadata(sd, heads)
    except ConvertError as e:
        raise ConvertError(f"{src}: {e}") from None
    write_safetensors(dst, sd, meta)
    return meta
