"""`humanego preprocess` and `humanego datasets`."""

from __future__ import annotations

import time
import uuid

import typer

from flows.cli_app import command, print_rows
from storage.datasets import registered_datasets
from storage.registry import Registry
from storage.settings import get_settings

DATASET_COLUMNS = ("id", "task", "path", "episodes", "frames", "created_at")


def _preprocess_with_progress(task: str | None, recording: str | None):
    """Run the flow in a worker thread; a bar on stderr counts its finished stage tasks."""
    from concurrent.futures import ThreadPoolExecutor

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterName
    from rich.console import Console
    from rich.progress import Progress

    from flows.preprocess import preprocess, select_recordings
    from tasks.pipeline import STAGES

    registry = Registry.from_settings(get_settings())
    try:
        _, recordings = select_recordings(registry, task, recording)  # bad input fails here
    finally:
        registry.close()
    run_name = f"preprocess-{uuid.uuid4().hex[:12]}"
    runs_of_this_flow = FlowRunFilter(name=FlowRunFilterName(any_=[run_name]))
    with (
        ThreadPoolExecutor(max_workers=1) as pool,
        Progress(console=Console(stderr=True), transient=True) as progress,
        get_client(sync_client=True) as client,
    ):
        job = pool.submit(
            preprocess.with_options(flow_run_name=run_name), task=task, recording_id=recording
        )
        bar = progress.add_task("preprocess", total=len(STAGES) * len(recordings) + 1)
        while not job.done():
            time.sleep(0.5)
            runs = client.read_task_runs(flow_run_filter=runs_of_this_flow)
            progress.update(
                bar, completed=sum(r.state is not None and r.state.is_final() for r in runs)
            )
        return job.result()


@command("preprocess")
def preprocess_command(
    task: str | None = typer.Option(None, "--task", help="every accepted recording of a task"),
    recording: str | None = typer.Option(None, "--recording", help="one recording id"),
) -> None:
    """Build the dataset of a task's recordings (cached stages: a rerun redoes only changes)."""
    from flows.prefect_local import local_prefect

    settings = get_settings()
    with local_prefect(settings):
        summary = _preprocess_with_progress(task, recording)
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
