"""`humanego train` / `humanego runs` over the train flow and the registry."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from flows.cli import app
from storage.datasets import open_dataset, register_dataset
from storage.registry import Registry
from storage.settings import Settings
from tasks.policy.inference import Policy

TINY = [
    "model.layers=1",
    "model.width=32",
    "model.heads=2",
    "train.batch_size=8",
    "train.max_steps=4",
    "train.checkpoint_every_steps=2",
    "train.val_max_samples=8",
    "train.euler_steps=2",
    "train.num_workers=0",
]


def test_cli_trains_a_registered_dataset_and_lists_the_run(
    prefect_harness: None, data_settings: Settings, small_dataset: Path
) -> None:
    dataset = open_dataset(small_dataset)
    with Registry.from_settings(data_settings) as registry:
        register_dataset(registry, dataset)
    args = ["train", "--dataset", dataset.info.id, "--profile", "cpu-small"]
    for item in TINY:
        args += ["--set", item]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert ": completed," in result.stdout
    listed = CliRunner().invoke(app, ["runs", "--json"])
    assert listed.exit_code == 0
    [row] = json.loads(listed.stdout)
    assert (row["dataset_id"], row["status"]) == (dataset.info.id, "completed")
    assert [m["step"] for m in row["metrics_per_epoch"]] == [2, 4]
    assert set(row["metrics"]) >= {"position_error_mm", "rotation_error_deg", "grasp_f1"}
    assert row["config"]["train"]["max_steps"] == 4 and row["code_version"]
    assert Policy.load(row["checkpoint"]).config.model.width == 32


def test_cli_rejects_an_unknown_config_key_in_one_line(
    prefect_harness: None, data_settings: Settings
) -> None:
    result = CliRunner().invoke(
        app, ["train", "--dataset", "x", "--set", "model.depth=3"], catch_exceptions=False
    )
    assert result.exit_code == 1
    assert result.stderr.startswith("error: --set model.depth: unknown key")
    assert "Traceback" not in result.output


def test_cli_names_a_dataset_that_is_not_registered(
    prefect_harness: None, data_settings: Settings
) -> None:
    result = CliRunner().invoke(app, ["train", "--dataset", "nope"])
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert result.exit_code == 1 and len(errors) == 1
    assert "dataset 'nope': not in the registry" in errors[0]
