"""The closed loop in the simulator: the world observes, a `d3fields.Rearranger` session decides
(association on the first frame, tracking after, one goal match per observation, the policy
that picks the next object), the simulated robot acts and reports, until the session answers
"done" or the step budget runs out. This file holds only the world, the executor and the
pictures; success is judged from the simulator's true poses, never from the engine's
estimates."""

import json
import math
import os
import time

import numpy as np

import d3fields
from d3fields.files import write_atomic

from . import images, score
from .tasks import TASKS, judge
from .robot import Ideal, Panda
from .world import WORKSPACE, World, instance_of, label_of

ROBOTS = {"panda": Panda, "ideal": Ideal}

class Episode:
    """One seeded episode of a task; `run()` returns its result dict."""

    def __init__(self, task, seed, engine, out=None, keypoints=40, samples=1024, iterations=20, miss=0.0, false=0.0,
                 dynamics="analytic", robot="panda", reacquire=True, features=None, descriptors="fused",
                 correspondence=True, confirm_placed=None, reacquire_pushed=None):
        self.task = TASKS[task] if isinstance(task, str) else task
        self.seed = seed
        self.engine = engine
        self.out = out
        self.keypoints = keypoints
        self.samples, self.iterations = samples, iterations
        self.dynamics = dynamics
        self.reacquire = reacquire
        # None: the library's defaults (`Policy::confirm_placed`, `Policy::reacquire_pushed`)
        self.confirm_placed, self.reacquire_pushed = confirm_placed, reacquire_pushed
        # "fused": the goal match uses the field's descriptors; "raw": the RGBD+DINOv2 ablation's.
        self.descriptors = descriptors
        self.score_correspondence = correspondence  # off where another run of the seed scores it
        # `labels` are the objects' names (CATALOG keys or category instances); the goal image
        # shows `goal_names` (other instances of the same categories for the Table 1 tasks).
        self.labels, self.start, self.goal_poses, self.goal_names = self.task.sample(seed)
        # `features`: None for the stand-in descriptors; a d3fields.Dinov2 (`--features
        # dinov2:PATH`), whose maps the session computes from every observation on its engine
        # (on a GPU they never leave the device); or any callable (rgb uint8) -> (h, w, C) map,
        # computed here on the host. The goal image's map, and the views' maps that the
        # correspondence score and the RGBD+DINOv2 ablation read, come to the host either way.
        self.model = features if isinstance(features, d3fields.Dinov2) else None
        if self.model is not None:
            features = lambda rgb: engine.features([rgb], self.model)[0]  # noqa: E731
        self.on_device = self.model is not None and descriptors == "fused"
        self.features = features
        self.world = World(self.labels, self.start, seed=seed, miss=miss, false=false, features=features,
                           maps=not self.on_device)
        self.robot = ROBOTS[robot](self.world.client)
        self.log = []
        # Every push as the engine saw it (`collect.loop_episode` records them for training):
        # (keypoints before, lost before, start, end, keypoints after, lost after, and the
        # pushed object's true poses (x, y, yaw) before and after, for evaluation only).
        self.pushes = []

    # --- perception -------------------------------------------------------------------------
    def perceive(self):
        frame, self.images = self.world.observe()
        self.frame = frame
        seen = self.session.observe(frame)
        self.state = seen["objects"]
        return seen["time_ms"]

    def points(self, id):
        return next(s["points"] for s in self.state if s["id"] == id)

    # --- acting -----------------------------------------------------------------------------
    def grasped(self, id):
        """The simulated object under an instance's keypoints (the robot grasps where the engine
        says the object is): the nearest within 6 cm of their centroid, else None."""
        c = self.points(id).mean(0)
        d = [math.hypot(self.world.pose(i)[0] - c[0], self.world.pose(i)[1] - c[1]) for i in range(len(self.labels))]
        i = int(np.argmin(d))
        return i if d[i] < 0.06 else None

    def act(self, action):
        """Executes a session's action with the robot: (the outcome to report, what happened by
        the simulator's truth)."""
        # The simulated object under the session's keypoints: the one grasped, or pushed.
        i = self.grasped(action["object"])
        moved = None if i is None else self.world.bodies[i]
        body = None if action["kind"] == "push" else moved
        before = [self.world.pose(i) for i in range(len(self.labels))]
        # By the simulator's truth, before the push: did the pusher come down on an object?
        onto = self.world.lowered_onto(action["start"], action["end"]) if action["kind"] == "push" else None
        outcome, record = self.robot.execute(action, self.world, body)
        if onto is not None:
            record["lowered_onto"] = bool(onto)
        if moved is not None:
            i = self.world.bodies.index(moved)
            t = np.asarray(action["object_transform"], np.float64)
            x, y, yaw = before[i]
            want = t @ np.array([x, y, 0.0, 1.0])
            want_yaw = yaw + math.atan2(t[1, 0], t[0, 0])
            now = self.world.pose(i)
            # Where the object ended against where the action should have put it (for a push,
            # where the push model predicted it).
            kind = "push" if action["kind"] == "push" else "place"
            record[f"{kind}_error_m"] = round(math.hypot(now[0] - want[0], now[1] - want[1]), 4)
            record[f"{kind}_error_deg"] = round(abs(math.degrees((now[2] - want_yaw + math.pi) % (2 * math.pi) - math.pi)), 1)
        shifts = [math.hypot(a[0] - b[0], a[1] - b[1]) for a, b in zip(before, (self.world.pose(i) for i in range(len(self.labels))))]
        record["others_moved_m"] = round(max([m for k, m in enumerate(shifts) if self.world.bodies[k] != moved] or [0.0]), 4)
        return outcome, record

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
    def goal_view(self):
        """The goal image: of the scene's own objects moved, or of the goal's instances in a world
        of their own (the same categories, so the same stand-in descriptor classes)."""
        if list(self.goal_names) == list(self.labels):
            return self.world.goal_view(self.goal_poses)
        other = World(self.goal_names, self.goal_poses, seed=self.seed, features=self.features)
        try:
            return other.goal_view(self.goal_poses)
        finally:
            other.close()

    def correspondence(self, frame):
        """The correspondence score on this observation (category instances only), fused field
        against the RGBD+DINOv2 ablation (`score.correspondence`)."""
        if not self.score_correspondence or any(instance_of(n) is None for n in self.labels):
            return None
        views = self.world.last_views
        if self.on_device:
            # The ablation reads each view's own descriptors on the host: the model runs once
            # over the views as a batch, and the scored field fuses those same maps.
            maps = self.engine.features([v["color"] for v in views], self.model)
            views = [dict(v, features=m) for v, m in zip(views, maps)]
            frame = d3fields.Frame.from_arrays(views)
        field = self.engine.fuse(frame)  # the engine's own field slot; the session keeps its own
        keypoints = [self.world.keypoints(i) for i in range(len(self.labels))]
        return score.correspondence(field, views, self.world.cameras, WORKSPACE, self.goal_info,
                                    self.world.reference, [label_of(n) for n in self.labels], keypoints)

    def run(self):
        try:
            self.goal_info = self.goal_view()
            self.goal, self.goal_rgb = self.goal_info["goal"], self.goal_info["rgb"]
            push = self.task.skill == "push"
            reach = self.robot.reach()
            self.session = d3fields.Rearranger(
                self.engine, self.goal, labels=sorted(set(map(label_of, self.labels))), task=self.task.skill,
                dynamics=self.dynamics if push else "analytic", keypoints=self.keypoints, samples=self.samples,
                iterations=self.iterations, seed=self.seed * 1000, workspace=WORKSPACE,
                grasps=self.robot.name == "panda", reach=reach, reacquire=self.reacquire,
                association_voxel=self.task.association_voxel, descriptors=self.descriptors,
                features=self.model if self.on_device else None, confirm_placed=self.confirm_placed,
                reacquire_pushed=self.reacquire_pushed,
                **self.robot.placed[self.task.skill])
            budget = self.task.budget * len(self.labels)
            timings = [self.perceive()]
            correspondence = self.correspondence(self.frame)
            steps = 0
            stuck = None
            while steps < budget:
                try:
                    action = self.session.next_action()
                except d3fields.InputError as e:  # e.g. every object waits and no blocker can be grasped
                    stuck = str(e)
                    break
                if action["kind"] == "done":
                    break
                timings[-1] += action["decision_ms"]
                chosen = next((c for c in action["candidates"] if c["status"] == "chosen"), None)
                self.draw(steps, chosen)
                seen = next(s for s in self.state if s["id"] == action["object"])
                body = self.grasped(action["object"])
                pose_before = None if body is None else self.world.pose(body)
                outcome, record = self.act(action)
                self.session.report(action["id"], outcome)
                entry = {"step": steps, "action": action["kind"], "instance": action["object"], "outcome": outcome,
                         "reason": action["reason"], **record}
                if "grasp" in action:
                    entry["grasp_width_m"] = round(float(action["grasp"]["width_m"]), 4)
                    entry["grasp_quality"] = round(float(action["grasp"]["quality"]), 3)
                if chosen is not None:
                    entry.update(planned_move_m=round(chosen["planned_move_m"], 4),
                                 planned_turn_deg=round(chosen["planned_turn_deg"], 1),
                                 cost=round(float(chosen["goal_cost"]), 1),
                                 planned_cost=round(float(chosen["planned_cost"]), 1),
                                 planned_with=chosen["planned_with"])
                self.log.append(entry)
                steps += 1
                timings.append(self.perceive())
                if action["kind"] == "push":
                    after = next((s for s in self.state if s["id"] == action["object"]), None)
                    if after is not None:
                        poses = None if body is None else (pose_before, self.world.pose(body))
                        self.pushes.append((seen["points"].copy(), seen["lost"], list(action["start"]), list(action["end"]),
                                            after["points"].copy(), after["lost"], poses))
            self.draw(steps)
            for entry, attempt in zip(self.log, self.session.attempts):
                for key, digits in [("observed_error_m", 4), ("observed_error_deg", 1), ("observed_move_m", 4),
                                    ("observed_turn_deg", 1)]:
                    entry[key] = None if attempt[key] is None else round(attempt[key], digits)
                entry["reacquired"] = attempt["reacquired"]
            objects = judge(self.labels, [self.world.pose(i) for i in range(len(self.labels))], self.goal_poses)
            iou = score.mask_iou(self.world.reference_masks(), self.goal_info["masks"])
            return {
                "seed": self.seed,
                "robot": self.robot.name,
                "descriptors": self.descriptors,
                "objects_placed": list(self.labels),
                "goal_objects": list(self.goal_names),
                "iou": {k: round(v, 4) for k, v in iou.items()},
                "correspondence": correspondence,
                "success": all(o["success"] for o in objects),
                "steps": steps,
                "stuck": stuck,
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
        write_atomic(os.path.join(out, "results.json"), json.dumps(result, indent=1))
    return result
