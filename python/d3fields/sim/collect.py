"""Push episodes for learning dynamics (`python -m d3fields.sim collect-push`): random pushes
of one object, recorded as a real robot would record them: the engine's own tracked keypoints
before and after each push (never the simulator's truth), and the push.

`collect-push --policy MODEL` records instead the pushes the planner itself chooses: the push
task's closed loop with that push model (`analytic`, `learned`, `learned:PATH`), each executed
push with the session's tracked keypoints before and after it. Training on these covers the
pushes the planner picks, where random pushes say little (model exploitation).

Format: DIR/episode_{k:03}.json, one per episode,
`{"object": label, "seed", "keypoints": [[[x, y, z] × N] × (P + 1)], "actions": [[x0, y0, x1, y1] × P],
"lost": [bool × (P + 1)], "poses": [[x, y, yaw] × (P + 1)]}`: keypoints before the first push
and after each; action p moved the object from keypoints[p] to keypoints[p + 1]. The pusher is
the simulator's (3 cm wide, lowered at the start point), each push at most 0.2 m (the planner's
max_length). `poses` are the simulator's true planar poses of the object at the same moments,
for evaluation only (`d3fields dynamics eval` scores predictions against them as well): no
training reads them, as a real robot has none (a loop episode has them where the simulator
knew which object every push moved).
"""

import json
import math
import os

import numpy as np

import d3fields
from d3fields.files import write_atomic

from .world import WORKSPACE, World

# The objects pushed: a shoe-sized box and an irregular one (the duck), alternating.
OBJECTS = ["shoe", "duck"]
# Pushes are tracked through frames this far apart (metres of pusher travel): tracking follows
# small motions between frames, as a camera stream gives them.
TRACK_EVERY_M = 0.03


def random_push(rng, centroid):
    """A push aimed near the object, covering what a planner samples: from 0-14 cm behind its
    centroid on a random side (some starting on the object, where the pusher lands on it), with
    an offset across of up to 6 cm (some glancing or missing it), 2-20 cm long."""
    heading = rng.uniform(-math.pi, math.pi)
    d = np.array([math.cos(heading), math.sin(heading)])
    normal = np.array([-d[1], d[0]])
    start = centroid[:2] - d * rng.uniform(0.0, 0.14) + normal * rng.uniform(-0.06, 0.06)
    return np.concatenate([start, start + d * rng.uniform(0.02, 0.2)])


def episode(engine, seed, pushes=8, keypoints=20):
    rng = np.random.default_rng(seed)
    label = OBJECTS[seed % len(OBJECTS)]
    pose = (float(rng.uniform(-0.05, 0.05)), float(rng.uniform(-0.05, 0.05)), float(rng.uniform(-math.pi, math.pi)))
    world = World([label], [pose], seed=seed)
    try:
        frame, _ = world.observe()
        instances, consistent = d3fields.associate(frame, [label], workspace=WORKSPACE)
        tracker = d3fields.Tracker(engine, consistent, instances, keypoints=keypoints)
        state = tracker.keypoints[0]
        record = {"object": label, "seed": seed, "keypoints": [state["points"].tolist()], "actions": [], "lost": [state["lost"]],
                  "poses": [list(world.pose(0))]}
        for _ in range(pushes):
            c = state["points"].mean(0)
            if not (abs(c[0]) < 0.2 and abs(c[1]) < 0.2):
                break  # pushed out of the area the cameras cover well
            action = random_push(rng, c)
            track = []

            def follow():
                track.append(tracker.step(world.observe()[0])[0])

            world.push(action[:2], action[2:], every=TRACK_EVERY_M, callback=follow)
            follow()  # after the pusher is lifted and the object settled
            state = track[-1]
            record["actions"].append(action.tolist())
            record["keypoints"].append(state["points"].tolist())
            record["lost"].append(state["lost"])
            record["poses"].append(list(world.pose(0)))
        return record
    finally:
        world.close()


def loop_episode(engine, seed, policy, robot="ideal"):
    """The push task's closed loop on `seed` with push model `policy`, recorded in the episode
    format: the planner's pushes and the session's keypoints around each; None when it pushed
    nothing."""
    from .loop import Episode

    ep = Episode("push", seed, engine, dynamics=policy, robot=robot)
    ep.run()
    record = {"object": ep.labels[0], "seed": seed, "policy": policy, "keypoints": [], "actions": [], "lost": []}
    poses = []
    for before, lost_before, start, end, after, lost_after, truth in ep.pushes:
        if record["keypoints"] and not np.allclose(record["keypoints"][-1], before.tolist()):
            break  # not consecutive: a push whose object the session no longer reported was left out
        if not record["keypoints"]:
            record["keypoints"].append(before.tolist())
            record["lost"].append(bool(lost_before))
            poses.append(None if truth is None else list(truth[0]))
        record["actions"].append([float(v) for v in (*start, *end)])
        record["keypoints"].append(after.tolist())
        record["lost"].append(bool(lost_after))
        poses.append(None if truth is None else list(truth[1]))
    if poses and all(p is not None for p in poses):
        record["poses"] = poses
    return record if record["actions"] else None


def collect(episodes, seed, out, backend="cpu", policy=None, log=print):
    """`episodes` episodes from `seed` on: random pushes, or with `policy` the push task's closed
    loop with that push model."""
    engine = d3fields.Engine(backend)
    os.makedirs(out, exist_ok=True)
    for k in range(episodes):
        record = episode(engine, seed + k) if policy is None else loop_episode(engine, seed + k, policy)
        if record is None:
            if log:
                log(f"episode {k} (seed {seed + k}): no push executed, not written")
            continue
        write_atomic(os.path.join(out, f"episode_{k:03}.json"), json.dumps(record))
        if log:
            log(f"episode {k} ({record['object']}, seed {seed + k}): {len(record['actions'])} pushes, lost {sum(record['lost'])}")
