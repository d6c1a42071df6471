"""The ingest flow: every complete upload in the inbox, one task each, in a bounded pool."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger, unmapped
from prefect.task_runners import ThreadPoolTaskRunner

from storage.registry import Registry
from storage.settings import Settings, get_settings
from tasks.ingest import (
    STAGING,
    IngestSummary,
    discover_uploads,
    ingest_upload_task,
    is_complete,
    reconcile,
)


@flow(name="ingest", task_runner=ThreadPoolTaskRunner(max_workers=get_settings().ingest_workers))
def ingest(inbox: str | None = None) -> IngestSummary:
    """Validate, store and register every complete upload in `inbox` (default: the settings')."""
    settings = Settings(inbox=Path(inbox)) if inbox else get_settings()
    logger = get_run_logger()
    registry = Registry.from_settings(settings)
    if recovered := reconcile(settings, registry):
        logger.warning("registered %d upload(s) that an interrupted ingest had stored", recovered)
    uploads = discover_uploads(settings.inbox_dir, settings.path(STAGING))
    ready = [u for u in uploads if is_complete(u, settings.upload_quiet_s)]
    futures = ingest_upload_task.map(
        ready, settings=unmapped(settings), registry=unmapped(registry)
    )
    summary = IngestSummary.of(futures.result(), waiting=len(uploads) - len(ready))
    registry.close()
    logger.info(
        "accepted %d, rejected %d, duplicates %d, skipped %d (%d not complete yet)",
        summary.accepted,
        summary.rejected,
        summary.duplicates,
        summary.skipped,
        len(uploads) - len(ready),
    )
    return summary
