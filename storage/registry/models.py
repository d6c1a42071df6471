"""Registry tables as typed SQLAlchemy 2 models; each table arrives in its own migration.

Later areas append their models to this file and add the matching migration in
`storage/migrations/versions/` (0002_datasets, 0003_training_runs, 0004_evaluations).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Literal

from sqlalchemy import JSON, CheckConstraint, DateTime, Dialect, String, Text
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


class Recording(Base):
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


class Dataset(Base):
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
