#!/usr/bin/env bash
# The main job, from nothing, on the embedded defaults (SQLite, local folders, CPU):
# synthesize Serve Bread demonstrations into a fresh inbox, ingest them, preprocess them into
# a Parquet dataset, train a cpu-small policy, evaluate it zero-shot on the simulated robot,
# and print the registry. Usage: scripts/pipeline.sh [DATA_DIR] (default ./data/pipeline).
# Sizes: EPISODES, TRIALS, TRAIN_SET (extra `--set key=value` for training) in the environment.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

export HUMANEGO_DATA_DIR="${1:-data/pipeline}"
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl PREFECT_SERVER_ANALYTICS_ENABLED=false
episodes="${EPISODES:-20}"
trials="${TRIALS:-10}"
humanego=.venv/bin/humanego
json_field() { .venv/bin/python -c "import json,sys; rows=json.load(sys.stdin); print(rows[-1]['$1'])"; }

rm -rf "$HUMANEGO_DATA_DIR"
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
$humanego train --dataset "$dataset_id" --profile cpu-small ${TRAIN_SET:-}
$humanego runs
run_id=$($humanego runs --json | json_field id)
echo "== evaluate run $run_id zero-shot in simulation ($trials trials)"
$humanego evaluate --run "$run_id" --task serve_bread --trials "$trials"
$humanego evals
