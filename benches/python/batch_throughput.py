"""The dataset job's throughput (not a test), at GenDP's sizes on the bundled scene's frames
(4 views of 640 × 360, 128-channel descriptors; 4000 points, 3 reference descriptors):

1. the engine's own time per frame (fuse + semantic_points, the library calls) against the
   in-process job's (`--workers 0`: reading the frame, the calls, stacking, writing the npz);
2. with Ray (`pip install "d3fields[batch]"`), started on this machine: episodes per second
   with 1 and 2 workers, and Ray's overhead per episode against the in-process job.

    .venv/bin/python benches/python/batch_throughput.py [EPISODES=8] [BACKEND=cpu] [--no-ray]
"""

import pathlib
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

import d3fields
from d3fields import batch

ROOT = pathlib.Path(__file__).resolve().parents[2]
SCENE = ROOT / "data" / "tabletop"
COUNT = 4000
FRAMES = 4  # the bundled scene's


def link_episode(dst: pathlib.Path):
    """An episode folder whose files are links to the bundled scene's."""
    dst.mkdir(parents=True)
    for p in SCENE.rglob("*"):
        rel = p.relative_to(SCENE)
        if rel.parts[0] == "goal":
            continue
        if p.is_dir():
            (dst / rel).mkdir(parents=True, exist_ok=True)
        else:
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            (dst / rel).symlink_to(p)


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    n = int(args[0]) if args else 8
    backend = args[1] if len(args) > 1 else "cpu"
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="d3f-batch-"))
    try:
        for i in range(n):
            link_episode(tmp / "episodes" / f"ep{i:02d}")
        refs = np.random.default_rng(0).standard_normal((3, 128)).astype(np.float32)
        np.save(tmp / "refs.npy", refs)
        opts = batch.Options(count=COUNT, outputs=("positions", "dist", "similarity"), group=FRAMES, backend=backend)

        engine = d3fields.Engine(backend)
        scene = d3fields.Scene.load(str(SCENE))
        print(f"adapter: {engine.adapter['name']}; {n} episodes × {FRAMES} frames; {COUNT} points, 3 references")
        # 1. The engine's own time per frame, median over the frames (after a warm-up frame).
        engine.fuse(scene.frame(0), mu=scene.mu).semantic_points(count=COUNT, references=refs)
        own, load, parts = [], [], []
        for _ in range(3):
            for t in scene.frames:
                t0 = time.perf_counter()
                frame = scene.frame(t)
                t1 = time.perf_counter()
                out = engine.fuse(frame, mu=scene.mu).semantic_points(
                    count=COUNT, workspace=scene.workspace, references=refs, outputs=["dist", "similarity"])
                own.append(time.perf_counter() - t1)
                load.append(t1 - t0)
                parts.append(out["timings"])
        e, ld = statistics.median(own), statistics.median(load)
        part = {k: statistics.median(p[k] for p in parts) * 1e3 for k in parts[0]}
        print(f"engine per frame: {e * 1e3:.1f} ms (fuse + semantic_points; of it "
              + ", ".join(f"{k} {v:.1f}" for k, v in part.items()) + f" ms); reading the frame {ld * 1e3:.1f} ms")

        m = batch.run([str(tmp / "episodes")], str(tmp / "inproc"), opts, str(tmp / "refs.npy"))
        r = m["run"]
        per_frame = r["seconds"] / r["frames"]
        print(f"in-process job: {r['frames_per_second']:.2f} frames/s, {per_frame * 1e3:.1f} ms a frame = "
              f"{per_frame / e:.3f} × the engine's own, {per_frame / (e + ld):.3f} × engine + reading; "
              f"{r['episodes_per_second']:.3f} episodes/s")
        if "--no-ray" in sys.argv:
            return
        base = r["seconds"] / r["processed"]
        for workers in (1, 2):
            out = tmp / f"ray{workers}"
            t0 = time.perf_counter()
            m = batch.run([str(tmp / "episodes")], str(out), opts, str(tmp / "refs.npy"), workers=workers)
            wall = time.perf_counter() - t0
            r = m["run"]
            same = all((out / e["episode"] / f["file"]).read_bytes()
                       == (tmp / "inproc" / e["episode"] / f["file"]).read_bytes()
                       for e in m["episodes"] for f in e["files"])
            busy = r["seconds"] - r["ray_start_seconds"]
            print(f"Ray, {workers} worker(s): {r['processed'] / busy:.3f} episodes/s after Ray's start "
                  f"({r['ray_start_seconds']:.1f} s; {r['episodes_per_second']:.3f} episodes/s with it, {wall:.1f} s "
                  f"in all); overhead per episode against in-process {(busy * workers / r['processed'] - base) * 1e3:.0f}"
                  f" ms of worker time (the workers' start included); outputs identical: {same}")
            import ray

            ray.shutdown()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
