"""`humanego preprocess` and `humanego datasets`."""

from __future__ import annotations

import typer

from flows.cli_app import command, print_rows
from storage.datasets import registered_datasets
from storage.registry import Registry
from storage.settings import get_settings

DATASET_COLUMNS = ("id", "task", "path", "episodes", "frames", "created_at")


@command("preprocess")
def preprocess_command(
    task: str | None = typer.Option(None, "--task", help="every accepted recording of a task"),
    recording: str | None = typer.Option(None, "--recording", help="one recording id"),
) -> None:
    """Build the dataset of a task's recordings (cached stages: a rerun redoes only changes)."""
    from flows.prefect_local import local_prefect
    from flows.preprocess import preprocess

    settings = get_settings()
    with local_prefect(settings):
        summary = preprocess(task=task, recording_id=recording)
    for recording_id, reason in summary.failures.items():
        typer.echo(f"error: recording {recording_id}: {reason}", err=True)
    if summary.dataset_id is None:
        typer.echo(f"no dataset: all {len(summary.failures)} recording(s) failed", err=True)
        raise typer.Exit(1)
    typer.echo(
        f"dataset {summary.dataset_id}: {summary.episodes} episodes, {summary.frames} frames "
        f"from {len(summary.recordings)} recording(s), {len(summary.failures)} left out\n"
        f"{summary.dataset_path}"
    )


@command("datasets")
def datasets_command(
    as_json: bool = typer.Option(False, "--json", help="print a JSON list and nothing else"),
) -> None:
    """List built datasets."""
    registry = Registry.from_settings(get_settings())
    rows = [dataset.as_row() for dataset in registered_datasets(registry)]
    registry.close()
    print_rows(rows, as_json, DATASET_COLUMNS)
