"""The closed loop: observe -> associate (first frame) -> track -> match the goal -> choose the
next object -> plan -> act -> observe again, until the engine finds every object placed or the
step budget runs out. Success is judged from the simulator's true poses, never from the
engine's estimates."""

import json
import math
import os
import time

import numpy as np

import d3fields

from . import images
from .tasks import TASKS, judge
from .world import WORKSPACE, World

# The engine counts an object as placed when the plan for it moves it less than this, half the
# success tolerances: the goal pixels pin a pose only to about a centimetre and several degrees
# (4-pixel descriptor cells, soft-argmax refined), and every re-place risks knocking the object.
PLACED_M = 0.01
PLACED_DEG = 7.5
# A place waits (the goal spot is taken) when another unplaced object's keypoints come within
# this of the planned keypoints (metres, on the table; neighbours in a tidy row are closer than
# 2 cm).
CLEARANCE_M = 0.01


def motion_of(transform, points):
    """(translation of the keypoints' centroid in metres, |yaw| in degrees) of a 4×4 transform."""
    t = np.asarray(transform, np.float64)
    c = np.asarray(points, np.float64).mean(0)
    moved = t[:3, :3] @ c + t[:3, 3]
    return float(np.linalg.norm((moved - c)[:2])), abs(math.degrees(math.atan2(t[1, 0], t[0, 0])))


def footprint_overlap(a, b, clearance=CLEARANCE_M):
    """Whether two keypoint sets (N, 3) come within `clearance` of each other on the table."""
    a, b = np.asarray(a)[:, :2], np.asarray(b)[:, :2]
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return bool(d.min() < clearance)


def translation(dx, dy):
    t = np.eye(4)
    t[0, 3], t[1, 3] = dx, dy
    return t


class Episode:
    """One seeded episode of a task; `run()` returns its result dict."""

    def __init__(self, task, seed, engine, out=None, keypoints=40, samples=1024, iterations=20, miss=0.0, false=0.0,
                 dynamics="analytic"):
        self.task = TASKS[task] if isinstance(task, str) else task
        self.seed = seed
        self.engine = engine
        self.out = out
        self.keypoints = keypoints
        self.samples, self.iterations = samples, iterations
        self.dynamics = dynamics
        self.labels, self.start, self.goal_poses = self.task.sample(seed)
        self.world = World(self.labels, self.start, seed=seed, miss=miss, false=false)
        self.log = []

    # --- perception -------------------------------------------------------------------------
    def perceive(self, first=False):
        frame, self.images = self.world.observe()
        t0 = time.perf_counter()
        if first:
            instances, consistent = d3fields.associate(frame, sorted(set(self.labels)), workspace=WORKSPACE)
            self.tracker = d3fields.Tracker(self.engine, consistent, instances, keypoints=self.keypoints)
            self.state = self.tracker.keypoints
        else:
            self.state = self.tracker.step(frame)
        self.matches = {m["id"]: m for m in d3fields.match_goal(self.engine, self.tracker, self.goal)}
        return (time.perf_counter() - t0) * 1e3

    def points(self, id):
        return next(s["points"] for s in self.state if s["id"] == id)

    # --- planning ---------------------------------------------------------------------------
    def plan(self, id, skill):
        return d3fields.plan(self.engine, self.tracker, self.goal, id, task=skill, samples=self.samples,
                             horizon=1, iterations=self.iterations, seed=self.seed * 1000 + len(self.log),
                             workspace=WORKSPACE, dynamics=self.dynamics if skill == "push" else "analytic")

    def choose(self):
        """The next action: (kind, id, plan or transform, planning ms) or None when every object
        is placed. Every object with a goal instance is planned; one whose plan barely moves it
        is placed. The others go by decreasing goal cost; one whose planned spot an unplaced
        object occupies waits (a placed one never blocks: it sits on its own goal); when every
        remaining object waits, the first one's blocker is set aside to a free spot."""
        t0 = time.perf_counter()
        pending = []
        for m in sorted(self.matches.values(), key=lambda m: -m["cost"]):
            if m["goal_mask_id"] is None:
                continue  # no goal instance for it: leave it
            p = self.plan(m["id"], self.task.skill)
            moved, turned = motion_of(p["object_transform"], p["keypoints"])
            if moved >= PLACED_M or turned >= PLACED_DEG:
                pending.append((m, p))
        t_plan = (time.perf_counter() - t0) * 1e3
        unplaced = {m["id"] for m, _ in pending}
        waiting = []
        for m, p in pending:
            if self.task.skill == "pick-place":
                blockers = [s["id"] for s in self.state if s["id"] in unplaced and s["id"] != m["id"]
                            and footprint_overlap(p["predicted_keypoints"], s["points"])]
                if blockers:
                    waiting.append((m, p, blockers))
                    continue
            return ("act", m["id"], p, t_plan)
        if waiting:
            m, p, blockers = waiting[0]
            return ("set-aside", blockers[0], self.free_spot(blockers[0], p["predicted_keypoints"]), t_plan)
        return None

    def free_spot(self, id, keep_clear):
        """A translation taking object `id` to a spot clear of every other object and of
        `keep_clear` (points), inside the task area."""
        pts = self.points(id)
        c = pts.mean(0)
        others = [s["points"] for s in self.state if s["id"] != id] + [np.asarray(keep_clear)]
        rng = np.random.default_rng(self.seed)
        for _ in range(500):
            x, y = rng.uniform(WORKSPACE[0][0] + 0.06, WORKSPACE[1][0] - 0.06, 2)
            moved = pts + np.array([x - c[0], y - c[1], 0.0])
            if not any(footprint_overlap(moved, o, 0.04) for o in others):
                return translation(x - c[0], y - c[1])
        return translation(0.0, 0.0)

    # --- acting -----------------------------------------------------------------------------
    def grasped(self, id):
        """The simulated object under an instance's keypoints (the robot grasps where the engine
        says the object is): the nearest within 6 cm of their centroid, else None."""
        c = self.points(id).mean(0)
        d = [math.hypot(self.world.pose(i)[0] - c[0], self.world.pose(i)[1] - c[1]) for i in range(len(self.labels))]
        i = int(np.argmin(d))
        return i if d[i] < 0.06 else None

    def act(self, kind, id, what):
        if kind == "set-aside" or self.task.skill == "pick-place":
            transform = what if kind == "set-aside" else np.asarray(what["object_transform"])
            body = self.grasped(id)
            if body is not None:
                self.world.pick_place(body, transform)
            self.tracker.apply_motion(id, transform)
        else:
            a = np.asarray(what["actions"][0], np.float64)
            start, end = a[:2], a[2:]
            length = np.linalg.norm(end - start)
            if length > 0.2:  # the push model's max_length
                end = start + (end - start) * 0.2 / length
            self.world.push(start, end)
            self.tracker.apply_motion(id, what["object_transform"])

    # --- pictures ---------------------------------------------------------------------------
    def draw(self, step, plan=None):
        if not self.out:
            return
        os.makedirs(self.out, exist_ok=True)
        tiles = []
        for cam, rgb in zip(self.world.cameras, self.images):
            img = rgb.copy()
            for s in self.state:
                uv, ok = cam.project(s["points"])
                for p in uv[ok]:
                    images.disc(img, p, 3, (0, 0, 0))
                    images.disc(img, p, 2, (0, 0, 0) if s["lost"] else images.instance_color(s["id"]))
            tiles.append(img)
        mosaic = np.concatenate([np.concatenate(tiles[:2], 1), np.concatenate(tiles[2:], 1)], 0)
        images.write_png(os.path.join(self.out, f"step_{step}_cameras.png"), mosaic)
        now = self.world.render_reference().astype(np.float32)
        ref = (0.5 * now + 0.5 * self.goal_rgb.astype(np.float32)).astype(np.uint8)
        cam = self.world.reference
        for s in self.state:
            uv, ok = cam.project(s["points"])
            for p in uv[ok]:
                images.disc(ref, p, 3, (0, 0, 0))
                images.disc(ref, p, 2, images.instance_color(s["id"]))
        if plan is not None:
            for p in plan["goal_pixels"]:
                images.disc(ref, p, 2, (255, 255, 0))
            uv, ok = cam.project(plan["predicted_keypoints"])
            for p in uv[ok]:
                images.cross(ref, p, 3, (255, 255, 255))
        images.write_png(os.path.join(self.out, f"step_{step}_reference.png"), ref)

    # --- the loop ---------------------------------------------------------------------------
    def run(self):
        try:
            self.goal, self.goal_rgb = self.world.goal(self.goal_poses)
            budget = self.task.budget * len(self.labels)
            timings = [self.perceive(first=True)]
            steps = 0
            while steps < budget:
                choice = self.choose()
                if choice is None:
                    break
                kind, id, what, t_plan = choice
                timings[-1] += t_plan
                self.draw(steps, what if kind == "act" else None)
                self.act(kind, id, what)
                entry = {"step": steps, "action": kind, "instance": id}
                if kind == "act":
                    moved, turned = motion_of(what["object_transform"], what["keypoints"])
                    entry.update(planned_move_m=round(moved, 4), planned_turn_deg=round(turned, 1),
                                 cost=round(float(self.matches[id]["cost"]), 1), planned_cost=round(float(what["cost"][-1]), 1))
                self.log.append(entry)
                steps += 1
                timings.append(self.perceive())
            self.draw(steps)
            objects = judge(self.labels, [self.world.pose(i) for i in range(len(self.labels))], self.goal_poses)
            return {
                "seed": self.seed,
                "success": all(o["success"] for o in objects),
                "steps": steps,
                "objects": objects,
                "actions": self.log,
                "planning_step_ms": {"mean": round(float(np.mean(timings)), 1), "max": round(float(np.max(timings)), 1)},
            }
        finally:
            self.world.close()


def run(task, seeds, out=None, backend="cpu", log=print, **options):
    """Runs `task` on every seed; returns (and writes to `out/results.json`) {"task",
    "success_rate", "episodes": [...]}. Step images go to `out/seed_{seed}/`."""
    engine = d3fields.Engine(backend)
    episodes = []
    for seed in seeds:
        t0 = time.perf_counter()
        ep = Episode(task, seed, engine, out=os.path.join(out, f"seed_{seed}") if out else None, **options).run()
        ep["wall_s"] = round(time.perf_counter() - t0, 1)
        episodes.append(ep)
        if log:
            errs = ", ".join(f"{o['label']} {o['position_error_m'] * 100:.1f} cm {o['yaw_error_deg']:.0f}°" for o in ep["objects"])
            log(f"{task} seed {seed}: {'success' if ep['success'] else 'failure'} in {ep['steps']} steps ({errs})")
    result = {
        "task": task,
        "success_rate": sum(e["success"] for e in episodes) / max(len(episodes), 1),
        "episodes": episodes,
    }
    if out:
        os.makedirs(out, exist_ok=True)
        path = os.path.join(out, "results.json")
        tmp = os.path.join(out, f".results.json.partial-{os.getpid()}")
        with open(tmp, "w") as f:
            json.dump(result, f, indent=1)
        os.replace(tmp, path)
    return result
