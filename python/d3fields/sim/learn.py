"""Learning the push dynamics (`python -m d3fields.sim learn-push EPISODES --out MODEL`): the
graph network of `kernel::push_net` (src/kernel/push_net.rs documents it and the weights'
layout) in PyTorch, trained on push episodes (`collect-push`) to predict every keypoint's
displacement for one push, saved as safetensors for the engine. Needs PyTorch (the `learn`
extra: `pip install ".[learn]"`); the engine itself does not.

`python -m d3fields.sim push-net-fixture OUT` writes random weights, random inputs and this
module's outputs for them, which the Rust tests hold the engine's forward pass equal to.
"""

import glob
import json
import math
import os
import struct

import numpy as np

from d3fields.files import write_atomic

HIDDEN, MESSAGE_STEPS, RADIUS, POSITION_SCALE, LENGTH_SCALE, MAX_LENGTH = 16, 2, 0.04, 10.0, 5.0, 0.2
TENSORS = [
    ("enc1.weight", (HIDDEN, 6)), ("enc1.bias", (HIDDEN,)), ("enc2.weight", (HIDDEN, HIDDEN)), ("enc2.bias", (HIDDEN,)),
    ("msg.a", (HIDDEN, HIDDEN)), ("msg.b", (HIDDEN, 2)), ("msg.c", (HIDDEN,)), ("upd.weight", (HIDDEN, 2 * HIDDEN)),
    ("upd.bias", (HIDDEN,)), ("dec1.weight", (HIDDEN, HIDDEN)), ("dec1.bias", (HIDDEN,)), ("dec2.weight", (2, HIDDEN)),
    ("dec2.bias", (2,)),
]


def push_net():
    """The network as a torch module (imported lazily: torch is optional)."""
    import torch
    from torch import nn

    class PushNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.enc1, self.enc2 = nn.Linear(6, HIDDEN), nn.Linear(HIDDEN, HIDDEN)
            self.msg = nn.Module()
            self.msg.a = nn.Parameter(torch.randn(HIDDEN, HIDDEN) / math.sqrt(HIDDEN))
            self.msg.b = nn.Parameter(torch.randn(HIDDEN, 2) * 0.5)
            self.msg.c = nn.Parameter(torch.zeros(HIDDEN))
            self.upd = nn.Linear(2 * HIDDEN, HIDDEN)
            self.dec1, self.dec2 = nn.Linear(HIDDEN, HIDDEN), nn.Linear(HIDDEN, 2)

        def forward(self, points, length, mask):
            """points (B, N, 3) push frame metres, length (B,), mask (B, N) real keypoints ->
            displacements (B, N, 2) metres in the push frame."""
            p = points * POSITION_SCALE
            w = mask[..., None].float()
            centroid = (p[..., :2] * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp(min=1)
            x = torch.cat([p, (length * LENGTH_SCALE)[:, None, None].expand(-1, p.shape[1], 1), p[..., :2] - centroid], -1)
            h = torch.relu(self.enc2(torch.relu(self.enc1(x))))
            d = p[:, None, :, :2] - p[:, :, None, :2]  # d[b, i, j] = p_j - p_i
            n = p.shape[1]
            adj = ((d ** 2).sum(-1) < (RADIUS * POSITION_SCALE) ** 2) & ~torch.eye(n, dtype=torch.bool)[None]
            adj = adj & mask[:, None, :] & mask[:, :, None]
            count = adj.sum(-1, keepdim=True).clamp(min=1)
            for _ in range(MESSAGE_STEPS):
                a = h @ self.msg.a.T  # (B, N, H)
                e = torch.relu(a[:, None, :, :] + d @ self.msg.b.T + self.msg.c)  # (B, i, j, H)
                m = (e * adj[..., None]).sum(2) / count
                h = h + torch.relu(self.upd(torch.cat([h, m], -1)))
            return self.dec2(torch.relu(self.dec1(h))) / POSITION_SCALE

    return PushNet()


def tensors_of(model):
    sd = {k: v.detach().cpu().numpy().astype("<f4") for k, v in model.state_dict().items()}
    return {name: sd[name].reshape(shape) for name, shape in TENSORS}


def write_safetensors(path, tensors, metadata=None):
    header, data = {}, b""
    for name, a in tensors.items():
        raw = np.ascontiguousarray(a, "<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(a.shape), "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    if metadata:
        header["__metadata__"] = {k: str(v) for k, v in metadata.items()}
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    write_atomic(path, struct.pack("<Q", len(h)) + h + data)


def push_frame(points, action):
    """Keypoints (N, 3) in the push's frame, its unit direction and left, the capped length."""
    start, end = np.asarray(action[:2]), np.asarray(action[2:])
    length = float(np.linalg.norm(end - start))
    d = (end - start) / max(length, 1e-9)
    left = np.array([-d[1], d[0]])
    r = points[:, :2] - start
    return np.stack([r @ d, r @ left, points[:, 2]], -1), d, left, min(length, MAX_LENGTH)


def transitions(folder):
    """Every push of every episode in `folder`: (push-frame keypoints, length, displacement in
    the push frame), skipping pushes whose tracking was lost."""
    out = []
    for path in sorted(glob.glob(os.path.join(folder, "episode_*.json"))):
        e = json.load(open(path))
        k = np.asarray(e["keypoints"], np.float64)
        for p, action in enumerate(e["actions"]):
            if e["lost"][p] or e["lost"][p + 1] or np.linalg.norm(np.subtract(action[2:], action[:2])) < 1e-6:
                continue
            local, d, left, length = push_frame(k[p], action)
            move = k[p + 1][:, :2] - k[p][:, :2]
            out.append((local, length, np.stack([move @ d, move @ left], -1)))
    return out


def train(folder, out, epochs=2000, seed=0, weight_decay=1e-2, drop=0.3, log=print):
    import torch

    torch.manual_seed(seed)
    data = transitions(folder)
    if not data:
        raise SystemExit(f"{folder}: no push transitions (episode_*.json from collect-push)")
    n = max(d[0].shape[0] for d in data)
    pts = torch.zeros(len(data), n, 3)
    tgt = torch.zeros(len(data), n, 2)
    mask = torch.zeros(len(data), n, dtype=torch.bool)
    for i, (local, _, move) in enumerate(data):
        pts[i, : len(local)] = torch.tensor(local, dtype=torch.float32)
        tgt[i, : len(local)] = torch.tensor(move, dtype=torch.float32)
        mask[i, : len(local)] = True
    length = torch.tensor([d[1] for d in data], dtype=torch.float32)
    # Augmentation, both exact symmetries of pushing physics on a set of keypoints: the mirror
    # image about the push line (y -> -y: a mirrored object moves as the mirror image), and
    # random subsets of the keypoints (the tracked keypoints are a sample of the surface).
    flip = torch.tensor([1.0, -1.0, 1.0])
    pts = torch.cat([pts, pts * flip])
    tgt = torch.cat([tgt, tgt * flip[:2]])
    mask = torch.cat([mask, mask])
    length = torch.cat([length, length])
    model = push_net()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    for epoch in range(epochs):
        opt.zero_grad()
        keep = mask & (torch.rand(mask.shape) > drop)
        keep[:, 0] |= mask[:, 0]
        pred = model(pts, length, keep)
        loss = (((pred - tgt) * POSITION_SCALE) ** 2).sum(-1)[keep].mean()
        loss.backward()
        opt.step()
        sched.step()
        if log and (epoch % 500 == 0 or epoch == epochs - 1):
            with torch.no_grad():
                err = ((pred - tgt) ** 2).sum(-1).sqrt()[mask].mean().item()
            log(f"epoch {epoch}: loss {loss.item():.4f}, mean keypoint error {err * 1000:.1f} mm")
    write_safetensors(out, tensors_of(model), {"transitions": len(data), "epochs": epochs, "seed": seed, "source": folder})
    return model


def fixture(out, seed=0):
    """Random weights and inputs and the torch forward's outputs (for the Rust parity test)."""
    import torch

    torch.manual_seed(seed)
    model = push_net()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    tensors = tensors_of(model)
    rng = np.random.default_rng(seed)
    for case, n in enumerate([1, 5, 20, 64]):
        pts = rng.uniform([-0.1, -0.08, 0.0], [0.15, 0.08, 0.06], size=(n, 3)).astype(np.float32)
        if n >= 5:
            pts[0, :2] = [0.5, 0.5]  # an isolated keypoint: no neighbours
        length = float(rng.uniform(0.02, 0.2))
        with torch.no_grad():
            y = model(torch.tensor(pts)[None], torch.tensor([length]), torch.ones(1, n, dtype=torch.bool))[0].numpy()
        tensors[f"case{case}.points"] = pts
        tensors[f"case{case}.length"] = np.array([length], np.float32)
        tensors[f"case{case}.displacement"] = y.astype(np.float32)
    write_safetensors(out, tensors, {"torch": torch.__version__, "seed": seed})
