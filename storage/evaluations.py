"""Evaluations in the registry (DESIGN.md 4.6): one row per evaluation, written in one
transaction, so a reader never sees half of one."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime

from sqlalchemy import select

from schemas.errors import NotFoundError
from storage.registry import Registry
from storage.registry.models import Evaluation


def new_evaluation_id() -> str:
    return f"eval-{datetime.now(UTC):%Y%m%d-%H%M%S}-{uuid.uuid4().hex[:6]}"


def save_evaluation(registry: Registry, evaluation: Evaluation) -> None:
    with registry.transaction() as session:
        session.add(evaluation)


def evaluations(registry: Registry, run_id: str | None = None) -> list[Evaluation]:
    """Evaluations oldest first, optionally of one run."""
    query = select(Evaluation).order_by(Evaluation.created_at, Evaluation.id)
    if run_id is not None:
        query = query.where(Evaluation.run_id == run_id)
    with registry.transaction() as session:
        return list(session.scalars(query))


def evaluation(registry: Registry, evaluation_id: str) -> Evaluation:
    with registry.transaction() as session:
        row = session.get(Evaluation, evaluation_id)
    if row is None:
        raise NotFoundError(
            f"evaluation {evaluation_id!r}: not in the registry (see `humanego evals`)"
        )
    return row
