"""Write and read the Parquet datasets of DESIGN.md 4.5.

`DatasetWriter` streams one episode at a time into `frames/part-*.parquet` inside a hidden
temporary folder, accumulates the normalisation statistics on the way, and at `finish` writes
`episodes.parquet`, `stats.json` and `dataset.json` and publishes the folder whole as
`datasets/<dataset_id>/` (a rename, or an upload to an object store: storage/location.py).
A dataset is immutable afterwards: finishing an id that already exists keeps the existing one.
`open_dataset` checks every Parquet file against the schemas in `schemas/dataset.py` before
anything reads a row.
"""

from __future__ import annotations

import json
import shutil
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq
from pydantic import BaseModel
from sqlalchemy import select

from schemas.constants import (
    HANDS,
    MAX_ENTITIES,
    MAX_OBJECTS,
    NUM_TRACE_KEYPOINTS,
    POLICY_IMAGE_HEIGHT,
    POLICY_IMAGE_WIDTH,
    POSE9,
    TOKEN_DIM,
)
from schemas.dataset import EPISODE_SCHEMA, FRAME_SCHEMA, DatasetInfo, FeatureInfo, check_schema
from schemas.errors import HumanEgoError, NotFoundError, StorageError
from storage.artefacts import artefact_key
from storage.location import LocalFolder, Location, disk_faults
from storage.registry import DatasetRow, Registry
from storage.settings import get_settings

DATASET_VERSION = "1"

_POSE9_NAMES = ["x", "y", "z", "r0", "r1", "r2", "r3", "r4", "r5"]
_TOKEN_NAMES = (
    ["type"]
    + [f"ref_T_e.{n}" for n in _POSE9_NAMES]
    + [f"e_T_lh.{n}" for n in _POSE9_NAMES]
    + [f"e_T_rh.{n}" for n in _POSE9_NAMES]
    + ["grasp"]
)
_HAND_ACTION_NAMES = [*_POSE9_NAMES, "grasp"]
_TRACE_NAMES = ["left_gripper", "right_gripper", "anchor"]

# Every frame column's shape and element names (dataset.json "features", as LeRobot's info.json).
FEATURES: dict[str, FeatureInfo] = {
    "index": FeatureInfo(dtype="int64", shape=[1]),
    "episode_index": FeatureInfo(dtype="int64", shape=[1]),
    "frame_index": FeatureInfo(dtype="int64", shape=[1]),
    "timestamp": FeatureInfo(dtype="float32", shape=[1]),
    "timestamp_ns": FeatureInfo(dtype="int64", shape=[1]),
    "task_index": FeatureInfo(dtype="int64", shape=[1]),
    "observation.ict": FeatureInfo(
        dtype="float32", shape=[MAX_ENTITIES, TOKEN_DIM], names=_TOKEN_NAMES
    ),
    "observation.ict_mask": FeatureInfo(dtype="bool", shape=[MAX_ENTITIES]),
    "action": FeatureInfo(
        dtype="float32",
        shape=[2 * len(_HAND_ACTION_NAMES)],
        names=[f"{hand}.{n}" for hand in HANDS for n in _HAND_ACTION_NAMES],
    ),
    "action_mask": FeatureInfo(dtype="bool", shape=[2 * len(_HAND_ACTION_NAMES)]),
    "observation.object_poses": FeatureInfo(
        dtype="float32", shape=[MAX_OBJECTS, POSE9], names=_POSE9_NAMES
    ),
    "observation.object_mask": FeatureInfo(dtype="bool", shape=[MAX_OBJECTS]),
    "observation.keypoints_2d": FeatureInfo(
        dtype="float32", shape=[NUM_TRACE_KEYPOINTS, 2], names=_TRACE_NAMES
    ),
    "observation.keypoints_2d_mask": FeatureInfo(
        dtype="bool", shape=[NUM_TRACE_KEYPOINTS], names=_TRACE_NAMES
    ),
    "observation.image": FeatureInfo(
        dtype="jpeg", shape=[POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH, 3], names=["h", "w", "c"]
    ),
}

# Float features that get statistics, and the mask column that says which elements are valid
# (statistics only count valid elements: an absent hand's zeros must not shrink the std).
STATS_FEATURES: dict[str, str | None] = {
    "timestamp": None,
    "observation.ict": "observation.ict_mask",
    "action": "action_mask",
    "observation.object_poses": "observation.object_mask",
    "observation.keypoints_2d": "observation.keypoints_2d_mask",
}
STAT_NAMES = ("mean", "std", "min", "max", "q01", "q99", "count")

# Columns the writer fills itself; `add_episode` takes the others, one row per kept frame.
_WRITER_COLUMNS = ("index", "episode_index", "frame_index", "timestamp", "task_index")
EPISODE_FRAME_COLUMNS = tuple(f.name for f in FRAME_SCHEMA if f.name not in _WRITER_COLUMNS)


@dataclass(frozen=True)
class EpisodeMeta:
    """What the flow knows about an episode; the writer adds indices, length and duration."""

    recording_id: str
    first_frame: int  # recording frame index of the first kept frame
    last_frame: int  # inclusive
    split: str  # "train" | "val"
    T_world_ref: np.ndarray  # (4, 4)
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy of the policy image


def dataset_id(task: str, recording_keys: Mapping[str, str], params: BaseModel) -> str:
    """Content address of a dataset: its task, each recording's last stage key, its build params.

    An unchanged rebuild gets the same id and so finds the dataset it built before.
    """
    return f"{task}-{artefact_key('dataset', DATASET_VERSION, recording_keys, params)[:16]}"


class RunningStats:
    """Exact mean/std/min/max per element over valid entries; quantiles from a bounded sample.

    `quantiles` name the stats `q01`, `q99`, ...: ours (STAT_NAMES) by default; the LeRobot
    export asks for LeRobot's five.
    """

    def __init__(
        self,
        shape: tuple[int, ...],
        max_sample_rows: int,
        quantiles: tuple[float, ...] = (0.01, 0.99),
    ) -> None:
        self.shape = shape
        self.quantiles = quantiles
        self.count = np.zeros(shape, np.int64)
        self.sum = np.zeros(shape)
        self.sumsq = np.zeros(shape)
        self.min = np.full(shape, np.inf)
        self.max = np.full(shape, -np.inf)
        self.max_sample_rows = max_sample_rows
        self.sample: list[np.ndarray] = []  # rows with NaN at invalid elements
        self.sample_rows = 0
        self.seen_rows = 0
        self.rng = np.random.default_rng(0)

    def update(self, values: np.ndarray, valid: np.ndarray) -> None:
        v = values.astype(np.float64)
        self.count += valid.sum(axis=0)
        self.sum += np.where(valid, v, 0.0).sum(axis=0)
        self.sumsq += np.where(valid, v * v, 0.0).sum(axis=0)
        self.min = np.minimum(self.min, np.where(valid, v, np.inf).min(axis=0))
        self.max = np.maximum(self.max, np.where(valid, v, -np.inf).max(axis=0))
        rows = np.where(valid, v, np.nan)
        # Bernoulli thinning keeps the quantile sample bounded on large datasets, deterministically.
        self.seen_rows += len(rows)
        keep_prob = min(1.0, self.max_sample_rows / max(self.seen_rows, 1))
        if keep_prob < 1.0:
            rows = rows[self.rng.random(len(rows)) < keep_prob]
        self.sample.append(rows)
        self.sample_rows += len(rows)
        if self.sample_rows > 2 * self.max_sample_rows:
            merged = np.concatenate(self.sample)
            idx = self.rng.choice(len(merged), self.max_sample_rows, replace=False)
            self.sample = [merged[np.sort(idx)]]
            self.sample_rows = self.max_sample_rows

    def result(self) -> dict[str, list]:
        n = np.maximum(self.count, 1)
        mean = self.sum / n
        std = np.sqrt(np.maximum(self.sumsq / n - mean**2, 0.0))
        seen = self.count > 0
        sample = np.concatenate(self.sample) if self.sample else np.full((1, *self.shape), np.nan)
        with warnings.catch_warnings():  # all-NaN columns (never-valid elements) are expected
            warnings.simplefilter("ignore", RuntimeWarning)
            values = np.nanquantile(sample, self.quantiles, axis=0)  # one pass for all
            qs = {f"q{round(q * 100):02d}": v for q, v in zip(self.quantiles, values, strict=True)}
        out = {
            "mean": mean,
            "std": std,
            "min": np.where(seen, self.min, 0.0),
            "max": np.where(seen, self.max, 0.0),
            **{name: np.where(seen, np.nan_to_num(q), 0.0) for name, q in qs.items()},
            "count": self.count,
        }
        return {k: np.asarray(v).tolist() for k, v in out.items()}


def valid_elements(values: np.ndarray, mask: Any | None) -> np.ndarray:
    """Which elements of a feature's `values` (n, *shape) count in its statistics: the finite
    ones that its mask (n, ...) calls valid; a mask entry covers a whole entity row (or a single
    action element)."""
    valid = np.isfinite(values)
    if mask is None:
        return valid
    n, shape = len(values), values.shape[1:]
    mask = np.asarray(mask, bool).reshape(n, -1)
    return valid & mask.reshape(n, *mask.shape[1:], *([1] * (len(shape) - 1)))


def _column(name: str, values: Any, n: int) -> pa.Array:
    """A numpy array (n, ...) or a list of n bytes -> the Arrow column of FRAME_SCHEMA."""
    field_type = FRAME_SCHEMA.field(name).type
    if pa.types.is_fixed_size_list(field_type):
        width = field_type.list_size
        flat = np.asarray(values).reshape(n, -1)
        if flat.shape[1] != width:
            raise HumanEgoError(f"frame column {name!r}: expected {width} values per row")
        inner = pa.array(flat.reshape(-1), type=field_type.value_type)
        return pa.FixedSizeListArray.from_arrays(inner, width)
    if pa.types.is_binary(field_type):
        return pa.array(list(values), type=field_type)
    return pa.array(np.asarray(values).reshape(n), type=field_type)


class DatasetWriter:
    """Stream episodes into a new dataset; nothing is visible under `datasets/` until `finish`.

    A write the disk refuses (full, read-only) removes the temporary folder and raises one
    StorageError line, so nothing half-written is left and the next run writes it whole.
    """

    def __init__(
        self,
        datasets: Path | Location,
        dataset_id: str,
        rows_per_part: int = 4096,
        rows_per_group: int = 512,
        max_stats_sample_rows: int = 100_000,
    ) -> None:
        self.location = datasets if isinstance(datasets, Location) else LocalFolder(Path(datasets))
        self.dataset_id = dataset_id
        self.tmp = self.location.new_folder(dataset_id)
        self._part: pq.ParquetWriter | None = None
        with self._disk_faults():
            (self.tmp / "frames").mkdir()
        self.rows_per_part = rows_per_part
        self.rows_per_group = rows_per_group
        self._part_rows = 0
        self._parts = 0
        self._episodes: list[dict[str, Any]] = []
        self._rows = 0
        self._stats = {
            name: RunningStats(tuple(FEATURES[name].shape), max_stats_sample_rows)
            for name in STATS_FEATURES
        }

    def add_episode(self, meta: EpisodeMeta, frames: Mapping[str, Any]) -> int:
        """Append one episode: `frames` maps every column of EPISODE_FRAME_COLUMNS to n rows.

        Returns the new episode's index.
        """
        missing = [c for c in EPISODE_FRAME_COLUMNS if c not in frames]
        if missing:
            raise HumanEgoError(f"episode of {meta.recording_id}: missing frame columns {missing}")
        timestamp_ns = np.asarray(frames["timestamp_ns"], np.int64)
        n = len(timestamp_ns)
        if n == 0:
            raise HumanEgoError(f"episode of {meta.recording_id}: no frames")
        episode_index = len(self._episodes)
        columns = {
            "index": np.arange(self._rows, self._rows + n),
            "episode_index": np.full(n, episode_index),
            "frame_index": np.arange(n),
            "timestamp": (timestamp_ns - timestamp_ns[0]) * 1e-9,
            "task_index": np.zeros(n, np.int64),
            **{c: frames[c] for c in EPISODE_FRAME_COLUMNS},
        }
        table = pa.Table.from_arrays(
            [_column(f.name, columns[f.name], n) for f in FRAME_SCHEMA], schema=FRAME_SCHEMA
        )
        self._update_stats(columns, n)
        with self._disk_faults():
            self._write_rows(table)
        duration_s = float((timestamp_ns[-1] - timestamp_ns[0]) * 1e-9)
        self._episodes.append(
            {
                "episode_index": episode_index,
                "recording_id": meta.recording_id,
                "first_frame": meta.first_frame,
                "last_frame": meta.last_frame,
                "length": n,
                "duration_s": duration_s,
                "split": meta.split,
                "dataset_from_index": self._rows,
                "T_world_ref": np.asarray(meta.T_world_ref, np.float64).reshape(16).tolist(),
                "intrinsics": [float(x) for x in meta.intrinsics],
            }
        )
        self._rows += n
        return episode_index

    def _update_stats(self, columns: Mapping[str, Any], n: int) -> None:
        for name, mask_name in STATS_FEATURES.items():
            values = np.asarray(columns[name], np.float64).reshape(n, *FEATURES[name].shape)
            mask = None if mask_name is None else columns[mask_name]
            self._stats[name].update(values, valid_elements(values, mask))

    def _write_rows(self, table: pa.Table) -> None:
        while table.num_rows:
            if self._part is None:
                path = self.tmp / "frames" / f"part-{self._parts:05d}.parquet"
                self._part = pq.ParquetWriter(path, FRAME_SCHEMA)
                self._parts += 1
            take = min(table.num_rows, self.rows_per_part - self._part_rows)
            self._part.write_table(table.slice(0, take), row_group_size=self.rows_per_group)
            self._part_rows += take
            table = table.slice(take)
            if self._part_rows >= self.rows_per_part:
                self._close_part()

    def _close_part(self) -> None:
        if self._part is not None:
            self._part.close()
            self._part = None
            self._part_rows = 0

    def finish(
        self,
        task: str,
        source_recordings: Sequence[str],
        stage_keys: Mapping[str, str],
        stage_params: Mapping[str, dict],
        fps: float,
    ) -> Path:
        """Write episodes, stats and dataset.json, then make the dataset visible at once.

        Returns its local folder (the cached copy when the store is an object store).
        """
        if not self._episodes:
            self.abort()
            raise HumanEgoError(f"dataset {self.dataset_id}: no episodes to write")
        stats = {name: s.result() for name, s in self._stats.items()}
        info = DatasetInfo(
            id=self.dataset_id,
            task=task,
            source_recordings=list(source_recordings),
            stage_keys=dict(stage_keys),
            stage_params={k: dict(v) for k, v in stage_params.items()},
            fps=fps,
            num_episodes=len(self._episodes),
            num_frames=self._rows,
            created_at=datetime.now(UTC),
            features=FEATURES,
        )
        with self._disk_faults():
            self._close_part()
            episodes = pa.Table.from_pylist(self._episodes, schema=EPISODE_SCHEMA)
            pq.write_table(episodes, self.tmp / "episodes.parquet")
            (self.tmp / "stats.json").write_text(json.dumps(stats))
            (self.tmp / "dataset.json").write_text(info.model_dump_json(indent=2))
            published = self.location.publish(self.tmp, self.dataset_id)
        if not published:
            self.abort()  # the same content-addressed dataset exists already: keep it
        return self.location.fetch(self.dataset_id)

    def abort(self) -> None:
        """Remove the temporary folder, also when the open part cannot close (a full disk)."""
        part, self._part = self._part, None
        if part is not None:
            with suppress(OSError):  # its file goes with the folder
                part.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    @contextmanager
    def _disk_faults(self) -> Iterator[None]:
        """`storage.location.disk_faults`, the temporary folder removed before the line."""
        try:
            with disk_faults(
                f"dataset {self.location.url(self.dataset_id)}",
                then="the half-written folder was removed",
            ):
                yield
        except StorageError:
            self.abort()
            raise

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is not None:
            self.abort()


@dataclass(frozen=True)
class Dataset:
    """An opened dataset: its metadata in memory, its frames as a lazy pyarrow dataset."""

    path: Path  # a local folder (a cached copy when the data dir is an object store)
    info: DatasetInfo
    stats: dict[str, dict[str, np.ndarray]]  # feature -> stat name -> array of the feature shape
    episodes: pa.Table
    frames: pads.Dataset
    uri: str  # where the registry finds it: the resolved path, or the object-store URL

    def split_episodes(self, split: str) -> list[int]:
        """Episode indices of one split ("train" | "val")."""
        table = self.episodes
        return [
            i
            for i, s in zip(
                table["episode_index"].to_pylist(), table["split"].to_pylist(), strict=True
            )
            if s == split
        ]


def open_dataset(path: Path | str, uri: str | None = None) -> Dataset:
    """Open a local dataset folder, failing loudly on a missing file or a column off the contract.

    `uri` names a copy's origin (an object-store URL); by default the folder itself.
    """
    path = Path(path)
    info_path = path / "dataset.json"
    if not info_path.is_file():
        raise HumanEgoError(f"{info_path}: missing (not a dataset folder)")
    info = DatasetInfo.model_validate_json(info_path.read_text())
    stats_raw = json.loads((path / "stats.json").read_text())
    stats = {
        name: {stat: np.asarray(values) for stat, values in per_stat.items()}
        for name, per_stat in stats_raw.items()
    }
    episodes_path = path / "episodes.parquet"
    check_schema(pq.read_schema(episodes_path), EPISODE_SCHEMA, episodes_path)
    episodes = pq.read_table(episodes_path)
    parts = sorted((path / "frames").glob("part-*.parquet"))
    if not parts:
        raise HumanEgoError(f"{path / 'frames'}: no part-*.parquet files")
    for part in parts:
        check_schema(pq.read_schema(part), FRAME_SCHEMA, part)
    frames = pads.dataset([str(p) for p in parts], schema=FRAME_SCHEMA, format="parquet")
    if frames.count_rows() != info.num_frames:
        raise HumanEgoError(f"{path}: frames: expected {info.num_frames} rows per dataset.json")
    return Dataset(
        path=path,
        info=info,
        stats=stats,
        episodes=episodes,
        frames=frames,
        uri=uri or str(path.resolve()),
    )


def open_stored_dataset(datasets: Location, dataset_id: str) -> Dataset:
    """Open a dataset of the datasets store by its id (read through the cache when remote)."""
    return open_dataset(datasets.fetch(dataset_id), uri=datasets.url(dataset_id))


def register_dataset(registry: Registry, dataset: Dataset) -> None:
    """Insert (or refresh) the registry row of a written dataset, in one transaction."""
    info = dataset.info
    row = DatasetRow(
        id=info.id,
        task=info.task,
        path=dataset.uri,
        episodes=info.num_episodes,
        frames=info.num_frames,
        recording_ids=list(info.source_recordings),
        stage_keys=dict(info.stage_keys),
        created_at=info.created_at,
    )
    with registry.transaction() as session:
        session.merge(row)


def registered_datasets(registry: Registry, task: str | None = None) -> list[DatasetRow]:
    """Registered datasets, oldest first, optionally of one task."""
    query = select(DatasetRow).order_by(DatasetRow.created_at, DatasetRow.id)
    if task is not None:
        query = query.where(DatasetRow.task == task)
    with registry.transaction() as session:
        return list(session.scalars(query))


def registered_dataset(registry: Registry, dataset_id: str) -> DatasetRow:
    """A dataset's registry row by its id (`humanego datasets show ID`)."""
    with registry.transaction() as session:
        row = session.get(DatasetRow, dataset_id)
    if row is None:
        raise NotFoundError(
            f"dataset {dataset_id!r}: not in the registry (see `humanego datasets`)"
        )
    return row


def open_registered_dataset(registry: Registry, dataset_id: str) -> Dataset:
    """Open a dataset by its registry id (what `humanego train --dataset ID` resolves).

    A dataset in an object store is read from this machine's cached copy of it.
    """
    row = registered_dataset(registry, dataset_id)
    return open_dataset(get_settings().store("datasets").local_path(row.path), uri=row.path)
