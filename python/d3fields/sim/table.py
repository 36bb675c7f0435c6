"""The supplement's Table 1 in simulation: every row's task over seeds, scored the way the paper
scores it (`score.py`), written as `table.json` and `table.md`.

Per task: the row it stands for, its objects, the success rate at 2 cm / 15° and at Ravens'
1 cm / 15°, the reference camera's mask IoU (final state against the goal image, mean ± sd over
episodes), and the correspondence accuracy at 1-5 cm (pooled over the episodes' labelled
keypoint pairs), for the engine (the goal match on the fused field's descriptors) and for the
RGBD+DINOv2 ablation (the same loop on the same seeds, its goal match on the views' raw
descriptors; its correspondence score from the raw point cloud).
"""

import json
import math
import os
import time

import numpy as np

import d3fields
from d3fields.files import write_atomic

from . import score
from .loop import run
from .tasks import SAMPLERS, TABLE, TASKS
from .world import label_of

STRICT_M = 0.01  # Ravens' position tolerance, reported beside the tasks' 2 cm


def summarise(task, episodes, ablation=()):
    """One row of the table from a task's episode results (the engine's) and the ablation's."""
    t = TASKS[task]
    cats = sorted({o["label"] for e in episodes for o in e["objects"]})
    iou = np.asarray([e["iou"]["all"] for e in episodes])
    strict = [all(o["success"] and o["position_error_m"] <= STRICT_M for o in e["objects"]) for e in episodes]
    row = {
        "task": task,
        "row": t.row,
        "skill": t.skill,
        "objects": cats,
        "episodes": len(episodes),
        "success": sum(e["success"] for e in episodes) / max(len(episodes), 1),
        "success_1cm": sum(strict) / max(len(episodes), 1),
        "iou_mean": float(iou.mean()) if len(iou) else None,
        "iou_sd": float(iou.std()) if len(iou) else None,
        "iou_per_category": {c: float(np.mean([e["iou"][c] for e in episodes if c in e["iou"]])) for c in cats},
        "steps_mean": float(np.mean([e["steps"] for e in episodes])) if episodes else None,
    }
    if ablation:
        a_iou = np.asarray([e["iou"]["all"] for e in ablation])
        row["ablation_success"] = sum(e["success"] for e in ablation) / len(ablation)
        row["ablation_iou_mean"] = float(a_iou.mean())
        row["ablation_iou_sd"] = float(a_iou.std())
    # Pooled over the pairs: each episode's accuracies weighted by its pair count.
    scored = [e["correspondence"] for e in episodes if e["correspondence"] and e["correspondence"]["pairs"]]
    row["pairs"] = total = sum(c["pairs"] for c in scored)
    for name in ("fused", "raw"):
        row[f"correspondence_{name}"] = (
            [float(sum(c["pairs"] * c[name][i] for c in scored) / total) for i in range(len(score.THRESHOLDS_M))]
            if total else None)
    return row


def pooled_pr(episodes):
    """Per category, `d3fields pr`'s curves averaged over the episodes that have the category
    (precision and recall at each threshold), and the mean of their AUCs, for the engine and
    the ablation: {category: {"episodes", "fused": {"precision", "recall", "auc"}, "raw": ...}}."""
    by = {}
    for e in episodes:
        for label, curves in ((e.get("correspondence") or {}).get("pr") or {}).items():
            by.setdefault(label, []).append(curves)
    out = {}
    for label, cs in sorted(by.items()):
        out[label] = {"episodes": len(cs)}
        for name in ("fused", "raw"):
            out[label][name] = {
                "precision": np.mean([c[name]["precision"] for c in cs], axis=0).round(4).tolist(),
                "recall": np.mean([c[name]["recall"] for c in cs], axis=0).round(4).tolist(),
                "auc": float(np.mean([c[name]["auc"] for c in cs])),
            }
    return out


def markdown(rows, meta, pr=None):
    th = "/".join(f"{t * 100:.0f}" for t in score.THRESHOLDS_M)
    lines = [
        f"Table 1 in simulation: seeds {meta['seeds']}, robot `{meta['robot']}`, backend `{meta['backend']}`, "
        f"d3fields {meta['version']}.",
        "",
        f"| Table 1 row | task | objects | success 2 cm / 15° | success 1 cm / 15° | IoU (mean ± sd) | "
        f"correspondence ({th} cm) | RGBD+DINOv2: success | IoU | correspondence ({th} cm) | pairs |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    pct = lambda v: "–" if v is None else f"{v * 100:.0f} %"  # noqa: E731
    accs = lambda a: "–" if a is None else " / ".join(f"{x * 100:.0f}" for x in a)  # noqa: E731
    for r in rows:
        lines.append(
            f"| {r['row']} | `{r['task']}` | {', '.join(r['objects'])} | {pct(r['success'])} | {pct(r['success_1cm'])} | "
            f"{r['iou_mean']:.2f} ± {r['iou_sd']:.2f} | {accs(r['correspondence_fused'])} | "
            f"{pct(r.get('ablation_success'))} | "
            + (f"{r['ablation_iou_mean']:.2f} ± {r['ablation_iou_sd']:.2f}" if "ablation_iou_mean" in r else "–")
            + f" | {accs(r['correspondence_raw'])} | {r['pairs']} |")
    if pr:
        lines += ["", f"Precision-recall per category (`d3fields pr`'s curve, positives within {score.PR_RADIUS_M * 100:.0f} cm "
                  "of the category's labelled keypoints; the mean AUC over the episodes with the category; "
                  "curves in `pr/CATEGORY.csv`):", "",
                  "| category | AUC, engine | AUC, RGBD+DINOv2 | episodes |", "|---|---|---|---|"]
        for label, c in pr.items():
            lines.append(f"| {label} | {c['fused']['auc']:.3f} | {c['raw']['auc']:.3f} | {c['episodes']} |")
    return "\n".join(lines) + "\n"


def table(seeds, out, tasks=TABLE, robot="ideal", backend="cpu", log=print, ablation=True, **options):
    """Runs every task on every seed (and, with `ablation`, again with the RGBD+DINOv2 goal
    match); writes OUT/TASK/results.json (and results_ablation.json), OUT/table.json and
    OUT/table.md; returns the rows."""
    for task in tasks:
        if task not in SAMPLERS:
            raise ValueError(f"unknown task '{task}' (tasks: {', '.join(sorted(TASKS))})")
    os.makedirs(out, exist_ok=True)
    rows, engine_episodes = [], []
    t0 = time.perf_counter()
    for task in tasks:
        result = run(task, seeds, out=None, backend=backend, robot=robot, log=None, **options)
        os.makedirs(os.path.join(out, task), exist_ok=True)
        write_atomic(os.path.join(out, task, "results.json"), json.dumps(result, indent=1))
        raw = []
        if ablation:
            # The ablation's first observation is the engine run's, which scored both.
            raw = run(task, seeds, out=None, backend=backend, robot=robot, log=None, descriptors="raw",
                      correspondence=False, **options)
            write_atomic(os.path.join(out, task, "results_ablation.json"), json.dumps(raw, indent=1))
            raw = raw["episodes"]
        engine_episodes += result["episodes"]
        row = summarise(task, result["episodes"], raw)
        rows.append(row)
        if log:
            log(f"{task}: success {row['success']:.2f} (ablation {row.get('ablation_success')}), IoU {row['iou_mean']:.2f}, "
                f"correspondence at 2 cm {row['correspondence_fused'] and round(row['correspondence_fused'][1], 2)} "
                f"(ablation {row['correspondence_raw'] and round(row['correspondence_raw'][1], 2)})")
    meta = {"seeds": f"{seeds[0]}..{seeds[-1]}", "robot": robot, "backend": backend,
            "version": d3fields.__version__, "thresholds_m": list(score.THRESHOLDS_M),
            "wall_s": round(time.perf_counter() - t0, 1), "labels": sorted({label_of(c) for r in rows for c in r["objects"]})}
    pr = pooled_pr(engine_episodes)
    os.makedirs(os.path.join(out, "pr"), exist_ok=True)
    thresholds = score.PR_THRESHOLDS
    for label, c in pr.items():
        csv = "threshold,precision_engine,recall_engine,precision_ablation,recall_ablation\n" + "".join(
            f"{t:.2f},{a},{b},{x},{y}\n" for t, a, b, x, y in zip(thresholds, c["fused"]["precision"], c["fused"]["recall"],
                                                                 c["raw"]["precision"], c["raw"]["recall"]))
        write_atomic(os.path.join(out, "pr", f"{label}.csv"), csv)
    summary = {label: {k: (v["auc"] if isinstance(v, dict) else v) for k, v in c.items()} for label, c in pr.items()}
    write_atomic(os.path.join(out, "table.json"), json.dumps({"meta": meta, "rows": rows, "pr_auc": summary}, indent=1))
    write_atomic(os.path.join(out, "table.md"), markdown(rows, meta, pr))
    return rows
