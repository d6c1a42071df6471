"""Export a Parquet dataset (DESIGN.md 4.5) as a LeRobot v3.0 dataset that `LeRobotDataset` opens.

Why a copy in LeRobot's layout: robot-learning users train their own policies (ACT, diffusion,
pi0) with LeRobot's loaders and push datasets to their hubs. The layout follows LeRobot's format
code (`lerobot/datasets/utils.py`, `lerobot_dataset.py`): `meta/info.json`, `meta/stats.json`,
`meta/tasks.parquet`, `meta/episodes/chunk-*/file-*.parquet` and `data/chunk-*/file-*.parquet`,
each episode whole in one data file.

Choices:
- The policy image is an image feature (`observation.images.policy`, Hugging Face `Image`
  struct): our JPEG bytes pass through unchanged, so a frame decodes to exactly our pixels and
  the bytes are never held twice (the struct column reuses the read buffers).
- Every other feature is a flat float32 vector with one name per element, as LeRobot's policies
  expect of `observation.*` features; masks become 1.0 (valid) / 0.0.
- Training episodes come first, then validation ones, so that `splits` can name each split as
  LeRobot's `start:end` episode range; every column of our episodes table is carried under
  `humanego/` (our episode index, recording id, split, REF pose, intrinsics).
- Statistics are LeRobot's (min, max, mean, std, count, q01 ... q99), per episode in the episodes
  table (LeRobot's dataset tools aggregate those) and in stats.json; a masked feature counts only
  its valid elements, as our own stats.json does.

Streamed: one episode's rows are in memory at a time. Atomic: everything is written into a hidden
folder beside the target, which is renamed into place at the end.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schemas.constants import (
    MAX_ENTITIES,
    MAX_OBJECTS,
    POLICY_IMAGE_HEIGHT,
    POLICY_IMAGE_WIDTH,
)
from schemas.errors import HumanEgoError
from schemas.task_specs import get_task_spec
from storage.datasets import FEATURES, STATS_FEATURES, Dataset, RunningStats, valid_elements
from storage.location import LocalFolder, disk_faults

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILE_SIZE_MB = 100  # a data file takes episodes until it holds about this much
VIDEO_FILE_SIZE_MB = 200  # LeRobot's default; no videos here, but info.json carries the key
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/" + CHUNK_FILE
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES
IMAGE_KEY = "observation.images.policy"
IMAGE_STATS_STRIDE = 5  # every 5th frame, at an eighth of its size, gives the image statistics
MAX_STATS_SAMPLE_ROWS = 100_000

ENTITY_SLOTS = ["left_hand", "right_hand", "anchor"] + [
    f"object{i}" for i in range(1, MAX_ENTITIES - 2)
]
OBJECT_SLOTS = ["anchor"] + [f"object{i}" for i in range(1, MAX_OBJECTS)]


def _product(outer: Sequence[str], inner: Sequence[str]) -> list[str]:
    return [f"{a}.{b}" for a in outer for b in inner]


# Every exported float feature (one of our frame columns, flattened) and its element names.
VECTOR_NAMES: dict[str, list[str]] = {
    "observation.ict": _product(ENTITY_SLOTS, FEATURES["observation.ict"].names),
    "observation.ict_mask": ENTITY_SLOTS,
    "observation.object_poses": _product(OBJECT_SLOTS, FEATURES["observation.object_poses"].names),
    "observation.object_mask": OBJECT_SLOTS,
    "observation.keypoints_2d": _product(FEATURES["observation.keypoints_2d"].names, ["u", "v"]),
    "observation.keypoints_2d_mask": FEATURES["observation.keypoints_2d_mask"].names,
    "action": FEATURES["action"].names,
    "action_mask": FEATURES["action"].names,
}
INDEX_COLUMNS = {  # LeRobot's DEFAULT_FEATURES
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # datasets.Image


def lerobot_features() -> dict[str, dict]:
    """info.json's `features`: dtype, shape and names of every column of the data files."""
    features: dict[str, dict] = {
        IMAGE_KEY: {
            "dtype": "image",
            "shape": [POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH, 3],
            "names": ["height", "width", "channels"],
        }
    }
    for name, names in VECTOR_NAMES.items():
        features[name] = {"dtype": "float32", "shape": [len(names)], "names": names}
    for name, dtype in INDEX_COLUMNS.items():
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def _schema(features: dict[str, dict]) -> pa.Schema:
    fields = []
    for name, ft in features.items():
        if ft["dtype"] == "image":
            fields.append(pa.field(name, _IMAGE_TYPE))
        elif ft["shape"] == [1]:
            fields.append(pa.field(name, pa.type_for_alias(ft["dtype"])))
        else:
            fields.append(pa.field(name, pa.list_(pa.type_for_alias(ft["dtype"]), ft["shape"][0])))
    return pa.schema(fields)


class _Stats:
    """LeRobot's statistics: each episode's own (the `stats/` columns of the episodes table,
    which LeRobot's dataset tools aggregate) and the whole dataset's (stats.json)."""

    def __init__(self, features: dict[str, dict]) -> None:
        self.features = features
        self.frames = 0
        self.total = self._fresh()

    def _fresh(self) -> dict[str, RunningStats]:
        return {
            name: RunningStats((3,) if ft["dtype"] == "image" else tuple(ft["shape"]),
                               MAX_STATS_SAMPLE_ROWS, QUANTILES)
            for name, ft in self.features.items()
        }  # fmt: skip

    def add_episode(self, source: pa.Table, table: pa.Table) -> dict[str, dict[str, list]]:
        """Count an episode in the totals and return its own statistics. `source`: its rows as
        our dataset holds them (with the masks); `table`: as exported."""
        n = table.num_rows
        self.frames += n
        episode = self._fresh()
        for name in self.features:
            if name == IMAGE_KEY:
                values, valid = _image_pixels(table.column(name))
            else:
                values = _numpy(table.column(name), n)
                valid = np.isfinite(values)
                if (mask_name := STATS_FEATURES.get(name)) is not None:
                    ours = _numpy(source.column(name), n).reshape(n, *FEATURES[name].shape)
                    mask = _numpy(source.column(mask_name), n)
                    valid = valid_elements(ours, mask).reshape(n, -1)
            self.total[name].update(values, valid)
            episode[name].update(values, valid)
        return _lerobot_stats(episode, n)

    def result(self) -> dict[str, dict[str, list]]:
        return _lerobot_stats(self.total, self.frames)


def _lerobot_stats(stats: dict[str, RunningStats], frames: int) -> dict[str, dict[str, list]]:
    out = {}
    for name, running in stats.items():
        result = running.result()
        result["count"] = [frames]  # LeRobot counts frames, not valid elements
        if name == IMAGE_KEY:  # per channel, shaped (3, 1, 1) as LeRobot's image stats
            result = {k: v if k == "count" else [[[c]] for c in v] for k, v in result.items()}
        out[name] = result
    return out


def _numpy(column: pa.ChunkedArray, n: int) -> np.ndarray:
    """A scalar or fixed-size-list column as a float64 array (n, width)."""
    array = column.combine_chunks()
    if pa.types.is_fixed_size_list(array.type):
        array = array.flatten()
    return array.to_numpy(zero_copy_only=False).astype(np.float64).reshape(n, -1)


def _image_pixels(column: pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray]:
    """RGB values in [0, 1] of every IMAGE_STATS_STRIDE-th image at an eighth of its size
    (LeRobot samples and downsizes too), as rows (pixels, 3), and their validity."""
    jpegs = pc.struct_field(column, "bytes")
    pixels = []
    for i in range(0, len(jpegs), IMAGE_STATS_STRIDE):
        jpeg = jpegs[i].as_buffer()
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR_RGB)
        if image is None:
            raise HumanEgoError(f"column 'observation.image': row {i}: not a decodable JPEG")
        pixels.append(image[::8, ::8].reshape(-1, 3) / 255.0)
    rows = np.concatenate(pixels)
    return rows, np.ones_like(rows, bool)


def _episode_table(
    source: pa.Table, schema: pa.Schema, episode_index: int, first_index: int
) -> pa.Table:
    """One episode's rows in the export's columns; the JPEG buffers are reused, not copied."""
    n = source.num_rows
    images = pa.chunked_array(
        [
            pa.StructArray.from_arrays(
                [chunk, pa.nulls(len(chunk), pa.string())], fields=list(_IMAGE_TYPE)
            )
            for chunk in source.column("observation.image").chunks
        ],
        type=_IMAGE_TYPE,
    )
    columns = {
        IMAGE_KEY: images,
        **{name: pc.cast(source.column(name), schema.field(name).type) for name in VECTOR_NAMES},
        "timestamp": source.column("timestamp"),
        "frame_index": source.column("frame_index"),
        "episode_index": pa.array(np.full(n, episode_index, np.int64)),
        "index": pa.array(np.arange(first_index, first_index + n, dtype=np.int64)),
        "task_index": pa.array(np.zeros(n, np.int64)),  # a dataset is of one task
    }
    return pa.Table.from_arrays([columns[f.name] for f in schema], schema=schema)


def export_order(dataset: Dataset) -> list[int]:
    """Our episode indices in export order: training episodes first, then validation ones
    (each split contiguous, as `splits` needs); our order within a split."""
    episodes = dataset.episodes.to_pydict()
    split = episodes["split"]
    order = sorted(range(len(split)), key=lambda row: (split[row] != "train", split[row]))
    return [episodes["episode_index"][row] for row in order]


def _splits(split_of_exported: Sequence[str]) -> dict[str, str]:
    """LeRobot's `splits`: each split's range of exported episodes, as "start:end"."""
    splits = {}
    for name in dict.fromkeys(split_of_exported):
        indices = [i for i, s in enumerate(split_of_exported) if s == name]
        splits[name] = f"{indices[0]}:{indices[-1] + 1}"
    return splits


def check_export_target(out: Path) -> None:
    """Refuse a target that exists and is not an empty folder (an export never merges)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise HumanEgoError(f"{out}: not an empty folder (the export writes a new one)")


def export_lerobot(
    dataset: Dataset, out: Path, on_episode: Callable[[], None] | None = None
) -> Path:
    """Write `dataset` as a LeRobot v3.0 dataset at `out` (absent or an empty folder).

    `on_episode` is called after each episode (a progress bar). Returns `out`.
    """
    out = Path(out)
    check_export_target(out)
    info = dataset.info
    fps = round(info.fps)
    if abs(info.fps - fps) > 1e-6:
        raise HumanEgoError(f"dataset {info.id}: fps {info.fps} (LeRobot needs a whole number)")
    task = get_task_spec(info.task).description
    store = LocalFolder(out.parent.resolve())
    tmp = store.new_folder(out.name)
    try:
        with disk_faults(f"export {out}", then="the half-written folder was removed"):
            _write(dataset, tmp, fps, task, on_episode)
            published = store.publish(tmp, out.name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not published:
        shutil.rmtree(tmp, ignore_errors=True)
        raise HumanEgoError(f"{out}: filled by someone else during the export; nothing written")
    return out


def _write(
    dataset: Dataset, root: Path, fps: int, task: str, on_episode: Callable[[], None] | None
) -> None:
    features = lerobot_features()
    schema = _schema(features)
    stats = _Stats(features)
    ours = dataset.episodes.to_pylist()
    by_index = {row["episode_index"]: row for row in ours}
    episodes: list[dict] = []
    chunk_index = file_index = 0
    file_bytes = 0
    writer: pq.ParquetWriter | None = None
    try:
        for exported, source_index in enumerate(export_order(dataset)):
            source = dataset.frames.to_table(filter=pc.field("episode_index") == source_index)
            # Rows come in file order, which our writer keeps sorted: sorting (a copy) is rare.
            if np.any(np.diff(source.column("index").to_numpy()) < 0):
                source = source.sort_by("index")
            first = sum(e["length"] for e in episodes)
            table = _episode_table(source, schema, exported, first)
            if writer is not None and file_bytes + table.nbytes > DATA_FILE_SIZE_MB * 2**20:
                writer.close()
                writer, file_bytes = None, 0
                file_index += 1
                if file_index == CHUNKS_SIZE:
                    chunk_index, file_index = chunk_index + 1, 0
            if writer is None:
                path = root / DATA_PATH.format(chunk_index=chunk_index, file_index=file_index)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, schema, compression="snappy")
            writer.write_table(table)
            file_bytes += table.nbytes
            episode_stats = stats.add_episode(source, table)
            episodes.append(
                {
                    "episode_index": exported,
                    "tasks": [task],
                    "length": table.num_rows,
                    "data/chunk_index": chunk_index,
                    "data/file_index": file_index,
                    "dataset_from_index": first,
                    "dataset_to_index": first + table.num_rows,
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                    **{f"humanego/{k}": v for k, v in by_index[source_index].items()},
                    **{
                        f"stats/{name}/{stat}": value
                        for name, per_stat in episode_stats.items()
                        for stat, value in per_stat.items()
                    },
                }
            )
            del source, table
            if on_episode is not None:
                on_episode()
    finally:
        if writer is not None:
            writer.close()
    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(
        pa.Table.from_pylist(episodes), root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    )
    pd.DataFrame({"task_index": [0]}, index=pd.Index([task], name="task")).to_parquet(
        meta / "tasks.parquet"
    )
    (meta / "stats.json").write_text(json.dumps(stats.result(), indent=2))
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": None,  # human demonstrations: no robot recorded them
        "total_episodes": len(episodes),
        "total_frames": sum(e["length"] for e in episodes),
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILE_SIZE_MB,
        "fps": fps,
        "splits": _splits([e["humanego/split"] for e in episodes]),
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=2))
