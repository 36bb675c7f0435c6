#!/usr/bin/env bash
# The test command: makes sure a Vulkan adapter exists (installing the software one when none
# does), runs every Rust test, then builds the Python package into .venv and runs its tests.
# D3F_REQUIRE_GPU=1 makes a missing adapter a failure; D3F_REQUIRE_PYTHON=1 makes a missing
# Python a failure instead of a skipped step.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/ensure-vulkan.sh
# Mesa's WSI layer complains when this is unset; compute does not need it.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime-$(id -u)}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
cargo test "$@"

if ! command -v python3 >/dev/null; then
  if [ "${D3F_REQUIRE_PYTHON:-0}" = 1 ]; then echo "python3 not found" >&2; exit 1; fi
  echo "test.sh: no python3: skipping the Python package tests" >&2
  exit 0
fi
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check "maturin>=1.5,<2" numpy pytest
# Share the Rust build folder so the extension reuses compiled dependencies.
# With the simulator extra (PyBullet from the package registry) for the closed-loop tests and
# the batch extra (Ray) for the dataset job's cluster tests.
CARGO_TARGET_DIR="$PWD/target" .venv/bin/python -m pip install -q --disable-pip-version-check ".[sim,batch]"
D3F_CLI="$PWD/target/debug/d3fields" .venv/bin/python -m pytest -q python/tests
