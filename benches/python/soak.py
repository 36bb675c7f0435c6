"""A soak run (not a test): N fuse + query calls from Python on the bundled scene, printing the
process's resident memory after the first call, at the middle and at the end.

    .venv/bin/python benches/python/soak.py [N=10000] [BACKEND=cpu]
"""
import pathlib
import sys
import time

import numpy as np

import d3fields

ROOT = pathlib.Path(__file__).resolve().parents[2]


def resident_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 10_000
    backend = sys.argv[2] if len(sys.argv) > 2 else "cpu"
    scene = d3fields.Scene.load(str(ROOT / "data" / "tabletop"))
    frames = [scene.frame(t) for t in range(4)]
    engine = d3fields.Engine(backend)
    rng = np.random.default_rng(0)
    lo, hi = np.array(scene.workspace[0]), np.array(scene.workspace[1])
    points = (lo + (hi - lo) * rng.random((1000, 3))).astype(np.float32)
    start = time.perf_counter()
    for i in range(n):
        field = engine.fuse(frames[i % 4])
        out = field.query(points)
        assert out["features"].shape == (1000, 128)
        if i in (0, n // 2, n - 1):
            objects = engine.device_objects
            gpu = "" if objects is None else f"; GPU: {objects['buffers']} buffers ({objects['buffer_bytes'] / 2**20:.1f} MiB)"
            print(f"call {i + 1:6d}: resident {resident_mib():7.1f} MiB at {time.perf_counter() - start:6.1f} s{gpu}", flush=True)
    print(f"{n} fuse + query calls on {engine.adapter['name']}")


if __name__ == "__main__":
    main()
