"""Open the registry database, migrate it to head, and run each write as one transaction.

SQLite (the default, `<data_dir>/registry.db`) runs in WAL mode with a busy timeout, and every
transaction starts with `BEGIN IMMEDIATE`: concurrent writers queue up instead of failing
half-way with "database is locked". PostgreSQL takes an advisory lock while migrating so that
two processes opening a fresh database do not both create the tables.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from sqlalchemy import Connection, Engine, create_engine, event, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from schemas.errors import StorageError
from storage.location import disk_faults
from storage.registry.models import RecordingRow
from storage.settings import Settings

if TYPE_CHECKING:
    from alembic.config import Config

MIGRATIONS_DIR = Path(__file__).resolve().parents[1] / "migrations"
SQLITE_BUSY_TIMEOUT_S = 60.0
_MIGRATION_LOCK_KEY = 0x48756D45  # any constant shared by every process of this service
# The newest migration (tests check it is alembic's head). A database already there opens with
# one query and without importing alembic, which costs more than the rest of a list command.
HEAD_REVISION = "0007_studies"


def normalise_url(url: str) -> str:
    """`postgresql://` means psycopg 3 here (the only PostgreSQL driver installed)."""
    parsed = make_url(url)
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed.render_as_string(hide_password=False)


def alembic_config(url: str | None = None) -> Config:
    """An alembic Config pointing at `storage/migrations`, no alembic.ini needed."""
    from alembic.config import Config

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


def _connect_failure(url: str, error: OperationalError) -> StorageError:
    """The driver's reason in one line: libpq's "connection to server at ... failed: Connection
    refused" and its hint line become "connection refused; is the server running ...?"."""
    lines = [line.strip() for line in str(error.orig).splitlines() if line.strip()]
    reason = lines[0].rpartition("failed: ")[2].removeprefix("FATAL:").strip() if lines else ""
    sqlite = make_url(url).get_backend_name() == "sqlite"
    message = f"registry {url}: cannot {'open' if sqlite else 'connect'} ({_lower(reason)})"
    hints = [_lower(hint) for hint in lines[1:]]
    database = make_url(url).database
    if sqlite and database and database != ":memory:":
        folder = Path(database).parent
        if folder.is_dir() and os.statvfs(folder).f_flag & os.ST_RDONLY:
            hints.append(f"{folder}: read-only file system")  # SQLite says only "unable to open"
    return StorageError("; ".join([message, *hints]))


def _lower(sentence: str) -> str:
    return sentence[:1].lower() + sentence[1:]


class Registry:
    """The run registry; `Registry(url)` migrates the database to the newest revision.

    Use it as `with Registry.from_settings(settings) as registry:`, which disposes of its
    connections at the end of the block. A database that cannot be reached is one
    StorageError line naming the URL, its password hidden.
    """

    def __init__(self, url: str) -> None:
        self.url = normalise_url(url)
        self.shown_url = make_url(self.url).render_as_string(hide_password=True)
        if make_url(self.url).get_backend_name() == "sqlite":
            database = make_url(self.url).database
            if database and database != ":memory:":
                with disk_faults(f"registry {self.shown_url}"):
                    Path(database).parent.mkdir(parents=True, exist_ok=True)
            self.engine = _sqlite_engine(self.url)
        else:
            self.engine = create_engine(self.url, pool_pre_ping=True)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        try:
            self.upgrade()
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_settings(cls, settings: Settings) -> Registry:
        return cls(settings.registry_url)

    def __enter__(self) -> Registry:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def __reduce__(self) -> tuple[type[Registry], tuple[str]]:
        """Pickled as its URL: a Dask or Ray worker process opens its own engine."""
        return (Registry, (self.url,))

    def _connect(self) -> Connection:
        """A connection, or the one line that says why the database cannot be reached."""
        try:
            return self.engine.connect()
        except OperationalError as error:
            raise _connect_failure(self.shown_url, error) from error

    def upgrade(self, revision: str = "head") -> None:
        if revision == "head" and self._at_head():
            return
        from alembic import command

        config = alembic_config()
        with self._connect() as connection, connection.begin():
            if connection.dialect.name == "postgresql":
                connection.execute(
                    text("SELECT pg_advisory_xact_lock(:key)"), {"key": _MIGRATION_LOCK_KEY}
                )
            config.attributes["connection"] = connection
            command.upgrade(config, revision)

    def _at_head(self) -> bool:
        with self._connect() as connection:
            if not connection.dialect.has_table(connection, "alembic_version"):
                return False
            version = connection.execute(text("SELECT version_num FROM alembic_version"))
            return version.scalar() == HEAD_REVISION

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
        """Dispose of the engine's connections (what the end of a `with` block does)."""
        self.engine.dispose()

    # --- recordings -------------------------------------------------------------------------

    def recording(self, recording_id: str) -> RecordingRow | None:
        with self.transaction() as session:
            return session.get(RecordingRow, recording_id)

    def recordings(self, task: str | None = None, status: str | None = None) -> list[RecordingRow]:
        """Recordings oldest first, optionally of one task and/or status."""
        query = select(RecordingRow).order_by(RecordingRow.created_at, RecordingRow.id)
        if task is not None:
            query = query.where(RecordingRow.task == task)
        if status is not None:
            query = query.where(RecordingRow.status == status)
        with self.transaction() as session:
            return list(session.scalars(query))

    def recording_ids(self) -> set[str]:
        with self.transaction() as session:
            return set(session.scalars(select(RecordingRow.id)))

    def save_recording(self, recording: RecordingRow) -> bool:
        """Insert or update one recording row; False (and no write) where that would turn an
        accepted recording into a rejection (the same content failed under another name)."""
        try:
            return self._save_recording(recording)
        except IntegrityError:
            # Another process inserted this id between our read and our insert (PostgreSQL;
            # SQLite serialises writers): the second try sees its row.
            return self._save_recording(recording)

    def _save_recording(self, recording: RecordingRow) -> bool:
        with self.transaction() as session:
            existing = session.get(RecordingRow, recording.id, with_for_update=True)
            if existing is not None and existing.status == "accepted" != recording.status:
                return False
            session.merge(recording)
        return True
