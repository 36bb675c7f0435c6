#!/usr/bin/env python3
"""The crate's layers import one way: each top-level module of src/ may name only the modules
its layer allows (the rule each module's doc states under "May import"). Edges are found as
scripts/import_cycles.py finds them (`crate::` and `super::` paths, comments skipped). Prints
every forbidden import and exits 1 when there is any.

    python3 scripts/check_layers.py [SRC_DIR]
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from import_cycles import modules, paths, resolve  # noqa: E402

HOST = {"camera", "frame", "rng"}
ALLOWED = {
    # host data
    "camera": set(),
    "frame": {"camera"},
    "rng": set(),
    # kernel contracts
    "kernel": HOST,
    # files in, files out
    "scene": HOST | {"kernel"},
    "output": HOST | {"kernel", "scene"},
    # backends: contracts and host data only, never each other
    "cpu": HOST | {"kernel"},
    "gpu": HOST | {"kernel"},
    # the façade
    "engine": HOST | {"kernel", "cpu", "gpu"},
    "field": HOST | {"kernel", "engine", "scene", "output"},
    # capabilities: through the façade, never a backend
    "association": HOST | {"kernel", "scene"},
    "keypoints": HOST | {"kernel", "field", "engine"},
    "tracking": HOST | {"kernel", "field", "engine", "keypoints"},
    "mesh": HOST | {"kernel", "field", "engine", "scene", "output"},
    "correspond": HOST | {"kernel", "scene", "output"},
    "plan": HOST | {"kernel", "engine", "field", "scene"},
    # test and bench data
    "synthetic": HOST | {"kernel"},
}
TOP = "app"  # applications may import anything; nothing may import them


def main():
    root = sys.argv[1] if len(sys.argv) > 1 else "src"
    files = modules(root)
    bad = []
    for mod, path in sorted(files.items()):
        if not mod:
            continue  # lib.rs re-exports every layer
        layer = mod.split("::")[0]
        for p in paths(open(path, encoding="utf8").read()):
            parts = resolve(mod, p)
            if not parts:
                continue
            target = parts[0]
            if target == layer or target not in ALLOWED and target != TOP:
                continue
            if target == TOP and layer != TOP:
                bad.append(f"{path}: {mod} imports {p} (nothing below the applications may)")
            elif layer != TOP and target not in ALLOWED.get(layer, set()):
                bad.append(f"{path}: {mod} imports {p} ({layer} may import {sorted(ALLOWED.get(layer, set()))})")
    for b in sorted(set(bad)):
        print(b)
    print(f"{len(files)} files, {len(set(bad))} imports against the layers")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
