"""Collect Debris (d3fields.sim.debris, PyBullet): the pile's particles taken from the fused
field lie on the pieces and cover them, the goal's lie in the goal disc, one planned push
brings the pile towards its goal, and the command line writes debris.json."""

import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest

if os.environ.get("D3F_REQUIRE_PYTHON") != "1":
    pytest.importorskip("pybullet")  # an optional extra; CI installs it and requires it

import d3fields  # noqa: E402
from d3fields.sim import debris, learn  # noqa: E402


def nearest(a, b):
    """Per row of `a`, the distance to the nearest row of `b`."""
    return np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2), axis=1)


def test_particles_from_the_field_lie_on_the_pieces_and_the_goal_in_its_disc():
    world = debris.Debris(seed=5, pieces=40)
    try:
        engine = d3fields.Engine("cpu")
        particles = world.particles(engine)
        centres = world.centres()
        assert 40 <= len(particles) <= debris.MAX_PARTICLES
        # On the pieces (within a piece's length of a centre: the grid is 5 mm, the pieces 1.6 cm
        # long, and an oblique camera's shadow of a piece reads as inside too) ...
        assert np.mean(nearest(particles, centres) < 0.02) >= 0.95
        # ... and every piece found.
        assert np.mean(nearest(centres, particles) < 0.01) >= 0.95
        mask, goal = world.goal()
        assert mask.any() and len(goal) > 40
        assert np.all(np.linalg.norm(goal - world.goal_centre, axis=1) <= world.radius + 0.015)
        # The goal image did not move the pieces.
        assert np.allclose(world.centres(), centres)
    finally:
        world.close()


@pytest.mark.parametrize("model,seed,pieces", [("sweep", 7, 40), ("learned", 11, 60)])
def test_a_planned_push_brings_the_pile_towards_its_goal(model, seed, pieces):
    """With either model (the learned one shipped), the planned push (one, the library's default
    horizon), executed by the simulator, brings the pile at least 1 cm closer to its goal on
    average."""
    world = debris.Debris(seed=seed, pieces=pieces)
    try:
        engine = d3fields.Engine("cpu")
        _, goal = world.goal()
        before = np.linalg.norm(world.centres() - world.goal_centre, axis=1).mean()
        plan = d3fields.plan_pile(engine, world.particles(engine), goal[: debris.MAX_PARTICLES], samples=256,
                                  iterations=10, half_width=debris.HALF_WIDTH, model=model)
        assert plan["actions"].shape == (1, 4) and plan["cost"] < plan["start_cost"]
        a = plan["actions"][0]
        world.world.push(a[:2], a[2:], half_width=debris.HALF_WIDTH)
        after = np.linalg.norm(world.centres() - world.goal_centre, axis=1).mean()
        assert after < before - 0.01, (before, after)
    finally:
        world.close()


def test_plan_pile_rejects_bad_arrays_with_typed_errors():
    engine = d3fields.Engine("cpu")
    pile = np.zeros((3, 2), np.float32)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        d3fields.plan_pile(engine, np.zeros((3, 3), np.float32), pile)
    with pytest.raises(d3fields.InputError):
        d3fields.plan_pile(engine, np.zeros((0, 2), np.float32), pile)
    with pytest.raises(d3fields.InputError, match="unknown pile model 'rule'"):
        d3fields.plan_pile(engine, pile, pile, model="rule")
    with tempfile.TemporaryDirectory() as d:
        with pytest.raises(d3fields.InputError, match="missing.safetensors"):
            d3fields.plan_pile(engine, pile, pile, model="learned:" + os.path.join(d, "missing.safetensors"))
        bad = os.path.join(d, "bad.safetensors")
        learn.write_safetensors(bad, {"l1.weight": np.zeros((16, 7), np.float32)})
        with pytest.raises(d3fields.InputError, match=r"bad.safetensors: pile model: tensor 'l1.weight' has shape \[16, 7\]"):
            d3fields.plan_pile(engine, pile, pile, model="learned:" + bad)


def test_the_command_line_writes_debris_json():
    with tempfile.TemporaryDirectory() as out:
        subprocess.run([sys.executable, "-m", "d3fields.sim", "debris", "--seeds", "0", "--budget", "1",
                        "--samples", "64", "--out", out], check=True, capture_output=True, text=True)
        r = json.load(open(os.path.join(out, "debris.json")))
        assert r["task"] == "collect-debris" and len(r["episodes"]) == 1
        # The task's defaults: the shipped learned pile model, one push planned ahead.
        assert (r["model"], r["horizon"]) == ("learned", 1)
        e = r["episodes"][0]
        assert 30 <= e["pieces"] <= 100 and e["pushes"] <= 1
        assert 0.0 <= e["inside"] <= 1.0 and 0.0 <= e["iou"] <= 1.0


def test_recorded_pile_pushes_give_particles_that_follow_their_pieces():
    """collect-pile's records (d3fields.sim.pile_learn, the learned pile model's data): every
    push's particles lie on the pieces before it and, moved with their pieces, on them after
    it; the training rows are finite and the sweep's features mark the particles it moved."""
    from d3fields.sim import pile_learn

    with tempfile.TemporaryDirectory() as d:
        pile_learn.collect_pile(1, 4242, d, pushes=2)
        episodes = pile_learn.episodes_of([d])
        assert len(episodes) == 1 and episodes[0]["actions"].shape == (2, 4)
        e = episodes[0]
        rng = np.random.default_rng(0)
        transitions = pile_learn.transitions_of(episodes, rng)
        assert len(transitions) == 2
        for k, (s, t, a) in enumerate(transitions):
            assert 0 < len(s) <= debris.MAX_PARTICLES and s.shape == t.shape
            # Within a piece's half length of a piece centre, before and after.
            assert np.all(nearest(s, e["before"][k][:, :2]) <= debris.PIECE_HALF[0] + 1e-6)
            assert np.all(nearest(t, e["after"][k][:, :2]) <= debris.PIECE_HALF[0] + 1e-3)
        x, y = pile_learn.examples_of(transitions)
        assert x.shape[1] == pile_learn.INPUTS and len(x) == len(y) > 0
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
        moved = [np.linalg.norm(t - s, axis=1).max() for s, t, _ in transitions]
        assert max(moved) > 0.02, moved
        # The same particles followed through both pushes, the first step as particles_of's.
        s, tracks = pile_learn.tracks_of(e["before"][0], e["after"], np.random.default_rng(3))
        s1, t1 = pile_learn.particles_of(e["before"][0], e["after"][0], np.random.default_rng(3))
        assert tracks.shape == (2, len(s), 2) and np.array_equal(s, s1) and np.array_equal(tracks[0], t1)
        for k in range(2):
            assert np.all(nearest(tracks[k], e["after"][k][:, :2]) <= debris.PIECE_HALF[0] + 1e-3)
        # Rows from a rollout of the sweep (a network whose last layer is zero): each row's
        # correction, applied to the sweep of the rolled-out particles, puts them where their
        # pieces went.
        rng = np.random.default_rng(0)
        weights = {name: rng.standard_normal(shape).astype(np.float32) for name, shape in pile_learn.TENSORS}
        weights["l3.weight"][:] = 0
        weights["l3.bias"][:] = 0
        rx, ry = pile_learn.rollout_examples(weights, episodes, np.random.default_rng(3))
        p1 = pile_learn.rolled(None, s, e["actions"][:1])
        q, x, near, d, right = pile_learn.sweep_features(p1, e["actions"][1])
        assert np.array_equal(rx, x[near]) and len(ry) == near.sum() > 0
        fixed = q[near] + (ry[:, :1] * d + ry[:, 1:] * right) / pile_learn.SCALE
        assert np.allclose(fixed, tracks[1][near], atol=1e-5)
