"""The PyTorch-autograd formulation of one tracking frame, the baseline of the engine's tracker.

The public pipeline tracks by querying its fused field in PyTorch and letting autograd
differentiate the loss. This script does the same on the problem `examples/export_tracking.rs`
writes (the synthetic four-object tabletop, frame 1, keypoints initialised on frame 0): per
instance a rigid motion about the keypoints' centroid, 100 Adam steps (lr 0.01) on
mean(‖f(x') − f⁰‖) + mean(max(valid·d(x'), 0)) + 0.01 (‖t‖ + ‖ω‖) — the engine's loss and
settings (README, tracking) — with the fusion of SPEC §2 written in torch (nearest depth,
view weights, corner-aligned zero-padded bilinear descriptor taps via grid_sample).

    cargo run --release --example export_tracking
    python benches/torch/track_autograd.py out/tracking_problem

Prints the time per frame (100 iterations, all instances) and per instance the loss at rest
(iteration 0, which the engine's must equal) and the best loss reached.
"""

import pathlib
import sys
import time

import numpy as np
import torch

MU, EPS, FREE_WEIGHT, REG, LR, ITERATIONS = 0.02, 1e-6, 1.0, 0.01, 0.01, 100


def load(folder):
    d = pathlib.Path(folder)
    views = []
    i = 0
    while (d / f"K_{i}.npy").exists():
        views.append(
            {
                "K": torch.from_numpy(np.load(d / f"K_{i}.npy")),
                "T": torch.from_numpy(np.load(d / f"world_to_camera_{i}.npy")),
                "depth": torch.from_numpy(np.load(d / f"depth_{i}.npy")),
                # (1, C, h, w) for grid_sample
                "features": torch.from_numpy(np.load(d / f"features_{i}.npy")).permute(2, 0, 1)[None].contiguous(),
            }
        )
        i += 1
    points = torch.from_numpy(np.load(d / "points.npy"))
    refs = torch.from_numpy(np.load(d / "references.npy"))
    spans = np.load(d / "spans.npy").astype(int)
    return views, points, refs, spans


def rodrigues(w):
    """R(ω) for an axis-angle vector (differentiable, safe at 0)."""
    theta = torch.sqrt((w * w).sum() + 1e-24)
    k = w / theta
    kx = torch.zeros(3, 3, dtype=w.dtype)
    kx = torch.stack(
        [
            torch.stack([torch.zeros((), dtype=w.dtype), -k[2], k[1]]),
            torch.stack([k[2], torch.zeros((), dtype=w.dtype), -k[0]]),
            torch.stack([-k[1], k[0], torch.zeros((), dtype=w.dtype)]),
        ]
    )
    return torch.eye(3, dtype=w.dtype) + torch.sin(theta) * kx + (1 - torch.cos(theta)) * (kx @ kx)


def fuse(views, x):
    """Fused distance, validity and descriptors at points x (N, 3), SPEC §2."""
    sum_v = torch.zeros(x.shape[0], dtype=x.dtype)
    sum_vd = torch.zeros_like(sum_v)
    coefs, samples = [], []
    for v in views:
        p = x @ v["T"][:3, :3].T + v["T"][:3, 3]
        z = p[:, 2]
        fx, fy, cx, cy = v["K"]
        safe_z = torch.where(z > 1e-4, z, torch.ones_like(z))
        u = fx * p[:, 0] / safe_z + cx
        vv = fy * p[:, 1] / safe_z + cy
        h, w = v["depth"].shape
        iu = torch.floor(u.detach() + 0.5).long()
        iv = torch.floor(vv.detach() + 0.5).long()
        inside = (iu >= 0) & (iv >= 0) & (iu < w) & (iv < h)
        d = torch.zeros_like(z)
        d[inside] = v["depth"][iv[inside], iu[inside]]
        r = d - z
        seen = ((d > 0) & (z > 1e-4) & (r > -MU)).to(x.dtype)
        weight = torch.exp(torch.clamp(MU - r.abs(), max=0.0) / MU)
        sum_v = sum_v + seen
        sum_vd = sum_vd + seen * torch.clamp(r, -MU, MU)
        coefs.append(seen * weight)
        # Corner-aligned: pixel 0 ↔ cell 0, pixel W−1 ↔ cell W_m−1 is grid_sample's align_corners.
        grid = torch.stack([2 * u / (w - 1) - 1, 2 * vv / (h - 1) - 1], dim=1)[None, :, None, :]
        s = torch.nn.functional.grid_sample(v["features"], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        samples.append(s[0, :, :, 0].T)
    denom = sum_v + EPS
    f = sum(c[:, None] * s for c, s in zip(coefs, samples)) / denom[:, None]
    dist = sum_vd / denom
    return dist, sum_v > 0, f


def main():
    views, points, refs, spans = load(sys.argv[1] if len(sys.argv) > 1 else "out/tracking_problem")
    torch.set_num_threads(int(torch.get_num_threads()))
    motions = [(torch.zeros(3, dtype=points.dtype, requires_grad=True), torch.zeros(3, dtype=points.dtype, requires_grad=True)) for _ in spans]
    pivots = [points[b:e].mean(0) for b, e in spans]
    opt = torch.optim.Adam([p for m in motions for p in m], lr=LR)
    start = time.perf_counter()
    first = None
    best = [float("inf")] * len(spans)
    for _ in range(ITERATIONS):
        opt.zero_grad()
        moved = []
        for (t, w), (b, e), c in zip(motions, spans, pivots):
            moved.append((points[b:e] - c) @ rodrigues(w) + c + t)  # R(ω)ᵀ (x − c) + c + t
        x = torch.cat(moved)
        dist, valid, f = fuse(views, x)
        desc = torch.linalg.norm(f - refs, dim=1)
        free = torch.clamp(torch.where(valid, dist, torch.zeros_like(dist)), min=0.0)
        loss = 0
        losses = []
        for (t, w), (b, e) in zip(motions, spans):
            li = desc[b:e].mean() + FREE_WEIGHT * free[b:e].mean() + REG * (torch.sqrt((t * t).sum() + 1e-24) + torch.sqrt((w * w).sum() + 1e-24))
            losses.append(li.item())
            loss = loss + li
        first = first or list(losses)
        best = [min(b, l) for b, l in zip(best, losses)]
        loss.backward()
        opt.step()
    ms = (time.perf_counter() - start) * 1e3
    print(f"torch {torch.__version__} on {torch.get_num_threads()} threads: {len(points)} keypoints of {len(spans)} instances, "
          f"{refs.shape[1]} channels, {len(views)} views: {ms:.0f} ms per frame ({ITERATIONS} iterations); "
          f"losses at rest {[round(v, 4) for v in first]}, best {[round(v, 4) for v in best]}")


if __name__ == "__main__":
    main()
