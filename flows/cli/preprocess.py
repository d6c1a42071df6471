"""`humanego preprocess` and `humanego datasets`."""

from __future__ import annotations

import contextvars
import time
import uuid
from typing import TYPE_CHECKING

import typer

from flows.cli.app import command, field, list_command, open_registry, overrides_option

if TYPE_CHECKING:
    from storage.registry import Registry


def _preprocess_with_progress(task: str | None, recordings: list[str], params):
    """Run the flow in a worker thread; a bar on stderr counts its finished stage tasks."""
    from concurrent.futures import ThreadPoolExecutor

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterName
    from rich.console import Console
    from rich.progress import Progress

    from flows.preprocess import preprocess
    from tasks.pipeline import STAGES, select_recordings

    with open_registry() as registry:
        _, rows = select_recordings(registry, task, recordings)  # bad input fails here
    run_name = f"preprocess-{uuid.uuid4().hex[:12]}"
    runs_of_this_flow = FlowRunFilter(name=FlowRunFilterName(any_=[run_name]))
    with (
        ThreadPoolExecutor(max_workers=1) as pool,
        Progress(console=Console(stderr=True), transient=True) as progress,
        get_client(sync_client=True) as client,
    ):
        # The worker thread runs in a copy of this context: Prefect's settings (the server's
        # URL) are context variables, and a bare thread would start a temporary server.
        job = pool.submit(
            contextvars.copy_context().run,
            preprocess.with_options(flow_run_name=run_name),
            task=task,
            recording_ids=recordings or None,
            params=params,
        )
        bar = progress.add_task("preprocess", total=len(STAGES) * len(rows) + 1)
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
    recordings: list[str] = typer.Option(
        [], "--recording", help="a recording id (repeatable: a dataset of those recordings)"
    ),
    overrides: list[str] = overrides_option(),
) -> None:
    """Build the dataset of a task's recordings (cached stages: a rerun redoes only changes).

    `--set` changes a stage parameter (e.g. retarget.closed_below=0.6): that stage and those
    after it rerun, nothing before.
    """
    from flows.service.local_server import use_server
    from schemas.overrides import apply_overrides
    from tasks.pipeline import PreprocessParams

    params = apply_overrides(PreprocessParams(), overrides)  # a bad key fails here, in one line
    with use_server():
        summary = _preprocess_with_progress(task, recordings, params)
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


def _datasets(registry: Registry) -> list[dict]:
    from storage.datasets import registered_datasets

    return [dataset.as_row() for dataset in registered_datasets(registry)]


def _dataset(registry: Registry, dataset_id: str) -> dict:
    from storage.datasets import registered_dataset

    return registered_dataset(registry, dataset_id).as_row()


list_command(
    "datasets",
    "List built datasets.",
    _datasets,
    [(c, field(c)) for c in ("id", "task", "episodes", "frames", "created_at", "path")],
    _dataset,
)
