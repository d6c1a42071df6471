#!/usr/bin/env bash
# The test command: install what is missing (scripts/setup.sh), then run the default suite.
# Extra arguments go to pytest, e.g. `scripts/test.sh -m slow` for the long accuracy tests.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
scripts/lerobot_venv.sh  # the LeRobot round-trip test's own environment (its pins clash with ours)
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl PREFECT_SERVER_ANALYTICS_ENABLED=false
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest -n 2 "$@"
