"""Dataset processing: GenDP's semantic points over every frame of many recorded episodes, in
this process or on Ray (``python -m d3fields.batch run EPISODES... --out DIR``).

:func:`run` is the job; :mod:`d3fields.batch.job` holds the per-episode work, the file layout
and the manifests, :mod:`d3fields.batch.cluster` the Ray side.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from .job import (  # noqa: F401
    OUTPUTS,
    JobError,
    Options,
    failure,
    find_episodes,
    finished,
    load_model,
    load_references,
    model_digest,
    parse_frames,
    pin_options,
    process_episode,
    sweep_staging,
    write_manifest,
)


def run(
    inputs: Sequence[str],
    out: str,
    options: Options = Options(),
    similarity: Optional[str] = None,
    workers: int = 0,
    address: Optional[str] = None,
    gpus_per_worker: Optional[float] = None,
) -> Dict[str, Any]:
    """Processes every episode of ``inputs`` into ``out`` and returns the manifest (also written
    to ``OUT/manifest.json``). ``workers=0`` runs in this process, the reference; more runs on
    Ray with that many workers, on the cluster at ``address`` ("auto" or HOST:PORT) or on Ray
    started on this machine. Episodes already in ``out`` are skipped; a bad episode is listed
    in the manifest's failures while the others finish."""
    if workers < 0:
        raise JobError(f"--workers must be 0 (in this process) or more, not {workers}")
    references, digest = load_references(similarity)
    options = dataclasses.replace(options, references=digest)
    options.check(references)
    options = dataclasses.replace(options, model=model_digest(options.model_path()))
    episodes = find_episodes(inputs)
    out_dir = Path(out)
    pinned = pin_options(out_dir, options)
    sweep_staging(out_dir)
    started = time.perf_counter()
    before: List[Dict[str, Any]] = []
    todo = []
    for name, path in episodes:
        done = finished(out_dir, name)
        if done is None:
            todo.append((name, path))
        else:
            before.append(done)
    cluster: Dict[str, Any] = {}
    if workers == 0:
        import d3fields

        engine = d3fields.Engine(options.backend)
        model = load_model(options) if todo else None
        records, failures = [], []
        for name, path in todo:
            try:
                records.append(process_episode(engine, name, path, out_dir, options, references, model))
            except Exception as e:  # a bad episode is reported by name; the others go on
                failures.append(failure(name, path, e))
    else:
        from . import cluster as ray_cluster

        records, failures, cluster = ray_cluster.run(
            todo, out_dir, options, references, workers, address, gpus_per_worker
        )
    sweep_staging(out_dir)
    seconds = time.perf_counter() - started
    frames = sum(len(r["frames"]) for r in records)
    run_info = {
        "workers": workers,
        "address": address,
        "seconds": seconds,
        "processed": len(records),
        "skipped": len(before),
        "failed": len(failures),
        "frames": frames,
        "episodes_per_second": len(records) / seconds if seconds > 0 else None,
        "frames_per_second": frames / seconds if seconds > 0 else None,
        **({k: cluster[k] for k in ("gpus_per_worker", "ray_start_seconds")} if cluster else {}),
    }
    return write_manifest(out_dir, pinned, before + records, failures, run_info)
