"""The data dir as a folder or an fsspec URL: publishing and fetching store folders."""

from __future__ import annotations

import importlib.util
import uuid
from pathlib import Path

import pytest

from schemas.errors import HumanEgoError, NotFoundError, StorageError
from storage.location import COMPLETE, LocalFolder, RemoteFolder
from storage.settings import Settings, load_settings


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for name in ("DATA_DIR", "LOCAL_DIR", "CACHE_DIR", "DATABASE_URL", "INBOX", "CONFIG"):
        monkeypatch.delenv(f"HUMANEGO_{name}", raising=False)
    monkeypatch.chdir(tmp_path)


def _folder(tmp_path: Path, name: str = "work") -> Path:
    folder = tmp_path / name
    (folder / "frames").mkdir(parents=True)
    (folder / "dataset.json").write_text('{"id": "ds-1"}')
    (folder / "frames" / "part-00000.parquet").write_bytes(bytes(range(256)) * 4)
    return folder


def _remote_settings(data_dir: str, tmp_path: Path, **fields: object) -> Settings:
    """Settings of an object-store data dir (which needs an explicit registry URL)."""
    return Settings(data_dir=data_dir, database_url=f"sqlite:///{tmp_path}/r.db", **fields)


def _memory_settings(tmp_path: Path, cache: str = "cache") -> Settings:
    data_dir = f"memory://humanego-{uuid.uuid4().hex}"
    return _remote_settings(data_dir, tmp_path, cache_dir=tmp_path / cache)


def test_plain_path_data_dir_keeps_every_folder_in_it(tmp_path: Path) -> None:
    settings = Settings(data_dir=str(tmp_path / "d"))
    store = settings.store("datasets")
    assert store == LocalFolder(tmp_path / "d" / "datasets") and store.root.is_dir()
    assert settings.path("prefect") == tmp_path / "d" / "prefect"
    assert settings.inbox_dir == tmp_path / "d" / "inbox"
    assert settings.registry_url == f"sqlite:///{tmp_path / 'd' / 'registry.db'}"


def test_file_url_is_the_plain_path(tmp_path: Path) -> None:
    settings = Settings(data_dir=f"file://{tmp_path}/d")
    assert settings.data_dir == f"{tmp_path}/d"
    assert settings.store("raw") == LocalFolder(tmp_path / "d" / "raw")


def test_local_publish_renames_and_the_first_writer_wins(tmp_path: Path) -> None:
    store = Settings(data_dir=str(tmp_path / "d")).store("datasets")
    first = store.new_folder("ds-1")
    assert first.parent == store.root and first.name.startswith(".")  # hidden, same disk
    (first / "who").write_text("first")
    assert store.publish(first, "ds-1") and not first.exists()
    second = store.new_folder("ds-1")
    (second / "who").write_text("second")
    assert not store.publish(second, "ds-1")
    assert second.is_dir()  # left to the caller
    assert (store.fetch("ds-1") / "who").read_text() == "first"
    assert store.folders() == ["ds-1"]  # the hidden folder is not one


def test_url_data_dir_keeps_local_folders_on_this_machine(tmp_path: Path) -> None:
    settings = _remote_settings(
        "memory://lab/humanego", tmp_path, local_dir=tmp_path / "here", cache_dir=tmp_path / "c"
    )
    assert settings.path("quarantine") == tmp_path / "here" / "quarantine"
    assert settings.inbox_dir == tmp_path / "here" / "inbox"
    store = settings.store("raw")
    assert isinstance(store, RemoteFolder) and store.url("abc") == "memory://lab/humanego/raw/abc"
    assert store.cache.parent.parent == tmp_path / "c"


def test_memory_publish_uploads_the_marker_last_and_a_fresh_cache_reads_it_back(
    tmp_path: Path,
) -> None:
    machine_a = _memory_settings(tmp_path, "cache-a")
    store = machine_a.store("datasets")
    folder = _folder(tmp_path)
    expected = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    assert not store.complete("ds-1")
    assert store.publish(folder, "ds-1")
    assert store.complete("ds-1") and store.exists("ds-1", "dataset.json")
    remote = sorted(store.fs.find(store.root))
    assert remote == sorted(
        f"{store.root}/ds-1/{name}"
        for name in ("dataset.json", "frames/part-00000.parquet", COMPLETE)
    )
    # The written folder became this machine's cached copy: nothing to download.
    assert not folder.exists() and (store.cache / "ds-1" / "dataset.json").is_file()

    machine_b = machine_a.model_copy(update={"cache_dir": tmp_path / "cache-b"})
    copy = machine_b.store("datasets").fetch("ds-1")
    assert copy.is_relative_to(tmp_path / "cache-b")
    got = {p.relative_to(copy): p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert got == expected
    part = machine_b.store("datasets").local_path(store.url("ds-1", "frames/part-00000.parquet"))
    assert part == copy / "frames" / "part-00000.parquet"
    assert machine_b.store("datasets").folders() == ["ds-1"]


def test_memory_folder_without_its_marker_is_not_there(tmp_path: Path) -> None:
    store = _memory_settings(tmp_path).store("artefacts")
    store.fs.pipe_file(f"{store.root}/decode/k1/frames.parquet", b"half an upload")
    assert not store.complete("decode", "k1")
    with pytest.raises(NotFoundError, match=r"decode/k1: not in the store \(no \.complete"):
        store.fetch("decode", "k1")
    folder = _folder(tmp_path)
    assert store.publish(folder, "decode", "k1")  # a rerun completes it
    assert store.complete("decode", "k1")
    assert not store.publish(_folder(tmp_path, "again"), "decode", "k1")


def test_local_path_outside_the_store_is_an_error(tmp_path: Path) -> None:
    store = _memory_settings(tmp_path).store("raw")
    with pytest.raises(NotFoundError, match="not inside the store"):
        store.local_path("memory://elsewhere/raw/abc/rec")


@pytest.mark.parametrize(
    ("value", "reason"),
    [
        ("nosuch://bucket/x", "unknown storage protocol 'nosuch'"),
        ("s3://", "no bucket or folder after s3://"),
    ],
)
def test_bad_data_dir_url_is_one_line_naming_the_variable(
    monkeypatch: pytest.MonkeyPatch, value: str, reason: str
) -> None:
    monkeypatch.setenv("HUMANEGO_DATA_DIR", value)
    with pytest.raises(HumanEgoError) as error:
        load_settings(Settings)
    message = str(error.value)
    assert message.startswith("HUMANEGO_DATA_DIR ") and reason in message
    assert "\n" not in message


@pytest.mark.skipif(importlib.util.find_spec("gcsfs") is not None, reason="gcsfs is installed")
def test_url_of_a_protocol_without_its_package_names_the_package(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HUMANEGO_DATA_DIR", "gs://bucket/lab")
    with pytest.raises(HumanEgoError, match=r"^HUMANEGO_DATA_DIR .*gs:// needs a package.*gcsfs"):
        load_settings(Settings)


def test_url_data_dir_with_the_default_sqlite_registry_is_one_line(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HUMANEGO_DATA_DIR", "s3://bucket/lab")
    with pytest.raises(HumanEgoError) as error:
        load_settings(Settings)  # at once, before any work starts
    assert str(error.value) == (
        "HUMANEGO_DATA_DIR=s3://bucket/lab: an object-store data dir needs HUMANEGO_DATABASE_URL "
        "(a PostgreSQL registry every machine reaches); the default SQLite registry is a local file"
    )
    explicit = Settings(data_dir="s3://bucket/lab", database_url="postgresql+psycopg://u@db/h")
    assert explicit.registry_url == "postgresql+psycopg://u@db/h"


def test_first_write_to_a_read_only_data_dir_is_one_line_naming_it(
    tmp_path: Path, read_only_under
) -> None:
    settings = Settings(data_dir=str(tmp_path / "d"))
    read_only_under(tmp_path)
    for first_write in (lambda: settings.store("raw"), lambda: settings.path("ingesting")):
        with pytest.raises(StorageError) as error:
            first_write()
        assert str(error.value) == f"data dir {tmp_path / 'd'}: read-only file system"


def test_s3_publish_and_fetch_through_a_local_server(s3_data_dir: str, tmp_path: Path) -> None:
    import s3fs

    settings = _remote_settings(s3_data_dir, tmp_path, cache_dir=tmp_path / "cache-a")
    store = settings.store("raw")
    assert store.publish(_folder(tmp_path), "abc")
    bucket = s3_data_dir.removeprefix("s3://")
    fresh = s3fs.S3FileSystem(skip_instance_cache=True)
    assert sorted(fresh.find(f"{bucket}/raw")) == [
        f"{bucket}/raw/abc/{COMPLETE}",
        f"{bucket}/raw/abc/dataset.json",
        f"{bucket}/raw/abc/frames/part-00000.parquet",
    ]
    other = settings.model_copy(update={"cache_dir": tmp_path / "cache-b"}).store("raw")
    assert other.folders() == ["abc"] and other.read_text("abc", "dataset.json") == '{"id": "ds-1"}'
    assert (other.fetch("abc") / "frames" / "part-00000.parquet").read_bytes()[:4] == b"\0\1\2\3"
