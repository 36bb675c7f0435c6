#!/usr/bin/env bash
# Runs a comparison against a Python peer in its own virtual environment (.venv-PEER), installing
# the peer from the package registry through benches/PEER/requirements.txt:
#   bash scripts/compare.sh open3d [SCENE] [FRAME] [STEP]   mesh time and accuracy vs Open3D
#   bash scripts/compare.sh torch                           tracking vs PyTorch autograd
# Open3D needs the Debian packages libusb-1.0-0 and libgomp1 (installed here when missing and
# apt-get is usable).
set -euo pipefail
cd "$(dirname "$0")/.."
peer="${1:?usage: compare.sh open3d|torch [args]}"
shift
case "$peer" in
  open3d | torch) ;;
  *) echo "compare.sh: unknown peer '$peer' (expected open3d or torch)" >&2; exit 2 ;;
esac
if [ "$peer" = open3d ] && ! { ldconfig -p | grep -q libgomp.so.1 && ldconfig -p | grep -q libusb-1.0.so.0; }; then
  sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get install -y -q libusb-1.0-0 libgomp1
fi
venv=".venv-$peer"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check -r "benches/$peer/requirements.txt"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime-$(id -u)}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
case "$peer" in
  open3d)
    cargo build --release --bin d3fields
    "$venv/bin/python" benches/open3d/mesh_compare.py "$@"
    ;;
  torch)
    cargo run --release --example export_tracking
    "$venv/bin/python" benches/torch/track_autograd.py out/tracking_problem "$@"
    ;;
esac
