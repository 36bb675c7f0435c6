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
                assert isinstance(a.get("lowered_onto"), bool) == (a["action"] == "push")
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


# The arm runs this project's own tasks; on the Table 1 tasks the flat utensils and the pen slip
# from the pads' tips (docs/simulator.md, measured on 5 seeds).
ARM_TASKS = ["mugs", "push", "tidy"]


@pytest.mark.parametrize("task", ARM_TASKS)
def test_the_arm_executes_every_task(task):
    # The Franka arm executes: each pick grasped from the field and checked by the arm (held
    # or failed, with the cause), the place measured by the simulator's truth. The arm meets the
    # 90 % target on every task over 20 seeds (docs/simulator.md); these two succeed.
    result = run_sim(task, "panda")
    assert result["success_rate"] == 1.0, result["episodes"]
    picks = [a for e in result["episodes"] for a in e["actions"] if a["action"] != "push"]
    for a in picks:
        assert 0 < a["grasp_width_m"] < 0.08 and a["grasp_held"] == (a["outcome"] == "executed")
        assert a["place_error_m"] >= 0 and "others_moved_m" in a
        assert a["grasp_held"] or a["why"].startswith(("missed", "slipped"))
    if TASKS[task].skill == "push":
        pushes = [a for e in result["episodes"] for a in e["actions"]]
        assert pushes and all(a["push_error_m"] >= 0 and a["push_error_deg"] >= 0 for a in pushes)
    else:
        held = sum(a["grasp_held"] for a in picks)
        # Two seeds are few attempts (3 to 6): two thirds held is far below the 92-100 % measured.
        assert picks and held >= 2 / 3 * len(picks), f"{held} of {len(picks)} grasps held"


def test_bad_seeds_are_refused():
    with pytest.raises(subprocess.CalledProcessError) as e:
        sim("run", "--task", "mugs", "--seeds", "3..1", "--out", "unused")
    assert "need 0 <= A <= B" in e.value.stderr


def test_a_push_lowered_onto_an_object_is_told_apart():
    # The 14 × 6 cm box at the origin, long side along x; the pusher is 1 cm thick along the
    # push and 3 cm wide. Telling it apart moves nothing.
    from d3fields.sim.world import World

    world = World(["shoe"], [(0.0, 0.0, 0.0)], seed=0)
    try:
        before = world.pose(0)
        cases = [
            ((0.0, 0.0), (0.1, 0.0), [0]),  # lowered on its middle
            ((0.073, 0.0), (0.2, 0.0), [0]),  # the pusher's back half over its far end
            ((-0.08, 0.0), (0.1, 0.0), []),  # 5 mm clear of its near end, pushing it
            ((0.0, 0.05), (0.1, 0.05), []),  # 5 mm beside it (the pusher's half width 1.5 cm)
            ((0.0, 0.036), (0.0, 0.1), []),  # turned, 1 mm clear of its long side
            ((0.0, 0.032), (0.0, 0.1), [0]),  # turned, 3 mm over it
        ]
        for start, end, want in cases:
            assert world.lowered_onto(start, end) == want, (start, end)
        assert world.pose(0) == before
    finally:
        world.close()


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
    labels, start, goal_poses, _ = TASKS["push"].sample(0)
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
    assert p.returncode == 2 and "expected standin, dinov2:PATH or dinov2-f16:PATH" in p.stderr, p.stderr


def test_a_session_computes_the_maps_on_its_engine():
    """`Rearranger(features=model)` (the simulator's `--features dinov2:PATH`): frames rendered
    without maps (`World(maps=False)`) get theirs from the model on the session's engine, and the
    session sees what one given the same model's maps on the host sees. The ablation, which reads
    the frames' maps on the host, refuses a model."""
    import numpy as np

    import d3fields
    from d3fields.sim.world import WORKSPACE, World, label_of

    from helpers import ROOT

    engine = d3fields.Engine("cpu")
    model = d3fields.Dinov2(str(ROOT / "tests" / "data" / "dinov2" / "reg_d2_w96.safetensors"))
    names, start, goal_poses, _ = TASKS["push"].sample(0)
    host = World(names, start, seed=0, features=lambda rgb: engine.features([rgb], model)[0])
    bare = World(names, start, seed=0, maps=False)
    try:
        goal, _ = host.goal(goal_poses)
        with_maps, _ = host.observe()
        without, _ = bare.observe()
        assert with_maps.feature_channels == 96 and without.feature_channels is None
        kw = dict(labels=sorted({label_of(n) for n in names}), task="push", workspace=WORKSPACE)
        want = d3fields.Rearranger(engine, goal, **kw).observe(with_maps)["objects"]
        got = d3fields.Rearranger(engine, goal, features=model, **kw).observe(without)["objects"]
        assert len(got) == len(want) > 0
        for g, w in zip(got, want):
            assert (g["id"], g["label"], g["goal_mask_id"]) == (w["id"], w["label"], w["goal_mask_id"])
            assert np.abs(g["points"] - w["points"]).max() < 1e-5
            assert g["cost"] == pytest.approx(w["cost"], rel=1e-4)
        with pytest.raises(d3fields.InputError, match="on the host"):
            d3fields.Rearranger(engine, goal, descriptors="raw", features=model, **kw)
    finally:
        host.close()
        bare.close()


def test_categories_have_three_distinct_instances_with_ten_keypoints_on_them():
    import numpy as np

    from d3fields.sim.categories import CATEGORIES, instances

    table_objects = {"shoe", "mug", "knife", "spoon", "fork", "bowl", "cupcake", "bread", "tomato", "lemon", "banana",
                     "apple", "mouse", "pen"}
    assert table_objects <= set(CATEGORIES)
    for name in CATEGORIES:
        insts = instances(name)
        assert len(insts) == 3 and len({(i.scale, i.rgba) for i in insts}) == 3, name
        for inst in insts:
            kps = inst.keypoints()
            assert kps.shape == (10, 3) and len({tuple(np.round(k, 4)) for k in kps}) == 10, inst.name
            # Each keypoint is on (or within 1.5 cm of) one of the instance's parts: the labels
            # are points of the object, not of the air beside it.
            for k in kps:
                d = min(_distance_to_part(k, part) for part in inst.parts())
                assert d < 0.015, f"{inst.name}: keypoint {k} is {d * 100:.1f} cm from every part"


def _distance_to_part(p, part):
    import numpy as np

    kind, c, size, axis, yaw = part
    q = np.asarray(p) - np.asarray(c)
    if kind == "box":
        cs, sn = np.cos(-yaw), np.sin(-yaw)
        q = np.array([cs * q[0] - sn * q[1], sn * q[0] + cs * q[1], q[2]])
        return float(np.linalg.norm(np.maximum(np.abs(q) - np.asarray(size), 0)))
    if kind == "sphere":
        return max(float(np.linalg.norm(q)) - size[0], 0.0)
    along = 0 if axis == "x" else 2
    r, length = size
    t = np.clip(q[along], -length / 2, length / 2)
    radial = np.delete(q, along)
    if kind == "capsule":
        return max(float(np.hypot(np.linalg.norm(radial), q[along] - t)) - r, 0.0)
    return float(np.hypot(max(np.linalg.norm(radial) - r, 0), abs(q[along]) - length / 2 if abs(q[along]) > length / 2 else 0))


def test_goal_images_show_other_instances_of_the_same_categories():
    import numpy as np

    from d3fields.sim.tasks import TABLE, pick_instances
    from d3fields.sim.world import label_of

    rng = np.random.default_rng(0)
    scene, goal = pick_instances(rng, ["knife", "spoon", "mug", "mug", "mug"])
    assert [label_of(n) for n in scene] == [label_of(n) for n in goal] == ["knife", "spoon", "mug", "mug", "mug"]
    assert scene[0] != goal[0] and scene[1] != goal[1], "a category with spare instances shows another"
    assert sorted(scene[2:]) == sorted(goal[2:]) and scene[2:] != goal[2:], "all three mugs: each in another slot"
    for task in TABLE:
        names, start, goals, goal_names = TASKS[task].sample(3)
        assert len(names) == len(start) == len(goals) == len(goal_names) and TASKS[task].row
        assert [label_of(n) for n in names] == [label_of(n) for n in goal_names]


def test_mask_iou_and_the_engine_s_bilinear_convention():
    import numpy as np

    import d3fields
    from d3fields.sim import score

    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2, :2] = True
    b[:2, 1:3] = True
    iou = score.mask_iou({"mug": a, "pen": np.zeros_like(a)}, {"mug": b, "pen": a})
    # All objects: the final mug (4 pixels) inside the goal's mug and pen (6 pixels).
    assert iou["mug"] == pytest.approx(2 / 6) and iou["pen"] == 0.0 and iou["all"] == pytest.approx(4 / 6)
    # The goal's descriptors are sampled as the engine samples a map (Frame.pixel_descriptor).
    rng = np.random.default_rng(1)
    fmap = rng.normal(size=(9, 12, 5)).astype(np.float32)
    view = {"depth": np.full((30, 40), 0.5, np.float32), "K": [40.0, 40.0, 20.0, 15.0], "world_to_camera": np.eye(4),
            "features": fmap}
    frame = d3fields.Frame.from_arrays([view])
    uv = rng.uniform(0, [39, 29], size=(20, 2))
    ours = score.bilinear(fmap, (40, 30), uv)
    theirs = np.stack([frame.pixel_descriptor(0, float(u), float(v)) for u, v in uv])
    np.testing.assert_allclose(ours, theirs, atol=1e-5)


def test_the_table_scores_every_row_as_the_paper():
    # One seed of two rows through the command line: the files, the rows' fields, and scores
    # that fail when the matching breaks (the fused field finds most labelled keypoints).
    with tempfile.TemporaryDirectory() as out:
        sim("table", "--seeds", "0", "--tasks", "organize-mugs,push-shoes", "--out", out)
        table = json.load(open(os.path.join(out, "table.json")))
        md = open(os.path.join(out, "table.md")).read()
        assert [r["task"] for r in table["rows"]] == ["organize-mugs", "push-shoes"]
        for r in table["rows"]:
            assert r["row"] in md and r["success"] == 1.0 and 0.4 < r["iou_mean"] <= 1.0
            assert r["pairs"] > 0 and len(r["correspondence_fused"]) == len(r["correspondence_raw"]) == 5
            assert r["correspondence_fused"] == sorted(r["correspondence_fused"]), "accuracy grows with the threshold"
            assert r["correspondence_fused"][-1] >= 0.6, r
            # The ablation ran the same seeds with the raw views' descriptors in the goal match.
            assert 0 <= r["ablation_success"] <= 1 and 0.3 < r["ablation_iou_mean"] <= 1.0
        ablation = json.load(open(os.path.join(out, "organize-mugs", "results_ablation.json")))
        assert [e["descriptors"] for e in ablation["episodes"]] == ["raw"]
        results = json.load(open(os.path.join(out, "organize-mugs", "results.json")))
        assert [e["descriptors"] for e in results["episodes"]] == ["fused"]
        e = results["episodes"][0]
        assert sorted(e["objects_placed"]) == sorted(e["goal_objects"]) and e["objects_placed"] != e["goal_objects"]
        assert not [f for f in os.listdir(out) if f.startswith(".")]
    with pytest.raises(subprocess.CalledProcessError) as err:
        sim("table", "--seeds", "0", "--tasks", "organize-nothing", "--out", "unused")
    assert "unknown organize-nothing" in err.value.stderr


def test_small_objects_need_the_finer_association_voxel():
    # serve-food seed 7 puts the smallest tomato (5 cm) on the table: at the engine's 3 cm voxel
    # it shows fewer than the 10 voxels an instance needs and is dropped; the Table 1 tasks'
    # 1.5 cm keeps it (and the session is told so through `association_voxel`).
    import d3fields
    from d3fields.sim.loop import Episode
    from d3fields.sim.world import WORKSPACE

    ep = Episode("serve-food", 7, d3fields.Engine("cpu"), robot="ideal")
    try:
        assert "tomato/2" in ep.labels
        frame, _ = ep.world.observe()
        labels = sorted({n.split("/")[0] for n in ep.labels})
        coarse, _ = d3fields.associate(frame, labels=labels, workspace=WORKSPACE)
        fine, _ = d3fields.associate(frame, labels=labels, workspace=WORKSPACE, voxel=TASKS["serve-food"].association_voxel)
        assert "tomato" not in [i["label"] for i in coarse] and sorted(i["label"] for i in fine) == labels
        goal = ep.goal_view()["goal"]
        with pytest.raises(d3fields.InputError, match="voxel"):
            d3fields.Rearranger(d3fields.Engine("cpu"), goal, labels=labels, association_voxel=0.0).observe(frame)
        with pytest.raises(d3fields.InputError, match="fused or raw"):
            d3fields.Rearranger(d3fields.Engine("cpu"), goal, labels=labels, descriptors="fusion")
    finally:
        ep.world.close()


def test_the_planners_own_pushes_are_recorded_for_training():
    """`collect-push --policy`: the push task's closed loop, each executed push with the tracked
    keypoints before and after it, consecutive and in the format `learn-push` and `d3fields
    dynamics eval` read."""
    import numpy as np

    with tempfile.TemporaryDirectory() as out:
        sim("collect-push", "--episodes", "1", "--seed", "3", "--policy", "analytic", "--out", out)
        e = json.load(open(os.path.join(out, "episode_000.json")))
        assert e["object"] == "shoe" and e["policy"] == "analytic" and e["seed"] == 3
        assert len(e["actions"]) >= 1 and len(e["keypoints"]) == len(e["actions"]) + 1 == len(e["lost"])
        k = np.asarray(e["keypoints"])
        assert k.shape[1:] == (40, 3) and all(len(a) == 4 for a in e["actions"])
        # The planner pushed the box towards its goal: the keypoints moved with each push.
        assert np.linalg.norm(k[-1].mean(0)[:2] - k[0].mean(0)[:2]) > 0.03
        # The box's true poses at the same moments (for evaluation): it moved as its keypoints
        # did, to within tracking's error.
        poses = np.asarray(e["poses"])
        assert poses.shape == (len(e["keypoints"]), 3)
        true_move = poses[-1, :2] - poses[0, :2]
        assert np.linalg.norm(true_move - (k[-1].mean(0)[:2] - k[0].mean(0)[:2])) < 0.01
        from d3fields.sim.learn import transitions_of, windows_of

        assert len(transitions_of([e])) == len(e["actions"]) - sum(e["lost"][1:])
        assert len(windows_of([e], 1)) >= len(transitions_of([e]))
