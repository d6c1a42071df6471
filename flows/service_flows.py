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
    """The per-recording fan-out runner the settings select (DESIGN.md 5, scale-out).

    Without an address, Dask and Ray start a local cluster of `fanout_workers` single-threaded
    workers and no dashboard (no port to collide with another flow run's).
    """
    address, workers = settings.task_runner_address, settings.fanout_workers
    if settings.task_runner == "threads":
        return ThreadPoolTaskRunner(max_workers=workers)
    try:
        if settings.task_runner == "dask":
            from prefect_dask import DaskTaskRunner

            if address:
                return DaskTaskRunner(address=address)
            local = {"n_workers": workers, "threads_per_worker": 1, "dashboard_address": None}
            return DaskTaskRunner(cluster_kwargs=local)
        from prefect_ray import RayTaskRunner

        if address:
            return RayTaskRunner(address=address)
        return RayTaskRunner(init_kwargs={"num_cpus": workers, "include_dashboard": False})
    except ImportError:
        name = settings.task_runner
        install = {"dask": "prefect-dask", "ray": "'.[ray]'"}[name]
        raise HumanEgoError(
            f"HUMANEGO_TASK_RUNNER={name}: needs prefect-{name} "
            f"(pip install -c requirements.lock {install})"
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
