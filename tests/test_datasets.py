"""Parquet datasets (DESIGN.md 4.5): round trip, statistics, immutability, schema check on read."""

from __future__ import annotations

import errno
import json
import os
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from pydantic import BaseModel

from schemas.constants import (
    ACTION_DIM,
    MAX_ENTITIES,
    MAX_OBJECTS,
    NUM_TRACE_KEYPOINTS,
    POSE9,
    TOKEN_DIM,
)
from schemas.errors import HumanEgoError, NotFoundError, StorageError
from storage.datasets import (
    DatasetWriter,
    EpisodeMeta,
    dataset_id,
    open_dataset,
    open_registered_dataset,
    open_stored_dataset,
    register_dataset,
    registered_datasets,
)
from storage.settings import Settings, get_settings


def _episode_frames(n: int, rng: np.random.Generator, right_only: bool = True) -> dict:
    action = rng.normal(size=(n, ACTION_DIM)).astype(np.float32)
    action_mask = np.ones((n, ACTION_DIM), bool)
    if right_only:
        action[:, :10] = 0.0
        action_mask[:, :10] = False
    return {
        "timestamp_ns": 1_000_000_000 + np.arange(n) * 33_333_333,
        "observation.ict": rng.normal(size=(n, MAX_ENTITIES, TOKEN_DIM)),
        "observation.ict_mask": np.tile([False, True, True, True] + [False] * 4, (n, 1)),
        "action": action,
        "action_mask": action_mask,
        "observation.object_poses": rng.normal(size=(n, MAX_OBJECTS, POSE9)),
        "observation.object_mask": np.tile([True, True] + [False] * 4, (n, 1)),
        "observation.keypoints_2d": rng.uniform(size=(n, NUM_TRACE_KEYPOINTS, 2)),
        "observation.keypoints_2d_mask": np.ones((n, NUM_TRACE_KEYPOINTS), bool),
        "observation.image": [bytes([i % 256]) * 10 for i in range(n)],
    }


def _meta(recording_id: str, split: str) -> EpisodeMeta:
    return EpisodeMeta(
        recording_id=recording_id,
        first_frame=5,
        last_frame=5 + 99,
        split=split,
        T_world_ref=np.eye(4),
        intrinsics=(160.0, 160.0, 159.5, 119.5),
    )


def _write(tmp_path, lengths=(100, 60), rows_per_part=64):
    rng = np.random.default_rng(1)
    episodes = [_episode_frames(n, rng) for n in lengths]
    with DatasetWriter(tmp_path / "datasets", "ds-1", rows_per_part=rows_per_part) as writer:
        for i, frames in enumerate(episodes):
            writer.add_episode(_meta(f"rec{i}", "train" if i == 0 else "val"), frames)
        path = writer.finish(
            task="serve_bread",
            source_recordings=[f"rec{i}" for i in range(len(lengths))],
            stage_keys={"retarget": "abc"},
            stage_params={"retarget": {"d_min": 0.01}},
            fps=30.0,
        )
    return path, episodes


def test_dataset_round_trip_keeps_rows_episodes_and_split(tmp_path):
    path, episodes = _write(tmp_path)
    ds = open_dataset(path)
    assert ds.info.num_frames == 160 and ds.info.num_episodes == 2
    assert len(list((path / "frames").glob("part-*.parquet"))) == 3  # 160 rows / 64 per part
    table = ds.frames.to_table().sort_by("index")
    assert table["index"].to_pylist() == list(range(160))
    assert table["frame_index"].to_pylist()[100:] == list(range(60))
    actions = np.asarray(table["action"].to_pylist(), np.float32)
    np.testing.assert_array_equal(actions[:100], episodes[0]["action"])
    assert table["observation.image"][3].as_py() == bytes([3]) * 10
    timestamps = np.asarray(table["timestamp"].to_pylist())
    np.testing.assert_allclose(timestamps[:3], [0.0, 1 / 30, 2 / 30], atol=1e-6)
    assert ds.episodes["dataset_from_index"].to_pylist() == [0, 100]
    assert ds.episodes["length"].to_pylist() == [100, 60]
    assert ds.split_episodes("val") == [1]


def test_stats_are_per_element_and_ignore_masked_entries(tmp_path):
    path, episodes = _write(tmp_path)
    stats = open_dataset(path).stats
    actions = np.concatenate([e["action"] for e in episodes]).astype(np.float64)
    assert stats["action"]["mean"].shape == (ACTION_DIM,)
    np.testing.assert_allclose(stats["action"]["mean"][10:], actions[:, 10:].mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"][10:], actions[:, 10:].std(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["q99"][10:], np.quantile(actions[:, 10:], 0.99, 0))
    assert (stats["action"]["count"][:10] == 0).all()  # the absent left hand counts nothing
    assert stats["observation.ict"]["mean"].shape == (MAX_ENTITIES, TOKEN_DIM)
    assert set(stats["observation.object_poses"]) >= {"mean", "std", "min", "max", "q01", "q99"}


def test_finishing_an_existing_dataset_keeps_the_first(tmp_path):
    path, _ = _write(tmp_path)
    created = json.loads((path / "dataset.json").read_text())["created_at"]
    again, _ = _write(tmp_path)
    assert again == path
    assert json.loads((path / "dataset.json").read_text())["created_at"] == created
    assert [p.name for p in (tmp_path / "datasets").iterdir()] == ["ds-1"]  # no temp folders


def test_failed_build_leaves_no_dataset(tmp_path):
    rng = np.random.default_rng(0)
    with pytest.raises(RuntimeError), DatasetWriter(tmp_path / "datasets", "ds-x") as writer:
        writer.add_episode(_meta("rec", "train"), _episode_frames(10, rng))
        raise RuntimeError("killed")
    assert list((tmp_path / "datasets").iterdir()) == []


def test_open_fails_loudly_on_a_wrong_column_type(tmp_path):
    path, _ = _write(tmp_path)
    part = sorted((path / "frames").glob("part-*.parquet"))[1]
    table = pq.read_table(part)
    broken = table.set_column(
        table.schema.get_field_index("frame_index"),
        "frame_index",
        table["frame_index"].cast("int32"),
    )
    pq.write_table(broken, part)
    with pytest.raises(
        HumanEgoError, match=r"part-00001.parquet: column 'frame_index': expected int64"
    ):
        open_dataset(path)


def test_open_fails_loudly_on_a_missing_column(tmp_path):
    path, _ = _write(tmp_path)
    part = sorted((path / "frames").glob("part-*.parquet"))[0]
    pq.write_table(pq.read_table(part).drop(["action_mask"]), part)
    with pytest.raises(HumanEgoError, match="column 'action_mask': missing"):
        open_dataset(path)


def test_dataset_id_is_content_addressed():
    class Params(BaseModel):
        val_fraction: float = 0.2

    keys = {"rec_a": "k1", "rec_b": "k2"}
    assert dataset_id("serve_bread", keys, Params()) == dataset_id(
        "serve_bread", dict(reversed(keys.items())), Params()
    )
    assert dataset_id("serve_bread", keys, Params()) != dataset_id(
        "serve_bread", {**keys, "rec_b": "k3"}, Params()
    )
    assert dataset_id("serve_bread", keys, Params()) != dataset_id(
        "serve_bread", keys, Params(val_fraction=0.3)
    )


def test_dataset_in_an_object_store_registers_its_url_and_opens_from_a_fresh_cache(
    tmp_path, sqlite_registry, monkeypatch
):
    data_dir = f"memory://datasets-{uuid.uuid4().hex}"
    monkeypatch.setenv("HUMANEGO_DATA_DIR", data_dir)
    monkeypatch.setenv("HUMANEGO_DATABASE_URL", sqlite_registry.engine.url.render_as_string())
    monkeypatch.setenv("HUMANEGO_CACHE_DIR", str(tmp_path / "cache-a"))
    store = get_settings().store("datasets")
    rng = np.random.default_rng(2)
    with DatasetWriter(store, "ds-1", rows_per_part=32) as writer:
        for i, n in enumerate((50, 30)):
            writer.add_episode(_meta(f"rec{i}", "train"), _episode_frames(n, rng))
        local = writer.finish("serve_bread", ["rec0", "rec1"], {}, {}, fps=30.0)
    assert local.is_relative_to(tmp_path / "cache-a")
    register_dataset(sqlite_registry, open_stored_dataset(store, "ds-1"))
    [row] = registered_datasets(sqlite_registry)
    assert row.path == f"{data_dir}/datasets/ds-1"

    monkeypatch.setenv("HUMANEGO_CACHE_DIR", str(tmp_path / "cache-b"))  # another machine
    dataset = open_registered_dataset(sqlite_registry, "ds-1")
    assert dataset.path.is_relative_to(tmp_path / "cache-b") and dataset.uri == row.path
    assert dataset.frames.to_table().equals(open_dataset(local).frames.to_table())


def test_registered_dataset_round_trips_through_the_registry(tmp_path, sqlite_registry):
    path, _ = _write(tmp_path)
    register_dataset(sqlite_registry, open_dataset(path))
    register_dataset(sqlite_registry, open_dataset(path))  # idempotent
    rows = registered_datasets(sqlite_registry, task="serve_bread")
    assert [r.as_row()["episodes"] for r in rows] == [2]
    assert rows[0].recording_ids == ["rec0", "rec1"]
    assert open_registered_dataset(sqlite_registry, "ds-1").info.num_frames == 160
    with pytest.raises(NotFoundError, match="dataset 'nope': not in the registry"):
        open_registered_dataset(sqlite_registry, "nope")


def _enospc(*_: object, **__: object) -> None:
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _full_after_rows(monkeypatch: pytest.MonkeyPatch, rows: int) -> None:
    """Frame parts take `rows` rows, then the disk is full; a part then cannot close either."""
    write_table, written = pq.ParquetWriter.write_table, [0]

    def write_until_full(self: pq.ParquetWriter, table: pa.Table, **kwargs: object) -> None:
        if written[0] + table.num_rows > rows:
            monkeypatch.setattr(pq.ParquetWriter, "close", _enospc)
            _enospc()
        written[0] += table.num_rows
        write_table(self, table, **kwargs)

    monkeypatch.setattr(pq.ParquetWriter, "write_table", write_until_full)


@pytest.mark.parametrize(
    "fill",
    [
        pytest.param(lambda m: _full_after_rows(m, 100), id="frames"),
        pytest.param(lambda m: m.setattr(pq, "write_table", _enospc), id="episodes"),
        pytest.param(lambda m: m.setattr(Path, "write_text", _enospc), id="metadata"),
    ],
)
def test_full_disk_mid_dataset_leaves_no_folder_or_row_and_a_rerun_completes(
    fill, tmp_path, sqlite_registry, monkeypatch
):
    def build_and_register() -> None:  # what the preprocess flow does: write, then register
        path, _ = _write(tmp_path)
        register_dataset(sqlite_registry, open_dataset(path))

    with monkeypatch.context() as full_disk:
        fill(full_disk)
        with pytest.raises(StorageError) as raised:
            build_and_register()
    assert str(raised.value) == (
        f"dataset {(tmp_path / 'datasets' / 'ds-1').resolve()}: no space left on device; "
        "the half-written folder was removed"
    )
    assert list((tmp_path / "datasets").iterdir()) == []
    assert registered_datasets(sqlite_registry) == []
    build_and_register()
    assert [p.name for p in (tmp_path / "datasets").iterdir()] == ["ds-1"]
    assert [r.frames for r in registered_datasets(sqlite_registry)] == [160]


def test_dataset_on_a_read_only_data_dir_is_one_line_naming_the_folder(
    tmp_path, monkeypatch, read_only_under
):
    settings = Settings(data_dir=str(tmp_path / "data"))
    store = settings.store("datasets")
    read_only_under(tmp_path / "data")
    with pytest.raises(StorageError) as raised, DatasetWriter(store, "ds-1"):
        pass
    assert str(raised.value) == f"data dir {store.root}: read-only file system"
    assert list(store.root.iterdir()) == []
