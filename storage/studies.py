"""Studies in the registry (DESIGN.md 4.6): a study row and its points, each point naming the
training run and evaluation it consists of; every write is one transaction.

A point is done when its run and its evaluation rows exist. Points are keyed by what they train
and evaluate, not by the study, so a killed study resumes where it stopped and two studies that
share a point (the same data, config and trials) run it once.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select

from schemas.errors import NotFoundError
from storage.registry import Registry
from storage.registry.models import Evaluation, Study, StudyPoint, TrainingRun, utc_now


def content_key(content: dict[str, Any]) -> str:
    """The sha256 of `content` as canonical JSON (sorted keys)."""
    return hashlib.sha256(json.dumps(content, sort_keys=True, default=str).encode()).hexdigest()


def study_id(kind: str, task: str, params: dict[str, Any]) -> str:
    """A study's id: the same kind, task and parameters give the same study (and resume it)."""
    return f"{kind}-{task}-{content_key({'kind': kind, 'task': task, **params})[:12]}"


def open_study(
    registry: Registry, study_id: str, kind: str, task: str, params: dict, out_dir: str
) -> None:
    """Register the study, or mark an existing one (a rerun, a resume) running again."""
    with registry.transaction() as session:
        row = session.get(Study, study_id, with_for_update=True)
        if row is None:
            session.add(
                Study(id=study_id, kind=kind, task=task, params=params, status="running",
                      out_dir=out_dir)
            )  # fmt: skip
        else:
            row.status, row.updated_at = "running", utc_now()


def finish_study(registry: Registry, study_id: str, error: str | None = None) -> None:
    with registry.transaction() as session:
        row = session.get(Study, study_id, with_for_update=True)
        if row is None:
            raise NotFoundError(f"study {study_id!r}: not in the registry")
        row.status, row.updated_at = ("failed" if error else "completed"), utc_now()


def save_point(registry: Registry, point: StudyPoint) -> None:
    """Insert or update one point of a study."""
    with registry.transaction() as session:
        session.merge(point)


@dataclass(frozen=True)
class Reusable:
    """What an earlier point with the same key left: a completed run, and maybe its evaluation."""

    run_id: str
    evaluation_id: str | None


def reusable(registry: Registry, key: str) -> Reusable | None:
    """The most finished earlier point with this key (of any study): one whose evaluation row
    exists, else one whose run completed; None when the point must be trained."""
    query = (
        select(StudyPoint, TrainingRun.status, Evaluation.id)
        .join(TrainingRun, TrainingRun.id == StudyPoint.run_id, isouter=True)
        .join(Evaluation, Evaluation.id == StudyPoint.evaluation_id, isouter=True)
        .where(StudyPoint.key == key)
    )
    with registry.transaction() as session:
        found = list(session.execute(query))
    evaluated = [p for p, _, evaluation in found if evaluation is not None]
    if evaluated:
        return Reusable(evaluated[0].run_id, evaluated[0].evaluation_id)
    # Killed between training and evaluation: the run is reused, only the evaluation reruns.
    trained = [p for p, status, _ in found if status == "completed"]
    return Reusable(trained[0].run_id, None) if trained else None


def study(registry: Registry, study_id: str) -> Study:
    with registry.transaction() as session:
        row = session.get(Study, study_id)
    if row is None:
        raise NotFoundError(f"study {study_id!r}: not in the registry")
    return row


def study_points(registry: Registry, study_id: str) -> list[tuple[StudyPoint, Evaluation]]:
    """The study's evaluated points with their evaluations, in the order they were added."""
    query = (
        select(StudyPoint, Evaluation)
        .join(Evaluation, Evaluation.id == StudyPoint.evaluation_id)
        .where(StudyPoint.study_id == study_id)
        .order_by(StudyPoint.created_at, StudyPoint.name)
    )
    with registry.transaction() as session:
        return [(p, e) for p, e in session.execute(query)]
