"""The Python package against the Rust CLI on the bundled scene, array round trips and errors."""

import os
import pathlib
import subprocess
import tempfile

import numpy as np
import pytest

import d3fields
from helpers import ROOT, SCENE, cli  # noqa: F401

def read_npy(path):
    return np.load(path)


@pytest.fixture(scope="module")
def scene():
    return d3fields.Scene.load(SCENE)


@pytest.fixture(scope="module")
def points():
    rng = np.random.default_rng(3)
    return rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.15], size=(500, 3)).astype(np.float32)


def test_python_equals_the_cli(scene, points):
    frame = scene.frame(1)
    _, frame = d3fields.associate(frame, scene.queries, scene.workspace)
    field = d3fields.Engine("cpu").fuse(frame)
    out = field.query(points)
    with tempfile.TemporaryDirectory() as d:
        np.save(os.path.join(d, "p.npy"), points)
        subprocess.run(
            [cli(), "query", SCENE, "--frame", "1", "--points", os.path.join(d, "p.npy"), "--out", d, "--backend", "cpu"],
            check=True,
            capture_output=True,
        )
        for name in ["dist", "valid", "features", "instance", "color"]:
            want = read_npy(os.path.join(d, f"{name}.npy"))
            assert out[name].shape == want.shape, name
            np.testing.assert_array_equal(out[name], want, err_msg=name)


def test_frame_from_arrays_round_trip(scene, points):
    h, w = 48, 64
    yy, xx = np.mgrid[0:h, 0:w]
    depth = np.full((h, w), 0.8, np.float32)
    color = np.zeros((h, w, 3), np.uint8)
    color[..., 0] = 255
    feats = np.random.default_rng(1).normal(size=(6, 8, 16)).astype(np.float16)
    masks = ((xx > 20) & (xx < 40)).astype(np.uint8)
    view = {
        "depth": depth,
        "K": np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]),
        "world_to_camera": np.eye(4),
        "color": color,
        "features": feats,
        "masks": masks,
        "instances": [{"id": 1, "label": "box", "confidence": 0.9}],
    }
    frame = d3fields.Frame.from_arrays([view])
    assert frame.views == 1 and frame.feature_channels == 16
    field = d3fields.Engine("cpu").fuse(frame)
    pts = np.array([[0.0, 0.0, 0.8], [0.0, 0.0, 0.5], [0.0, 0.0, -1.0]], np.float32)
    out = field.query(pts)
    assert out["valid"].tolist() == [True, True, False]
    assert abs(out["dist"][0]) < 1e-5 and abs(out["dist"][1] - 0.02) < 1e-5 and out["dist"][2] == d3fields.FAR
    np.testing.assert_allclose(out["color"][0], [1.0, 0.0, 0.0], atol=1e-5)
    assert out["features"].dtype == np.float32 and out["features"].shape == (3, 16)
    assert out["instance"].shape == (3, 2) and out["instance"][0, 1] > 0.99
    g = field.grid((-0.1, -0.1, 0.7), (0.1, 0.1, 0.9), 0.05, outputs=["dist"])
    assert list(g) == ["dist"] and g["dist"].shape == (4, 4, 4)
    d = frame.pixel_descriptor(0, 31.5, 23.5)
    s = field.similarity(d, pts[:1])
    assert s.shape == (1,) and s[0] > 0.9


def test_errors_are_raised_as_documented(scene):
    field = d3fields.Engine("cpu").fuse(scene.frame(0))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        field.query(np.zeros((4, 2), np.float32))
    with pytest.raises(TypeError, match="float32"):
        field.query(np.zeros((4, 3), np.float64))
    with pytest.raises(ValueError, match="contiguous"):
        field.query(np.zeros((3, 6), np.float32)[:, ::2])
    with pytest.raises(ValueError, match="unknown output"):
        field.query(np.zeros((1, 3), np.float32), outputs=["normals"])
    with pytest.raises(ValueError, match="step"):
        field.grid((0, 0, 0), (1, 1, 1), 0.0)
    with pytest.raises(ValueError, match="frame 9"):
        scene.frame(9)
    with pytest.raises(ValueError, match="not found"):
        d3fields.Scene.load("/no/such/scene")
    with pytest.raises(ValueError, match="backend"):
        d3fields.Engine("tpu")
    with pytest.raises(ValueError, match="depth"):
        d3fields.Frame.from_arrays([{"K": [1, 1, 0, 0], "world_to_camera": np.eye(4)}])
    bad = np.eye(4)
    bad[2, 2] = 0.0
    with pytest.raises(ValueError, match="rotation"):
        d3fields.Frame.from_arrays([{"depth": np.ones((4, 4), np.float32), "K": [1, 1, 0, 0], "world_to_camera": bad}])
    engine = d3fields.Engine("cpu")
    first = engine.fuse(scene.frame(0))
    engine.fuse(scene.frame(1))
    with pytest.raises(d3fields.StaleFieldError, match="replaced") as e:
        first.query(np.zeros((1, 3), np.float32))
    assert isinstance(e.value, RuntimeError) and isinstance(e.value, d3fields.Error)


def test_mesh_and_association(scene):
    frame = scene.frame(0)
    instances, frame = d3fields.associate(frame, scene.queries, scene.workspace)
    assert [i["label"] for i in instances] == ["duck", "mug", "mug"]
    field = d3fields.Engine().fuse(frame)
    m = field.mesh(*scene.workspace, step=0.01, color="instance")
    assert m["triangles"].dtype == np.uint32 and m["triangles"].max() < len(m["positions"])
    assert m["colors"].shape == m["positions"].shape and m["colors"].dtype == np.uint8
    split = field.mesh(*scene.workspace, step=0.01, color="rgb", instances=True)
    parts = split["parts"]
    assert sorted(p["id"] for p in parts) == [0, 1, 2, 3]
    # Faces are kept whole: every face of the mesh lands in exactly one part.
    assert sum(len(p["triangles"]) for p in parts) == len(split["triangles"])
    for p in parts:
        assert len(p["triangles"]) > 0 and p["triangles"].max() < len(p["positions"])
        assert p["colors"].shape == p["positions"].shape
    closed = field.mesh(*scene.workspace, step=0.01, closed=True)
    assert len(closed["triangles"]) > len(split["triangles"])


def test_readme_example_runs():
    readme = (ROOT / "README.md").read_text()
    code = readme.split("```python\n", 1)[1].split("```", 1)[0]
    cwd = os.getcwd()
    os.chdir(ROOT)
    ns = {"__name__": "readme"}
    try:
        exec(compile(code, "README example", "exec"), ns)
    finally:
        os.chdir(cwd)
    # What it printed is what the engine gives: the bundled scene's three objects, and at the
    # point queried the same values a CPU field of the same frame gives.
    assert len(ns["instances"]) == 3
    out = ns["out"]
    assert out["dist"].shape == (1,) and out["instance"].shape[0] == 1
    reference = d3fields.Engine("cpu").fuse(ns["frame"]).query(np.array([[0.0, 0.0, 0.02]], np.float32))
    np.testing.assert_allclose(out["dist"], reference["dist"], atol=1e-5)
    assert out["instance"].argmax(axis=1)[0] == reference["instance"].argmax(axis=1)[0]


def test_concurrent_callers_get_the_serial_results(scene):
    """Threads sharing one field serialise safely; separate engines' fields run side by side
    (the GIL is released while the engine works). Both equal a serial run exactly."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(7)
    lo, hi = np.array(scene.workspace[0]), np.array(scene.workspace[1])
    batches = [(lo + (hi - lo) * rng.random((4000, 3))).astype(np.float32) for _ in range(6)]
    fields = [d3fields.Engine("cpu").fuse(scene.frame(t)) for t in (0, 1)]
    serial = [fields[k % 2].query(b) for k, b in enumerate(batches)]

    def work(k):
        return [fields[k % 2].query(batches[k]) for _ in range(3)]

    with ThreadPoolExecutor(max_workers=6) as pool:
        results = list(pool.map(work, range(len(batches))))
    for k, runs in enumerate(results):
        for r in runs:
            for name in ("dist", "valid", "features"):
                np.testing.assert_array_equal(r[name], serial[k][name], err_msg=f"batch {k} {name}")


def test_an_out_of_memory_grid_is_an_error_before_any_work(scene):
    """A grid whose outputs would not fit in memory (0.5 mm over the workspace: 270 M cells ×
    128 channels, 140 GB) is refused at once, on every entry point: Python, the CLI, and the
    same field still answers afterwards."""
    import time

    field = d3fields.Engine("cpu").fuse(scene.frame(0))
    lo, hi = scene.workspace
    start = time.perf_counter()
    with pytest.raises(d3fields.MemoryBudgetError, match="bytes allowed"):
        field.grid(lo, hi, 0.0005)
    assert time.perf_counter() - start < 5.0, "the refusal came after work"
    assert field.grid(lo, hi, 0.05, outputs=["dist"])["dist"].ndim == 3
    with tempfile.TemporaryDirectory() as d:
        r = subprocess.run(
            [cli(), "grid", SCENE, "--lower", ",".join(map(str, lo)), "--upper", ",".join(map(str, hi)), "--step", "0.0005",
             "--backend", "cpu", "--out", os.path.join(d, "g")],
            capture_output=True, text=True,
        )
        assert r.returncode != 0 and "bytes allowed" in r.stderr, r.stderr
        assert not os.path.exists(os.path.join(d, "g", "features.npy"))


def test_similarity_to_several_references_without_descriptors(scene, points):
    field = d3fields.Engine("cpu").fuse(scene.frame(1))
    feats = field.query(points, outputs=["features"])["features"]
    refs = np.ascontiguousarray(feats[[3, 40, 77]])
    sim = field.similarity(refs, points)
    assert sim.shape == (len(points), 3) and sim.dtype == np.float32
    norms = np.linalg.norm(feats, axis=1, keepdims=True) * np.linalg.norm(refs, axis=1)
    want = np.where(norms > 0, feats @ refs.T / np.where(norms > 0, norms, 1), 0)
    np.testing.assert_allclose(sim, want, atol=1e-5)
    np.testing.assert_allclose(field.similarity(refs[1], points), sim[:, 1], atol=1e-6)
    with pytest.raises(ValueError, match="descriptor channels"):
        field.similarity(np.ones((2, 5), np.float32), points)
    with pytest.raises(ValueError, match="at most 32"):
        field.similarity(np.ones((33, feats.shape[1]), np.float32), points)


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_float16_descriptors_are_the_float32_ones_rounded(scene, points, backend):
    field = d3fields.Engine(backend).fuse(scene.frame(1))
    want = field.query(points, outputs=["features"])["features"]
    got = field.query_features_f16(points)
    assert got.dtype == np.float16 and got.shape == want.shape
    # Within one float16 rounding (2^-11 relative) of the float32 descriptors.
    np.testing.assert_allclose(got.astype(np.float32), want, rtol=2 ** -11, atol=1e-5)
    with pytest.raises(ValueError, match="not finite|finite"):
        field.query_features_f16(np.full((2, 3), np.nan, np.float32))


def test_query_into_preallocated_arrays(scene, points):
    """`query(points, out=...)` writes the outputs it names into the caller's arrays and returns
    them: equal to a plain query, nothing allocated, errors for wrong arrays."""
    field = d3fields.Engine("cpu").fuse(scene.frame(1))
    want = field.query(points)
    n, c = len(points), want["features"].shape[1]
    out = {"dist": np.empty(n, np.float32), "valid": np.empty(n, bool), "features": np.empty((n, c), np.float32)}
    got = field.query(points, out=out)
    assert got is out
    for k in out:
        np.testing.assert_array_equal(out[k], want[k], err_msg=k)
    addresses = [a.__array_interface__["data"][0] for a in out.values()]
    field.query(points[::-1].copy(), out=out)  # reused in place
    assert [a.__array_interface__["data"][0] for a in out.values()] == addresses
    np.testing.assert_array_equal(out["dist"], want["dist"][::-1])
    with pytest.raises(ValueError, match="first dimension"):
        field.query(points, out={"dist": np.empty(n + 1, np.float32)})
    with pytest.raises(TypeError, match="float32"):
        field.query(points, out={"dist": np.empty(n, np.float64)})
    with pytest.raises(ValueError, match="has .* values|needs"):
        field.query(points, out={"features": np.empty((n, c + 1), np.float32)})
    with pytest.raises(ValueError, match="C-contiguous"):
        field.query(points, out={"features": np.empty((c, n), np.float32).T})
    with pytest.raises(ValueError, match="unknown output"):
        field.query(points, out={"normals": np.empty(n, np.float32)})



def test_fortran_ordered_inputs_are_refused_not_misread(scene, points):
    """numpy's contiguous-slice view accepts Fortran order, whose flat order is column-major:
    such points would be read as the wrong coordinates, so they are refused."""
    field = d3fields.Engine("cpu").fuse(scene.frame(1))
    with pytest.raises(ValueError, match="C-contiguous"):
        field.query(np.asfortranarray(points))
    np.testing.assert_array_equal(field.query(np.ascontiguousarray(points))["dist"], field.query(points)["dist"])


def test_precision_recall_is_the_pr_command_s_curve():
    # Four points, two positives; thresholds 0, 0.5: above 0 three points (two positives),
    # above 0.5 one (a positive).
    sim = np.array([0.9, 0.4, 0.2, -0.3], np.float32)
    pos = np.array([True, True, False, False])
    c = d3fields.precision_recall(sim, pos, thresholds=[0.5, 0.0])
    np.testing.assert_allclose(c["thresholds"], [0.0, 0.5])
    np.testing.assert_allclose(c["precision"], [2 / 3, 1.0], rtol=1e-6)
    np.testing.assert_allclose(c["recall"], [1.0, 0.5])
    # Trapezoids over recall: (1 − 0.5) · (2/3 + 1) / 2.
    assert c["auc"] == pytest.approx(0.5 * (2 / 3 + 1) / 2, rel=1e-6)
    assert len(d3fields.precision_recall(sim, pos)["thresholds"]) == 201
    with pytest.raises(ValueError, match="one each per point"):
        d3fields.precision_recall(sim, pos[:3])
    with pytest.raises(ValueError, match="finite"):
        d3fields.precision_recall(sim, pos, thresholds=[float("nan")])
