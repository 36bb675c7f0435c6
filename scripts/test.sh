#!/usr/bin/env bash
# The test command: makes sure a Vulkan adapter exists (installing the software one when none
# does), then runs every test. Set D3F_REQUIRE_GPU=1 to make a missing adapter a failure.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/ensure-vulkan.sh
# Mesa's WSI layer complains when this is unset; compute does not need it.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime-$(id -u)}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
cargo test "$@"
