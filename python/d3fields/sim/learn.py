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
# The analytic push a correction model (`base="rule"`) starts from: `plan::dynamics::Push`'s
# default pusher half width and `kernel::rollout`'s shortest push and least gyration.
HALF_WIDTH, MIN_PUSH, MIN_GYRATION = 0.015, 1e-6, 1e-6
# What the network predicts: the whole motion, a correction to the analytic push, or that
# correction only on pushes the rule says meet the object from at least CLEARANCE ahead of their
# start (`kernel::rollout::RuleBase`; CLEARANCE is `kernel::rollout::DEFAULT_CONTACT_CLEARANCE`).
BASES = ("none", "rule", "rule-contact")
CLEARANCE = 0.01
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


def read_safetensors(path):
    """The tensors (name -> float32 array) and string metadata of a safetensors file."""
    with open(path, "rb") as f:
        raw = f.read()
    (size,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + size])
    metadata = header.pop("__metadata__", {})
    data = raw[8 + size:]
    tensors = {name: np.frombuffer(data[t["data_offsets"][0]:t["data_offsets"][1]], "<f4").reshape(t["shape"])
               for name, t in header.items()}
    return tensors, metadata


def set_metadata(path, out, **changes):
    """Writes `path`'s model to `out` with its metadata changed (the tensors unchanged): how the
    shipped ensemble became a correction only on contact (`base="rule-contact", clearance=0.01`)."""
    tensors, metadata = read_safetensors(path)
    write_safetensors(out, tensors, {**metadata, **changes})


def push_frame(points, action):
    """Keypoints (N, 3) in the push's frame, its unit direction and left, the capped length."""
    start, end = np.asarray(action[:2]), np.asarray(action[2:])
    length = float(np.linalg.norm(end - start))
    d = (end - start) / max(length, 1e-9)
    left = np.array([-d[1], d[0]])
    r = points[:, :2] - start
    return np.stack([r @ d, r @ left, points[:, 2]], -1), d, left, min(length, MAX_LENGTH)


def episodes_of(folders):
    """Every episode (the parsed `episode_*.json`) in `folders` (a folder or a list of them)."""
    folders = [folders] if isinstance(folders, str) else list(folders)
    out = []
    for folder in folders:
        paths = sorted(glob.glob(os.path.join(folder, "episode_*.json")))
        if not paths:
            raise SystemExit(f"{folder}: no push episodes (episode_*.json from collect-push)")
        out += [json.load(open(path)) for path in paths]
    return out


def transitions_of(episodes):
    """Every push of `episodes`: (push-frame keypoints, length, displacement in the push
    frame), skipping pushes whose tracking was lost."""
    out = []
    for e in episodes:
        k = np.asarray(e["keypoints"], np.float64)
        for p, action in enumerate(e["actions"]):
            if e["lost"][p] or e["lost"][p + 1] or np.linalg.norm(np.subtract(action[2:], action[:2])) < 1e-6:
                continue
            local, d, left, length = push_frame(k[p], action)
            move = k[p + 1][:, :2] - k[p][:, :2]
            out.append((local, length, np.stack([move @ d, move @ left], -1)))
    return out


def windows_of(episodes, steps):
    """Every run of `steps` consecutive pushes of `episodes` with no lost state: (start
    keypoints (N, 3), the pushes (steps, 4), the keypoints after each (steps, N, 2))."""
    out = []
    for e in episodes:
        k = np.asarray(e["keypoints"], np.float64)
        for first in range(len(e["actions"]) - steps + 1):
            if any(e["lost"][first:first + steps + 1]):
                continue
            out.append((k[first], np.asarray(e["actions"][first:first + steps], np.float64), k[first + 1:first + steps + 1, :, :2]))
    return out


def rule_push(points, action, mask, half_width=HALF_WIDTH):
    """The analytic push (`kernel::rollout::push_step`) in torch, batched: points (B, N, 3)
    world, action (B, 4), mask (B, N) the keypoints the object has -> its points after the
    push. The contact is the masked keypoint in the pusher's band least far along the push (the
    first on ties); the object translates and turns about its centroid by the closed form."""
    return rule_push_moves(points, action, mask, half_width)[0]


def rule_push_moves(points, action, mask, half_width=HALF_WIDTH, clearance=None):
    """`rule_push` and whether the rule's pusher moves the object (B,) bool
    (`kernel::rollout::push_moves`); with `clearance`, from a contact at least that far ahead of
    the push's start (where a `rule-contact` correction applies)."""
    import torch

    start, d = action[:, :2], action[:, 2:] - action[:, :2]
    raw = d.norm(dim=-1)
    length = raw.clamp(max=MAX_LENGTH)
    d = d / raw.clamp(min=1e-12)[:, None]
    q = points[..., :2]
    r = q - start[:, None]
    along = (r * d[:, None]).sum(-1)
    across = r[..., 0] * d[:, None, 1] - r[..., 1] * d[:, None, 0]
    swept = torch.where((across.abs() <= half_width) & mask, along, torch.full_like(along, math.inf))
    contact, index = swept.min(dim=1)
    advance = length - contact
    moves = (raw > MIN_PUSH) & (contact >= 0) & (advance > 0)
    w = mask.to(q.dtype)
    n = w.sum(1).clamp(min=1)
    c = (q * w[..., None]).sum(1) / n[:, None]
    rho2 = ((((q - c[:, None]) ** 2).sum(-1) * w).sum(1) / n).clamp(min=MIN_GYRATION)
    rc = c - start
    b = across.gather(1, index[:, None])[:, 0] - (rc[:, 0] * d[:, 1] - rc[:, 1] * d[:, 0])
    advance = torch.where(moves, advance, torch.zeros_like(advance))
    denom = rho2 + b * b
    shift = d * (advance * rho2 / denom)[:, None]
    yaw = advance * b / denom
    new = rotated(q - c[:, None], yaw) + (c + shift)[:, None]
    if clearance is not None:
        moves = moves & (contact >= clearance)
    return torch.cat([new, points[..., 2:]], -1), moves


def rotated(u, angle):
    """Planar vectors `u` (B, N, 2) turned by `angle` (B,)."""
    import torch

    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    return torch.stack([c * u[..., 0] - s * u[..., 1], s * u[..., 0] + c * u[..., 1]], -1)


def rule_displacement(local, length, mask, clearance=None):
    """The analytic push's displacement of push-frame keypoints `local` (B, N, 3) by pushes of
    `length` (B,) along +x from the origin, in the push frame (B, N, 2), and whether it moves
    the object (B,; with `clearance`, as `rule_push_moves`)."""
    import torch

    zero = torch.zeros_like(length)
    action = torch.stack([zero, zero, length, zero], -1)
    after, moves = rule_push_moves(local, action, mask, clearance=clearance)
    return after[..., :2] - local[..., :2], moves


def rigid_step(model, points, action, mask, base="none", clearance=CLEARANCE):
    """One push through the network and the planar rigid projection, as the engine's rollout
    step (`kernel::rollout::learned_step`), differentiable: points (B, N, 3) world, action
    (B, 4), mask (B, N) -> the points after the push. With `base="rule"` the network's
    displacements start from the analytic push's points (a correction to the rule); with
    `base="rule-contact"` too, but a push the rule says misses, or meets less than `clearance`
    ahead of its start, leaves the points."""
    import torch

    start, end = action[:, :2], action[:, 2:]
    d = end - start
    length = d.norm(dim=-1).clamp(min=1e-9)
    d = d / length[:, None]
    left = torch.stack([-d[:, 1], d[:, 0]], -1)
    r = points[..., :2] - start[:, None]
    local = torch.stack([(r * d[:, None]).sum(-1), (r * left[:, None]).sum(-1), points[..., 2]], -1)
    disp = model(local, length.clamp(max=MAX_LENGTH), mask)
    q = points[..., :2]
    if base == "none":
        origin, moves = q, None
    else:
        ruled, moves = rule_push_moves(points, action, mask, clearance=clearance if base == "rule-contact" else None)
        origin = ruled[..., :2]
    moved = origin + disp[..., :1] * d[:, None] + disp[..., 1:] * left[:, None]
    w = mask[..., None].float()
    n = w.sum(1, keepdim=True).clamp(min=1)
    cq, cm = (q * w).sum(1, keepdim=True) / n, (moved * w).sum(1, keepdim=True) / n
    u, v = q - cq, moved - cm
    cross = ((u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]) * w[..., 0]).sum(1)
    dot = ((u * v).sum(-1) * w[..., 0]).sum(1)
    new = rotated(u, torch.atan2(cross, dot)) + cm
    if base == "rule-contact":
        new = torch.where(moves[:, None, None], new, q)
    return torch.cat([new, points[..., 2:]], -1)


def batches_of(items, size, rng):
    """`items` split into shuffled batches of at most `size`, each of one keypoint count (so
    none is padded to another's)."""
    by_n = {}
    for it in items:
        by_n.setdefault(it[0].shape[0], []).append(it)
    out = []
    for group in by_n.values():
        order = rng.permutation(len(group))
        out += [[group[k] for k in order[a:a + size]] for a in range(0, len(group), size)]
    return [out[k] for k in rng.permutation(len(out))]


def train_member(data, rollouts, epochs, seed, weight_decay, drop, rollout_weight, log, batch=256, base="none",
                 clearance=CLEARANCE):
    """One network on single pushes `data` and, with weight `rollout_weight`, on multi-push
    `rollouts` (each rolled out through `rigid_step` from its start keypoints), in minibatches
    of `batch` (AdamW, cosine learning rate over all steps). With `base="rule"` it learns the
    correction to the analytic push, starting from none (its last layer zero: the rule); with
    `base="rule-contact"` only on the pushes the rule says meet the object from `clearance` ahead
    of their start (the others' predicted motion is none)."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    # Augmentation, both exact symmetries of pushing physics on a set of keypoints: the mirror
    # image about the push line (y -> -y: a mirrored object moves as the mirror image; for
    # rollouts, about the world's x axis), and random subsets of the keypoints (the tracked
    # keypoints are a sample of the surface).
    flip = np.array([1.0, -1.0, 1.0])
    data = data + [(p * flip, length, d * flip[:2]) for p, length, d in data]
    rollouts = rollouts + [(x * flip, a * np.array([1.0, -1.0, 1.0, -1.0]), after * flip[:2]) for x, a, after in rollouts]
    # Rollout batches as many as single-push ones, each a fraction of the windows.
    per_epoch = len(batches_of(data, batch, rng))
    roll_batch = max(1, -(-len(rollouts) // per_epoch)) if rollouts else 0

    def keep_of(mask):
        keep = mask & (torch.rand(mask.shape) > drop)
        keep[:, 0] |= mask[:, 0]
        return keep

    model = push_net()
    if base != "none":
        with torch.no_grad():
            model.dec2.weight.zero_()
            model.dec2.bias.zero_()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs * per_epoch)
    for epoch in range(epochs):
        singles = batches_of(data, batch, rng)
        rolls = batches_of(rollouts, roll_batch, rng) if rollouts else []
        total, err, count = 0.0, 0.0, 0
        for k, group in enumerate(singles):
            opt.zero_grad()
            pts = torch.tensor(np.stack([g[0] for g in group]), dtype=torch.float32)
            tgt = torch.tensor(np.stack([g[2] for g in group]), dtype=torch.float32)
            length = torch.tensor([g[1] for g in group], dtype=torch.float32)
            mask = torch.ones(pts.shape[:2], dtype=torch.bool)
            keep = keep_of(mask)
            pred = model(pts, length, keep)
            if base != "none":
                ruled, moves = rule_displacement(pts, length, keep, clearance if base == "rule-contact" else None)
                pred = pred + ruled
                if base == "rule-contact":
                    pred = torch.where(moves[:, None, None], pred, torch.zeros_like(pred))
            loss = (((pred - tgt) * POSITION_SCALE) ** 2).sum(-1)[keep].mean()
            if k < len(rolls):
                win = rolls[k]
                x = torch.tensor(np.stack([w[0] for w in win]), dtype=torch.float32)
                actions = torch.tensor(np.stack([w[1] for w in win]), dtype=torch.float32)
                after = torch.tensor(np.stack([w[2] for w in win]), dtype=torch.float32)  # (B, steps, N, 2)
                keep_r = keep_of(torch.ones(x.shape[:2], dtype=torch.bool))
                roll = 0.0
                for t in range(actions.shape[1]):
                    x = rigid_step(model, x, actions[:, t], keep_r, base, clearance)
                    roll = roll + (((x[..., :2] - after[:, t]) * POSITION_SCALE) ** 2).sum(-1)[keep_r].mean()
                loss = loss + rollout_weight * roll / actions.shape[1]
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item()
            with torch.no_grad():
                err += ((pred - tgt) ** 2).sum(-1).sqrt().sum().item()
                count += pred.shape[0] * pred.shape[1]
        if log and (epoch % 100 == 0 or epoch == epochs - 1):
            log(f"seed {seed} epoch {epoch}: loss {total / len(singles):.4f}, mean keypoint error {err / count * 1000:.1f} mm")
    return model


def train(folders, out, epochs=300, seed=0, weight_decay=1e-2, drop=0.3, members=1, rollout_steps=0,
          rollout_weight=1.0, disagreement=None, base="none", clearance=CLEARANCE, log=print):
    """Trains the push model on the episodes in `folders` and writes it to `out`: one network,
    or with `members` > 1 an ensemble, each member on its own resample (with replacement) of the
    episodes and its own seed; with `rollout_steps` > 1 each also learns from its own rollouts
    of that many consecutive pushes. `disagreement` (metadata the engine reads) weighs the
    members' disagreement in the planner's cost (the engine's default: 1). `base="rule"` trains
    corrections to the analytic push instead of the whole motion, `base="rule-contact"` those
    corrections only where the rule's pusher meets the object from `clearance` (metres) ahead of
    the push's start (metadata `base`, `clearance`)."""
    import torch

    if base not in BASES:
        raise SystemExit(f"learn-push: base '{base}': expected one of {', '.join(BASES)}")

    folders = [folders] if isinstance(folders, str) else list(folders)
    eps = episodes_of(folders)
    rng = np.random.default_rng(seed)
    tensors = {}
    for m in range(members):
        # Resampling whole episodes keeps a member's pushes and windows from the same draws.
        pick = np.arange(len(eps)) if members == 1 else rng.integers(0, len(eps), len(eps))
        chosen = [eps[i] for i in pick]
        data, rolls = transitions_of(chosen), windows_of(chosen, rollout_steps) if rollout_steps > 1 else []
        if not data:
            raise SystemExit(f"{folders}: no push transitions (episode_*.json from collect-push)")
        model = train_member(data, rolls, epochs, seed + m, weight_decay, drop, rollout_weight, log, base=base,
                             clearance=clearance)
        prefix = "" if members == 1 else f"member{m}."
        tensors.update({prefix + k: v for k, v in tensors_of(model).items()})
    extra = {} if disagreement is None else {"disagreement": float(disagreement)}
    if base == "rule-contact":
        extra["clearance"] = float(clearance)
    write_safetensors(out, tensors, {**extra, "base": base, "members": members, "rollout_steps": rollout_steps, "epochs": epochs, "seed": seed,
                                     "episodes": len(eps), "source": ",".join(folders),
                                     "torch": torch.__version__})


# The fixture's second clearance: some of its pushes meet their block less far ahead, some more.
FIXTURE_CLEARANCE = 0.08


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
    # The analytic push and a correction to it (`rule_push`, `rigid_step(base="rule")`, and
    # `"rule-contact"`) on random blocks: pushes that hit off-centre, past the cap, that miss,
    # and from inside.
    for case, n in enumerate([1, 4, 12, 30, 30, 40]):
        centre = rng.uniform([0.3, -0.1], [0.5, 0.1])
        size = rng.uniform(0.02, 0.06, 2)
        pts = np.concatenate([centre + rng.uniform(-size, size, (n, 2)), np.full((n, 1), 0.02)], 1).astype(np.float32)
        angle = rng.uniform(-math.pi, math.pi)
        d = np.array([math.cos(angle), math.sin(angle)])
        offset = {4: 0.2, 5: 0.0}.get(case, rng.uniform(-0.02, 0.02))
        back = 0.0 if case == 5 else 0.1
        start = centre - d * back + np.array([-d[1], d[0]]) * offset
        action = np.concatenate([start, start + d * rng.uniform(0.05, 0.3)]).astype(np.float32)
        x, a = torch.tensor(pts)[None], torch.tensor(action)[None]
        mask = torch.ones(1, n, dtype=torch.bool)
        with torch.no_grad():
            tensors[f"rule{case}.points"] = pts
            tensors[f"rule{case}.action"] = action
            tensors[f"rule{case}.after"] = rule_push(x, a, mask)[0, :, :2].numpy().astype(np.float32)
            tensors[f"rule{case}.corrected"] = rigid_step(model, x, a, mask, "rule")[0, :, :2].numpy().astype(np.float32)
            # Only on contact, from the start (clearance 0) and from FIXTURE_CLEARANCE ahead of it.
            tensors[f"rule{case}.contact"] = rigid_step(model, x, a, mask, "rule-contact", 0.0)[0, :, :2].numpy().astype(np.float32)
            tensors[f"rule{case}.clear"] = rigid_step(model, x, a, mask, "rule-contact", FIXTURE_CLEARANCE)[0, :, :2].numpy().astype(np.float32)
    write_safetensors(out, tensors, {"torch": torch.__version__, "seed": seed, "clearance": FIXTURE_CLEARANCE})
