#!/usr/bin/env bash
# Makes sure a Vulkan driver exists for the GPU tests: when no ICD is installed, installs
# Mesa's software adapter (lavapipe, Debian package mesa-vulkan-drivers). Safe to run often.
set -euo pipefail
have_icd() {
  [ -n "${VK_ICD_FILENAMES:-}${VK_DRIVER_FILES:-}" ] && return 0
  for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/share/vulkan/icd.d; do
    ls "$d"/*.json >/dev/null 2>&1 && return 0
  done
  return 1
}
if have_icd && ldconfig -p 2>/dev/null | grep -q libvulkan.so.1; then
  exit 0
fi
echo "ensure-vulkan: no Vulkan driver found; installing mesa-vulkan-drivers (software adapter)" >&2
SUDO=""
[ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && SUDO="sudo"
if command -v apt-get >/dev/null; then
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
else
  echo "ensure-vulkan: no apt-get here; install a Vulkan driver by hand (GPU tests skip without one)" >&2
fi
