"""Registry tables as typed SQLAlchemy 2 models; each table arrives in its own migration.

Later areas append their models to this file and add the matching migration in
`storage/migrations/versions/` (0002_datasets, 0003_training_runs, 0004_evaluations).
A row class whose table has a domain type of the same name is called `...Row`
(`RecordingRow` beside `schemas.recording.Recording`, `DatasetRow` beside
`storage.datasets.Dataset`), so that one name never means two things.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Literal

from sqlalchemy import JSON, CheckConstraint, DateTime, Dialect, ForeignKey, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

RecordingStatus = Literal["accepted", "rejected"]


def utc_now() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend (SQLite stores none and returns naive)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        return None if value is None else value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    pass


class RecordingRow(Base):
    """One upload, keyed by its content sha256; a rejected one says why in `error`."""

    __tablename__ = "recordings"
    __table_args__ = (
        CheckConstraint("status IN ('accepted', 'rejected')", name="ck_recordings_status"),
    )

    id: Mapped[str] = mapped_column(String(64), primary_key=True)  # content sha256
    task: Mapped[str] = mapped_column(String(128), index=True)
    status: Mapped[str] = mapped_column(String(16), index=True)  # RecordingStatus
    kind: Mapped[str | None] = mapped_column(String(16))  # aria | frames; None if unrecognised
    device: Mapped[str | None] = mapped_column(String(128))
    frames: Mapped[int | None]
    duration_s: Mapped[float | None]
    error: Mapped[str | None] = mapped_column(Text)
    original_name: Mapped[str] = mapped_column(String(512))
    # raw/<id>/<entry> for an accepted recording, quarantine/<time>-<name>/ for a rejected one
    raw_path: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)

    def as_row(self) -> dict[str, object]:
        """The `humanego recordings` columns plus provenance, JSON-ready."""
        return {
            "id": self.id,
            "task": self.task,
            "status": self.status,
            "kind": self.kind,
            "device": self.device,
            "frames": self.frames,
            "duration_s": self.duration_s,
            "error": self.error,
            "original_name": self.original_name,
            "raw_path": self.raw_path,
            "created_at": None if self.created_at is None else self.created_at.isoformat(),
        }


class DatasetRow(Base):
    """One built Parquet dataset (DESIGN.md 4.5), content-addressed by its stage keys."""

    __tablename__ = "datasets"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    task: Mapped[str] = mapped_column(String(128), index=True)
    path: Mapped[str] = mapped_column(Text)
    episodes: Mapped[int]
    frames: Mapped[int]
    recording_ids: Mapped[list[str]] = mapped_column(JSON)
    stage_keys: Mapped[dict[str, str]] = mapped_column(JSON)  # "<recording>/<stage>" -> key
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)

    def as_row(self) -> dict[str, object]:
        """The `humanego datasets` columns plus the recordings it was built from, JSON-ready."""
        return {
            "id": self.id,
            "task": self.task,
            "path": self.path,
            "episodes": self.episodes,
            "frames": self.frames,
            "recording_ids": list(self.recording_ids),
            "created_at": self.created_at.isoformat(),
        }


class TrainingRun(Base):
    """One policy training run: its config, dataset, code version, metrics and checkpoint."""

    __tablename__ = "training_runs"
    __table_args__ = (
        CheckConstraint(
            "status IN ('running', 'completed', 'failed')", name="ck_training_runs_status"
        ),
    )

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    dataset_id: Mapped[str] = mapped_column(String(128), index=True)
    profile: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), index=True)
    config: Mapped[dict] = mapped_column(JSON)  # the full resolved PolicyConfig
    code_version: Mapped[str] = mapped_column(String(128))
    metrics: Mapped[list[dict]] = mapped_column(JSON)  # one row per checkpoint (epoch)
    run_dir: Mapped[str] = mapped_column(Text)
    checkpoint: Mapped[str | None] = mapped_column(Text)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)

    def as_row(self) -> dict[str, object]:
        """The `humanego runs` columns (metrics: the latest checkpoint's) plus provenance."""
        return {
            "id": self.id,
            "dataset_id": self.dataset_id,
            "status": self.status,
            "metrics": self.metrics[-1] if self.metrics else None,
            "checkpoint": self.checkpoint,
            "profile": self.profile,
            "code_version": self.code_version,
            "metrics_per_epoch": list(self.metrics),
            "config": self.config,
            "error": self.error,
            "created_at": self.created_at.isoformat(),
            "updated_at": self.updated_at.isoformat(),
        }


class Evaluation(Base):
    """One evaluation of a policy on the simulated robot: N seeded trials of one task and
    condition, each trial's outcome and failure mode, and the aggregate (DESIGN.md 4.6)."""

    __tablename__ = "evaluations"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    run_id: Mapped[str] = mapped_column(String(64), index=True)  # a training run, or "oracle"
    policy: Mapped[str] = mapped_column(String(32))  # "trained" | "oracle"
    task: Mapped[str] = mapped_column(String(128), index=True)
    condition: Mapped[str] = mapped_column(String(64))
    seeds: Mapped[list[int]] = mapped_column(JSON)
    # One object per trial: seed, success, failure_mode, duration_s, mp4, mcap.
    trials_detail: Mapped[list[dict]] = mapped_column(JSON)
    trials: Mapped[int]
    successes: Mapped[int]
    success_rate: Mapped[float]
    ci_low: Mapped[float]  # 95% Wilson interval
    ci_high: Mapped[float]
    failures: Mapped[dict[str, int]] = mapped_column(JSON)  # failure mode -> count
    # What the trials ran with: plan_every, the controller and the environment parameters
    # (sim_eval.evaluate.EvalParams); None for rows written before migration 0006.
    settings: Mapped[dict | None] = mapped_column(JSON)
    out_dir: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)

    def as_row(self) -> dict[str, object]:
        """The `humanego evals` columns plus the interval, breakdown and per-trial results."""
        return {
            "id": self.id,
            "run_id": self.run_id,
            "task": self.task,
            "condition": self.condition,
            "trials": self.trials,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "ci_low": self.ci_low,
            "ci_high": self.ci_high,
            "failures": dict(self.failures),
            "policy": self.policy,
            "seeds": list(self.seeds),
            "trials_detail": list(self.trials_detail),
            "settings": self.settings,
            "out_dir": self.out_dir,
            "created_at": self.created_at.isoformat(),
        }


class BestRun(Base):
    """Append-only history of the best policy per task: a row each time a retrain beats the
    previous best (the current best is a task's newest row)."""

    __tablename__ = "best_runs"

    id: Mapped[int] = mapped_column(primary_key=True, autoincrement=True)
    task: Mapped[str] = mapped_column(String(128), index=True)
    run_id: Mapped[str] = mapped_column(String(64))
    success_rate: Mapped[float]  # mean over the evaluated conditions
    evaluation_ids: Mapped[list[str]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)


class Study(Base):
    """One study (data efficiency, ablation, conditions): its parameters and where its plot and
    CSV are. The id is a hash of kind and parameters, so rerunning a study resumes it."""

    __tablename__ = "studies"
    __table_args__ = (
        CheckConstraint("status IN ('running', 'completed', 'failed')", name="ck_studies_status"),
    )

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    kind: Mapped[str] = mapped_column(String(32))  # data-efficiency | ablation | conditions
    task: Mapped[str] = mapped_column(String(128))
    params: Mapped[dict] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(16))
    out_dir: Mapped[str] = mapped_column(Text)  # plot (PNG, SVG) and CSV
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)


class StudyPoint(Base):
    """One point of a study: a training run (or the run under study) and its evaluation.

    `name` is its place in the study's plot; `key` hashes everything it trains and evaluates on
    (dataset, resolved policy config, evaluation settings), so points with the same key, in this
    study or another, are one experiment: a resumed or overlapping study reuses its run and
    evaluation instead of redoing them.
    """

    __tablename__ = "study_points"

    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id"), primary_key=True)
    name: Mapped[str] = mapped_column(String(256), primary_key=True)  # group / label / seed
    key: Mapped[str] = mapped_column(String(64), index=True)
    group: Mapped[str] = mapped_column(String(64))  # the plot's panel: minutes, auxiliary, ...
    label: Mapped[str] = mapped_column(String(128))  # "4 min", "ICT only", "lighting"
    x: Mapped[float | None]  # minutes of demonstration (data efficiency)
    seed: Mapped[int | None]  # training seed
    dataset_id: Mapped[str | None] = mapped_column(String(128))
    run_id: Mapped[str] = mapped_column(String(64))
    evaluation_id: Mapped[str | None] = mapped_column(String(64))  # None: not evaluated yet
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
