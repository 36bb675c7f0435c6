"""The dataset job without Ray: options, one episode's processing, atomic files and manifests.

An episode is a recording in the engine's layout (``camera_i/``, ``scene.json``). Each frame is
one library call, :meth:`d3fields.Field.semantic_points`: GenDP's farthest-point-sampled
surface points inside the workspace and the field there. An episode's frames are grouped
(``group`` frames a file) and each group is one ``.npz`` of stacked arrays:

- ``frames`` (F,) int64, the recording's frame numbers;
- ``positions`` (F, N, 3) float32, always;
- ``dist`` (F, N), ``similarity`` (F, N, K), ``color`` (F, N, 3) float32, as asked;
- ``instance`` (F, N, I) float32 with ``instance_channels`` (F,) int32: frames of one group may
  have different instance counts, so rows are zero-padded to the group's widest and each frame's
  own width is kept.

Why npz and not Parquet: every output is a dense fixed-shape float array per frame, which npz
stores as is (shape and dtype in the header, memory-mappable, numpy alone reads it); Parquet is
a table format whose nested lists would have to be reshaped back. The zip entries carry a fixed
timestamp and are stored uncompressed, so the same inputs give byte-identical files.

Nothing is written half: an episode is built in ``OUT/.staging/`` and renamed into ``OUT/NAME/``
whole once its last file and its ``episode.json`` are written; a killed worker leaves only a
staging folder, which the job removes. ``OUT/options.json`` pins the options (and the engine
version) of the first run: a later run with other options is refused, one with the same options
skips the episodes already there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import shutil
import time
import uuid
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

import d3fields
from d3fields.files import write_atomic

#: The outputs a job can write (``positions`` always is).
OUTPUTS = ("positions", "dist", "similarity", "instance", "color")
#: Descriptor sources: the recording's maps, or ``dinov2:PATH``, DINOv2 (``d3fields.Dinov2``)
#: on each view's colour image (``dinov2-f16:PATH``: in float16 weights and activations).
FEATURES = ("recording", "dinov2:PATH", "dinov2-f16:PATH")
#: The fixed timestamp of every zip entry (the earliest a zip can hold), for identical bytes.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)
STAGING = ".staging"


class JobError(d3fields.InputError):
    """A job that cannot run as asked (options, inputs, an output folder of another job)."""


@dataclasses.dataclass(frozen=True)
class Options:
    """What each frame gives and how the files are cut. Everything here shapes the outputs, so
    all of it is pinned in ``options.json``."""

    count: int = d3fields.DEFAULT_SEMANTIC_COUNT
    voxel: float = d3fields.DEFAULT_SEMANTIC_VOXEL
    outputs: Tuple[str, ...] = ("positions", "dist")
    #: The frames to process: None for all, else (first, last) inclusive.
    frames: Optional[Tuple[int, int]] = None
    group: int = 50
    features: str = "recording"
    backend: str = "auto"
    #: The workspace box ((min), (max)); None: each episode's scene.json (else the default box).
    workspace: Optional[Tuple[Tuple[float, float, float], Tuple[float, float, float]]] = None
    #: The reference descriptors' digest (sha256 of shape and float32 bytes), None without.
    references: Optional[str] = None
    #: The DINOv2 weights' digest (sha256 of the file) with ``dinov2:PATH``, None otherwise: a
    #: run with other weights at the same path is refused like any changed option.
    model: Optional[str] = None

    def check(self, references: Optional[np.ndarray]) -> None:
        """Raises :class:`JobError` for options that do not go together."""
        if self.count < 1:
            raise JobError(f"--count must be at least 1, not {self.count}")
        if not (np.isfinite(self.voxel) and self.voxel >= 0):
            raise JobError(f"--voxel must be a size >= 0 m, not {self.voxel}")
        if self.group < 1:
            raise JobError(f"--group must be at least 1 frame, not {self.group}")
        bad = [o for o in self.outputs if o not in OUTPUTS]
        if bad:
            raise JobError(f"unknown output {bad[0]!r}: expected some of {', '.join(OUTPUTS)}")
        if "positions" not in self.outputs:
            raise JobError("the outputs must include positions")
        if ("similarity" in self.outputs) != (references is not None):
            raise JobError("the similarity output and --similarity R.npy go together: give both or neither")
        if self.features != "recording" and self.model_path() is None:
            raise JobError(f"--features must be one of {', '.join(FEATURES)}, not {self.features!r}")
        if self.model_path() is not None and not Path(self.model_path()).is_file():
            raise JobError(
                f"--features {self.features}: no weights file {self.model_path()} (a safetensors file; convert the "
                "authors' .pth with python -m d3fields.tools convert-dinov2 IN.pth OUT.safetensors)"
            )
        if self.frames is not None and (self.frames[0] < 0 or self.frames[1] < self.frames[0]):
            raise JobError(f"--frames {self.frames[0]}..{self.frames[1]} is not a range")

    def model_path(self) -> Optional[str]:
        """The DINOv2 weights of ``dinov2:PATH`` or ``dinov2-f16:PATH``, or None."""
        found = d3fields.dinov2_spec(self.features)
        return found[0] if found else None

    def model_precision(self) -> str:
        """The precision the worker's engine holds the model at ("f32" unless ``dinov2-f16:``)."""
        found = d3fields.dinov2_spec(self.features)
        return found[1] if found else "f32"

    def to_json(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["outputs"] = list(self.outputs)
        d["frames"] = list(self.frames) if self.frames else None
        d["workspace"] = [list(self.workspace[0]), list(self.workspace[1])] if self.workspace else None
        return d


def load_references(path: Optional[str]) -> Tuple[Optional[np.ndarray], Optional[str]]:
    """The (K, C) float32 reference descriptors of ``R.npy`` (a (C,) file is one reference) and
    their digest, or (None, None)."""
    if path is None:
        return None, None
    try:
        r = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise JobError(f"{path}: cannot read the reference descriptors: {e}") from e
    if r.ndim == 1:
        r = r[None, :]
    if r.ndim != 2 or r.shape[0] < 1 or r.shape[1] < 1 or not np.issubdtype(r.dtype, np.floating):
        raise JobError(f"{path}: reference descriptors must be a float array (K, C) or (C,), not {r.dtype} {r.shape}")
    r = np.ascontiguousarray(r, dtype=np.float32)
    if not np.isfinite(r).all():
        raise JobError(f"{path}: the reference descriptors hold non-finite values")
    h = hashlib.sha256(repr(r.shape).encode() + r.tobytes()).hexdigest()
    return r, h


def model_digest(path: Optional[str]) -> Optional[str]:
    """sha256 of a weights file (None for None)."""
    if path is None:
        return None
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                h.update(block)
    except OSError as e:
        raise JobError(f"{path}: cannot read the DINOv2 weights: {e}") from e
    return h.hexdigest()


def load_model(options: "Options"):
    """The DINOv2 model of ``--features dinov2[-f16]:PATH`` (built once per worker), or None."""
    path = options.model_path()
    return d3fields.Dinov2(path, precision=options.model_precision()) if path else None


def parse_frames(text: Optional[str]) -> Optional[Tuple[int, int]]:
    """``A..B`` (inclusive) or ``T`` → (A, B); None → None."""
    if text is None:
        return None
    try:
        if ".." in text:
            a, b = text.split("..", 1)
            return int(a), int(b)
        return int(text), int(text)
    except ValueError:
        raise JobError(f"--frames {text!r}: expected A..B or T") from None


def find_episodes(inputs: Sequence[str]) -> List[Tuple[str, Path]]:
    """(name, folder) of every episode: each input is an episode (it has ``camera_0/``) or a
    folder of episodes (its sub-folders that have one). Names must be unique."""
    found: List[Tuple[str, Path]] = []
    for arg in inputs:
        p = Path(arg)
        if not p.is_dir():
            raise JobError(f"{p}: not a folder")
        if (p / "camera_0").is_dir():
            found.append((p.name, p))
            continue
        subs = sorted(q for q in p.iterdir() if q.is_dir() and (q / "camera_0").is_dir())
        if not subs:
            raise JobError(f"{p}: neither an episode (no camera_0/) nor a folder of episodes")
        found.extend((q.name, q) for q in subs)
    names = [n for n, _ in found]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise JobError(f"episode names must be unique across the inputs: {', '.join(dup)} appear twice")
    if any(n.startswith(".") for n in names):
        raise JobError("episode folder names must not start with '.'")
    return found


def pin_options(out: Path, options: Options) -> Dict[str, Any]:
    """Writes ``OUT/options.json`` on the first run; refuses a run whose options (or engine
    version) differ from the pinned ones."""
    pinned = {"engine": d3fields.__version__, "options": options.to_json()}
    path = out / "options.json"
    if path.exists():
        old = json.loads(path.read_text())
        if old != pinned:
            changed = sorted(
                k for k in set(old.get("options", {})) | set(pinned["options"])
                if old.get("options", {}).get(k) != pinned["options"].get(k)
            )
            if old.get("engine") != pinned["engine"]:
                changed.append(f"engine version {old.get('engine')} → {pinned['engine']}")
            raise JobError(
                f"{out} holds a job with other options ({', '.join(changed)}): use another --out folder, "
                "or delete this one to start again; outputs of different options are never mixed"
            )
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps(pinned, indent=1).encode())
    return pinned


def finished(out: Path, name: str) -> Optional[Dict[str, Any]]:
    """The record of an episode already in ``OUT/NAME/``, or None."""
    p = out / name / "episode.json"
    return json.loads(p.read_text()) if p.exists() else None


def npz_bytes(arrays: Dict[str, np.ndarray]) -> bytes:
    """An npz (``np.load`` reads it) whose bytes depend only on the arrays: stored entries with
    a fixed timestamp, in the given order."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as z:
        for name, a in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_TIME)
            info.external_attr = 0o644 << 16
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _stack(rows: List[Dict[str, Any]], frames: List[int], outputs: Sequence[str]) -> Dict[str, np.ndarray]:
    arrays: Dict[str, np.ndarray] = {"frames": np.asarray(frames, dtype=np.int64)}
    for name in outputs:
        if name == "instance":
            width = max(r["instance"].shape[1] for r in rows)
            inst = np.zeros((len(rows), rows[0]["instance"].shape[0], width), dtype=np.float32)
            for i, r in enumerate(rows):
                inst[i, :, : r["instance"].shape[1]] = r["instance"]
            arrays["instance"] = inst
            arrays["instance_channels"] = np.asarray([r["instance"].shape[1] for r in rows], dtype=np.int32)
        else:
            arrays[name] = np.stack([r[name] for r in rows])
    return arrays


def process_episode(
    engine: "d3fields.Engine",
    name: str,
    path: Path,
    out: Path,
    options: Options,
    references: Optional[np.ndarray],
    model: Optional["d3fields.Dinov2"] = None,
) -> Dict[str, Any]:
    """Processes one episode into ``OUT/NAME/`` (built in staging, renamed whole) and returns its
    record. An episode already there is returned as it is (a retried task after a worker died
    between the rename and its reply). Raises on a bad episode; nothing of it is left."""
    done = finished(out, name)
    if done is not None:
        return done
    started = time.perf_counter()
    scene = d3fields.Scene.load(str(path))
    scene.require_complete()
    frames = list(scene.frames)
    if options.frames is not None:
        frames = [t for t in frames if options.frames[0] <= t <= options.frames[1]]
    if not frames:
        raise JobError(f"{path}: no frames to process (recorded {list(scene.frames)}, asked {options.frames})")
    workspace = options.workspace or scene.workspace
    wanted = [o for o in options.outputs if o != "positions"]
    staging = out / STAGING / f"{name}.{uuid.uuid4().hex}"
    staging.mkdir(parents=True)
    files, shapes = [], {}
    engine_time = load_time = 0.0
    # The next frame is read (PNG and npy decoding, which releases the GIL) while the engine
    # works on this one, so reading costs no time of its own on a machine with a core to spare.
    reader = ThreadPoolExecutor(max_workers=1)
    try:
        pending = reader.submit(_read, scene, frames[0])
        for g in range(0, len(frames), options.group):
            group = frames[g : g + options.group]
            rows = []
            for i, t in enumerate(group):
                t0 = time.perf_counter()
                frame = pending.result()
                t1 = time.perf_counter()
                nxt = g + i + 1
                if nxt < len(frames):
                    pending = reader.submit(_read, scene, frames[nxt])
                # With a model the engine computes the maps from the colour images (on a GPU
                # engine on the device, where the fusion reads them).
                field = engine.fuse(frame, mu=scene.mu, features=model)
                rows.append(
                    field.semantic_points(
                        count=options.count,
                        workspace=workspace,
                        voxel=options.voxel,
                        references=references,
                        outputs=wanted,
                    )
                )
                load_time += t1 - t0
                engine_time += time.perf_counter() - t1
            arrays = _stack(rows, group, options.outputs)
            file = f"frames_{group[0]:06d}-{group[-1]:06d}.npz"
            write_atomic(staging / file, npz_bytes(arrays))
            files.append({"file": file, "frames": [group[0], group[-1]], "count": len(group)})
            for k, a in arrays.items():
                # Frames vary per file (None); so does the instance width (the widest frame's).
                shapes[k] = [None, *a.shape[1:-1], None] if k == "instance" else [None, *a.shape[1:]]
        record = {
            "episode": name,
            "path": str(path),
            "frames": frames,
            "files": files,
            "shapes": shapes,
            "engine": d3fields.__version__,
            "options": options.to_json(),
            "adapter": engine.adapter["name"],
            "timings": {
                "seconds": time.perf_counter() - started,
                "load_wait_seconds": load_time,
                "engine_seconds": engine_time,
                "per_frame_seconds": (time.perf_counter() - started) / len(frames),
            },
        }
        write_atomic(staging / "episode.json", json.dumps(record, indent=1).encode())
        try:
            os.rename(staging, out / name)
        except OSError:
            # Another worker finished the same episode first (a retried task): keep its copy.
            if finished(out, name) is None:
                raise
            shutil.rmtree(staging, ignore_errors=True)
            return finished(out, name)  # type: ignore[return-value]
        return record
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        reader.shutdown(wait=True, cancel_futures=True)


def _read(scene: "d3fields.Scene", t: int) -> "d3fields.Frame":
    """Frame ``t`` (the reader thread's call)."""
    return scene.frame(t)


def failure(name: str, path: Path, e: BaseException) -> Dict[str, Any]:
    """A failed episode's manifest entry: its name, folder, the error's class and message."""
    return {"episode": name, "path": str(path), "kind": type(e).__name__, "error": str(e)}


def sweep_staging(out: Path) -> None:
    """Removes what killed workers left in ``OUT/.staging``."""
    shutil.rmtree(out / STAGING, ignore_errors=True)


def write_manifest(out: Path, pinned: Dict[str, Any], records: List[Dict[str, Any]], failures: List[Dict[str, Any]],
                   run: Dict[str, Any]) -> Dict[str, Any]:
    """``OUT/manifest.json``: the pinned options, every finished episode (sorted by name), the
    failures of this run and this run's figures."""
    manifest = {
        **pinned,
        "episodes": sorted(
            ({k: r[k] for k in ("episode", "path", "frames", "files", "shapes", "adapter")} for r in records),
            key=lambda r: r["episode"],
        ),
        "failures": sorted(failures, key=lambda f: f["episode"]),
        "run": run,
    }
    write_atomic(out / "manifest.json", json.dumps(manifest, indent=1).encode())
    return manifest
