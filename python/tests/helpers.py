"""What the Python tests share: the repository root, the bundled scene, the command line."""

import os
import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[2]
SCENE = str(ROOT / "data" / "tabletop")


def cli():
    """The d3fields binary ($D3F_CLI, else the debug build, built when missing)."""
    exe = os.environ.get("D3F_CLI") or str(ROOT / "target" / "debug" / "d3fields")
    if not os.path.exists(exe):
        subprocess.run(["cargo", "build", "--quiet"], cwd=ROOT, check=True)
    return exe
