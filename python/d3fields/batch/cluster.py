"""The dataset job on Ray (``pip install "d3fields[batch]"``): Ray Data over the episode list,
with a stateful worker that builds its engine once and processes one episode per call.

Ray Data's actor pool restarts a worker that dies and reruns its episode on a live one
(``max_restarts=-1``, ``max_task_retries=-1``, its defaults), and :func:`process_episode`
builds each episode in staging and renames it whole, so a killed worker leaves no partial
episode and every episode is there once. On a cluster ``--out`` must be a folder every node
sees (a shared file system): workers write the episodes, the driver the manifest.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .job import Options, failure, load_model, process_episode


class EpisodeWorker:
    """One Ray Data worker: an engine (and a DINOv2 model) built once, then one episode per batch."""

    def __init__(self, out: str, options: Options, references: Optional[np.ndarray]) -> None:
        import d3fields

        self.engine = d3fields.Engine(options.backend)
        self.model = load_model(options)
        self.out, self.options, self.references = Path(out), options, references

    def __call__(self, batch: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        results = []
        for name, path in zip(batch["name"], batch["path"]):
            name, path = str(name), Path(str(path))
            try:
                rec = process_episode(self.engine, name, path, self.out, self.options, self.references, self.model)
                results.append(json.dumps({"ok": rec}))
            except Exception as e:  # a bad episode is reported by name; the others go on
                results.append(json.dumps({"failed": failure(name, path, e)}))
        return {"result": np.asarray(results, dtype=object)}


def connect(address: Optional[str]) -> Dict[str, float]:
    """Joins the cluster at ``address`` ("auto" or HOST:PORT), or starts Ray on this machine's
    cores; returns the cluster's resources."""
    import ray

    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    return ray.cluster_resources()


def run(
    todo: Sequence[Tuple[str, Path]],
    out: Path,
    options: Options,
    references: Optional[np.ndarray],
    workers: int,
    address: Optional[str],
    gpus_per_worker: Optional[float],
) -> Tuple[List[Dict[str, Any]], List[Dict[str, Any]], Dict[str, Any]]:
    """Processes ``todo`` on ``workers`` Ray workers; returns (records, failures, cluster)."""
    try:
        import ray
        import ray.data
    except ImportError as e:
        from .job import JobError

        raise JobError(
            f"--workers {workers} runs on Ray, which is not installed ({e}): pip install \"d3fields[batch]\", "
            "or --workers 0 to run in this process"
        ) from e
    import time

    t0 = time.perf_counter()
    resources = connect(address)
    info: Dict[str, Any] = {"resources": resources, "ray_start_seconds": time.perf_counter() - t0}
    if gpus_per_worker is None:
        gpus_per_worker = 1.0 if resources.get("GPU", 0) >= 1 and options.backend != "cpu" else 0.0
    info["gpus_per_worker"] = gpus_per_worker
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.execution_options.preserve_order = False
    items = [{"name": n, "path": str(p)} for n, p in todo]
    if not items:
        return [], [], info
    ds = ray.data.from_items(items, override_num_blocks=len(items))
    ds = ds.map_batches(
        EpisodeWorker,
        fn_constructor_kwargs={"out": str(out), "options": options, "references": references},
        batch_size=1,
        batch_format="numpy",
        compute=ray.data.ActorPoolStrategy(size=min(workers, len(items))),
        num_cpus=1,
        num_gpus=gpus_per_worker,
    )
    records, failures = [], []
    for row in ds.take_all():
        r = json.loads(row["result"])
        if "ok" in r:
            records.append(r["ok"])
        else:
            failures.append(r["failed"])
    return records, failures, info
