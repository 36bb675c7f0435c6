"""Collect Debris (supplement Table 1; issue 27, part 2): a pile of 30-100 almond-sized pieces
pushed into a goal region by pushes the MPC plans on the pile's particles
(`d3fields.plan_pile`: the Chamfer cost, and the sweep model or the learned one, the sweep
corrected by a network trained on recorded pile pushes, `d3fields.sim.pile_learn`).

Each step the four ring cameras' noisy depth is fused by the engine, and the pile's particles
are the points of a 5 mm grid 3 mm above the table, inside the workspace, that the fused
distance puts 2 mm inside something (the pieces are 8 mm tall, the table's surface 3 mm below:
no masks, no labels), at most 400 of them at random. The goal's particles are the goal image's piece pixels, back-projected from
the reference camera onto the plane of the pieces' middles. The MPC plans three pushes and the
simulator's pusher executes the first; the episode ends when no plan predicts a gain over doing
nothing, or after `budget` pushes.

Scores (the paper's): the fraction of pieces whose centre lies inside the goal region (the
disc the goal pile was scattered in, grown by a piece's half length) and the IoU of the pieces'
footprint in the reference camera (their mask grown by 1 cm) with the goal image's. Success:
at least 80 % inside."""

import json
import math
import os
import time

import numpy as np
import pybullet as pb

import d3fields

from .world import World

# An almond: 1.6 x 1.0 x 0.8 cm, 1.2 g.
PIECE_HALF = (0.008, 0.005, 0.004)
PIECE_MASS = 0.0012
# The pusher's half width (a 6 cm spatula) and longest push, as the planner assumes.
HALF_WIDTH = 0.03
MAX_PUSH = 0.2
# The share of the goal disc the pieces' footprints cover.
PACKING = 0.4
# Where particles are looked for: a 5 mm grid 3 mm above the table over this square.
GRID_STEP = 0.005
GRID_HEIGHT = 0.003
GRID_HALF = 0.3
# Inside something: the fused distance below this (m). A piece's interior at that height reads
# about -7 mm, the bare table +3 mm give or take the depth noise (1.5 mm at the ring's range).
INSIDE = -0.002
# Particles and goal particles the planner gets, at most (a random subset beyond): the cost is
# their product per sample.
MAX_PARTICLES = 400
SUCCESS = 0.8
# Pushes each plan looks ahead; the loop executes the first and replans. One gathers better than
# three (seeds 0-19: 15/20 against 12/20 with the sweep, 19/20 against 8/20 learned).
HORIZON = 1
# The pile model the task plans with (`d3fields.plan_pile`): the shipped learned one (trained
# on single pushes and three rounds of its own rollouts), 39/40 seeds over 0-19 and 100-119 at
# one push ahead against the sweep's 32/40.
MODEL = "learned"
# The episode ends when the best plan predicts less than this share of the cost saved.
MIN_GAIN = 0.02
# The pile's footprint for the IoU: each mask grown by this many reference pixels (1 cm), so the
# score compares where the pile is, not where each piece of two random scatterings lies.
FOOTPRINT_PX = 6


def grown(mask, r=FOOTPRINT_PX):
    """`mask` dilated by a (2r + 1)-pixel square."""
    h, w = mask.shape
    p = np.pad(mask, r)
    out = np.zeros_like(mask)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out |= p[dy:dy + h, dx:dx + w]
    return out


def goal_radius(n):
    """The radius of the disc `n` pieces cover at PACKING."""
    return math.sqrt(n * 4 * PIECE_HALF[0] * PIECE_HALF[1] / (PACKING * math.pi))


def scatter(rng, n, centre, radius):
    """`n` (x, y, yaw) uniformly in a disc."""
    r = radius * np.sqrt(rng.random(n))
    t = rng.uniform(0, 2 * math.pi, n)
    return np.stack([centre[0] + r * np.cos(t), centre[1] + r * np.sin(t), rng.uniform(0, math.pi, n)], 1)


class Debris:
    """A tabletop with a pile of pieces, the ring cameras and the reference camera."""

    def __init__(self, seed, pieces=None):
        self.rng = np.random.default_rng(seed)
        self.n = int(pieces if pieces is not None else self.rng.integers(30, 101))
        self.world = World([], [], seed=seed)
        c = self.world.client
        self.radius = goal_radius(self.n)
        a = self.rng.uniform(0, 2 * math.pi)
        self.goal_centre = np.array([0.08 * math.cos(a), 0.08 * math.sin(a)])
        away = self.rng.uniform(0.12, 0.18)
        b = a + math.pi + self.rng.uniform(-0.6, 0.6)
        start_centre = self.goal_centre + away * np.array([math.cos(b), math.sin(b)])
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=PIECE_HALF, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=PIECE_HALF, rgbaColor=[0.6, 0.4, 0.22, 1],
                                   physicsClientId=c)
        self.pieces = []
        for x, y, yaw in scatter(self.rng, self.n, start_centre, 1.2 * self.radius):
            body = pb.createMultiBody(PIECE_MASS, col, vis, [x, y, PIECE_HALF[2] + 0.001],
                                      pb.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c)
            pb.changeDynamics(body, -1, lateralFriction=0.5, physicsClientId=c)
            self.pieces.append(body)
        self.world.settle()
        self.goal_layout = scatter(self.rng, self.n, self.goal_centre, self.radius)

    def close(self):
        self.world.close()

    def centres(self):
        """(n, 2) piece centres on the table."""
        c = self.world.client
        return np.array([pb.getBasePositionAndOrientation(b, physicsClientId=c)[0][:2] for b in self.pieces])

    def reference_mask(self):
        _, _, seg = self.world.reference.render(self.world.client)
        return np.isin(seg, self.pieces)

    def goal(self):
        """The goal image's piece mask and its particles (G, 2): the pieces put at the goal
        layout, rendered by the reference camera, put back."""
        c = self.world.client
        saved = [pb.getBasePositionAndOrientation(b, physicsClientId=c) for b in self.pieces]
        for body, (x, y, yaw) in zip(self.pieces, self.goal_layout):
            pb.resetBasePositionAndOrientation(body, [x, y, PIECE_HALF[2] + 0.001],
                                               pb.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c)
        mask = self.reference_mask()
        for body, (pos, orn) in zip(self.pieces, saved):
            pb.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=c)
            pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        return mask, self.table_points(mask)

    def table_points(self, mask, every=3):
        """The reference camera's `mask` pixels (every `every`-th row and column) on the plane
        of the pieces' middles."""
        cam = self.world.reference
        v, u = np.nonzero(mask[::every, ::every])
        v, u = v * every, u * every
        fx, fy, cx, cy = cam.K
        r, t = cam.world_to_camera[:3, :3], cam.world_to_camera[:3, 3]
        rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, np.float64)], 1) @ r  # world directions
        origin = -(r.T @ t)
        s = (PIECE_HALF[2] - origin[2]) / rays[:, 2]
        return (origin[None, :2] + s[:, None] * rays[:, :2]).astype(np.float32)

    def particles(self, engine):
        """The pile's particles from the fused field (module doc), at most MAX_PARTICLES."""
        views = []
        for cam in self.world.cameras:
            rgb, z, _ = cam.render(self.world.client)
            views.append({"depth": self.world._noisy(z), "K": cam.K, "world_to_camera": cam.world_to_camera,
                          "color": rgb})
        field = engine.fuse(d3fields.Frame.from_arrays(views))
        g = np.arange(-GRID_HALF, GRID_HALF + 1e-9, GRID_STEP, dtype=np.float32)
        xx, yy = np.meshgrid(g, g)
        points = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, GRID_HEIGHT, np.float32)], 1)
        out = field.query(points, outputs=["dist", "valid"])
        inside = out["valid"] & (out["dist"] < INSIDE)
        found = points[inside, :2]
        if len(found) > MAX_PARTICLES:
            found = found[self.rng.choice(len(found), MAX_PARTICLES, replace=False)]
        return np.ascontiguousarray(found, np.float32)

    def score(self, goal_mask):
        d = np.linalg.norm(self.centres() - self.goal_centre, axis=1)
        inside = float(np.mean(d <= self.radius + PIECE_HALF[0]))
        now, goal = grown(self.reference_mask()), grown(goal_mask)
        union = np.logical_or(now, goal).sum()
        return inside, float(np.logical_and(now, goal).sum() / max(union, 1))


def episode(seed, engine, budget=15, samples=1024, iterations=20, pieces=None, model=MODEL, record=None,
            horizon=HORIZON):
    """One Collect Debris episode: {"seed", "pieces", "pushes", "inside", "iou", "success",
    "steps": per push {"particles", "predicted_cost", "start_cost", "inside", "iou"},
    "plan_ms" (mean)}. `model` names the pile model (`d3fields.plan_pile`), `horizon` the pushes
    each plan looks ahead (the first is executed, then the loop replans); with `record` (a
    folder) the pushes executed are saved as `pile_learn` records them (record/pile_{seed}.npz),
    so the planner's own pushes can train the model."""
    from .pile_learn import poses, record as save_record

    world = Debris(seed, pieces)
    before, after, executed = [], [], []
    try:
        goal_mask, goal = world.goal()
        if len(goal) > MAX_PARTICLES:
            goal = goal[world.rng.choice(len(goal), MAX_PARTICLES, replace=False)]
        steps, plan_ms = [], []
        for k in range(budget):
            particles = world.particles(engine)
            if len(particles) == 0:
                break
            t0 = time.perf_counter()
            plan = d3fields.plan_pile(engine, particles, goal, samples=samples, horizon=horizon, iterations=iterations,
                                      seed=seed * 1000 + k, max_length=MAX_PUSH, half_width=HALF_WIDTH, model=model)
            plan_ms.append((time.perf_counter() - t0) * 1e3)
            if not plan["cost"] < (1 - MIN_GAIN) * plan["start_cost"]:
                break
            a = plan["actions"][0]
            before.append(poses(world))
            world.world.push(a[:2], a[2:], half_width=HALF_WIDTH)
            after.append(poses(world))
            executed.append(a)
            inside, iou = world.score(goal_mask)
            steps.append({"particles": int(len(particles)), "predicted_cost": float(plan["cost"]),
                          "start_cost": float(plan["start_cost"]), "inside": inside, "iou": iou})
            if inside >= 0.95:
                break
        inside, iou = world.score(goal_mask)
        if record and executed:
            os.makedirs(record, exist_ok=True)
            save_record(os.path.join(record, f"pile_{seed}.npz"), before, after, executed)
        return {"seed": seed, "pieces": world.n, "pushes": len(steps), "inside": inside, "iou": iou,
                "success": inside >= SUCCESS, "steps": steps,
                "plan_ms": float(np.mean(plan_ms)) if plan_ms else 0.0}
    finally:
        world.close()


def run_debris(seeds, out=None, backend="cpu", budget=15, samples=1024, iterations=20, model=MODEL, record=None,
               horizon=HORIZON):
    """Collect Debris over `seeds` with the pile model `model`; writes `out`/debris.json when
    `out` is given (and the executed pushes into `record`, as `episode`)."""
    engine = d3fields.Engine(backend)
    episodes = [episode(s, engine, budget=budget, samples=samples, iterations=iterations, model=model, record=record,
                        horizon=horizon) for s in seeds]
    result = {
        "task": "collect-debris",
        "model": model,
        "horizon": horizon,
        "success_rate": float(np.mean([e["success"] for e in episodes])),
        "inside_mean": float(np.mean([e["inside"] for e in episodes])),
        "iou_mean": float(np.mean([e["iou"] for e in episodes])),
        "pushes_mean": float(np.mean([e["pushes"] for e in episodes])),
        "episodes": episodes,
    }
    if out:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "debris.json"), "w") as f:
            json.dump(result, f, indent=1)
    return result
