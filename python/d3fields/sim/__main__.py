"""`python -m d3fields.sim tasks` lists the tasks; `python -m d3fields.sim run --task TASK
--seeds A..B --out DIR` runs the closed loop on each seed (inclusive) and writes
DIR/results.json and per seed DIR/seed_{s}/step_{k}_{cameras,reference}.png;
`python -m d3fields.sim table --seeds A..B --out DIR` runs every Table 1 task and writes
DIR/table.md, DIR/table.json and DIR/TASK/results.json; `python -m d3fields.sim debris --seeds
A..B --out DIR` runs Collect Debris (a pile pushed into a goal region) and writes
DIR/debris.json."""

import argparse
import sys

from .learn import BASES, CLEARANCE
from .tasks import TABLE, TASKS


def seeds(text):
    a, sep, b = text.partition("..")
    try:
        first, last = int(a), int(b if sep else a)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds '{text}': expected A..B or one number") from None
    if first > last or first < 0:
        raise argparse.ArgumentTypeError(f"seeds '{text}': need 0 <= A <= B")
    return range(first, last + 1)


def feature_model(parser, spec):
    """`--features`: None for the stand-in descriptors, else a `d3fields.Dinov2` on a weights file
    (the session computes the maps on its engine)."""
    if spec == "standin":
        return None
    import d3fields

    found = d3fields.dinov2_spec(spec)
    if found is None:
        parser.error(f"--features {spec}: expected standin, dinov2:PATH or dinov2-f16:PATH")
    path, precision = found
    return d3fields.Dinov2(path, precision=precision)


def on_off(value):
    """An "on"/"off" option as True/False; None (not given) leaves the library's default."""
    return None if value is None else value == "on"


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
    r.add_argument("--dynamics", default="analytic", help="push model: analytic, learned or learned:PATH")
    r.add_argument("--confirm-placed", default=None, choices=["on", "off"],
                   help="with a learned push model that corrects the rule: placed only when the rule's plan would "
                        "leave the object too (default: the library's)")
    r.add_argument("--reacquire-pushed", default=None, choices=["on", "off"],
                   help="look for every pushed object again in the next frame's masks (default: the library's)")
    r.add_argument("--features", default="standin",
                   help="descriptor maps: standin (the simulator's, the default: no weights ship) or dinov2:PATH "
                        "(DINOv2 on the rendered colour images; dinov2-f16:PATH holds it in float16)")
    r.add_argument("--robot", default="panda", choices=["panda", "ideal"],
                   help="panda: the simulated Franka arm grasps from the field; ideal: the planned motion exactly")
    tb = sub.add_parser("table", help="the supplement's Table 1 tasks, scored as the paper (IoU, correspondence)")
    tb.add_argument("--seeds", type=seeds, default=range(0, 20), help="A..B, inclusive (default 0..19)")
    tb.add_argument("--out", required=True, help="folder for table.md, table.json and each task's results.json")
    tb.add_argument("--tasks", default=",".join(TABLE), help="comma-separated (default: every Table 1 row)")
    tb.add_argument("--robot", default="ideal", choices=["panda", "ideal"],
                    help="ideal (default): the planned motion exactly, so the table scores perception and planning; "
                         "panda: the simulated arm")
    tb.add_argument("--backend", default="cpu", choices=["auto", "gpu", "cpu"])
    tb.add_argument("--no-ablation", action="store_true", help="skip the RGBD+DINOv2 runs (half the time)")
    tb.add_argument("--features", default="standin", help="descriptor maps: standin, dinov2:PATH or dinov2-f16:PATH, as for run")
    db = sub.add_parser("debris", help="Collect Debris: a pile of 30-100 pieces pushed into a goal region")
    db.add_argument("--seeds", type=seeds, default=range(0, 20), help="A..B, inclusive (default 0..19)")
    db.add_argument("--out", required=True, help="folder for debris.json")
    db.add_argument("--backend", default="cpu", choices=["auto", "gpu", "cpu"])
    db.add_argument("--budget", type=int, default=15, help="most pushes per episode")
    db.add_argument("--samples", type=int, default=1024, help="MPC samples per iteration")
    db.add_argument("--model", default=None,
                    help="pile model: learned (the shipped one, the default), sweep (the closed form) or learned:PATH")
    db.add_argument("--horizon", type=int, default=None,
                    help="pushes each plan looks ahead; the first is executed, then the loop replans (default: the task's)")
    db.add_argument("--record", default=None, help="also save the executed pushes here (training data, as collect-pile)")
    c = sub.add_parser("collect-push", help="record random push episodes (tracked keypoints and pushes)")
    c.add_argument("--episodes", type=int, default=20)
    c.add_argument("--seed", type=int, default=0, help="seed of the first episode (then seed + 1, ...)")
    c.add_argument("--out", required=True, help="folder for episode_{k}.json")
    c.add_argument("--backend", default="cpu", choices=["auto", "gpu", "cpu"])
    c.add_argument("--policy", default=None,
                   help="record the push task's closed loop with this push model (analytic, learned, learned:PATH) "
                        "instead of random pushes")
    learn = sub.add_parser("learn-push", help="train the push dynamics model on collected episodes (needs PyTorch)")
    learn.add_argument("episodes", nargs="+", help="folders of episode_{k}.json")
    learn.add_argument("--out", required=True, help="the model file (safetensors)")
    learn.add_argument("--epochs", type=int, default=300, help="passes over the pushes, in minibatches of 256")
    learn.add_argument("--seed", type=int, default=0)
    learn.add_argument("--members", type=int, default=1,
                       help="ensemble members, each on a resample of the episodes (the planner charges their disagreement)")
    learn.add_argument("--rollout-steps", type=int, default=0,
                       help="also train on rollouts of this many consecutive pushes (0: single pushes only)")
    learn.add_argument("--disagreement", type=float, default=None,
                       help="the weight of the members' disagreement in the planner's cost, stored in the file (default 1)")
    learn.add_argument("--base", choices=BASES, default="none",
                       help="what the network predicts: the whole motion (none), a correction to the analytic push (rule), "
                            "or that correction only on pushes the rule says meet the object (rule-contact)")
    learn.add_argument("--clearance", type=float, default=CLEARANCE,
                       help="with --base rule-contact: how far ahead of the push's start (m) the rule's contact must lie "
                            "for the correction to apply (nearer, the pusher comes down on the object)")
    cp = sub.add_parser("collect-pile", help="record push episodes on random piles (the pieces' poses and the pushes)")
    cp.add_argument("--episodes", type=int, default=20)
    cp.add_argument("--seed", type=int, default=1000, help="seed of the first episode (then seed + 1, ...)")
    cp.add_argument("--pushes", type=int, default=6, help="pushes per episode")
    cp.add_argument("--out", required=True, help="folder for pile_{seed}.npz")
    lp = sub.add_parser("learn-pile", help="train the learned pile model on recorded pile episodes (needs PyTorch)")
    lp.add_argument("episodes", nargs="+", help="folders of pile_{seed}.npz")
    lp.add_argument("--out", required=True, help="the model file (safetensors)")
    lp.add_argument("--epochs", type=int, default=60)
    lp.add_argument("--seed", type=int, default=0)
    lp.add_argument("--rounds", type=int, default=0,
                    help="train again this many times, adding rows from the model's own multi-push rollouts")
    pf = sub.add_parser("pile-net-fixture", help="random pile-model weights, inputs and reference outputs for the parity test")
    pf.add_argument("out")
    fx = sub.add_parser("push-net-fixture", help="random weights, inputs and PyTorch outputs for the parity test")
    fx.add_argument("out")
    args = parser.parse_args(argv)
    if args.command == "learn-push":
        from .learn import train

        train(args.episodes, args.out, epochs=args.epochs, seed=args.seed, members=args.members,
              rollout_steps=args.rollout_steps, disagreement=args.disagreement, base=args.base,
              clearance=args.clearance)
        return 0
    if args.command == "collect-pile":
        from .pile_learn import collect_pile

        collect_pile(args.episodes, args.seed, args.out, pushes=args.pushes)
        return 0
    if args.command == "learn-pile":
        from .pile_learn import train as train_pile

        train_pile(args.episodes, args.out, epochs=args.epochs, seed=args.seed, rounds=args.rounds)
        return 0
    if args.command == "pile-net-fixture":
        from .pile_learn import fixture as pile_fixture

        pile_fixture(args.out)
        return 0
    if args.command == "push-net-fixture":
        from .learn import fixture

        fixture(args.out)
        return 0
    if args.command == "collect-push":
        from .collect import collect

        collect(args.episodes, args.seed, args.out, backend=args.backend, policy=args.policy)
        return 0
    if args.command == "table":
        from .table import table

        tasks = [t for t in args.tasks.split(",") if t]
        unknown = [t for t in tasks if t not in TASKS]
        if unknown:
            parser.error(f"--tasks: unknown {', '.join(unknown)} (tasks: {', '.join(sorted(TASKS))})")
        table(args.seeds, args.out, tasks=tasks, robot=args.robot, backend=args.backend, ablation=not args.no_ablation,
              features=feature_model(parser, args.features))
        print(f"wrote {args.out}/table.md and {args.out}/table.json")
        return 0
    if args.command == "debris":
        from .debris import HORIZON, MODEL, run_debris

        model = args.model or MODEL
        r = run_debris(args.seeds, out=args.out, backend=args.backend, budget=args.budget, samples=args.samples,
                       model=model, record=args.record, horizon=args.horizon or HORIZON)
        print(f"collect-debris ({model} model, horizon {r['horizon']}): success {r['success_rate']:.2f}, pieces inside {r['inside_mean']:.2f}, "
              f"IoU {r['iou_mean']:.2f}, {r['pushes_mean']:.1f} pushes over {len(r['episodes'])} seeds; "
              f"wrote {args.out}/debris.json")
        return 0
    if args.command == "tasks":
        for t in TASKS.values():
            print(f"{t.name}\t{t.description}")
        return 0
    from .loop import run

    features = feature_model(parser, args.features)
    result = run(args.task, args.seeds, out=args.out, backend=args.backend, keypoints=args.keypoints,
                 samples=args.samples, miss=args.miss, false=args.false, dynamics=args.dynamics,
                 robot=args.robot, features=features,
                 confirm_placed=on_off(args.confirm_placed), reacquire_pushed=on_off(args.reacquire_pushed))
    print(f"{args.task}: success rate {result['success_rate']:.2f} over {len(result['episodes'])} seeds; wrote {args.out}/results.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
