"""The best policy per task (registry table `best_runs`, append-only): what the nightly
retrain-and-evaluate compares a new run against."""

from __future__ import annotations

from sqlalchemy import select

from storage.registry import Registry
from storage.registry.models import BestRun


def mark_if_best(
    registry: Registry, task: str, run_id: str, success_rate: float, evaluation_ids: list[str]
) -> bool:
    """Append `run_id` as the task's best when it beats the current best (ties keep the old
    one); one transaction, so two concurrent retrains cannot both read the old best."""
    with registry.transaction() as session:
        query = select(BestRun).where(BestRun.task == task).order_by(BestRun.id.desc()).limit(1)
        current = session.scalars(query.with_for_update()).first()
        if current is not None and current.success_rate >= success_rate:
            return False
        session.add(
            BestRun(
                task=task, run_id=run_id, success_rate=success_rate, evaluation_ids=evaluation_ids
            )
        )
    return True


def best_runs(registry: Registry) -> dict[str, BestRun]:
    """Task -> its current best."""
    with registry.transaction() as session:
        rows = list(session.scalars(select(BestRun).order_by(BestRun.id)))
    return {row.task: row for row in rows}
