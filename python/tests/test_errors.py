"""Engine errors arrive as the `d3fields.Error` subclass of their kind (`python/d3fields/errors.py`):
bad input, unsupported requests, a lost device, a memory budget and other device failures,
each raised where the Rust error has that kind."""

import os
import subprocess
import sys

import numpy as np
import pytest

import d3fields
from helpers import ROOT, SCENE


def gpu_engine():
    """A GPU engine on whatever adapter exists; a failure when D3F_REQUIRE_GPU=1 and none does."""
    try:
        return d3fields.Engine("gpu")
    except d3fields.DeviceError as e:
        if os.environ.get("D3F_REQUIRE_GPU") == "1":
            raise
        pytest.skip(f"no GPU adapter: {e}")


def plane_view(w, h, channels, rng, masks=True):
    """A camera 0.8 m above a plane, looking down, with random descriptors and one instance."""
    world_to_camera = np.diag([1.0, -1.0, -1.0, 1.0])
    world_to_camera[2, 3] = 0.8
    view = {
        "depth": np.full((h, w), 0.8, np.float32),
        "K": [w * 0.9, w * 0.9, (w - 1) / 2, (h - 1) / 2],
        "world_to_camera": world_to_camera,
        "features": rng.normal(size=(h, w, channels)).astype(np.float32),
    }
    if masks:
        m = np.zeros((h, w), np.uint8)
        m[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = 1
        view["masks"] = m
        view["instances"] = [{"id": 1, "label": "box", "confidence": 1.0}]
    return view


def test_the_classes_are_one_family():
    for cls in [d3fields.InputError, d3fields.UnsupportedError, d3fields.DeviceLostError,
                d3fields.MemoryBudgetError, d3fields.DeviceError, d3fields.StaleFieldError]:
        assert issubclass(cls, d3fields.Error)
    assert issubclass(d3fields.InputError, ValueError)
    assert issubclass(d3fields.MemoryBudgetError, MemoryError)
    assert issubclass(d3fields.DeviceLostError, RuntimeError)
    assert not issubclass(d3fields.UnsupportedError, ValueError)


def test_bad_input_is_an_input_error():
    with pytest.raises(d3fields.InputError, match="nowhere"):
        d3fields.Scene.load(str(ROOT / "nowhere"))
    scene = d3fields.Scene.load(SCENE)
    with pytest.raises(d3fields.InputError, match="frame 9"):
        scene.frame(9)
    field = d3fields.Engine("cpu").fuse(scene.frame(0))
    with pytest.raises(d3fields.InputError, match="step"):
        field.grid([0, 0, 0], [0.1, 0.1, 0.1], -1.0)
    # A keyword the engine parses itself (a planning error, not a binding's check): bad input.
    engine = d3fields.Engine("cpu")
    instances, frame = d3fields.associate(scene.frame(0), scene.queries, scene.workspace)
    tracker = d3fields.Tracker(engine, frame, instances, keypoints=10)
    goal = d3fields.Goal.load(SCENE + "/goal")
    with pytest.raises(d3fields.InputError, match="unknown task"):
        d3fields.plan(engine, tracker, goal, object=1, task="juggle")


def test_outputs_over_the_limit_are_a_memory_budget_error():
    scene = d3fields.Scene.load(SCENE)
    field = d3fields.Engine("cpu").fuse(scene.frame(0))
    # 10⁹ cells × 128 descriptor channels: far over the output limit, refused before any work.
    with pytest.raises(d3fields.MemoryBudgetError, match="max_output_bytes") as e:
        field.grid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.001)
    assert isinstance(e.value, MemoryError)


def test_tracking_maps_over_several_bindings_is_unsupported():
    engine = gpu_engine()
    rng = np.random.default_rng(7)
    # Three views of 128 × 128 × 1024 float32 descriptors: 64 MiB each, so each fits a 128 MiB
    # storage binding (WebGPU's default, lavapipe's) but together they span several, and the
    # tracking kernel reads every view in one.
    views = [plane_view(128, 128, 1024, rng) for _ in range(3)]
    frame = d3fields.Frame.from_arrays(views)
    with pytest.raises(d3fields.UnsupportedError, match="storage bindings"):
        d3fields.Tracker(engine, frame, [{"id": 1, "label": "box"}], keypoints=8, iterations=2)


def test_a_lost_device_is_a_device_lost_error():
    engine = gpu_engine()
    rng = np.random.default_rng(8)
    field = engine.fuse(d3fields.Frame.from_arrays([plane_view(32, 24, 8, rng, masks=False)]))
    points = np.array([[0.0, 0.0, 0.0]], np.float32)
    field.query(points)
    engine.destroy_device()
    with pytest.raises(d3fields.DeviceLostError, match="lost") as e:
        field.query(points)
    assert isinstance(e.value, RuntimeError)


def test_no_adapter_is_a_device_error():
    # wgpu's backends narrowed to one this platform does not have: no adapter at all.
    backend = "metal" if sys.platform.startswith("linux") else "gl"
    code = (
        "import d3fields\n"
        "try:\n"
        "    d3fields.Engine('gpu')\n"
        "except d3fields.Error as e:\n"
        "    print(type(e).__name__)\n"
    )
    env = dict(os.environ, WGPU_BACKEND=backend)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "DeviceError", out.stdout + out.stderr
