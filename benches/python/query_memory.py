"""Cold and warm Python queries (not a test): 10⁵ points × 4 views × 1024 channels on a
synthetic frame, `field.query(points)` (fresh output arrays every call: the pages are touched
for the first time) against `field.query(points, out=arrays)` (the same arrays every call),
median of 7 calls each, with the engine's own time (`last_timings`). CPU backend by default.

    python benches/python/query_memory.py [N] [backend]
"""

import statistics
import sys
import time

import numpy as np

import d3fields


def frame(channels=1024, views=4, seed=0):
    rng = np.random.default_rng(seed)
    h, w = 360, 640
    out = []
    for i in range(views):
        az = 2 * np.pi * (i + 0.125) / views
        eye = np.array([0.6 * np.cos(az), 0.6 * np.sin(az), 0.5])
        z = -eye / np.linalg.norm(eye)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        m = np.eye(4)
        m[:3, :3] = np.stack([x, y, z])
        m[:3, 3] = -m[:3, :3] @ eye
        depth = np.full((h, w), np.linalg.norm(eye), np.float32)
        feats = rng.standard_normal((36, 64, channels)).astype(np.float32)
        out.append({"depth": depth, "K": [470.0, 470.0, w / 2 - 0.5, h / 2 - 0.5], "world_to_camera": m, "features": feats})
    return d3fields.Frame.from_arrays(out)


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
    backend = sys.argv[2] if len(sys.argv) > 2 else "cpu"
    engine = d3fields.Engine(backend)
    field = engine.fuse(frame())
    rng = np.random.default_rng(1)
    points = rng.uniform([-0.1, -0.1, -0.02], [0.1, 0.1, 0.02], size=(n, 3)).astype(np.float32)
    names = ["dist", "valid", "features"]

    def timed(call):
        ms, rust = [], []
        for _ in range(7):
            t = time.perf_counter()
            call()
            ms.append((time.perf_counter() - t) * 1e3)
            rust.append(field.last_timings["rust_ms"])
        return statistics.median(ms), statistics.median(rust)

    cold = timed(lambda: field.query(points, outputs=names))
    out = {"dist": np.empty(n, np.float32), "valid": np.empty(n, bool), "features": np.empty((n, 1024), np.float32)}
    field.query(points, out=out)  # first touch of the reused arrays
    warm = timed(lambda: field.query(points, out=out))
    print(f"{n} points x 4 views x 1024 channels on {engine.adapter['name']}")
    print(f"cold (fresh arrays): {cold[0]:.1f} ms per call (engine {cold[1]:.1f} ms)")
    print(f"warm (out= reused):  {warm[0]:.1f} ms per call (engine {warm[1]:.1f} ms)")


if __name__ == "__main__":
    main()
