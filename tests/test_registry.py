"""Run registry: migrations to head, one transaction per write, SQLite and PostgreSQL."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from sqlalchemy import create_engine, inspect, select, text
from sqlalchemy.exc import IntegrityError

from schemas.errors import StorageError
from storage.registry import RecordingRow, Registry
from storage.registry.db import HEAD_REVISION, MIGRATIONS_DIR, alembic_config
from storage.settings import Settings


def _recording(recording_id: str = "a" * 64, **fields: object) -> RecordingRow:
    values: dict[str, object] = {
        "task": "serve_bread",
        "status": "accepted",
        "kind": "aria",
        "device": "1WM093701M1276",
        "frames": 8,
        "duration_s": 0.35,
        "error": None,
        "original_name": "recording",
        "raw_path": f"/data/raw/{recording_id}/recording.vrs",
    }
    return RecordingRow(id=recording_id, **(values | fields))


def _head() -> str:
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def test_registry_opens_at_the_newest_migration(registry: Registry) -> None:
    assert registry.revision() == _head() == HEAD_REVISION  # a new migration moves the constant
    assert "recordings" in inspect(registry.engine).get_table_names()


def test_migration_chain_starts_at_0001_recordings() -> None:
    from alembic.script import ScriptDirectory

    scripts = ScriptDirectory.from_config(alembic_config())
    assert scripts.get_revision("0001_recordings").down_revision is None
    assert (MIGRATIONS_DIR / "versions" / "0001_recordings.py").exists()


def test_reopening_a_migrated_database_keeps_its_rows(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'r.db'}"
    with Registry(url) as registry:
        registry.save_recording(_recording())
    with Registry(url) as again:
        assert again.revision() == _head()
        assert again.recording_ids() == {"a" * 64}


def test_evaluations_from_before_migration_0006_read_back_without_settings(
    tmp_path: Path,
) -> None:
    from alembic import command

    from storage.evaluations import evaluations

    url = f"sqlite:///{tmp_path / 'r.db'}"
    command.upgrade(alembic_config(url), "0005_best_runs")
    engine = create_engine(url)
    with engine.begin() as connection:
        connection.execute(
            text(
                "INSERT INTO evaluations VALUES ('eval-old', 'oracle', 'oracle', 'serve_bread', "
                "'nominal', '[0]', '[]', 1, 1, 1.0, 0.2, 1.0, '{}', '/x', '2026-12-01 00:00:00')"
            )
        )
    engine.dispose()
    with Registry(url) as registry:
        (row,) = evaluations(registry)
    assert (row.id, row.successes, row.settings) == ("eval-old", 1, None)


def test_saved_recording_reads_back_with_utc_time(registry: Registry) -> None:
    registry.save_recording(_recording())
    row = registry.recording("a" * 64)
    assert row is not None
    assert (row.task, row.status, row.frames, row.duration_s) == (
        "serve_bread",
        "accepted",
        8,
        0.35,
    )
    assert (
        row.created_at.utcoffset() is not None and row.created_at.utcoffset().total_seconds() == 0
    )


def test_saving_a_known_id_updates_its_row(registry: Registry) -> None:
    registry.save_recording(_recording(status="rejected", error="x.csv: tx_world_device: finite"))
    registry.save_recording(_recording(status="rejected", error="x.csv: ty_world_device: finite"))
    rows = registry.recordings()
    assert [(r.status, r.error) for r in rows] == [("rejected", "x.csv: ty_world_device: finite")]


def test_recordings_filter_by_task_and_status(registry: Registry) -> None:
    registry.save_recording(_recording("a" * 64))
    registry.save_recording(_recording("b" * 64, status="rejected", error="bad"))
    registry.save_recording(_recording("c" * 64, task="other"))
    assert {r.id[0] for r in registry.recordings(task="serve_bread")} == {"a", "b"}
    assert [r.id[0] for r in registry.recordings(status="rejected")] == ["b"]


def test_status_outside_accepted_rejected_is_refused(registry: Registry) -> None:
    with pytest.raises(IntegrityError, match=r"(?i)check"):
        registry.save_recording(_recording(status="maybe"))
    assert registry.recording_ids() == set()


def test_failed_transaction_writes_nothing(registry: Registry) -> None:
    with pytest.raises(RuntimeError), registry.transaction() as session:
        session.add(_recording("a" * 64))
        session.flush()
        session.add(_recording("b" * 64))
        session.flush()
        raise RuntimeError("killed half-way")
    assert registry.recording_ids() == set()


def test_reader_never_sees_an_uncommitted_write(registry: Registry) -> None:
    outside = create_engine(registry.url)  # another connection, without our BEGIN IMMEDIATE

    def visible() -> int:
        with outside.connect() as connection:
            return connection.execute(text("SELECT count(*) FROM recordings")).scalar_one()

    with registry.transaction() as session:
        session.add(_recording())
        session.flush()
        assert visible() == 0
    assert visible() == 1
    outside.dispose()


def test_sqlite_registry_runs_in_wal_mode(sqlite_registry: Registry) -> None:
    with sqlite_registry.engine.connect() as connection:
        assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert connection.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 1000


def test_default_registry_is_sqlite_in_the_data_dir(data_settings: Settings) -> None:
    with Registry.from_settings(data_settings) as registry:
        assert registry.engine.dialect.name == "sqlite"
    assert (data_settings.local_root / "registry.db").exists()


def test_registry_disposes_of_its_connections_at_the_end_of_a_with_block(tmp_path: Path) -> None:
    with Registry(f"sqlite:///{tmp_path / 'r.db'}") as registry:
        registry.save_recording(_recording())
        assert registry.engine.pool.checkedin() == 1
    assert registry.engine.pool.checkedin() == 0


def _closed_port() -> int:
    """A local TCP port nobody listens on (bound, read and let go)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_unreachable_database_is_one_line_naming_the_url_without_its_password() -> None:
    port = _closed_port()
    with pytest.raises(StorageError) as raised:
        Registry(f"postgresql://humanego:s3cret-pw@127.0.0.1:{port}/humanego")
    assert str(raised.value) == (
        f"registry postgresql+psycopg://humanego:***@127.0.0.1:{port}/humanego: cannot connect "
        "(connection refused); is the server running on that host and accepting TCP/IP "
        "connections?"
    )
    assert "s3cret" not in str(raised.value)


@pytest.mark.postgres
def test_missing_postgresql_database_is_one_line_naming_it(postgres_url: str) -> None:
    url = postgres_url.rsplit("/", 1)[0] + "/no_such_db"
    with pytest.raises(StorageError) as raised:
        Registry(url)
    assert str(raised.value) == (
        f'registry {url}: cannot connect (database "no_such_db" does not exist)'
    )


def test_database_url_setting_selects_postgresql(
    postgres_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HUMANEGO_DATABASE_URL", postgres_url.replace("+psycopg", ""))
    with Registry.from_settings(Settings()) as registry:
        assert registry.engine.dialect.name == "postgresql"
        assert registry.engine.dialect.driver == "psycopg"
        with registry.transaction() as session:
            assert list(session.scalars(select(RecordingRow))) == []


_OPENER = """
import sys, time
from pathlib import Path
from storage.registry import Registry
Path(sys.argv[2]).touch()
while not Path(sys.argv[3]).exists():
    time.sleep(0.002)
with Registry(sys.argv[1]) as registry:
    print(registry.revision())
"""


@pytest.mark.parametrize(
    "backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def test_processes_opening_a_fresh_database_at_once_all_migrate_it(
    backend: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    import subprocess
    import sys
    import time

    url = (
        f"sqlite:///{tmp_path / 'fresh.db'}"
        if backend == "sqlite"
        else request.getfixturevalue("postgres_url")
    )
    repo = Path(__file__).resolve().parents[1]
    go = tmp_path / "go"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _OPENER, url, str(tmp_path / f"ready{i}"), str(go)],
            cwd=repo,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(3)
    ]
    deadline = time.monotonic() + 60
    while not all((tmp_path / f"ready{i}").exists() for i in range(3)):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
        time.sleep(0.01)
    go.touch()
    outputs = [p.communicate(timeout=60) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [err[-1500:] for _, err in outputs]
    assert {out.strip() for out, _ in outputs} == {_head()}
