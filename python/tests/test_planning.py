"""Tracking and planning from Python against the command line's `track` and `plan` on the bundled scene."""

import json
import os
import pathlib
import struct
import subprocess
import tempfile
import zlib

import numpy as np
import pytest

import d3fields
from helpers import ROOT, SCENE, cli  # noqa: F401

# The command line writes keypoints and transforms rounded to 1e-6 (plan.json, keypoints.json).
JSON_ROUNDING = 1.5e-6


def read_png(path):
    """8-bit grey or RGB PNG -> array (the goal folder's images; numpy has no PNG reader)."""
    data = pathlib.Path(path).read_bytes()
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    w, h, depth, color = header[:4]
    assert depth == 8 and color in (0, 2), "only 8-bit grey or RGB"
    ch = 1 if color == 0 else 3
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * ch)
    out = np.zeros((h, w * ch), np.int32)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        prev = out[y - 1] if y else np.zeros(w * ch, np.int32)
        if f in (0, 2):
            out[y] = (line + (prev if f == 2 else 0)) % 256
            continue
        row = np.zeros(w * ch, np.int32)
        for x in range(w * ch):
            a = row[x - ch] if x >= ch else 0
            b, c = prev[x], (prev[x - ch] if x >= ch else 0)
            if f == 1:
                pred = a
            elif f == 3:
                pred = (a + b) // 2
            else:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            row[x] = (line[x] + pred) % 256
        out[y] = row
    return out.astype(np.uint8).reshape(h, w, ch) if ch == 3 else out.astype(np.uint8)


@pytest.fixture(scope="module")
def scene():
    return d3fields.Scene.load(SCENE)


def tracker_at(engine, scene, t, **kw):
    instances, frame = d3fields.associate(scene.frame(t), scene.queries, scene.workspace)
    return instances, d3fields.Tracker(engine, frame, instances, **kw)


def test_tracker_equals_the_cli(scene):
    engine = d3fields.Engine("cpu")
    _, tracker = tracker_at(engine, scene, 0)
    mine = [tracker.keypoints] + [tracker.step(scene.frame(t)) for t in scene.frames[1:]]
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([cli(), "track", SCENE, "--frames", "0..3", "--backend", "cpu", "--out", d], check=True, capture_output=True)
        ref = json.load(open(os.path.join(d, "keypoints.json")))
    assert [i["id"] for i in ref["instances"]] == [i["id"] for i in tracker.instances]
    for inst in ref["instances"]:
        for f, points in enumerate(inst["frames"]):
            got = next(x for x in mine[f] if x["id"] == inst["id"])
            assert got["label"] == inst["label"]
            assert got["lost"] == inst["lost"][f]
            np.testing.assert_allclose(got["points"], points, atol=JSON_ROUNDING)
            np.testing.assert_allclose(got["confidence"], inst["confidence"][f], atol=JSON_ROUNDING)


def test_plan_equals_the_cli_and_goals_from_arrays_equal_goal_folders(scene):
    engine = d3fields.Engine("cpu")
    instances, tracker = tracker_at(engine, scene, 3)
    goal = d3fields.Goal.load(os.path.join(SCENE, "goal"))
    duck = next(i["id"] for i in instances if i["label"] == "duck")
    got = d3fields.plan(engine, tracker, goal, duck, workspace=scene.workspace)
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([cli(), "plan", SCENE, "--object", "duck", "--backend", "cpu", "--out", d], check=True, capture_output=True)
        ref = json.load(open(os.path.join(d, "plan.json")))
    np.testing.assert_allclose(got["object_transform"], ref["object_transform"], atol=JSON_ROUNDING)
    np.testing.assert_allclose(got["actions"], ref["actions"], atol=JSON_ROUNDING)
    np.testing.assert_allclose(got["cost"], ref["cost"], rtol=1e-6, atol=JSON_ROUNDING)
    np.testing.assert_allclose(got["predicted_keypoints"], ref["predicted_keypoints"], atol=JSON_ROUNDING)
    for g, r in zip(got["goal_instances"], ref["goal_instances"]):
        assert (g["id"], g["goal_mask_id"], g["already_there"]) == (r["id"], r["goal_mask_id"], r["already_there"])

    # The same goal from arrays gives the same plan.
    gdir = pathlib.Path(SCENE) / "goal"
    masks = json.load(open(gdir / "masks" / "0.json"))["instances"]
    same = d3fields.Goal.from_arrays(
        read_png(gdir / "color" / "0.png"),
        np.load(gdir / "features" / "0.npy"),
        np.load(gdir / "camera_params.npy").tolist(),
        np.load(gdir / "camera_extrinsics.npy"),
        masks=read_png(gdir / "masks" / "0.png"),
        instances=masks,
    )
    again = d3fields.plan(engine, tracker, same, duck, workspace=scene.workspace)
    np.testing.assert_array_equal(again["object_transform"], got["object_transform"])
    assert d3fields.match_goal(engine, tracker, same) == d3fields.match_goal(engine, tracker, goal)


def test_match_goal_costs_and_known_motions(scene):
    engine = d3fields.Engine("cpu")
    instances, tracker = tracker_at(engine, scene, 3, keypoints=30)
    goal = d3fields.Goal.load(os.path.join(SCENE, "goal"))
    matches = d3fields.match_goal(engine, tracker, goal)
    # The bundled goal moves one mug and leaves the duck and the other mug in place.
    moved = [m for m in matches if not m["already_there"]]
    assert len(moved) == 1 and moved[0]["label"] == "mug"
    assert moved[0]["cost"] > 10 * max(m["cost"] for m in matches if m["already_there"])
    # Executing the plan's transform on the keypoints lowers the object's cost to the plan's.
    p = d3fields.plan(engine, tracker, goal, moved[0]["id"], workspace=scene.workspace)
    tracker.apply_motion(moved[0]["id"], p["object_transform"])
    after = next(x for x in tracker.keypoints if x["id"] == moved[0]["id"])
    np.testing.assert_allclose(after["points"], p["predicted_keypoints"], atol=1e-4)
    now = next(m for m in d3fields.match_goal(engine, tracker, goal) if m["id"] == moved[0]["id"])
    assert now["cost"] < 0.1 * moved[0]["cost"]


def test_planning_errors(scene):
    engine = d3fields.Engine("cpu")
    instances, tracker = tracker_at(engine, scene, 3, keypoints=10)
    goal = d3fields.Goal.load(os.path.join(SCENE, "goal"))
    with pytest.raises(ValueError, match="unknown task"):
        d3fields.plan(engine, tracker, goal, instances[0]["id"], task="fly")
    with pytest.raises(ValueError, match="not tracked"):
        d3fields.plan(engine, tracker, goal, 99)
    with pytest.raises(ValueError, match="rigid"):
        tracker.apply_motion(instances[0]["id"], np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="goal instance mask is 5×5"):
        d3fields.Goal.from_arrays(np.zeros((4, 4, 3), np.uint8), np.zeros((2, 2, 8), np.float32), [4, 4, 2, 2], np.eye(4), masks=np.zeros((5, 5), np.uint8))
    with pytest.raises(ValueError, match="non-finite"):
        d3fields.Goal.from_arrays(np.zeros((4, 4, 3), np.uint8), np.full((2, 2, 8), np.nan, np.float32), [4, 4, 2, 2], np.eye(4))
    with pytest.raises(ValueError, match="no instances"):
        d3fields.Tracker(engine, scene.frame(0), [])


def test_plans_with_the_learned_push_model(scene):
    engine = d3fields.Engine("cpu")
    instances, tracker = tracker_at(engine, scene, 3, keypoints=40)
    goal = d3fields.Goal.load(os.path.join(SCENE, "goal"))
    mug = 3
    p = d3fields.plan(engine, tracker, goal, mug, task="push", samples=64, iterations=3, dynamics="learned")
    assert p["task"] == "push-learned" and p["actions"].shape == (3, 4)
    assert p["cost"][-1] <= p["initial_cost"]
    with pytest.raises(ValueError, match="use it with the push task"):
        d3fields.plan(engine, tracker, goal, mug, dynamics="learned")
    with pytest.raises(ValueError, match="nowhere.safetensors"):
        d3fields.plan(engine, tracker, goal, mug, task="push", dynamics="learned:/nowhere.safetensors")
    with pytest.raises(ValueError, match="unknown dynamics"):
        d3fields.plan(engine, tracker, goal, mug, task="push", dynamics="oracle")
