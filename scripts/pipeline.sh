#!/usr/bin/env bash
# The main job, from nothing, on the embedded defaults (SQLite, local folders, CPU):
# synthesize Serve Bread demonstrations into a fresh inbox, ingest them, preprocess them into
# a Parquet dataset, train a cpu-small policy, evaluate it zero-shot on the simulated robot,
# and print the registry. Usage: scripts/pipeline.sh [DATA_DIR] (default ./data/pipeline).
# Sizes (environment): EPISODES (12), TRIALS (5), TRAIN_SET (training overrides; default a
# 6-minute cpu-small run), PLAN_EVERY (control cycles per plan in simulation; default 1, the
# paper's re-plan at every 10 Hz cycle).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

export HUMANEGO_DATA_DIR="${1:-data/pipeline}"
# Start from nothing: the default folder is recreated; a folder you name must be new or empty.
if [ -z "${1:-}" ]; then
  rm -rf "$HUMANEGO_DATA_DIR"
elif [ -n "$(ls -A "$HUMANEGO_DATA_DIR" 2>/dev/null)" ]; then
  echo "pipeline: $HUMANEGO_DATA_DIR is not empty; name a new folder" >&2
  exit 1
fi
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl PREFECT_SERVER_ANALYTICS_ENABLED=false
episodes="${EPISODES:-12}"
trials="${TRIALS:-5}"
train_set="${TRAIN_SET:---set time_limit_s=360 --set max_steps=2000}"
plan_every="${PLAN_EVERY:-1}"
humanego=.venv/bin/humanego
json_field() { .venv/bin/python -c "import json,sys; rows=json.load(sys.stdin); print(rows[-1]['$1'])"; }

mkdir -p "$HUMANEGO_DATA_DIR"
echo "== synthesize $episodes demonstrations into $HUMANEGO_DATA_DIR/inbox"
$humanego synth --task serve_bread --episodes "$episodes" --seed 0 --out "$HUMANEGO_DATA_DIR/inbox"
echo "== ingest"
$humanego ingest
$humanego recordings
echo "== preprocess"
$humanego preprocess --task serve_bread
$humanego datasets
dataset_id=$($humanego datasets --json | json_field id)
echo "== train on $dataset_id"
# shellcheck disable=SC2086
$humanego train --dataset "$dataset_id" --profile cpu-small $train_set
$humanego runs
run_id=$($humanego runs --json | json_field id)
echo "== evaluate run $run_id zero-shot in simulation ($trials trials)"
$humanego evaluate --run "$run_id" --task serve_bread --trials "$trials" --workers 2 \
  --set plan_every="$plan_every"
$humanego evals
# The flow-running commands shared one local Prefect server; stop it rather than let it idle.
$humanego server stop
