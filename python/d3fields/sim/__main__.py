"""`python -m d3fields.sim tasks` lists the tasks; `python -m d3fields.sim run --task TASK
--seeds A..B --out DIR` runs the closed loop on each seed (inclusive) and writes
DIR/results.json and per seed DIR/seed_{s}/step_{k}_{cameras,reference}.png."""

import argparse
import sys

from .tasks import TASKS


def seeds(text):
    a, sep, b = text.partition("..")
    try:
        first, last = int(a), int(b if sep else a)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds '{text}': expected A..B or one number") from None
    if first > last or first < 0:
        raise argparse.ArgumentTypeError(f"seeds '{text}': need 0 <= A <= B")
    return range(first, last + 1)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m d3fields.sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("tasks", help="list the tasks, one a line, name first")
    r = sub.add_parser("run", help="run the closed loop")
    r.add_argument("--task", required=True, choices=sorted(TASKS))
    r.add_argument("--seeds", type=seeds, default=range(0, 1), help="A..B, inclusive (default 0)")
    r.add_argument("--out", required=True, help="folder for results.json and the step images")
    r.add_argument("--backend", default="cpu", choices=["auto", "gpu", "cpu"])
    r.add_argument("--keypoints", type=int, default=40, help="keypoints per object")
    r.add_argument("--samples", type=int, default=1024, help="MPC samples per iteration")
    r.add_argument("--miss", type=float, default=0.0, help="per-view probability a detector misses an object")
    r.add_argument("--false", type=float, default=0.0, help="per-view probability of a false detection")
    args = parser.parse_args(argv)
    if args.command == "tasks":
        for t in TASKS.values():
            print(f"{t.name}\t{t.description}")
        return 0
    from .loop import run

    result = run(args.task, args.seeds, out=args.out, backend=args.backend, keypoints=args.keypoints,
                 samples=args.samples, miss=args.miss, false=args.false)
    print(f"{args.task}: success rate {result['success_rate']:.2f} over {len(result['episodes'])} seeds; wrote {args.out}/results.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
