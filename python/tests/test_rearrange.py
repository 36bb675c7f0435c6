"""The rearrangement session from Python against the command line's `rearrange` on the bundled
scene, and its typed errors."""

import json
import os
import subprocess
import tempfile

import numpy as np
import pytest

import d3fields
from helpers import SCENE, cli

# action.json is written from float32 values; Python's dicts hold the same float32s.
TRANSFORM_TOLERANCE = 1e-6


def session(engine, **kw):
    scene = d3fields.Scene.load(SCENE)
    goal = d3fields.Goal.load(os.path.join(SCENE, "goal"))
    return scene, d3fields.Rearranger(engine, goal, workspace=scene.workspace, **kw)


def test_the_session_decides_as_the_command_line_does():
    engine = d3fields.Engine("cpu")
    scene, s = session(engine)
    for t in scene.frames:
        seen = s.observe(scene.frame(t))
    assert sorted(o["label"] for o in seen["objects"]) == ["duck", "mug", "mug"]
    assert all(o["points"].shape == (40, 3) for o in seen["objects"])
    d = s.next_action()
    with tempfile.TemporaryDirectory() as out:
        subprocess.run([cli(), "rearrange", SCENE, "--backend", "cpu", "--out", out], check=True, capture_output=True)
        want = json.load(open(os.path.join(out, "action.json")))
    assert d["kind"] == want["action"]["kind"] == "pick-place"
    assert d["object"] == want["action"]["object"]
    assert d["reason"] == want["reason"]
    np.testing.assert_allclose(d["object_transform"], np.array(want["action"]["object_transform"]), atol=TRANSFORM_TOLERANCE)
    assert [c["status"] for c in d["candidates"]] == [c["status"] for c in want["candidates"]]
    chosen = next(c for c in d["candidates"] if c["status"] == "chosen")
    assert chosen["predicted_keypoints"].shape == (40, 3) and chosen["goal_pixels"].shape == (40, 2)

    # The robot did it; the recording did not: the next observation measures the difference.
    s.report(d["id"], "executed")
    s.observe(scene.frame(scene.frames[-1]))
    [attempt] = s.attempts
    assert attempt["outcome"] == "executed" and attempt["observed_error_m"] is not None


def test_bad_input_is_a_typed_error():
    engine = d3fields.Engine("cpu")
    scene, s = session(engine)
    with pytest.raises(d3fields.InputError, match="nothing observed yet"):
        s.next_action()
    s.observe(scene.frame(0))
    d = s.next_action()
    with pytest.raises(d3fields.InputError, match="not awaiting a report"):
        s.report(d["id"] + 1, "executed")
    with pytest.raises(d3fields.InputError, match="unknown outcome"):
        s.report(d["id"], "dropped")
    s.report(d["id"], "failed")
    with pytest.raises(d3fields.InputError, match="observe before the next action"):
        s.next_action()
    with pytest.raises(d3fields.InputError, match="unknown task"):
        session(engine, task="throw")
    with pytest.raises(d3fields.InputError, match="push task"):
        session(engine, dynamics="learned")
    # Nothing of the labels asked for in the frame; the session stays unobserved.
    _, s = session(engine, labels=["teddy"])
    with pytest.raises(d3fields.InputError, match="no object labelled teddy"):
        s.observe(scene.frame(0))
    with pytest.raises(d3fields.InputError, match="nothing observed yet"):
        s.next_action()
