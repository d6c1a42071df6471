"""The service's ingest and preprocess flows: each wraps its area's flow, publishes its
artifacts and hands on to the next step (DESIGN.md 5); typed parameters give the UI its forms.
"""

from __future__ import annotations

from prefect import flow, get_run_logger
from prefect.deployments import run_deployment
from prefect.task_runners import TaskRunner, ThreadPoolTaskRunner

from flows.artifacts import publish_dataset, publish_ingest
from flows.ingest import ingest
from flows.preprocess import PreprocessSummary, preprocess
from flows.service_settings import ServiceSettings, get_service_settings
from schemas.errors import HumanEgoError
from tasks.ingest import IngestSummary

INGEST = "ingest-uploads/ingest"
PREPROCESS = "preprocess-task/preprocess"
NIGHTLY = "retrain-and-evaluate/nightly"


def task_runner(settings: ServiceSettings) -> TaskRunner:
    """The per-recording fan-out runner the settings select (DESIGN.md 5, scale-out)."""
    if settings.task_runner == "threads":
        return ThreadPoolTaskRunner(max_workers=settings.fanout_workers)
    try:
        if settings.task_runner == "dask":
            from prefect_dask import DaskTaskRunner

            return DaskTaskRunner(address=settings.task_runner_address)
        from prefect_ray import RayTaskRunner

        return RayTaskRunner(address=settings.task_runner_address)
    except ImportError:
        raise HumanEgoError(
            f"HUMANEGO_TASK_RUNNER={settings.task_runner}: needs the package "
            f"prefect-{settings.task_runner} (pip install prefect-{settings.task_runner})"
        ) from None


@flow(name="ingest-uploads")
def ingest_uploads(inbox: str | None = None, preprocess_after: bool = True) -> IngestSummary:
    """Ingest every complete upload; then preprocess each task that gained recordings."""
    settings = get_service_settings()
    summary = ingest.with_options(task_runner=task_runner(settings))(inbox=inbox)
    publish_ingest(summary)
    if preprocess_after:
        for task in sorted({r.task for r in summary.results if r.outcome == "accepted"}):
            get_run_logger().info("starting preprocessing of %s", task)
            run_deployment(PREPROCESS, parameters={"task": task}, timeout=0)
    return summary


@flow(name="preprocess-task")
def preprocess_task(
    task: str | None = "serve_bread", recording_id: str | None = None
) -> PreprocessSummary:
    """Build the dataset of a task's accepted recordings (or of one recording, if given)."""
    settings = get_service_settings()
    summary = preprocess.with_options(task_runner=task_runner(settings))(
        task=None if recording_id else task, recording_id=recording_id
    )
    publish_dataset(summary)
    return summary
