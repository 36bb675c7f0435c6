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
    # The recording's object stayed where it was, which the action's own move measures.
    assert attempt["observed_move_m"] < 0.01 < attempt["observed_error_m"]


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


def test_with_confirm_placed_a_learned_models_placed_is_checked_with_the_rule():
    """Two members that disagree by half of every push's length, charged a million times over,
    plan no push: alone the session is done; with `confirm_placed` the rule it corrects plans
    the push (the Rust test `a_learned_models_placed_is_checked_with_the_rule` has the model)."""
    from d3fields.sim.learn import TENSORS, write_safetensors

    tensors = {}
    for member, sign in [(0, 1.0), (1, -1.0)]:
        for name, shape in TENSORS:
            a = np.zeros(shape, np.float32)
            if name == "enc1.weight":
                a[0, 3] = 1.0  # hidden unit 0: the push length
            elif name in ("enc2.weight", "dec1.weight"):
                a[0, 0] = 1.0
            elif name == "dec2.weight":
                a[0, 0] = sign  # along the push: ±L/2 from the rule
            tensors[f"member{member}.{name}"] = a
    engine = d3fields.Engine("cpu")
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "unsure.safetensors")
        write_safetensors(path, tensors, {"base": "rule", "disagreement": "1e6"})
        decisions = {}
        for confirm in (False, True):
            scene, s = session(engine, task="push", dynamics=f"learned:{path}", samples=256, iterations=8,
                               confirm_placed=confirm)
            for t in scene.frames:
                s.observe(scene.frame(t))
            decisions[confirm] = s.next_action()
    alone, checked = decisions[False], decisions[True]
    assert alone["kind"] == "done", alone["reason"]
    assert {c["planned_with"] for c in alone["candidates"]} == {"push-learned"}
    assert checked["kind"] == "push", checked["reason"]
    chosen = next(c for c in checked["candidates"] if c["status"] == "chosen")
    assert chosen["planned_with"] == "push" and chosen["id"] == checked["object"]
    assert all(c["planned_with"] == "push-learned" for c in checked["candidates"] if c["status"] == "placed")
