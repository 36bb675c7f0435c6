#!/usr/bin/env python3
"""The crate's layers import one way: each top-level module of src/ may name only the modules
its layer allows (the rule each module's doc states under "May import"). Edges are found as
scripts/import_cycles.py finds them (`crate::` and `super::` paths, comments skipped).

The applications outside the library's modules (the command line in src/bin, the Python
bindings in python/src) reach the library through `d3fields::` paths: they may name the façade,
the capabilities, the file layers and the applications' shared runs, never the kernel contracts,
a backend or the test data (`kernel`, `cpu`, `gpu`, `synthetic`).

Prints every forbidden import and exits 1 when there is any.

    python3 scripts/check_layers.py [SRC_DIR]
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from import_cycles import modules, paths, resolve  # noqa: E402

HOST = {"camera", "frame", "rng", "goal", "workspace"}
ALLOWED = {
    # host data
    "camera": set(),
    "frame": {"camera"},
    "rng": set(),
    "goal": {"camera", "frame"},
    "workspace": set(),
    # kernel contracts
    "kernel": HOST,
    # file formats (read and written whole; the error kinds from the contracts)
    "io": {"kernel"},
    # files in (a scene's layout), results out (pictures, query arrays)
    "scene": HOST | {"kernel", "io"},
    "output": HOST | {"kernel", "io"},
    # backends: contracts and host data only, never each other
    "cpu": HOST | {"kernel"},
    "gpu": HOST | {"kernel"},
    # the façade
    "engine": HOST | {"kernel", "cpu", "gpu"},
    "field": HOST | {"io", "kernel", "engine", "scene", "output"},
    # capabilities: through the façade, never a backend
    "association": HOST | {"kernel", "scene"},
    "keypoints": HOST | {"kernel", "field", "engine"},
    "tracking": HOST | {"kernel", "field", "engine", "keypoints"},
    "mesh": HOST | {"io", "kernel", "field", "engine", "scene", "output", "association"},
    "correspond": HOST | {"io", "kernel", "field", "scene", "output"},
    "plan": HOST | {"io", "kernel", "engine", "field", "scene"},
    "semantic": HOST | {"kernel", "field", "engine"},
    # pixels in: descriptor maps from colour (the weights file, a scene's colour, the engine's ViT kernel)
    "dinov2": HOST | {"io", "scene", "kernel", "engine", "field"},
    # the closed loop as a session: composes the capabilities above
    "rearrange": HOST | {"kernel", "engine", "field", "association", "keypoints", "tracking", "plan"},
    # test and bench data
    "synthetic": HOST | {"kernel"},
    # the internals the parity tests and benches compare (feature `internals`)
    "internals": {"kernel", "cpu"},
}
TOP = "app"  # applications may import anything; nothing may import them
# What the command line and the bindings may not name (internals behind the façade).
APP_FORBIDDEN = {"kernel", "cpu", "gpu", "synthetic", "internals"}
APP_DIRS = ["bin"]  # under SRC_DIR
OUTSIDE_APPS = [os.path.join("python", "src")]  # beside SRC_DIR


def app_imports(path):
    """The top-level library modules a binary or binding file names through `d3fields::`."""
    found = paths(open(path, encoding="utf8").read(), roots=("d3fields",))
    return [(p, p.split("::")[1]) for p in found if len(p.split("::")) > 1]


def app_files(root):
    dirs = [os.path.join(root, d) for d in APP_DIRS]
    dirs += [os.path.join(os.path.dirname(os.path.normpath(root)) or ".", d) for d in OUTSIDE_APPS]
    for d in dirs:
        for base, _, names in os.walk(d):
            for n in sorted(names):
                if n.endswith(".rs"):
                    yield os.path.join(base, n)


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
    apps = list(app_files(root))
    for path in apps:
        for p, target in app_imports(path):
            if target in APP_FORBIDDEN:
                bad.append(f"{path}: names {p} (applications reach the library through the façade and the capabilities, never {sorted(APP_FORBIDDEN)})")
    for b in sorted(set(bad)):
        print(b)
    print(f"{len(files)} library files, {len(apps)} application files, {len(set(bad))} imports against the layers")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
