"""Files written whole or not at all, the engine's rule (`io::write_atomic`) for the Python side:
the dataset job's outputs and the simulator's results, pictures and models."""

import os
import uuid
from pathlib import Path
from typing import Union


def write_atomic(path: Union[str, Path], data: Union[bytes, str]) -> None:
    """Writes `path` through a temporary file beside it and a rename: readers see the old file
    or the whole new one. `str` data is written as UTF-8."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode()
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
