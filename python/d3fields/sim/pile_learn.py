"""The learned pile model (issue 27, part 2): push data recorded in the Collect Debris scene, the
network of `kernel::pile` (src/kernel/pile.rs documents the model and the weights' layout) in
PyTorch, trained to correct the sweep's prediction of every particle, and saved as safetensors
for the engine.

`python -m d3fields.sim collect-pile --episodes N --seed S --out DIR` records push episodes on
random piles (DIR/pile_{seed}.npz: the pieces' poses before and after every push, and the
pushes); `python -m d3fields.sim learn-pile DIR... --out MODEL` trains (needs PyTorch, the
`learn` extra); `python -m d3fields.sim pile-net-fixture OUT` writes random weights, inputs and
this module's outputs, which the Rust tests hold the engine's step equal to.

The particles are made as the task makes them from the fused field, from the true poses: the
points of the field's 5 mm grid 3 mm above the table that lie inside a piece's footprint shrunk by
2 mm (the fused distance must read 2 mm inside), at most 400 at random. A particle follows its
piece's rigid motion, so every particle has a true position after the push.
"""

import glob
import math
import os

import numpy as np

from d3fields.files import write_atomic

from .debris import (GRID_HALF, GRID_HEIGHT, GRID_STEP, HALF_WIDTH, INSIDE, MAX_PARTICLES, MAX_PUSH, PIECE_HALF,
                     Debris)

# `kernel::pile`'s learned model: hidden width, inputs, neighbour radius, the margin around the
# swept band where particles are corrected, the position scale, the neighbour count scale and the
# shortest push.
HIDDEN, INPUTS, RADIUS, MARGIN, SCALE, COUNT_SCALE, MIN_PUSH = 16, 8, 0.01, 0.03, 20.0, 16.0, 1e-6
TENSORS = [("l1.weight", (HIDDEN, INPUTS)), ("l1.bias", (HIDDEN,)), ("l2.weight", (HIDDEN, HIDDEN)),
           ("l2.bias", (HIDDEN,)), ("l3.weight", (2, HIDDEN)), ("l3.bias", (2,))]


# ----------------------------------------------------------------------------------------------
# Data


def piece_points(position, orientation):
    """The field-grid points 3 mm above the table inside a piece's footprint shrunk by the
    field's inside margin: (k, 2) world x, y."""
    import pybullet as pb

    inset = -INSIDE
    hx, hy = PIECE_HALF[0] - inset, PIECE_HALF[1] - inset
    r = np.array(pb.getMatrixFromQuaternion(orientation)).reshape(3, 3)
    reach = PIECE_HALF[0] + GRID_STEP
    lo = np.floor((np.array(position[:2]) - reach + GRID_HALF) / GRID_STEP).astype(int)
    hi = np.ceil((np.array(position[:2]) + reach + GRID_HALF) / GRID_STEP).astype(int)
    gx = np.arange(lo[0], hi[0] + 1) * GRID_STEP - GRID_HALF
    gy = np.arange(lo[1], hi[1] + 1) * GRID_STEP - GRID_HALF
    xx, yy = np.meshgrid(gx, gy)
    pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, GRID_HEIGHT)], 1)
    local = (pts - np.asarray(position)) @ r  # rows: r^T (p - c)
    keep = (np.abs(local[:, 0]) <= hx) & (np.abs(local[:, 1]) <= hy) & (np.abs(local[:, 2]) <= PIECE_HALF[2])
    return pts[keep, :2]


def particles_of(before, after, rng, most=MAX_PARTICLES):
    """Particles before a push and where their pieces' rigid motions put them after it:
    two (P, 2) float32 arrays. `before`, `after`: (n, 7) piece poses (position, quaternion)."""
    s, ends = tracks_of(before, [after], rng, most)
    return s, ends[0]


def tracks_of(before, afters, rng, most=MAX_PARTICLES):
    """Particles on the pieces at poses `before` and where their pieces' rigid motions put them
    at each of `afters` (T poses of the same pieces, such as an episode's after every push):
    (P, 2) and (T, P, 2) float32 arrays, the same particles throughout."""
    import pybullet as pb

    starts, ends = [], []
    for k, b in enumerate(before):
        pts = piece_points(b[:3], b[3:])
        if len(pts) == 0:
            continue
        rb = np.array(pb.getMatrixFromQuaternion(b[3:])).reshape(3, 3)
        p3 = np.concatenate([pts, np.full((len(pts), 1), GRID_HEIGHT)], 1)
        moved = []
        for after in afters:
            a = after[k]
            ra = np.array(pb.getMatrixFromQuaternion(a[3:])).reshape(3, 3)
            moved.append(((p3 - b[:3]) @ rb @ ra.T + a[:3])[:, :2])
        starts.append(pts)
        ends.append(np.stack(moved) if moved else np.zeros((0, len(pts), 2)))
    if not starts:
        return np.zeros((0, 2), np.float32), np.zeros((len(afters), 0, 2), np.float32)
    s, e = np.concatenate(starts), np.concatenate(ends, axis=1)
    if len(s) > most:
        keep = rng.choice(len(s), most, replace=False)
        s, e = s[keep], e[:, keep]
    return s.astype(np.float32), e.astype(np.float32)


def poses(world):
    import pybullet as pb

    c = world.world.client
    return np.array([[*p, *q] for p, q in (pb.getBasePositionAndOrientation(b, physicsClientId=c)
                                           for b in world.pieces)])


def planner_like_push(rng, centres, goal):
    """A push of the kind the planner makes: from behind a part of the pile, through it, roughly
    towards the goal (a quarter of them in any direction), 6-20 cm long."""
    target = centres[rng.integers(len(centres))] if rng.random() < 0.5 else centres.mean(0)
    to_goal = goal - target
    angle = math.atan2(to_goal[1], to_goal[0]) + rng.normal(0, 0.4)
    if rng.random() < 0.25:
        angle = rng.uniform(0, 2 * math.pi)
    d = np.array([math.cos(angle), math.sin(angle)])
    side = np.array([-d[1], d[0]]) * rng.uniform(-0.04, 0.04)
    start = target - d * rng.uniform(0.02, 0.08) + side
    return np.concatenate([start, start + d * rng.uniform(0.06, MAX_PUSH)]).astype(np.float32)


def collect_pile(episodes, seed, out, pushes=6):
    """Records `episodes` random pile episodes of `pushes` pushes each (seeds `seed`, `seed + 1`,
    ...) into `out`/pile_{seed}.npz: `before`, `after` (pushes, n, 7) piece poses, `actions`
    (pushes, 4)."""
    os.makedirs(out, exist_ok=True)
    for s in range(seed, seed + episodes):
        world = Debris(s)
        rng = np.random.default_rng(s + 7_000_003)
        try:
            before, after, actions = [], [], []
            for _ in range(pushes):
                p0 = poses(world)
                a = planner_like_push(rng, p0[:, :2], world.goal_centre)
                world.world.push(a[:2], a[2:], half_width=HALF_WIDTH)
                before.append(p0)
                after.append(poses(world))
                actions.append(a)
            record(os.path.join(out, f"pile_{s}.npz"), before, after, actions)
        finally:
            world.close()
        print(f"pile episode {s}: {world.n} pieces", flush=True)


def record(path, before, after, actions):
    import io

    buf = io.BytesIO()
    np.savez(buf, before=np.array(before), after=np.array(after), actions=np.array(actions, np.float32))
    write_atomic(path, buf.getvalue())


def episodes_of(folders):
    """Every recorded episode: a dict of `before`, `after` (pushes, n, 7) and `actions`."""
    out = []
    for folder in folders:
        for path in sorted(glob.glob(os.path.join(folder, "pile_*.npz"))):
            d = np.load(path)
            out.append({k: d[k] for k in ("before", "after", "actions")})
    return out


def transitions_of(episodes, rng):
    """Every push of `episodes` as (particles, next particles, action)."""
    out = []
    for e in episodes:
        for b, a, act in zip(e["before"], e["after"], e["actions"]):
            s, t = particles_of(b, a, rng)
            if len(s):
                out.append((s, t, act))
    return out


# ----------------------------------------------------------------------------------------------
# The model (numpy for the step's geometry, torch for the network)


def sweep_features(particles, action, max_length=MAX_PUSH, half_width=HALF_WIDTH):
    """The sweep's result, the network's inputs and which particles it corrects, with the
    push's frame: (swept (P, 2), inputs (P, INPUTS), near (P,), d, right); None for a push too
    short to have a direction. As `kernel::pile::learned_step` computes them, in float32."""
    p = np.asarray(particles, np.float32)
    start = np.asarray(action[:2], np.float32)
    delta = np.asarray(action[2:], np.float32) - start
    length = np.float32(math.sqrt(float(delta[0] * delta[0] + delta[1] * delta[1])))
    if not length > MIN_PUSH:
        return None
    d = (delta / length).astype(np.float32)
    L = np.float32(min(length, np.float32(max_length)))
    r = p - start
    along = r[:, 0] * d[0] + r[:, 1] * d[1]
    across = r[:, 0] * d[1] - r[:, 1] * d[0]
    swept = (np.abs(across) <= np.float32(half_width)) & (along >= 0) & (along < L)
    q = p.copy()
    q[swept] = p[swept] + d[None, :] * (L - along[swept])[:, None]
    u = np.where(swept, np.float32(0), along - L).astype(np.float32)
    margin, band = np.float32(MARGIN), np.float32(half_width) + np.float32(MARGIN)
    near = (u >= -(L + margin)) & (u <= margin) & (np.abs(across) <= band)
    dq = q[None, :, :] - q[:, None, :]  # dq[i, j] = q_j - q_i
    dist2 = dq[..., 0] * dq[..., 0] + dq[..., 1] * dq[..., 1]
    adj = dist2 < np.float32(RADIUS) * np.float32(RADIUS)
    np.fill_diagonal(adj, False)
    du = dq[..., 0] * d[0] + dq[..., 1] * d[1]
    dv = dq[..., 0] * d[1] - dq[..., 1] * d[0]
    n = adj.sum(1).astype(np.float32)
    su = np.where(adj, du, 0).sum(1, dtype=np.float32)
    sv = np.where(adj, dv, 0).sum(1, dtype=np.float32)
    k = np.maximum(n, 1)
    x = np.stack([u * SCALE, across * SCALE, along * SCALE, np.full_like(u, L * SCALE), swept.astype(np.float32),
                  n / COUNT_SCALE, su / k * SCALE, sv / k * SCALE], 1).astype(np.float32)
    return q, x, near, d, np.array([d[1], -d[0]], np.float32)


def pile_net():
    import torch
    from torch import nn

    class PileNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.l1, self.l2, self.l3 = nn.Linear(INPUTS, HIDDEN), nn.Linear(HIDDEN, HIDDEN), nn.Linear(HIDDEN, 2)
            nn.init.zeros_(self.l3.weight)
            nn.init.zeros_(self.l3.bias)

        def forward(self, x):
            """inputs (..., INPUTS) -> the correction (..., 2) in the push frame, in SCALE units."""
            return self.l3(torch.relu(self.l2(torch.relu(self.l1(x)))))

    return PileNet()


def tensors_of(model):
    sd = {k: v.detach().cpu().numpy().astype("<f4") for k, v in model.state_dict().items()}
    return {name: sd[name].reshape(shape) for name, shape in TENSORS}


def numpy_step(weights, particles, action):
    """One learned step in numpy float32 (the reference the fixture records)."""
    f = sweep_features(particles, action)
    if f is None:
        return np.asarray(particles, np.float32).copy()
    q, x, near, d, right = f
    h = np.maximum(x @ weights["l1.weight"].T + weights["l1.bias"], 0)
    h = np.maximum(h @ weights["l2.weight"].T + weights["l2.bias"], 0)
    c = (h @ weights["l3.weight"].T + weights["l3.bias"]) / np.float32(SCALE)
    move = c[:, :1] * d[None, :] + c[:, 1:] * right[None, :]
    return np.where(near[:, None], q + move, q).astype(np.float32)


def examples_of(transitions):
    """Training rows: the inputs of every corrected particle and its true correction in the
    push frame (SCALE units), with the sweep's own error for comparison."""
    xs, ys = [], []
    for s, e, a in transitions:
        row = example_rows(s, e, a)
        if row is not None:
            xs.append(row[0])
            ys.append(row[1])
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32)


def example_rows(particles, truth, action):
    """The inputs of the particles a push corrects, from `particles`, and the corrections in the
    push frame (SCALE units) that would put them at `truth`; None for a push too short."""
    f = sweep_features(particles, action)
    if f is None:
        return None
    q, x, near, d, right = f
    err = truth - q
    return x[near], np.stack([err @ d, err @ right], 1)[near] * SCALE


def rollout_examples(weights, episodes, rng):
    """Training rows from the model's own rollouts (Data as Demonstrator, Venkatraman et al.
    2015): each episode's particles are moved push after push by the model (`weights`), and
    at every push after the first the rows pair the inputs at the predicted particles with the
    correction that puts them where their pieces truly went. A model trained on single pushes
    only ever sees true states; in a plan it starts from its own predictions."""
    xs, ys = [], []
    for e in episodes:
        s, truths = tracks_of(e["before"][0], e["after"], rng)
        p = s
        for t, a in enumerate(e["actions"]):
            if t > 0 and len(p):
                row = example_rows(p, truths[t], a)
                if row is not None:
                    xs.append(row[0])
                    ys.append(row[1])
            p = numpy_step(weights, p, a)
    if not xs:
        return np.zeros((0, INPUTS), np.float32), np.zeros((0, 2), np.float32)
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32)


def train(folders, out, epochs=60, seed=0, held_out=0.15, rounds=0, log=print):
    """Trains the pile network on the recorded episodes in `folders` (a share `held_out` of the
    episodes kept apart), writes `out` (safetensors) and returns the held-out errors
    (`held_out_errors`). With `rounds`, the network is trained again that many times, each on
    the single pushes plus the rows of every earlier round's rollouts (`rollout_examples`)."""
    episodes = episodes_of(folders)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(episodes))
    cut = max(1, int(len(episodes) * held_out))
    test, train_set = [episodes[i] for i in order[:cut]], [episodes[i] for i in order[cut:]]
    x, y = examples_of(transitions_of(train_set, rng))
    weights = fit(x, y, epochs, seed, log)
    for r in range(1, rounds + 1):
        rx, ry = rollout_examples(weights, train_set, rng)
        x, y = np.concatenate([x, rx]), np.concatenate([y, ry])
        log(f"round {r}: {len(rx)} rows from the model's rollouts, {len(x)} in all")
        weights = fit(x, y, epochs, seed, log)
    errors = held_out_errors(weights, test, np.random.default_rng(seed + 1))
    pushes = sum(len(e["actions"]) for e in train_set)
    from .learn import write_safetensors

    write_safetensors(out, weights, {"model": "pile-sweep-correction", "episodes": len(train_set), "pushes": pushes,
                                     "epochs": epochs, "seed": seed, "rollout_rounds": rounds,
                                     **{f"held_out_{k}": f"{v:.3f}" for k, v in errors.items()}})
    log(f"trained on {pushes} pushes of {len(train_set)} episodes; held out ({len(test)} episodes): "
        + ", ".join(f"{k} {v:.2f}" for k, v in errors.items()))
    return errors


def fit(x, y, epochs, seed, log):
    """A fresh network trained on rows `x`, `y` (Adam, cosine schedule, L1 loss): its tensors."""
    import torch

    torch.manual_seed(seed)
    model = pile_net()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3, weight_decay=1e-5)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    for epoch in range(epochs):
        perm = torch.randperm(len(xt))
        total = 0.0
        for i in range(0, len(xt), 512):
            idx = perm[i:i + 512]
            # The L1 loss: a heap's particles scatter about the mean; the median keeps the
            # prediction where most of them are.
            loss = (model(xt[idx]) - yt[idx]).abs().sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        sched.step()
        if epoch % 10 == 0 or epoch == epochs - 1:
            log(f"epoch {epoch}: L1 error of the corrected particles {total / len(xt) / SCALE * 1e3:.2f} mm")
    return tensors_of(model)


def rolled(weights, particles, actions):
    """`particles` after `actions` by the learned model (`weights`) or the sweep (None)."""
    p = np.asarray(particles, np.float32)
    for a in actions:
        if weights is None:
            f = sweep_features(p, a)
            p = p if f is None else f[0]
        else:
            p = numpy_step(weights, p, a)
    return p


def held_out_errors(weights, episodes, rng, horizon=5):
    """The particles' mean distance to their true positions (mm) after one push (every push of
    `episodes`) and after `horizon` pushes from an episode's start (the episodes that long),
    for the sweep and the learned model: {"sweep_1_mm", "learned_1_mm", "sweep_5_mm", ...}."""
    out = {}
    one = transitions_of(episodes, rng)
    for name, w in (("sweep", None), ("learned", weights)):
        out[f"{name}_1_mm"] = float(np.mean([np.linalg.norm(rolled(w, s, [a]) - t, axis=1).mean()
                                             for s, t, a in one]) * 1e3)
    long = [e for e in episodes if len(e["actions"]) >= horizon]
    starts = [particles_of(e["before"][0], e["after"][horizon - 1], rng) + (e["actions"][:horizon],) for e in long]
    for name, w in (("sweep", None), ("learned", weights)):
        if starts:
            out[f"{name}_{horizon}_mm"] = float(np.mean([np.linalg.norm(rolled(w, s, acts) - t, axis=1).mean()
                                                        for s, t, acts in starts]) * 1e3)
    return out


def fixture(out, seed=0):
    """Random weights, particles and pushes, and `numpy_step`'s results (torch not needed)."""
    from .learn import write_safetensors

    rng = np.random.default_rng(seed)
    weights = {name: (rng.standard_normal(shape) * (0.5 if len(shape) == 2 else 0.2)).astype(np.float32)
               for name, shape in TENSORS}
    tensors = dict(weights)
    cases = 0
    for k, n in enumerate([1, 7, 90, 400]):
        p = (rng.standard_normal((n, 2)) * 0.03).astype(np.float32)
        a = np.array([-0.06, rng.uniform(-0.01, 0.01), 0.12, rng.uniform(-0.02, 0.02)], np.float32)
        tensors[f"case{k}.particles"] = p
        tensors[f"case{k}.action"] = a
        tensors[f"case{k}.result"] = numpy_step(weights, p, a)
        cases += 1
    write_safetensors(out, tensors, {"cases": cases, "seed": seed})
