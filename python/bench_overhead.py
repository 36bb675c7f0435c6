"""Overhead of the Python layer over the engine's own time for a field query.

Run: python python/bench_overhead.py   (after `pip install .`)
Prints, for 10^4 and 10^6 points on the bundled scene (CPU backend, dist + valid + 128-channel
descriptors), the wall time of `field.query` from Python, the wall time of the Rust
`Field::query` inside it, and their difference (argument checks, copying the points in, handing
the result buffers to numpy).
"""

import pathlib
import statistics
import time

import numpy as np

import d3fields

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main():
    scene = d3fields.Scene.load(str(ROOT / "data" / "tabletop"))
    engine = d3fields.Engine("cpu")
    field = engine.fuse(scene.frame(0))
    rng = np.random.default_rng(0)
    lo, hi = scene.workspace
    for n in (10_000, 1_000_000):
        pts = rng.uniform(lo, hi, size=(n, 3)).astype(np.float32)
        walls, engines = [], []
        for _ in range(7 if n <= 10_000 else 3):
            t = time.perf_counter()
            out = field.query(pts, outputs=["dist", "valid", "features"])
            walls.append((time.perf_counter() - t) * 1e3)
            del out  # freeing the result is not part of the call
            lt = field.last_timings
            engines.append(lt["rust_ms"])
        w, e = statistics.median(walls), statistics.median(engines)
        print(f"N={n:>8}: python {w:9.2f} ms, rust {e:9.2f} ms, overhead {w - e:7.2f} ms ({(w - e) / w * 100:4.1f}%)")


if __name__ == "__main__":
    main()
