#!/usr/bin/env bash
# Install everything the project needs on a fresh machine: Debian libraries, a virtual
# environment in .venv, and the pinned Python dependencies (requirements.lock).
set -euo pipefail
cd "$(dirname "$0")/.."

# Debian libraries: libusb for open3d, EGL (Mesa) for MuJoCo's offscreen renderer,
# Chromium for the browser test of the Prefect UI, docker-compose to validate docker/compose.yaml.
debs=(libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri chromium docker-compose)
missing=()
for p in "${debs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  python3.11 -m venv .venv 2>/dev/null || python3 -m venv .venv
fi
stamp=.venv/.installed-$(cat requirements.lock pyproject.toml | sha256sum | cut -c1-16)
if [ ! -f "$stamp" ]; then
  echo "setup: installing Python dependencies into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first, pinned: an unpinned torch would pull a multi-GB CUDA build.
  .venv/bin/python -m pip install -q torch==2.13.0
  .venv/bin/python -m pip install -q -c requirements.lock -e ".[dev,ray]"
  rm -f .venv/.installed-*
  touch "$stamp"
fi
