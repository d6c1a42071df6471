"""`humanego train` and `humanego runs`."""

from __future__ import annotations

import typer

from flows.cli_app import command, print_rows
from storage.registry import Registry
from storage.settings import get_settings
from storage.training_runs import training_run, training_runs

RUN_COLUMNS = ("id", "dataset_id", "status", "metrics", "checkpoint")


@command("train")
def train_command(
    dataset: str = typer.Option(..., "--dataset", help="a registered dataset id"),
    profile: str = typer.Option("cpu-small", "--profile", help="paper | cpu-small"),
    overrides: list[str] = typer.Option(
        [], "--set", help="config override key=value (any key, e.g. train.max_steps=100)"
    ),
) -> None:
    """Train a flow-matching policy on a dataset; prints the run id and its checkpoint."""
    from flows.prefect_local import local_prefect
    from flows.train import train
    from tasks.policy.config import resolve_config

    resolve_config(profile, overrides)  # a bad key or value fails here, in one line
    settings = get_settings()
    with local_prefect(settings):
        run_id = train(dataset_id=dataset, profile=profile, overrides=overrides)
    registry = Registry.from_settings(settings)
    run = training_run(registry, run_id)
    registry.close()
    last = run.metrics[-1] if run.metrics else {}
    typer.echo(f"run {run.id}: {run.status}, {last}\n{run.checkpoint}")


@command("runs")
def runs_command(
    as_json: bool = typer.Option(False, "--json", help="print a JSON list and nothing else"),
) -> None:
    """List training runs with their latest metrics and checkpoint."""
    registry = Registry.from_settings(get_settings())
    rows = [run.as_row() for run in training_runs(registry)]
    registry.close()
    print_rows(rows, as_json, RUN_COLUMNS)
