#!/usr/bin/env bash
# The device check (issue 13, item 8), one short script for a machine with a hardware GPU:
# builds, runs every GPU test with D3F_REQUIRE_GPU=1 on the hardware adapter, the embedding
# example (device-resident query and a caller kernel) at 10⁶ points, then the fusion, tracking,
# mesh, keypoints, planning, grasp and semantic benches at full size, and writes a short report. On a hardware
# GPU the benches run the hardware layouts (many-workgroup FPS, channel-major goal matching,
# the one-submission MPC solve) and, beside them, the CPU adapters' ones for comparison.
#
#   bash scripts/device-check.sh            # report in $OUT (the device tool's folder) or
#                                           # out/device-check/report.md
# Each phase has its own time limit (D3F_CHECK_TEST_S, D3F_CHECK_BENCH_S seconds) so the whole
# run fits a 10-minute device call (build 200 s, tests 120 s, embed 60 s, DINOv2 40 + 120 s, 7
# benches × 20 s: 680 s if every phase ran to its limit, so D3F_CHECK_BENCH_S=8 when it must
# fit 600 s); a phase that
# runs out is reported as such, not hidden. The machine needs cargo and a Vulkan loader with the
# GPU driver (libvulkan1; VK_DRIVER_FILES where the ICD is not found).
# The fusion bench includes the similarity query (similarity/cpu, similarity/gpu rows).
set -uo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-out/device-check}"
mkdir -p "$out"
report="$out/report.md"
test_s="${D3F_CHECK_TEST_S:-120}"
bench_s="${D3F_CHECK_BENCH_S:-20}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime-$(id -u)}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
export D3F_ADAPTER="${D3F_ADAPTER:-hardware}" D3F_REQUIRE_GPU=1 D3F_BENCH_FULL=1

{
  echo "# d3fields device check"
  echo
  echo "- date: $(date -u +%FT%TZ); commit: $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
  echo "- host: $(nproc) cores; $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //')"
  command -v nvidia-smi >/dev/null && echo "- GPU: $(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader)"
} >"$report"

if ! command -v cargo >/dev/null; then
  echo "- **no cargo on this machine**: nothing built" >>"$report"
  cat "$report"
  exit 1
fi

phase() { # name, seconds, command...
  local name="$1" seconds="$2"
  shift 2
  local log="$out/$name.log" start rc
  start=$(date +%s)
  timeout "$seconds" "$@" >"$log" 2>&1
  rc=$?
  local took=$(($(date +%s) - start))
  case $rc in
    0) echo "- $name: ok in ${took} s" >>"$report" ;;
    124) echo "- $name: **stopped at its ${seconds} s limit**" >>"$report" ;;
    *) echo "- $name: **failed (exit $rc) after ${took} s**; last lines:" >>"$report"
       tail -n 15 "$log" | sed 's/^/      /' >>"$report" ;;
  esac
  return $rc
}

phase build 200 cargo build --release --all-targets || { cat "$report"; exit 1; }
{
  echo
  echo '## Adapter'
  echo '```'
  ./target/release/d3fields info 2>&1 | head -20
  echo '```'
  echo
  echo '## Tests (hardware adapter required)'
} >>"$report"
phase tests "$test_s" cargo test --release --test parity_fuse --test parity_fps --test tracking \
  --test planning --test keypoints --test mesh --test send_sync --test known_answers --test shared_device \
  --test device_faults --test embed --test correspond --test shader_build --test parity_grasp --test grasp \
  --test rearrange --test semantic --test dinov2 --test parity_vit --test parity_pile
grep -E '^test result' "$out/tests.log" | sed 's/^/    /' >>"$report"

echo -e '\n## Embedding (the caller-device example on the bundled scene)' >>"$report"
phase embed 60 cargo run --release --example embed -- data/tabletop 1000000
sed 's/^/    /' "$out/embed.log" | grep -v Compiling | tail -6 >>"$report"

echo -e '\n## DINOv2 ViT-L/14 on the host (4 views at 336 × 448)' >>"$report"
phase dinov2 40 cargo run --release --example dinov2_profile -- vitl14 4
grep -E '^vitl14' "$out/dinov2.log" | sed 's/^/    /' >>"$report"
# On the GPU: ViT-S/14 and ViT-L/14 at 336 × 448 and ViT-L/14 at 672 × 896, 4 views, float32,
# float16 weights and float16 weights and activations
# (the forward pass read back; the frame to a fused 10⁵-point query with the maps on the device
# against the same maps read back and uploaded). PyTorch on the same GPU where it is installed
# (the machine has no network to install it).
echo -e '\n## DINOv2 on the GPU (benches/dinov2.rs, full sizes)' >>"$report"
phase bench-dinov2 120 cargo bench --bench dinov2 -- --noplot
awk '/^dinov2\/[^ ]+/ {name=$1} /time:/ {split($0, a, "["); split(a[2], t, " "); print "    " name ": " t[3] " " t[4]}' \
  "$out/bench-dinov2.log" >>"$report"
grep -E 'MB' "$out/bench-dinov2.log" | sed 's/^/    /' >>"$report"
python3 -c 'import torch; print("torch", torch.__version__, "cuda", torch.cuda.is_available())' >>"$report" 2>&1 \
  || echo "    (no PyTorch on this machine: no same-GPU PyTorch figure)" >>"$report"

echo -e '\n## Benches (median of criterion, one run; CPU and GPU rows side by side)' >>"$report"
for bench in fusion tracking mesh keypoints planning grasp semantic; do
  phase "bench-$bench" "$bench_s" cargo bench --bench "$bench" -- --noplot
  awk '/^[a-z_0-9]+\/[^ ]+/ {name=$1} /time:/ {split($0, a, "["); split(a[2], t, " "); print "    " name ": " t[3] " " t[4]}' \
    "$out/bench-$bench.log" >>"$report"
  # The benches' one-off breakdowns: wall, kernel (timestamps), transfer, host round trips.
  grep -E '^(fuse|track_frame|mpc_solve)/[^ ]+: ' "$out/bench-$bench.log" | sed 's/^/    /' >>"$report"
done
echo -e '\n(the fusion bench includes the similarity group: similarity/{cpu,gpu}/...)' >>"$report"
cat "$report"
