"""The dataset job (python -m d3fields.batch): the in-process run is the reference; a two-node Ray
cluster on the loopback address gives the same bytes, survives a worker killed mid-run, and
reports bad episodes by name while the others finish."""

import json
import os
import pathlib
import shutil
import secrets
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

import d3fields
from d3fields import batch
from helpers import ROOT, SCENE

EPISODES = 20
COUNT = 300  # points per frame: small episodes, the same code path as GenDP's thousands


def make_episode(dst: pathlib.Path, frames):
    """An episode of the bundled scene's `frames` (files linked, not copied)."""
    src = pathlib.Path(SCENE)
    dst.mkdir(parents=True)
    (dst / "scene.json").symlink_to(src / "scene.json")
    for cam in sorted(src.glob("camera_*")):
        d = dst / cam.name
        d.mkdir()
        for f in ("camera_params.npy", "camera_extrinsics.npy"):
            (d / f).symlink_to(cam / f)
        for sub, exts in (("color", ["png"]), ("depth", ["png"]), ("features", ["npy"]), ("masks", ["png", "json"])):
            (d / sub).mkdir()
            for t in frames:
                for e in exts:
                    (d / sub / f"{t}.{e}").symlink_to(cam / sub / f"{t}.{e}")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """20 good episodes (two frames each, different pairs), two bad ones, reference descriptors
    and the in-process reference run."""
    root = tmp_path_factory.mktemp("batch")
    good = root / "episodes"
    for i in range(EPISODES):
        make_episode(good / f"ep{i:02d}", sorted({i % 4, (i + 1 + i // 4) % 4}))
    bad = root / "bad"
    make_episode(bad / "missing_view", [0, 1])
    (bad / "missing_view" / "camera_2" / "depth" / "1.png").unlink()
    make_episode(bad / "corrupt_depth", [0])
    depth = bad / "corrupt_depth" / "camera_1" / "depth" / "0.png"
    data = depth.read_bytes()
    depth.unlink()
    depth.write_bytes(data[: len(data) // 2])  # a truncated PNG
    refs = np.random.default_rng(7).standard_normal((3, 128)).astype(np.float32)
    np.save(root / "refs.npy", refs)
    options = batch.Options(count=COUNT, outputs=("positions", "dist", "similarity", "instance", "color"), group=1,
                            backend="cpu")
    manifest = batch.run([str(good), str(bad)], str(root / "reference"), options, str(root / "refs.npy"))
    return {"root": root, "good": good, "bad": bad, "options": options, "manifest": manifest,
            "refs": str(root / "refs.npy")}


def test_semantic_points_refuses_what_the_frame_cannot_give():
    scene = d3fields.Scene.load(SCENE)
    field = d3fields.Engine("cpu").fuse(scene.frame(0), mu=scene.mu)
    out = field.semantic_points(count=50, workspace=scene.workspace)
    assert out["positions"].shape == (50, 3) and set(out) >= {"dist", "instance", "color", "candidates", "timings"}
    with pytest.raises(d3fields.InputError, match="fewer than the 10000000 asked for"):
        field.semantic_points(count=10_000_000)
    with pytest.raises(d3fields.InputError, match="unknown semantic output 'features'"):
        field.semantic_points(outputs=["features"])
    with pytest.raises(d3fields.InputError, match="reference descriptors"):
        field.semantic_points(outputs=["similarity"])
    with pytest.raises(d3fields.InputError, match="whole rows"):
        field.semantic_points(references=np.ones((2, 5), np.float32))


def files_of(out: pathlib.Path):
    """Every episode file's bytes, by relative path (the manifests aside)."""
    return {
        str(p.relative_to(out)): p.read_bytes()
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.name not in ("manifest.json", "options.json", "episode.json")
    }


def test_in_process_run_writes_every_episode_and_reports_the_bad_ones(dataset):
    m, out = dataset["manifest"], dataset["root"] / "reference"
    assert [e["episode"] for e in m["episodes"]] == [f"ep{i:02d}" for i in range(EPISODES)]
    failures = {f["episode"]: f for f in m["failures"]}
    assert set(failures) == {"missing_view", "corrupt_depth"}
    assert "camera_2/depth/1.png" in failures["missing_view"]["error"]
    assert failures["corrupt_depth"]["kind"] == "InputError"
    assert "camera_1/depth/0.png" in failures["corrupt_depth"]["error"]
    assert not (out / "missing_view").exists() and not (out / "corrupt_depth").exists(), "nothing of a bad episode"
    assert not (out / ".staging").exists()
    assert m["engine"] == d3fields.__version__ and m["options"]["count"] == COUNT
    # Each file holds what the library call gives for that frame.
    e = m["episodes"][5]
    scene = d3fields.Scene.load(e["path"])
    engine = d3fields.Engine("cpu")
    refs = np.load(dataset["refs"])
    for f in e["files"]:
        z = np.load(out / e["episode"] / f["file"])
        assert z["positions"].shape == (1, COUNT, 3) and z["similarity"].shape == (1, COUNT, 3)
        t = int(z["frames"][0])
        want = engine.fuse(scene.frame(t), mu=scene.mu).semantic_points(
            count=COUNT, workspace=scene.workspace, references=refs,
            outputs=["dist", "similarity", "instance", "color"])
        for k in ("positions", "dist", "similarity", "color"):
            np.testing.assert_array_equal(z[k][0], want[k], err_msg=k)
        n = int(z["instance_channels"][0])
        np.testing.assert_array_equal(z["instance"][0][:, :n], want["instance"])
        assert not z["instance"][0][:, n:].any()
    # npz files are deterministic: a second in-process run of one episode gives the same bytes.
    again = dataset["root"] / "again"
    batch.run([str(dataset["good"] / "ep05")], str(again), dataset["options"], dataset["refs"])
    assert files_of(again) == {k: v for k, v in files_of(out).items() if k.startswith("ep05/")}


def test_rerun_skips_finished_episodes_and_refuses_other_options(dataset, tmp_path):
    out = tmp_path / "out"
    opts = batch.Options(count=COUNT, group=2, backend="cpu")
    first = batch.run([str(dataset["good"] / "ep01"), str(dataset["good"] / "ep02")], str(out), opts)
    assert first["run"]["processed"] == 2
    again = batch.run([str(dataset["good"] / "ep01"), str(dataset["good"] / "ep02"), str(dataset["good"] / "ep03")],
                      str(out), opts)
    assert (again["run"]["processed"], again["run"]["skipped"]) == (1, 2)
    assert [e["episode"] for e in again["episodes"]] == ["ep01", "ep02", "ep03"]
    with pytest.raises(batch.JobError, match="other options \\(count\\)"):
        batch.run([str(dataset["good"] / "ep01")], str(out), batch.Options(count=COUNT + 1, group=2, backend="cpu"))
    with pytest.raises(batch.JobError, match="no weights file"):
        batch.run([str(dataset["good"] / "ep01")], str(tmp_path / "x"), batch.Options(features="dinov2:no/such.st"))
    with pytest.raises(batch.JobError, match="must be one of"):
        batch.run([str(dataset["good"] / "ep01")], str(tmp_path / "x2"), batch.Options(features="dinov3"))
    with pytest.raises(batch.JobError, match="go together"):
        batch.run([str(dataset["good"] / "ep01")], str(tmp_path / "y"),
                  batch.Options(outputs=("positions", "similarity")))
    with pytest.raises(batch.JobError, match="unique"):
        batch.run([str(dataset["good"] / "ep01"), str(dataset["good"] / "ep01")], str(tmp_path / "z"))
    # The command line: a refused job exits 2 and names the problem.
    p = subprocess.run([sys.executable, "-m", "d3fields.batch", "run", str(dataset["good"] / "ep01"),
                        "--out", str(out), "--count", "7"], capture_output=True, text=True)
    assert p.returncode == 2 and "other options" in p.stderr, p.stderr


def test_descriptors_computed_from_colour(dataset, tmp_path):
    """--features dinov2:PATH: each frame's maps come from the model, the same as the library call."""
    model = ROOT / "tests" / "data" / "dinov2" / "reg_d2_w96.safetensors"
    refs = np.random.default_rng(3).standard_normal((2, 96)).astype(np.float32)
    np.save(tmp_path / "refs96.npy", refs)
    opts = batch.Options(count=COUNT, outputs=("positions", "dist", "similarity"), group=1, backend="cpu",
                         features=f"dinov2:{model}")
    m = batch.run([str(dataset["good"] / "ep03")], str(tmp_path / "out"), opts, str(tmp_path / "refs96.npy"))
    assert m["options"]["model"] and not m["failures"]
    e = m["episodes"][0]
    scene = d3fields.Scene.load(e["path"])
    seen = d3fields.Dinov2(str(model)).frame(scene.frame(e["frames"][0]))
    want = d3fields.Engine("cpu").fuse(seen, mu=scene.mu).semantic_points(
        count=COUNT, workspace=scene.workspace, references=refs, outputs=["dist", "similarity"])
    z = np.load(tmp_path / "out" / "ep03" / e["files"][0]["file"])
    np.testing.assert_array_equal(z["similarity"][0], want["similarity"])
    # dinov2-f16:PATH holds the model in float16 weights and activations on the worker's engine
    # (the CPU twin here rounds as the GPU does): nearly the float32 similarities, not them.
    opts16 = batch.Options(count=COUNT, outputs=("positions", "dist", "similarity"), group=1, backend="cpu",
                           features=f"dinov2-f16:{model}")
    m16 = batch.run([str(dataset["good"] / "ep03")], str(tmp_path / "out16"), opts16, str(tmp_path / "refs96.npy"))
    assert not m16["failures"]
    z16 = np.load(tmp_path / "out16" / "ep03" / m16["episodes"][0]["files"][0]["file"])
    np.testing.assert_array_equal(z16["positions"], z["positions"])
    d = np.abs(z16["similarity"] - z["similarity"]).max()
    assert 0.0 < d < 1e-2, d
    with pytest.raises(batch.JobError, match="dinov2-f16:PATH"):
        batch.Options(features="dinov3:x").check(None)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A Ray head and a second node process on 127.0.0.1, one CPU each."""
    if os.environ.get("D3F_REQUIRE_PYTHON") == "1":
        import ray  # noqa: F401  (CI installs the extra, scripts/test.sh: a missing Ray fails there)
    else:
        pytest.importorskip("ray", reason="the Ray extra is not installed: pip install 'd3fields[batch]'")
    ray_bin = str(pathlib.Path(sys.executable).with_name("ray"))
    port = free_port()
    tmp = tmp_path_factory.mktemp("ray")
    # Ray 2.61 and later require token authentication for every cluster: one token for the
    # nodes and the jobs that connect (they inherit this process's environment); older Rays
    # honour the same variables since 2.52.
    auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    saved = {k: os.environ.get(k) for k in auth}
    os.environ.update(auth)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    common = ["--num-cpus=1", "--disable-usage-stats"]
    subprocess.run([ray_bin, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
                    "--include-dashboard=false", f"--temp-dir={tmp}", *common], check=True, env=env,
                   capture_output=True)
    address = f"127.0.0.1:{port}"
    try:
        subprocess.run([ray_bin, "start", f"--address={address}", "--node-ip-address=127.0.0.1", *common],
                       check=True, env=env, capture_output=True)
        yield address
    finally:
        subprocess.run([ray_bin, "stop", "--force"], env=env, capture_output=True)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def job(dataset, out, address, *extra):
    return [sys.executable, "-m", "d3fields.batch", "run", str(dataset["good"]), str(dataset["bad"]), "--out",
            str(out), "--count", str(COUNT), "--outputs", "positions,dist,similarity,instance,color", "--group", "1",
            "--backend", "cpu", "--similarity", dataset["refs"], "--workers", "2", "--address", address, *extra]


def worker_pids():
    """Processes of the job's Ray workers (Ray titles them after the worker class)."""
    pids = []
    for p in pathlib.Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if b"EpisodeWorker" in (p / "cmdline").read_bytes():
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def check_like_reference(dataset, out, manifest):
    ref = dataset["root"] / "reference"
    assert files_of(out) == files_of(ref), "every output equals the in-process run, bit for bit"
    names = [e["episode"] for e in manifest["episodes"]]
    assert names == [f"ep{i:02d}" for i in range(EPISODES)], "every episode once"
    strip = lambda e: {k: v for k, v in e.items() if k not in ("path",)}  # noqa: E731
    assert [strip(e) for e in manifest["episodes"]] == [strip(e) for e in dataset["manifest"]["episodes"]]
    assert {f["episode"] for f in manifest["failures"]} == {"missing_view", "corrupt_depth"}
    assert not (out / ".staging").exists()
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")], "no partial file"


def test_two_node_cluster_equals_the_in_process_run(dataset, cluster, tmp_path):
    out = tmp_path / "ray"
    p = subprocess.run(job(dataset, out, cluster), capture_output=True, text=True, timeout=600)
    assert p.returncode == 1, p.stderr[-3000:]  # 1: the two bad episodes failed, the others finished
    manifest = json.loads((out / "manifest.json").read_text())
    check_like_reference(dataset, out, manifest)
    assert manifest["run"]["workers"] == 2 and manifest["run"]["gpus_per_worker"] == 0


def test_a_worker_killed_mid_run_does_not_lose_or_double_an_episode(dataset, cluster, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(job(dataset, out, cluster), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        done = [p for p in out.glob("ep*") if (p / "episode.json").exists()] if out.exists() else []
        pids = worker_pids()
        if done and pids:
            killed = (len(done), pids[0])
            os.kill(pids[0], signal.SIGKILL)
            break
        time.sleep(0.02)
    _, err = proc.communicate(timeout=600)
    assert killed is not None, "the job ended before a worker could be killed"
    assert killed[0] < EPISODES, f"the worker was killed after all {killed[0]} episodes were done"
    assert proc.returncode == 1, err[-3000:]
    check_like_reference(dataset, out, json.loads((out / "manifest.json").read_text()))
    shutil.rmtree(out)
