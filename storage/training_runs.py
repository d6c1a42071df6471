"""Training runs in the registry (DESIGN.md 4.6): each write is one transaction."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import select

from schemas.errors import NotFoundError
from storage.registry import Registry
from storage.registry.models import TrainingRun, utc_now


def new_run_id() -> str:
    return f"run-{datetime.now(UTC):%Y%m%d-%H%M%S}-{uuid.uuid4().hex[:6]}"


def start_run(
    registry: Registry,
    run_id: str,
    dataset_id: str,
    profile: str,
    config: dict[str, Any],
    code_version: str,
    run_dir: Path,
) -> None:
    with registry.transaction() as session:
        session.add(
            TrainingRun(
                id=run_id,
                dataset_id=dataset_id,
                profile=profile,
                status="running",
                config=config,
                code_version=code_version,
                metrics=[],
                run_dir=str(run_dir),
            )
        )


def record_checkpoint(
    registry: Registry, run_id: str, checkpoint: Path, metrics_row: dict[str, Any]
) -> None:
    """Append one checkpoint's metrics and point the run at that checkpoint."""
    with registry.transaction() as session:
        run = session.get(TrainingRun, run_id, with_for_update=True)
        if run is None:
            raise NotFoundError(f"training run {run_id!r}: not in the registry")
        run.metrics = [*run.metrics, metrics_row]
        run.checkpoint = str(checkpoint)
        run.updated_at = utc_now()


def finish_run(registry: Registry, run_id: str, error: str | None = None) -> None:
    with registry.transaction() as session:
        run = session.get(TrainingRun, run_id, with_for_update=True)
        if run is None:
            raise NotFoundError(f"training run {run_id!r}: not in the registry")
        run.status = "failed" if error else "completed"
        run.error = error
        run.updated_at = utc_now()


def training_runs(registry: Registry, dataset_id: str | None = None) -> list[TrainingRun]:
    """Runs oldest first, optionally of one dataset."""
    query = select(TrainingRun).order_by(TrainingRun.created_at, TrainingRun.id)
    if dataset_id is not None:
        query = query.where(TrainingRun.dataset_id == dataset_id)
    with registry.transaction() as session:
        return list(session.scalars(query))


def training_run(registry: Registry, run_id: str) -> TrainingRun:
    """One run by id (what `humanego evaluate --run ID` resolves)."""
    with registry.transaction() as session:
        run = session.get(TrainingRun, run_id)
    if run is None:
        raise NotFoundError(f"training run {run_id!r}: not in the registry (see `humanego runs`)")
    return run
