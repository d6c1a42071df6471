#!/usr/bin/env bash
# The test command: install what is missing (scripts/setup.sh), then run the default suite.
# Extra arguments go to pytest, e.g. `scripts/test.sh -m slow` for the long accuracy tests.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# The LeRobot round-trip test's own environment (its pins clash with ours); without it that
# one test skips, saying why.
scripts/lerobot_venv.sh || echo "test: no .venv-lerobot; the LeRobot round-trip test will skip"
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl PREFECT_SERVER_ANALYTICS_ENABLED=false
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest -n 2 "$@"
