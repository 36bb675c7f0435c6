"""python -m d3fields.batch run EPISODES... --out DIR [options]

Evaluates GenDP's semantic points (farthest-point-sampled observed surface points inside the
workspace with the field's distance, similarity to reference descriptors, instance and colour)
on every frame of every episode, into one npz per frame group per episode and
OUT/manifest.json. Exit status: 0 when every episode is done, 1 when some failed (listed in the
manifest), 2 when the job cannot run as asked.
"""

from __future__ import annotations

import argparse
import sys

from . import OUTPUTS, JobError, Options, parse_frames, run


def _workspace(text):
    v = [float(x) for x in text.split(",")]
    if len(v) != 6:
        raise argparse.ArgumentTypeError("--workspace takes x0,y0,z0,x1,y1,z1")
    return (tuple(v[:3]), tuple(v[3:]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m d3fields.batch", description=__doc__.split("\n\n")[1])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="process episodes")
    r.add_argument("episodes", nargs="+", help="episode folders, or folders of episode folders")
    r.add_argument("--out", required=True, help="output folder (shared by every node on a cluster)")
    d = Options()
    r.add_argument("--count", type=int, default=d.count, help=f"points per frame (default {d.count})")
    r.add_argument("--voxel", type=float, default=d.voxel, help=f"metres the cloud is averaged over (default {d.voxel})")
    r.add_argument("--similarity", metavar="R.npy", help="reference descriptors (K, C): adds the similarity output")
    r.add_argument("--outputs", help=f"comma-separated, of {','.join(OUTPUTS)} (default positions,dist "
                   "and similarity with --similarity)")
    r.add_argument("--frames", help="A..B (inclusive) or T; default every frame")
    r.add_argument("--group", type=int, default=d.group, help=f"frames per file (default {d.group})")
    r.add_argument("--features", default=d.features,
                   help="recording (the episodes' descriptor maps), dinov2:PATH (DINOv2 weights, on colour) "
                        "or dinov2-f16:PATH (the same in float16 weights and activations)")
    r.add_argument("--backend", default=d.backend, help="auto, cpu or gpu (default auto)")
    r.add_argument("--workspace", type=_workspace, help="x0,y0,z0,x1,y1,z1 (default: each scene.json's)")
    r.add_argument("--workers", type=int, default=0, help="Ray workers; 0 runs in this process (default)")
    r.add_argument("--address", help="join a Ray cluster: auto or HOST:PORT (default: start Ray here)")
    r.add_argument("--gpus-per-worker", type=float, help="default 1 where the cluster has GPUs, else 0")
    a = p.parse_args(argv)
    try:
        outputs = a.outputs.split(",") if a.outputs else ["positions", "dist"] + (["similarity"] if a.similarity else [])
        options = Options(
            count=a.count,
            voxel=a.voxel,
            outputs=tuple(outputs),
            frames=parse_frames(a.frames),
            group=a.group,
            features=a.features,
            backend=a.backend,
            workspace=a.workspace,
        )
        m = run(a.episodes, a.out, options, a.similarity, a.workers, a.address, a.gpus_per_worker)
    except JobError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    r = m["run"]
    fps = f"{r['frames_per_second']:.2f}" if r["frames_per_second"] else "-"
    print(
        f"{r['processed']} episodes processed ({r['frames']} frames, {fps} frames/s), {r['skipped']} already done, "
        f"{r['failed']} failed; manifest: {a.out}/manifest.json"
    )
    for f in m["failures"]:
        print(f"failed: {f['episode']} ({f['path']}): {f['kind']}: {f['error']}", file=sys.stderr)
    return 1 if m["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
