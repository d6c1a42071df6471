"""The command line as a user meets it: light imports, one `--set` syntax, tables, `show ID`,
the shared local Prefect server and its credentials."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from flows.cli import app
from schemas.overrides import apply_overrides
from schemas.task_specs import get_task_spec
from sim_eval.evaluate import EvalParams
from sim_eval.synth import SynthParams
from storage.registry import RecordingRow, Registry
from storage.settings import Settings
from tasks.pipeline import (
    DECODE,
    OBJECTS,
    PHASES,
    RETARGET,
    ROWS,
    VISUAL,
    ObjectStageParams,
    PreprocessParams,
    RowStageParams,
)
from tasks.retarget import RetargetParams
from tests.fixtures.registry import register_frames_recording

HUMANEGO = str(Path(sys.executable).parent / "humanego")
HEAVY = ("prefect", "torch", "mujoco", "open3d", "cv2", "matplotlib")


def test_help_and_list_commands_import_no_heavy_library(data_settings: Settings) -> None:
    probe = (
        "import sys; from typer.testing import CliRunner; from flows.cli import app; "
        "r = CliRunner().invoke(app, ['recordings', '--json']); assert r.exit_code == 0; "
        "r = CliRunner().invoke(app, ['runs']); assert r.exit_code == 0; "
        f"print([m for m in {HEAVY!r} if m in sys.modules])"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize(
    ("command", "known"),
    [
        (["evaluate", "--policy", "oracle"], "controller.close_gate"),
        (["preprocess", "--task", "serve_bread"], "retarget.closed_below"),
        (["synth", "--out", "unused"], "noise."),
        (["train", "--dataset", "x"], "train.max_steps"),
    ],
)
def test_every_command_refuses_an_unknown_set_key_listing_the_known_ones(
    data_settings: Settings, command: list[str], known: str
) -> None:
    result = CliRunner().invoke(app, [*command, "--set", "no_such_key=1"])
    assert result.exit_code == 1
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: --set no_such_key: unknown key; known keys: ")
    assert known in line


def test_set_values_are_validated_against_the_model() -> None:
    with pytest.raises(Exception, match=r"--set controller.max_step_rad=-1: .*greater than"):
        apply_overrides(EvalParams(), ["controller.max_step_rad=-1"])
    params = apply_overrides(EvalParams(), ["controller.close_gate=false", "plan_every=2"])
    assert params.controller.close_gate is False and params.plan_every == 2
    synth = apply_overrides(SynthParams(), ["fps=15", "noise.drop_probability=0"])
    assert (synth.fps, synth.noise.drop_probability) == (15.0, 0.0)


def _stage_keys(params: PreprocessParams) -> dict[str, str]:
    """Every stage's artefact key for one recording, as the preprocess flow chains them."""
    spec = get_task_spec("serve_bread")
    d = DECODE.key(params.decode, recording_id="r" * 64)
    p = PHASES.key(params.phases, decode_key=d)
    r = RETARGET.key(params.retarget, decode_key=d)
    o = OBJECTS.key(
        ObjectStageParams(task_spec=spec, objects=params.objects), decode_key=d, phases_key=p
    )
    rows = RowStageParams(task_spec=spec, rows=params.rows)
    w = ROWS.key(rows, decode_key=d, phases_key=p, retarget_key=r, objects_key=o)
    v = VISUAL.key(params.visual, decode_key=d, objects_key=o, rows_key=w)
    return {"decode": d, "phases": p, "retarget": r, "objects": o, "rows": w, "visual": v}


def test_preprocess_set_changes_the_artefact_keys_of_its_stage_and_later_ones_only(
    data_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    import flows.cli.preprocess as cli

    seen: list[PreprocessParams] = []

    def run(task, recording, params):  # the flow itself is tested in test_preprocess.py
        seen.append(params)
        raise SystemExit(0)

    monkeypatch.setattr(cli, "_preprocess_with_progress", run)
    monkeypatch.setattr("flows.service.local_server.ensure_server", lambda _: "unused")
    args = ["preprocess", "--task", "serve_bread", "--set", "retarget.closed_below=0.6"]
    CliRunner().invoke(app, args)
    (params,) = seen
    assert params == PreprocessParams(retarget=RetargetParams(closed_below=0.6))
    before, after = _stage_keys(PreprocessParams()), _stage_keys(params)
    changed = {stage for stage in before if before[stage] != after[stage]}
    assert changed == {"retarget", "rows", "visual"}


def test_runs_table_names_its_columns_and_show_prints_the_whole_record(
    data_settings: Settings,
) -> None:
    from storage.training_runs import finish_run, record_checkpoint, start_run

    metrics = {"step": 120, "position_error_mm": 51.2, "plan_position_error_mm": 40.1,
               "grasp_f1": 0.96, "epoch": 3, "train_loss": 0.2}  # fmt: skip
    with Registry.from_settings(data_settings) as registry:
        start_run(registry, "run-1", "ds-1", "cpu-small", {"seed": 0}, "abc", Path("/tmp/r"))
        record_checkpoint(registry, "run-1", Path("/tmp/r/checkpoint"), metrics)
        finish_run(registry, "run-1")
    result = CliRunner().invoke(app, ["runs"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    header, *_ = [line for line in result.stdout.splitlines() if "status" in line]
    for column in ("status", "steps", "held-out mm", "plan mm", "grasp F1", "wall"):
        assert column in header
    assert "51.2" in result.stdout and "train_loss" not in result.stdout
    shown = CliRunner().invoke(app, ["runs", "show", "run-1"])
    assert shown.exit_code == 0
    assert json.loads(shown.stdout)["metrics_per_epoch"] == [metrics]
    missing = CliRunner().invoke(app, ["runs", "show", "nope"])
    assert missing.exit_code == 1 and missing.stderr.startswith("error: training run 'nope'")


def test_recordings_show_prints_one_recording(data_settings: Settings) -> None:
    with Registry.from_settings(data_settings) as registry:
        registry.save_recording(
            RecordingRow(
                id="a" * 64,
                task="serve_bread",
                status="rejected",
                error="bad",
                original_name="a",
                raw_path="q/a",
            )
        )
    shown = CliRunner().invoke(app, ["recordings", "show", "a" * 64])
    assert shown.exit_code == 0 and json.loads(shown.stdout)["error"] == "bad"


def test_serve_on_a_public_address_without_credentials_exits_with_one_line(
    data_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("HUMANEGO_SERVER_AUTH", raising=False)
    monkeypatch.delenv("HUMANEGO_SERVER_AUTH_FILE", raising=False)
    result = subprocess.run(
        [HUMANEGO, "serve", "--host", "0.0.0.0"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [
        "error: serve --host 0.0.0.0: not a loopback address, and no credentials: set "
        "HUMANEGO_SERVER_AUTH_FILE (a file holding user:password) or HUMANEGO_SERVER_AUTH"
    ]
    assert not (data_settings.path("prefect") / "server.json").exists()


def test_commands_share_one_local_server_that_refuses_calls_without_its_credentials(
    data_settings: Settings, tmp_path: Path, frames_upload: Path
) -> None:
    """Two ingests and a preprocess share one local server (started by the first); with
    credentials set, the API refuses a call without them and serves the CLI's; `server stop`
    stops it."""
    auth_file = tmp_path / "auth"
    auth_file.write_text("lab:s3cret\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env |= {"HUMANEGO_SERVER_AUTH_FILE": str(auth_file), "PREFECT_SERVER_ANALYTICS_ENABLED": "0"}
    server_file = data_settings.path("prefect") / "server.json"
    try:
        for _ in range(2):
            result = subprocess.run(
                [HUMANEGO, "ingest"], env=env, capture_output=True, text=True, timeout=400
            )
            assert result.returncode == 0, result.stderr
            assert result.stdout.strip() == "accepted 0, rejected 0, duplicates 0, skipped 0"
        recording_id = register_frames_recording(data_settings, frames_upload)
        result = subprocess.run(  # its flow runs in a worker thread of the command
            [HUMANEGO, "preprocess", "--task", "serve_bread"], env=env, capture_output=True,
            text=True, timeout=400,
        )  # fmt: skip
        assert f"error: recording {recording_id}: phases:" in result.stderr
        server = json.loads(server_file.read_text())
        assert server["kind"] == "local"
        refused = httpx.post(f"{server['url']}/flow_runs/filter", json={}, timeout=30)
        assert refused.status_code == 401
        served = httpx.post(
            f"{server['url']}/flow_runs/filter", json={}, timeout=30, auth=("lab", "s3cret")
        )
        assert served.status_code == 200
        names = sorted(
            run["flow_name"] if "flow_name" in run else run["name"] for run in served.json()
        )
        assert len(served.json()) == 3, names  # both ingests and the preprocess ran on it
    finally:
        stop = subprocess.run(
            [HUMANEGO, "server", "stop"], env=env, capture_output=True, text=True, timeout=120
        )
    assert stop.returncode == 0 and stop.stdout.startswith("stopped http://127.0.0.1:")
    assert not server_file.exists()
