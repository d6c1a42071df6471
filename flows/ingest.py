"""The ingest flow: every complete upload in the inbox -> a recording or a quarantined rejection,
one task each in a bounded pool (DESIGN.md 1, 7); then, for the service, preprocessing of each
robot task that gained recordings.

Its tasks are its own steps (the rule: tasks/pipeline.py); the logic is `tasks.ingest`.
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger, task, unmapped
from prefect.artifacts import create_table_artifact
from prefect.cache_policies import NO_CACHE

from flows.service.settings import get_service_settings, task_runner
from storage.registry import Registry
from storage.settings import Settings, get_settings
from tasks.artifacts import ingest_rows
from tasks.ingest import (
    STAGING,
    IngestResult,
    IngestSummary,
    Upload,
    discover_uploads,
    ingest_upload,
    is_complete,
    reconcile,
)


@task(cache_policy=NO_CACHE, task_run_name="ingest {upload.task}/{upload.name}")
def ingest_upload_task(upload: Upload, settings: Settings, registry: Registry) -> IngestResult:
    result = ingest_upload(upload, settings, registry)
    logger = get_run_logger()
    line = f"{result.outcome} {upload.task}/{upload.name}: {result.recording_id or ''}"
    if result.outcome == "rejected":
        logger.warning("%s %s", line, result.error)
    else:
        logger.info("%s %s", line, result.error or result.path or "")
    return result


@task(name="publish-ingest", cache_policy=NO_CACHE)
def publish_ingest_task(summary: IngestSummary) -> None:
    create_table_artifact(
        key="ingest-uploads",
        table=ingest_rows(summary),
        description=(
            f"accepted {summary.accepted}, rejected {summary.rejected}, "
            f"duplicates {summary.duplicates}, skipped or not complete {summary.skipped}"
        ),
    )


@task(name="start-preprocessing", cache_policy=NO_CACHE)
def start_preprocessing_task(summary: IngestSummary) -> list[str]:
    """Start the preprocess deployment for each robot task that gained recordings."""
    from prefect.deployments import run_deployment

    from flows.deployments import PREPROCESS

    tasks = sorted({r.task for r in summary.results if r.outcome == "accepted"})
    for name in tasks:
        get_run_logger().info("starting preprocessing of %s", name)
        run_deployment(PREPROCESS, parameters={"task": name}, timeout=0)
    return tasks


_SETTINGS = get_service_settings()


# Uploads fan out over the runner the settings select (HUMANEGO_TASK_RUNNER), in
# HUMANEGO_INGEST_WORKERS threads by default.
@flow(name="ingest", task_runner=task_runner(_SETTINGS, threads=_SETTINGS.ingest_workers))
def ingest(inbox: str | None = None, preprocess_after: bool = False) -> IngestSummary:
    """Validate, store and register every complete upload in `inbox` (default: the settings');
    with `preprocess_after` (the service's deployment), start preprocessing what was accepted."""
    settings = get_settings()
    if inbox:
        # Built anew: a model_copy would keep the copied settings' cached `inbox_dir`.
        settings = Settings(**{**settings.model_dump(), "inbox": Path(inbox)})
    logger = get_run_logger()
    with Registry.from_settings(settings) as registry:
        if recovered := reconcile(settings, registry):
            logger.warning("registered %d upload(s) an interrupted ingest had stored", recovered)
        settings.inbox_dir.mkdir(parents=True, exist_ok=True)  # where users drop their uploads
        uploads = discover_uploads(settings.inbox_dir, settings.path(STAGING))
        ready = [u for u in uploads if is_complete(u, settings.upload_quiet_s)]
        futures = ingest_upload_task.map(
            ready, settings=unmapped(settings), registry=unmapped(registry)
        )
        summary = IngestSummary.of(futures.result(), waiting=len(uploads) - len(ready))
    logger.info(
        "accepted %d, rejected %d, duplicates %d, skipped %d (%d not complete yet)",
        summary.accepted, summary.rejected, summary.duplicates, summary.skipped,
        len(uploads) - len(ready),
    )  # fmt: skip
    if preprocess_after:
        start_preprocessing_task(summary)
    publish_ingest_task(summary)
    return summary
