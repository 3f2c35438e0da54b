#!/usr/bin/env bash
# Install what edmpose needs on a fresh Debian/Ubuntu machine (run as root or with sudo).
# Idempotent: packages already present are skipped. The Rust toolchain comes from rustup
# (https://rustup.rs); this script only checks for it.
set -euo pipefail

# Mesa's software Vulkan (lavapipe) and GL (llvmpipe) for the renderer on machines without a GPU.
packages=(build-essential pkg-config mesa-vulkan-drivers libvulkan1 libegl1 libgl1-mesa-dri fonts-dejavu-core)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
fi
# Python 3 with venv and pip, for the Python package and its tests (Debian splits venv out).
if ! python3 -c "import venv, ensurepip" >/dev/null 2>&1; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3 python3-venv python3-pip
fi
if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found; install Rust with rustup (https://rustup.rs) and re-run" >&2
  exit 1
fi
echo "setup: ok ($(cargo --version), $(python3 --version))"
