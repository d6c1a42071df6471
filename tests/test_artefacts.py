"""Artefact keys, atomic artefact writes and the Prefect cache policy built on their keys."""

from __future__ import annotations

import errno
import os
import uuid

import pytest
from prefect import flow, task
from pydantic import BaseModel

from schemas.errors import StorageError
from storage.artefacts import PREFECT_RECORD, ArtefactStore, StageSpec, artefact_key
from storage.cache_policies import ArtefactCachePolicy
from storage.location import RemoteFolder


class Params(BaseModel):
    window: int = 21
    order: int = 2


UP = StageSpec("up", "1", inputs=("recording_id",))
DOWN = StageSpec("down", "1", inputs=("up_key",))


def test_key_changes_with_params_version_and_inputs_only():
    base = artefact_key("s", "1", {"a": "k"}, Params())
    assert base == artefact_key("s", "1", {"a": "k"}, Params(order=2, window=21))
    assert base != artefact_key("s", "1", {"a": "k"}, Params(window=11))
    assert base != artefact_key("s", "2", {"a": "k"}, Params())
    assert base != artefact_key("s", "1", {"a": "k2"}, Params())
    assert base != artefact_key("s", "1", {"b": "k"}, Params())


def test_a_params_change_moves_its_stage_and_later_keys_not_earlier_ones():
    up = UP.key(Params(), recording_id="rec")
    down = DOWN.key(Params(), up_key=up)
    up_changed = UP.key(Params(window=11), recording_id="rec")
    assert up_changed != up
    assert DOWN.key(Params(), up_key=up_changed) != down
    assert DOWN.key(Params(order=3), up_key=up) != down
    assert UP.key(Params(), recording_id="rec") == up  # the upstream key ignores downstream params


def test_stage_key_rejects_missing_inputs():
    with pytest.raises(TypeError, match="expected inputs"):
        DOWN.key(Params(), recording_id="rec")


def test_write_is_invisible_until_complete(tmp_path):
    store = ArtefactStore(tmp_path)
    with store.write("s", "k") as tmp:
        (tmp / "a.bin").write_bytes(b"x")
        assert not store.exists("s", "k")
    assert store.exists("s", "k")
    assert (store.path("s", "k") / "a.bin").read_bytes() == b"x"
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["k"]


def test_failed_write_leaves_nothing(tmp_path):
    store = ArtefactStore(tmp_path)
    with pytest.raises(KeyboardInterrupt), store.write("s", "k") as tmp:
        (tmp / "half.bin").write_bytes(b"x")
        raise KeyboardInterrupt
    assert not store.exists("s", "k")
    assert list((tmp_path / "s").iterdir()) == []


def test_full_disk_mid_artefact_leaves_nothing_and_a_rerun_completes(tmp_path):
    store = ArtefactStore(tmp_path)
    with pytest.raises(StorageError) as raised, store.write("s", "k") as tmp:
        (tmp / "half.bin").write_bytes(b"x")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert str(raised.value) == (
        f"artefact {(tmp_path / 's' / 'k').resolve()}: no space left on device; "
        "the half-written folder was removed"
    )
    assert list((tmp_path / "s").iterdir()) == []
    with store.write("s", "k") as tmp:
        (tmp / "whole.bin").write_bytes(b"x")
    assert [p.name for p in store.path("s", "k").iterdir()] == ["whole.bin"]


def test_artefact_on_a_read_only_data_dir_is_one_line_naming_the_folder(tmp_path, read_only_under):
    store = ArtefactStore(tmp_path / "artefacts")
    read_only_under(tmp_path)
    with pytest.raises(StorageError) as raised, store.write("s", "k"):
        pass
    assert str(raised.value) == f"data dir {tmp_path / 'artefacts' / 's'}: read-only file system"


def test_concurrent_writers_of_a_key_keep_the_first_finished(tmp_path):
    store = ArtefactStore(tmp_path)
    with store.write("s", "k") as outer:
        (outer / "who").write_text("first")
        with store.write("s", "k") as inner:
            (inner / "who").write_text("second")
    assert (store.path("s", "k") / "who").read_text() == "second"
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["k"]


def test_object_store_write_appears_whole_and_another_machine_reads_it(tmp_path):
    url = f"memory://artefacts-{uuid.uuid4().hex}"
    store = ArtefactStore(RemoteFolder.open(url, tmp_path / "cache-a"))
    with store.write("s", "k") as tmp:
        (tmp / "a.bin").write_bytes(b"x")
        assert not store.exists("s", "k")
    assert store.exists("s", "k")
    with pytest.raises(KeyboardInterrupt), store.write("s", "failed") as tmp:
        (tmp / "half.bin").write_bytes(b"x")
        raise KeyboardInterrupt
    remote = store.location
    assert not store.exists("s", "failed") and not remote.fs.exists(f"{remote.root}/s/failed")
    other = ArtefactStore(RemoteFolder.open(url, tmp_path / "cache-b"))
    assert other.exists("s", "k")
    assert other.path("s", "k").is_relative_to(tmp_path / "cache-b")
    assert (other.path("s", "k") / "a.bin").read_bytes() == b"x"


calls: list[str] = []


@task(cache_policy=ArtefactCachePolicy(stage=UP))
def up_task(recording_id: str, params: Params) -> str:
    key = UP.key(params, recording_id=recording_id)
    calls.append("up")
    with ArtefactStore.from_settings().write(UP.name, key) as tmp:
        (tmp / "value").write_text(recording_id)
    return key


@task(cache_policy=ArtefactCachePolicy(stage=DOWN))
def down_task(up_key: str, params: Params) -> str:
    key = DOWN.key(params, up_key=up_key)
    calls.append("down")
    with ArtefactStore.from_settings().write(DOWN.name, key) as tmp:
        (tmp / "value").write_text(up_key)
    return key


@flow
def two_stages(up_params: Params, down_params: Params) -> str:
    store = ArtefactStore.from_settings()
    up_key = store.bind(up_task)("rec", up_params)
    return store.bind(down_task)(up_key, down_params)


def test_prefect_cache_spans_runs_and_reruns_only_changed_stages(prefect_harness, data_settings):
    calls.clear()
    first = two_stages(Params(), Params())
    assert calls == ["up", "down"]
    record = ArtefactStore.from_settings().path("down", first) / PREFECT_RECORD
    assert record.is_file()  # the Prefect record lives inside its artefact

    assert two_stages(Params(), Params()) == first
    assert calls == ["up", "down"]  # both cache hits

    two_stages(Params(), Params(order=3))
    assert calls == ["up", "down", "down"]

    changed = UP.key(Params(window=11), recording_id="rec")
    two_stages(Params(window=11), Params())
    assert calls == ["up", "down", "down", "up", "down"]
    assert ArtefactStore.from_settings().exists("up", changed)


def test_deleted_artefact_reruns_its_stage(prefect_harness, data_settings):
    calls.clear()
    two_stages(Params(), Params())
    store = ArtefactStore.from_settings()
    up_key = UP.key(Params(), recording_id="rec")
    for path in store.path("up", up_key).iterdir():
        path.unlink()
    store.path("up", up_key).rmdir()
    two_stages(Params(), Params())
    assert calls == ["up", "down", "up"]  # down stays cached: its inputs' keys are unchanged
