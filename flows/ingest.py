"""The ingest flow: every complete upload in the inbox, one task each, in a bounded pool.

The task wrapper lives here rather than in `tasks/ingest.py` so that the ingest logic imports
without Prefect (a worker process or a test starts in a second instead of several).
"""

from __future__ import annotations

from contextlib import closing
from pathlib import Path

from prefect import flow, get_run_logger, task, unmapped
from prefect.cache_policies import NO_CACHE
from prefect.task_runners import ThreadPoolTaskRunner

from storage.registry import Registry
from storage.settings import Settings, get_settings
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


@flow(name="ingest", task_runner=ThreadPoolTaskRunner(max_workers=get_settings().ingest_workers))
def ingest(inbox: str | None = None) -> IngestSummary:
    """Validate, store and register every complete upload in `inbox` (default: the settings')."""
    settings = get_settings()
    if inbox:
        settings = settings.model_copy(update={"inbox": Path(inbox)})
    logger = get_run_logger()
    with closing(Registry.from_settings(settings)) as registry:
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
        summary.accepted,
        summary.rejected,
        summary.duplicates,
        summary.skipped,
        len(uploads) - len(ready),
    )
    return summary
