"""Open the registry database, migrate it to head, and run each write as one transaction.

SQLite (the default, `<data_dir>/registry.db`) runs in WAL mode with a busy timeout, and every
transaction starts with `BEGIN IMMEDIATE`: concurrent writers queue up instead of failing
half-way with "database is locked". PostgreSQL takes an advisory lock while migrating so that
two processes opening a fresh database do not both create the tables.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, create_engine, event, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from storage.registry.models import Recording
from storage.settings import Settings

MIGRATIONS_DIR = Path(__file__).resolve().parents[1] / "migrations"
SQLITE_BUSY_TIMEOUT_S = 60.0
_MIGRATION_LOCK_KEY = 0x48756D45  # any constant shared by every process of this service


def normalise_url(url: str) -> str:
    """`postgresql://` means psycopg 3 here (the only PostgreSQL driver installed)."""
    parsed = make_url(url)
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed.render_as_string(hide_password=False)


def alembic_config(url: str | None = None) -> Config:
    """An alembic Config pointing at `storage/migrations`, no alembic.ini needed."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    if url is not None:
        config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def _sqlite_engine(url: str) -> Engine:
    engine = create_engine(url, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_S})

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.isolation_level = None  # SQLAlchemy emits BEGIN, not sqlite3
        cursor = dbapi_connection.cursor()
        cursor.execute(f"PRAGMA busy_timeout = {int(SQLITE_BUSY_TIMEOUT_S * 1000)}")
        cursor.execute("PRAGMA journal_mode = WAL")
        cursor.execute("PRAGMA foreign_keys = ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        connection.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


class Registry:
    """The run registry; `Registry(url)` migrates the database to the newest revision."""

    def __init__(self, url: str) -> None:
        self.url = normalise_url(url)
        if make_url(self.url).get_backend_name() == "sqlite":
            database = make_url(self.url).database
            if database and database != ":memory:":
                Path(database).parent.mkdir(parents=True, exist_ok=True)
            self.engine = _sqlite_engine(self.url)
        else:
            self.engine = create_engine(self.url, pool_pre_ping=True)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self.upgrade()

    @classmethod
    def from_settings(cls, settings: Settings) -> Registry:
        return cls(settings.registry_url)

    def __reduce__(self) -> tuple[type[Registry], tuple[str]]:
        """Pickled as its URL: a Dask or Ray worker process opens its own engine."""
        return (Registry, (self.url,))

    def upgrade(self, revision: str = "head") -> None:
        config = alembic_config()
        with self.engine.begin() as connection:
            if connection.dialect.name == "postgresql":
                connection.execute(
                    text("SELECT pg_advisory_xact_lock(:key)"), {"key": _MIGRATION_LOCK_KEY}
                )
            config.attributes["connection"] = connection
            command.upgrade(config, revision)

    def revision(self) -> str | None:
        """The database's current migration revision id."""
        with self.engine.connect() as connection:
            return connection.execute(text("SELECT version_num FROM alembic_version")).scalar()

    @contextmanager
    def transaction(self) -> Iterator[Session]:
        """A session whose writes commit together at the end of the block, or not at all."""
        with self._sessions.begin() as session:
            yield session

    def close(self) -> None:
        self.engine.dispose()

    # --- recordings -------------------------------------------------------------------------

    def recording(self, recording_id: str) -> Recording | None:
        with self.transaction() as session:
            return session.get(Recording, recording_id)

    def recordings(self, task: str | None = None, status: str | None = None) -> list[Recording]:
        """Recordings oldest first, optionally of one task and/or status."""
        query = select(Recording).order_by(Recording.created_at, Recording.id)
        if task is not None:
            query = query.where(Recording.task == task)
        if status is not None:
            query = query.where(Recording.status == status)
        with self.transaction() as session:
            return list(session.scalars(query))

    def recording_ids(self) -> set[str]:
        with self.transaction() as session:
            return set(session.scalars(select(Recording.id)))

    def save_recording(self, recording: Recording) -> bool:
        """Insert or update one recording row; False (and no write) where that would turn an
        accepted recording into a rejection (the same content failed under another name)."""
        try:
            return self._save_recording(recording)
        except IntegrityError:
            # Another process inserted this id between our read and our insert (PostgreSQL;
            # SQLite serialises writers): the second try sees its row.
            return self._save_recording(recording)

    def _save_recording(self, recording: Recording) -> bool:
        with self.transaction() as session:
            existing = session.get(Recording, recording.id, with_for_update=True)
            if existing is not None and existing.status == "accepted" != recording.status:
                return False
            session.merge(recording)
        return True
