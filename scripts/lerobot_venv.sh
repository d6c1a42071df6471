#!/usr/bin/env bash
# The LeRobot round-trip test's own virtual environment, .venv-lerobot (tests/test_lerobot_export.py):
# lerobot's pins clash with ours, so it lives apart. Cached: rebuilt only when the pins change.
# torch is our CPU 2.13.0 from disk; everything else installs with --no-deps from the pinned list,
# so no resolver can swap in a CUDA torch.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.venv-lerobot
stamp=$venv/.installed-$(cat scripts/lerobot-requirements.txt scripts/lerobot_venv.sh | sha256sum | cut -c1-16)
if [ ! -f "$stamp" ]; then
  echo "lerobot_venv: installing $venv"
  rm -rf "$venv"
  python3.11 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
  "$venv/bin/python" -m pip install -q torch==2.13.0
  "$venv/bin/python" -m pip install -q --no-deps -r scripts/lerobot-requirements.txt
  touch "$stamp"
fi
