"""The closed loop in simulation (d3fields.sim, PyBullet): a 2-seed run of every task through
the command line with the Franka arm executing (and one with the ideal executor, the
ablation), the results file's format, success judged from the simulator's true poses, and the
judge's symmetry and interchangeability rules."""

import json
import math
import os
import subprocess
import sys
import tempfile

import pytest

if os.environ.get("D3F_REQUIRE_PYTHON") != "1":
    pytest.importorskip("pybullet")  # an optional extra; CI installs it and requires it

from d3fields.sim import TASKS, judge  # noqa: E402
from d3fields.sim.tasks import POSITION_TOLERANCE_M, YAW_TOLERANCE_DEG  # noqa: E402

CI_SEEDS = "0..1"


def sim(*args, **kw):
    return subprocess.run([sys.executable, "-m", "d3fields.sim", *args], check=True, capture_output=True, text=True, **kw)


def test_tasks_are_listed_name_first():
    lines = sim("tasks").stdout.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(TASKS)
    assert len(TASKS) >= 3


def run_sim(task, robot, seeds=CI_SEEDS):
    """Runs the closed loop through the command line and checks the results file."""
    with tempfile.TemporaryDirectory() as out:
        sim("run", "--task", task, "--seeds", seeds, "--robot", robot, "--out", out)
        result = json.load(open(os.path.join(out, "results.json")))
        assert result["task"] == task
        for e in result["episodes"]:
            assert e["robot"] == robot
            assert (0 < e["steps"] or e["stuck"]) and e["steps"] <= TASKS[task].budget * len(e["objects"])
            for o in e["objects"]:
                assert set(o) >= {"label", "position_error_m", "yaw_error_deg"}
            # Success is each object within 2 cm and 15° of its goal pose, by the simulator's truth.
            ok = all(o["position_error_m"] <= POSITION_TOLERANCE_M and o["yaw_error_deg"] <= YAW_TOLERANCE_DEG for o in e["objects"])
            assert e["success"] == ok
            # Every action the session chose was reported, and the next observation checked it.
            for a in e["actions"]:
                assert a["outcome"] in ("executed", "failed") and a["reason"]
                assert a["observed_error_m"] is not None and a["observed_error_m"] >= 0
            # Each planning step (perception and decision) well under the 1 s the task allows.
            assert e["planning_step_ms"]["max"] < 1000
            folder = os.path.join(out, f"seed_{e['seed']}")
            for k in range(e["steps"] + 1):
                for kind in ("cameras", "reference"):
                    assert os.path.getsize(os.path.join(folder, f"step_{k}_{kind}.png")) > 1000
        assert not [f for f in os.listdir(out) if f.startswith(".")], "a partial file was left"
        return result


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_rearranges_the_table(task):
    # The ideal executor (the planned motions exactly): the loop's perception and decisions.
    result = run_sim(task, "ideal")
    assert [e["seed"] for e in result["episodes"]] == [0, 1]
    for e in result["episodes"]:
        assert e["success"], f"{task} seed {e['seed']} failed: {e['objects']}"
        assert all("grasp_width_m" not in a for a in e["actions"]), "the ideal executor needs no grasp"
    assert result["success_rate"] == 1.0


@pytest.mark.parametrize("task", sorted(TASKS))
def test_the_arm_executes_every_task(task):
    # The Franka arm executes: each pick grasped from the field and checked by the arm (held
    # or failed, with the cause), the place measured by the simulator's truth. The arm meets the
    # success target on pushing (docs/simulator.md); on the pick-and-place tasks it does not
    # yet, so there the test holds the grasps and their records, not the outcome.
    result = run_sim(task, "panda")
    picks = [a for e in result["episodes"] for a in e["actions"] if a["action"] != "push"]
    for a in picks:
        assert 0 < a["grasp_width_m"] < 0.08 and a["grasp_held"] == (a["outcome"] == "executed")
        assert a["place_error_m"] >= 0 and "others_moved_m" in a
        assert a["grasp_held"] or a["why"].startswith(("missed", "slipped"))
    if TASKS[task].skill == "push":
        assert result["success_rate"] == 1.0, result["episodes"]
        pushes = [a for e in result["episodes"] for a in e["actions"]]
        assert pushes and all(a["push_error_m"] >= 0 and a["push_error_deg"] >= 0 for a in pushes)
    else:
        held = sum(a["grasp_held"] for a in picks)
        # Two seeds are few attempts (3 to 6): two thirds held is far below the 85–97 % measured.
        assert picks and held >= 2 / 3 * len(picks), f"{held} of {len(picks)} grasps held"


def test_bad_seeds_are_refused():
    with pytest.raises(subprocess.CalledProcessError) as e:
        sim("run", "--task", "mugs", "--seeds", "3..1", "--out", "unused")
    assert "need 0 <= A <= B" in e.value.stderr


def test_judging_uses_symmetry_and_interchangeable_instances():
    # Two mugs swapped are both in place: any mug may take any goal mug's spot.
    goals = [(0.0, 0.0, 0.0), (0.2, 0.0, 0.0)]
    out = judge(["mug", "mug"], [(0.2, 0.005, 0.1), (0.0, 0.0, 0.0)], goals)
    assert all(o["success"] for o in out) and out[0]["position_error_m"] == pytest.approx(0.005, abs=1e-4)
    # A mug has a handle (no symmetry): half a turn is 180° off. A cube turned by 90° is in place.
    assert judge(["mug"], [(0.0, 0.0, math.pi)], goals[:1])[0]["yaw_error_deg"] == pytest.approx(180)
    assert judge(["cube"], [(0.0, 0.0, math.pi / 2 + 0.05)], goals[:1])[0]["yaw_error_deg"] == pytest.approx(math.degrees(0.05), abs=0.01)
    # A shoe-sized box is symmetric under half a turn; 2.5 cm off fails.
    shoe = judge(["shoe"], [(0.025, 0.0, math.pi)], goals[:1])[0]
    assert shoe["yaw_error_deg"] == pytest.approx(0, abs=1e-6) and not shoe["success"]


def test_the_world_can_see_through_dinov2():
    """`--features dinov2:PATH`: every rendered view's and the goal image's maps come from the
    model (the committed small one here), and an unknown source is refused."""
    import d3fields
    from d3fields.sim.world import World

    from helpers import ROOT

    model = d3fields.Dinov2(str(ROOT / "tests" / "data" / "dinov2" / "reg_d2_w96.safetensors"))
    labels, start, goal_poses = TASKS["push"].sample(0)
    world = World(labels, start, seed=0, features=model.features)
    try:
        frame, images = world.observe()
        assert frame.feature_channels == 96
        h, w = images[0].shape[:2]
        assert frame.pixel_descriptor(0, 0.0, 0.0).shape == (96,)
        np_map = model.features(images[0])
        assert np_map.shape == (h // 10, w // 10, 96)
        import numpy as np

        assert np.abs(frame.pixel_descriptor(0, 0.0, 0.0) - np_map[0, 0]).max() < 1e-6
        goal, rgb = world.goal(goal_poses)  # the goal image's map goes through the model as well
        assert goal.size == (rgb.shape[1], rgb.shape[0])
    finally:
        world.close()
    p = subprocess.run([sys.executable, "-m", "d3fields.sim", "run", "--task", "push", "--seeds", "0..0", "--features",
                        "dinov3", "--out", tempfile.mkdtemp()], capture_output=True, text=True)
    assert p.returncode == 2 and "expected standin or dinov2:PATH" in p.stderr, p.stderr
