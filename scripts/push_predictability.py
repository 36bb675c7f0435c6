"""How predictable is a recorded push's outcome from the keypoints before it? Generic
regressors on hand features, trained on `train` and `random`, scored on the held-out `eval`
as `d3fields dynamics eval` scores a model (the mean distance between the keypoints that the
predicted planar motion puts and the recorded ones). A reference for the learned push model's
one-push error (docs/simulator.md, "What limits the one-push error"); needs numpy and PyTorch.

    python scripts/push_predictability.py [EPISODES_DIR [TRAIN_SETS [HELD_OUT_SET]]]

EPISODES_DIR defaults to data/dynamics/episodes, TRAIN_SETS (comma-separated folders in it) to
train,random and HELD_OUT_SET to eval; the planner's pushes: `... loop-rule,loop-learned,loop-correction eval-loop`.
"""

import glob
import json
import math
import os
import sys

import numpy as np

HALF_WIDTH = 0.015  # the pusher's half width (plan::dynamics::Push's default)
MAX_LENGTH = 0.2


def episodes(folder):
    paths = sorted(glob.glob(os.path.join(folder, "episode_*.json")))
    if not paths:
        raise SystemExit(f"{folder}: no episode_*.json (python -m d3fields.sim collect-push)")
    return [json.load(open(p)) for p in paths]


def procrustes(a, b):
    """The planar rigid motion nearest taking a (N, 2) to b: (angle, centroid of a, of b)."""
    ca, cb = a.mean(0), b.mean(0)
    u, v = a - ca, b - cb
    return math.atan2((u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]).sum(), (u * v).sum()), ca, cb


def samples(eps):
    """Per push: features, the recorded motion in the push's frame (along, across, turn) and
    what scoring needs (keypoints before and after, the frame, whether the pusher lands on
    the object: a keypoint in its band behind the start)."""
    X, Y, meta = [], [], []
    for e in eps:
        k = np.asarray(e["keypoints"], np.float64)
        for p, a in enumerate(e["actions"]):
            if e["lost"][p] or e["lost"][p + 1]:
                continue
            s, t = np.asarray(a[:2]), np.asarray(a[2:])
            length = float(np.linalg.norm(t - s))
            if length < 1e-6:
                continue
            d = (t - s) / length
            left = np.array([-d[1], d[0]])
            length = min(length, MAX_LENGTH)
            frame = lambda q: np.stack([(q - s) @ d, (q - s) @ left], -1)  # noqa: E731
            before, after = frame(k[p][:, :2]), frame(k[p + 1][:, :2])
            turn, ca, cb = procrustes(before, after)
            c = before.mean(0)
            u = before - c
            cov = u.T @ u / len(u)
            band = np.abs(before[:, 1]) <= HALF_WIDTH
            contact = before[band, 0].min() if band.any() else 0.3
            b = before[band, 1][np.argmin(before[band, 0])] if band.any() else 0.0
            X.append([length, c[0], c[1], 100 * cov[0, 0], 100 * cov[1, 1], 100 * cov[0, 1], contact, b, band.mean(),
                      before[:, 0].min(), before[:, 0].max(), before[:, 1].min(), before[:, 1].max(),
                      float(e["object"] == "shoe")])
            Y.append([cb[0] - ca[0], cb[1] - ca[1], turn])
            meta.append((k[p], k[p + 1], d, left, bool((band & (before[:, 0] < 0)).any())))
    return np.array(X), np.array(Y), meta


def errors(meta, motions):
    """Per push, mm: the recorded end against the start moved by `motions` (push frame)."""
    out = []
    for (bef, aft, d, left, _), (along, across, turn) in zip(meta, motions):
        c = bef[:, :2].mean(0)
        r = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
        q = bef.copy()
        q[:, :2] = (bef[:, :2] - c) @ r.T + c + d * along + left * across
        out.append(1000 * np.linalg.norm(q - aft, axis=1).mean())
    return np.array(out)


def main():
    import torch

    root = sys.argv[1] if len(sys.argv) > 1 else "data/dynamics/episodes"
    train = sys.argv[2].split(",") if len(sys.argv) > 2 else ["train", "random"]
    held_out = sys.argv[3] if len(sys.argv) > 3 else "eval"
    Xtr, Ytr, _ = samples([e for name in train for e in episodes(os.path.join(root, name))])
    Xte, Yte, meta = samples(episodes(os.path.join(root, held_out)))
    lands = np.array([m[4] for m in meta])
    print(f"{len(Xtr)} training pushes, {len(Xte)} held out ({lands.sum()} lowered onto the object)")
    still = errors(meta, np.zeros_like(Yte))
    split = ""
    if lands.any():
        split = f" (pushes lowered onto the object {still[lands].mean():.1f}, the others {still[~lands].mean():.1f})"
    print(f"no motion: {still.mean():.1f} mm{split}")
    print(f"the recorded motion's own rigid fit: {errors(meta, Yte).mean():.1f} mm")
    mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-9
    Z, Zte = (Xtr - mu) / sd, (Xte - mu) / sd
    for k in (3, 8, 16):
        nearest = np.argsort(((Zte[:, None] - Z[None]) ** 2).sum(-1), 1)[:, :k]
        print(f"{k} nearest neighbours: {errors(meta, Ytr[nearest].mean(1)).mean():.1f} mm")
    scale = np.array([0.05, 0.05, 0.5])
    x, y = torch.tensor(Z, dtype=torch.float32), torch.tensor(Ytr / scale, dtype=torch.float32)
    for hidden, decay in ((32, 1e-3), (64, 1e-3), (128, 1e-2)):
        scores = []
        for seed in range(3):
            torch.manual_seed(seed)
            net = torch.nn.Sequential(torch.nn.Linear(Z.shape[1], hidden), torch.nn.GELU(),
                                      torch.nn.Linear(hidden, hidden), torch.nn.GELU(), torch.nn.Linear(hidden, 3))
            opt = torch.optim.AdamW(net.parameters(), 3e-3, weight_decay=decay)
            for _ in range(2000):
                opt.zero_grad()
                ((net(x) - y) ** 2).mean().backward()
                opt.step()
            with torch.no_grad():
                scores.append(errors(meta, net(torch.tensor(Zte, dtype=torch.float32)).numpy() * scale).mean())
        print(f"MLP, 2 × {hidden} hidden, weight decay {decay}: {', '.join(f'{s:.1f}' for s in scores)} mm (3 seeds)")


if __name__ == "__main__":
    main()
