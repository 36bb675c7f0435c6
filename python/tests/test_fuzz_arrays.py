"""Fuzzing the array entry points (Frame.from_arrays, Goal.from_arrays): random shapes, dtypes,
NaN and infinite values, wrong instance lists. Each call either builds a valid object or raises
TypeError/ValueError; a Rust panic would surface as pyo3's PanicException (a BaseException, not
an Exception), so the test catches only those two. D3F_FUZZ_CASES sets the number of cases."""

import os

import numpy as np
import pytest

import d3fields

CASES = int(os.environ.get("D3F_FUZZ_CASES", "400"))
DTYPES = [np.float32, np.float64, np.float16, np.uint8, np.int32, np.bool_]


def rand_array(rng, good_shape, good_dtype):
    """A mutation of an array of `good_shape` and `good_dtype`: another dtype, another rank or
    size (zero included), NaN/inf values, non-contiguous, or the good one."""
    shape, dtype = list(good_shape), good_dtype
    r = rng.random()
    if r < 0.15:
        dtype = DTYPES[rng.integers(len(DTYPES))]
    elif r < 0.3:
        shape = [int(rng.integers(0, 5)) for _ in range(int(rng.integers(0, 4)))]
    elif r < 0.4 and shape:
        shape[int(rng.integers(len(shape)))] = int(rng.integers(0, 3))
    a = (rng.random(shape) * 2).astype(dtype) if shape else np.array(rng.random(), dtype)
    if rng.random() < 0.1 and a.dtype.kind == "f" and a.size:
        a.flat[int(rng.integers(a.size))] = [np.nan, np.inf, -np.inf][int(rng.integers(3))]
    if rng.random() < 0.05 and a.ndim >= 2 and a.shape[1] > 1:
        a = a[:, ::2]
    return a


def rand_instances(rng):
    r = rng.random()
    if r < 0.6:
        return [{"id": int(rng.integers(0, 300)), "label": "mug", "confidence": float(rng.uniform(-0.5, 1.5))}
                for _ in range(int(rng.integers(0, 4)))]
    if r < 0.8:
        return [{"label": "mug"}]
    return [1, "x", None][int(rng.integers(3))]


def call(f):
    """True when `f` built its object, False when it refused the input with a Python error
    (a Rust panic would be a PanicException, which is none of these, and fail the test)."""
    try:
        f()
        return True
    except (TypeError, ValueError, OverflowError):
        return False


def check_mix(built, what):
    """The mutations must leave both outcomes common: a checker that refused every input (or
    accepted every one) would pass the never-panics half alone."""
    assert 0.05 * CASES <= built <= 0.95 * CASES, f"{what}: {built} of {CASES} cases built"


def test_frame_from_arrays_never_panics():
    rng = np.random.default_rng(int(os.environ.get("D3F_FUZZ_SEED", "0")))
    h, w = 12, 16
    built = 0
    for _ in range(CASES):
        view = {
            "depth": rand_array(rng, (h, w), np.float32),
            "K": [20.0, 20.0, 7.5, 5.5] if rng.random() < 0.5 else rand_array(rng, (3, 3), np.float64),
            "world_to_camera": rand_array(rng, (4, 4), np.float64) if rng.random() < 0.5 else np.eye(4),
        }
        if rng.random() < 0.5:
            view["color"] = rand_array(rng, (h, w, 3), np.uint8)
        if rng.random() < 0.5:
            view["features"] = rand_array(rng, (3, 4, 8), np.float32)
        if rng.random() < 0.5:
            view["masks"] = rand_array(rng, (h, w), np.uint8)
            view["instances"] = rand_instances(rng)
        for k in list(view):
            if rng.random() < 0.03:
                del view[k]
        built += call(lambda: d3fields.Frame.from_arrays([view] * int(rng.integers(1, 3))))
    check_mix(built, "Frame.from_arrays")


def test_goal_from_arrays_never_panics():
    rng = np.random.default_rng(int(os.environ.get("D3F_FUZZ_SEED", "0")) + 1)
    h, w = 12, 16
    built = 0
    for _ in range(CASES):
        masks = rand_array(rng, (h, w), np.uint8) if rng.random() < 0.5 else None
        built += call(lambda: d3fields.Goal.from_arrays(
            rand_array(rng, (h, w, 3), np.uint8),
            rand_array(rng, (3, 4, 8), np.float32),
            [20.0, 20.0, 7.5, 5.5] if rng.random() < 0.5 else rand_array(rng, (3, 3), np.float64),
            rand_array(rng, (4, 4), np.float64) if rng.random() < 0.3 else np.eye(4),
            masks=masks,
            instances=rand_instances(rng) if masks is not None else None,
        ))
    check_mix(built, "Goal.from_arrays")


def test_valid_arrays_still_build():
    h, w = 12, 16
    d3fields.Frame.from_arrays([{"depth": np.full((h, w), 0.5, np.float32), "K": [20.0, 20.0, 7.5, 5.5], "world_to_camera": np.eye(4)}])
    goal = d3fields.Goal.from_arrays(np.zeros((h, w, 3), np.uint8), np.ones((3, 4, 8), np.float32), [20.0, 20.0, 7.5, 5.5], np.eye(4))
    assert goal.size == (w, h)
    with pytest.raises(ValueError):
        d3fields.Goal.from_arrays(np.zeros((h, w, 3), np.uint8), np.ones((3, 4, 8), np.float32), [20.0, 20.0, 7.5, 5.5], np.eye(4),
                                  masks=np.ones((h, w), np.uint8), instances=[])
