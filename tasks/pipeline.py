"""The preprocessing stages as cached Prefect tasks (DESIGN.md 3): load inputs, call, write.

Stage graph per recording (an arrow: the artefact key passed on), then one dataset:

    recording -> decode -> phases -> objects
                 decode -> retarget
                 decode, phases, retarget, objects -> rows (latching, tokens, actions)
                 decode, objects, rows -> visual (arm inpainted, gripper drawn)
    every recording's rows and visual -> dataset

Each task returns its artefact key; its Prefect cache key is that artefact key (storage/
artefacts.py), so an unchanged rerun is all cache hits and a changed parameter reruns only its
stage and those downstream of it. Every task is idempotent: an artefact already on disk (a
killed run, a lost Prefect record) is reused, not rebuilt.

Where Prefect tasks live (one rule for the project): a cached stage is a task here, beside its
loader; every other task is a step of exactly one flow and lives in that flow's module
(flows/<verb>.py), just above the flow. Either way a task is a few lines over a pure function
that tests call directly.
"""

from __future__ import annotations

import itertools
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from prefect import task
from pydantic import BaseModel, Field

from schemas.constants import PALM_CENTER
from schemas.errors import HumanEgoError, NotFoundError, StageError
from schemas.task_specs import TaskSpec, get_task_spec
from storage.artefacts import ArtefactStore, StageSpec
from storage.cache_policies import ArtefactCachePolicy, DatasetCachePolicy
from storage.datasets import DatasetWriter, EpisodeMeta, dataset_id
from storage.registry import Registry
from storage.registry.models import RecordingRow
from storage.settings import get_settings
from tasks.dataset import (
    ROWS_VERSION,
    EpisodeRows,
    RowParams,
    SplitParams,
    episode_rows,
    frame_columns,
    latch_recording,
    split_recordings,
)
from tasks.decode import (
    DECODE_VERSION,
    FRAMES_PER_GROUP,
    DecodedRecording,
    DecodeParams,
    encode_jpeg,
    write_decoded,
)
from tasks.objects import ObjectParams, localize_objects, select_sweep_frames
from tasks.phases import PHASES_VERSION, PhaseParams, PhaseResult, detect_phases
from tasks.recordings import open_recording
from tasks.retarget import RETARGET_VERSION, RetargetParams, RetargetResult, retarget_hands
from tasks.visual import VisualParams, episode_visual_frames

log = logging.getLogger(__name__)

OBJECTS_VERSION = "2"
VISUAL_VERSION = "1"

DECODE = StageSpec("decode", DECODE_VERSION, ("recording_id",))
PHASES = StageSpec("phases", PHASES_VERSION, ("decode_key",))
RETARGET = StageSpec("retarget", RETARGET_VERSION, ("decode_key",))
OBJECTS = StageSpec("objects", OBJECTS_VERSION, ("decode_key", "phases_key"))
ROWS = StageSpec("rows", ROWS_VERSION, ("decode_key", "phases_key", "retarget_key", "objects_key"))
VISUAL = StageSpec("visual", VISUAL_VERSION, ("decode_key", "objects_key", "rows_key"))
VISUAL_IMAGES = "images.parquet"
STAGES = (DECODE, PHASES, RETARGET, OBJECTS, ROWS, VISUAL)


class ObjectStageParams(BaseModel, frozen=True):
    """The objects stage depends on the task spec's objects too (their appearance hints)."""

    task_spec: TaskSpec
    objects: ObjectParams = Field(default_factory=ObjectParams)


class RowStageParams(BaseModel, frozen=True):
    task_spec: TaskSpec
    rows: RowParams = Field(default_factory=RowParams)


def _build(stage: StageSpec, key: str, write: Callable[[Path], None]) -> str:
    store = ArtefactStore.from_settings()
    if store.exists(stage.name, key):
        log.info("%s %s: artefact exists, reused", stage.name, key[:12])
        return key
    with store.write(stage.name, key) as folder:
        write(folder)
    return key


def artefact_path(stage: StageSpec, key: str) -> Path:
    return ArtefactStore.from_settings().path(stage.name, key)


# --- decode -------------------------------------------------------------------------------------


@task(name="decode", cache_policy=ArtefactCachePolicy(stage=DECODE))
def decode_task(recording_id: str, recording_path: str, params: DecodeParams) -> str:
    key = DECODE.key(params, recording_id=recording_id)
    return _build(
        DECODE,
        key,
        lambda folder: write_decoded(
            open_recording(get_settings().store("raw").local_path(recording_path)), params, folder
        ),
    )


def load_decoded(decode_key: str) -> DecodedRecording:
    return DecodedRecording(artefact_path(DECODE, decode_key))


# --- phases -------------------------------------------------------------------------------------


@task(name="phases", cache_policy=ArtefactCachePolicy(stage=PHASES))
def phases_task(decode_key: str, params: PhaseParams) -> str:
    def write(folder: Path) -> None:
        arrays = load_decoded(decode_key).arrays
        # The palm centre is the robust per-hand point phase detection asks for (E.2).
        palms = np.where(arrays.valid[..., None], arrays.landmarks_world[:, :, PALM_CENTER], np.nan)
        result = detect_phases(arrays.timestamps_ns, arrays.T_world_device, palms, params)
        if not result.episodes:
            raise StageError("phases: no manipulation phase (no MANIP or FINISHED frames)")
        np.savez(
            folder / "phases.npz",
            modes=result.modes,
            episodes=np.asarray(result.episodes, np.int64).reshape(-1, 2),
        )

    return _build(PHASES, PHASES.key(params, decode_key=decode_key), write)


def load_phases(phases_key: str) -> PhaseResult:
    with np.load(artefact_path(PHASES, phases_key) / "phases.npz") as data:
        episodes = [(int(a), int(b)) for a, b in data["episodes"]]
        return PhaseResult(modes=data["modes"], episodes=episodes)


# --- retarget -----------------------------------------------------------------------------------


@task(name="retarget", cache_policy=ArtefactCachePolicy(stage=RETARGET))
def retarget_task(decode_key: str, params: RetargetParams) -> str:
    def write(folder: Path) -> None:
        arrays = load_decoded(decode_key).arrays
        result = retarget_hands(arrays.landmarks_world, arrays.confidence, arrays.valid, params)
        if not result.valid.any():
            raise StageError("retarget: the hands are never tracked with enough confidence")
        np.savez(
            folder / "retarget.npz",
            T_world_ee=result.T_world_ee,
            grasp=result.grasp,
            grasp_closed=result.grasp_closed,
            valid=result.valid,
        )

    return _build(RETARGET, RETARGET.key(params, decode_key=decode_key), write)


def load_retarget(retarget_key: str) -> RetargetResult:
    with np.load(artefact_path(RETARGET, retarget_key) / "retarget.npz") as data:
        return RetargetResult(**{k: data[k] for k in data.files})


# --- objects ------------------------------------------------------------------------------------


@task(name="objects", cache_policy=ArtefactCachePolicy(stage=OBJECTS))
def objects_task(decode_key: str, phases_key: str, params: ObjectStageParams) -> str:
    """Object world poses from the scene sweep before the first manipulation frame (E.1)."""

    def write(folder: Path) -> None:
        decoded = load_decoded(decode_key)
        arrays = decoded.arrays
        first = load_phases(phases_key).episodes[0][0]
        sweep = select_sweep_frames(
            arrays.timestamps_ns, arrays.T_world_camera, first, params.objects.sweep
        )
        estimates = localize_objects(
            decoded.iter_images_at(sweep),
            decoded.camera.K,
            arrays.T_world_camera[sweep],
            params.task_spec,
            params.objects,
        )
        T_world_objects = np.stack([e.T_world_obj for e in estimates])
        points_world = np.full(
            (len(estimates), max(len(e.points_world) for e in estimates), 3), np.nan
        )
        for i, e in enumerate(estimates):
            points_world[i, : len(e.points_world)] = e.points_world
        np.savez(
            folder / "objects.npz",
            T_world_objects=T_world_objects,
            points_world=points_world,  # (M, P, 3) kept keypoints, NaN-padded
            sweep_frames=np.asarray(sweep, np.int64),
        )
        report = {
            e.name: {
                "position_world": e.T_world_obj[:3, 3].tolist(),
                "reprojection_error_px": e.reprojection_error_px,
                "num_views": e.num_views,
                "num_points": len(e.points_world),
            }
            for e in estimates
        }
        (folder / "objects.json").write_text(json.dumps(report, indent=2))

    key = OBJECTS.key(params, decode_key=decode_key, phases_key=phases_key)
    return _build(OBJECTS, key, write)


@dataclass(frozen=True)
class ObjectSweep:
    T_world_objects: np.ndarray  # (M, 4, 4) task-spec order
    points_world: np.ndarray  # (M, P, 3) triangulated keypoints, NaN-padded
    sweep_frames: np.ndarray  # (S,) the sweep's frame indices, in sweep order


def load_objects(objects_key: str) -> ObjectSweep:
    with np.load(artefact_path(OBJECTS, objects_key) / "objects.npz") as data:
        return ObjectSweep(**{k: data[k] for k in data.files})


# --- rows (latching, tokens, actions, 2D trace) -------------------------------------------------


@task(name="rows", cache_policy=ArtefactCachePolicy(stage=ROWS))
def rows_task(
    decode_key: str, phases_key: str, retarget_key: str, objects_key: str, params: RowStageParams
) -> str:
    def write(folder: Path) -> None:
        decoded = load_decoded(decode_key)
        gripper = load_retarget(retarget_key)
        episodes = load_phases(phases_key).episodes
        T_world_objects, anchors = latch_recording(
            episodes[0][0],
            gripper,
            load_objects(objects_key).T_world_objects,
            params.task_spec,
            params.rows,
        )
        for i, (first, last) in enumerate(episodes):
            rows = episode_rows(
                first,
                last,
                decoded.arrays,
                decoded.camera,
                gripper,
                T_world_objects,
                anchors,
                params.task_spec,
            )
            rows.save(folder / f"episode-{i:04d}.npz")

    key = ROWS.key(
        params,
        decode_key=decode_key,
        phases_key=phases_key,
        retarget_key=retarget_key,
        objects_key=objects_key,
    )
    return _build(ROWS, key, write)


def load_rows(rows_key: str) -> list[EpisodeRows]:
    folder = artefact_path(ROWS, rows_key)
    return [EpisodeRows.load(p) for p in sorted(folder.glob("episode-*.npz"))]


# --- visual (arm removed, virtual gripper and object keypoints drawn) ---------------------------


_IMAGES_SCHEMA = pa.schema(
    [
        pa.field("episode", pa.int64()),
        pa.field("frame_index", pa.int64()),
        pa.field("jpeg", pa.binary()),
    ]
)


@task(name="visual", cache_policy=ArtefactCachePolicy(stage=VISUAL))
def visual_task(decode_key: str, objects_key: str, rows_key: str, params: VisualParams) -> str:
    """Policy images of every kept frame (paper 3.2), one Parquet file of JPEGs."""

    def write(folder: Path) -> None:
        decoded = load_decoded(decode_key)
        sweep = load_objects(objects_key).sweep_frames
        with pq.ParquetWriter(folder / VISUAL_IMAGES, _IMAGES_SCHEMA) as writer:
            for episode, rows in enumerate(load_rows(rows_key)):
                frames = episode_visual_frames(decoded, rows, sweep, params)
                jpegs = (encode_jpeg(f.rendered, params.jpeg_quality) for f in frames)
                for start in range(0, rows.length, FRAMES_PER_GROUP):
                    chunk = list(itertools.islice(jpegs, FRAMES_PER_GROUP))
                    first = rows.first_frame + start
                    table = {
                        "episode": [episode] * len(chunk),
                        "frame_index": list(range(first, first + len(chunk))),
                        "jpeg": chunk,
                    }
                    writer.write_table(pa.table(table, schema=_IMAGES_SCHEMA))

    key = VISUAL.key(params, decode_key=decode_key, objects_key=objects_key, rows_key=rows_key)
    return _build(VISUAL, key, write)


def load_visual_jpeg(visual_key: str, episode: int) -> list[bytes]:
    """The policy images (JPEG) of one episode's kept frames, in frame order."""
    table = pq.read_table(
        artefact_path(VISUAL, visual_key) / VISUAL_IMAGES,
        columns=["jpeg"],
        filters=[("episode", "=", episode)],
    )
    return table["jpeg"].to_pylist()


# --- dataset ------------------------------------------------------------------------------------


class DatasetParams(BaseModel, frozen=True):
    split: SplitParams = Field(default_factory=SplitParams)


@task(name="dataset", cache_policy=DatasetCachePolicy())
def dataset_task(
    task_name: str,
    recording_keys: dict[str, str],
    stage_keys: dict[str, dict[str, str]],
    stage_params: dict[str, dict],
    params: DatasetParams,
) -> str:
    """Write the Parquet dataset of the recordings; returns its id (content-addressed).

    `recording_keys` maps each recording to its last stage's (visual) key, which determines
    everything else; `stage_keys` holds every stage's key per recording.
    """
    datasets = get_settings().store("datasets")
    ds_id = dataset_id(task_name, recording_keys, params)
    if datasets.complete(ds_id):
        log.info("dataset %s exists, reused", ds_id)
        return ds_id
    splits = split_recordings(list(recording_keys), params.split)
    frame_dt_ns: list[np.ndarray] = []
    with DatasetWriter(datasets, ds_id) as writer:
        for recording_id in sorted(recording_keys):
            keys = stage_keys[recording_id]
            decoded = load_decoded(keys[DECODE.name])
            frame_dt_ns.append(np.diff(decoded.arrays.timestamps_ns))
            for episode, rows in enumerate(load_rows(keys[ROWS.name])):
                meta = EpisodeMeta(
                    recording_id=recording_id,
                    first_frame=rows.first_frame,
                    last_frame=rows.last_frame,
                    split=splits[recording_id],
                    T_world_ref=rows.T_world_ref,
                    intrinsics=decoded.camera.intrinsics,
                )
                images = load_visual_jpeg(keys[VISUAL.name], episode)
                writer.add_episode(meta, frame_columns(rows, images))
        fps = 1e9 / float(np.median(np.concatenate(frame_dt_ns)))
        flat_keys = {
            f"{rid}/{stage}": key for rid, k in stage_keys.items() for stage, key in k.items()
        }
        writer.finish(task_name, sorted(recording_keys), flat_keys, stage_params, fps)
    return ds_id


# --- the whole chain ----------------------------------------------------------------------------


class PreprocessParams(BaseModel, frozen=True):
    """Every stage's parameters (paper defaults); a change reruns that stage and later ones.

    `humanego preprocess --set retarget.closed_below=0.6` sets one (schemas/overrides.py).
    """

    decode: DecodeParams = Field(default_factory=DecodeParams)
    phases: PhaseParams = Field(default_factory=PhaseParams)
    retarget: RetargetParams = Field(default_factory=RetargetParams)
    objects: ObjectParams = Field(default_factory=ObjectParams)
    rows: RowParams = Field(default_factory=RowParams)
    visual: VisualParams = Field(default_factory=VisualParams)
    dataset: DatasetParams = Field(default_factory=DatasetParams)


class PreprocessSummary(BaseModel):
    task: str
    dataset_id: str | None = None  # None when every recording failed
    dataset_path: str | None = None
    episodes: int = 0
    frames: int = 0
    recordings: list[str] = []  # the recordings in the dataset
    failures: dict[str, str] = {}  # recording id -> reason it was left out


def select_recordings(
    registry: Registry, task: str | None, recording_ids: list[str] | None
) -> tuple[str, list[RecordingRow]]:
    """The accepted recordings of a task, or the ones asked for (all of one task)."""
    if (task is None) == (not recording_ids):
        raise HumanEgoError("preprocess: give exactly one of --task or --recording")
    if recording_ids:
        rows = []
        for recording_id in recording_ids:
            row = registry.recording(recording_id)
            if row is None:
                raise NotFoundError(f"recording {recording_id!r}: not in the registry")
            if row.status != "accepted":
                raise HumanEgoError(f"recording {recording_id!r}: {row.status} ({row.error})")
            rows.append(row)
        if len({row.task for row in rows}) > 1:
            tasks = ", ".join(sorted({row.task for row in rows}))
            raise HumanEgoError(f"preprocess: the recordings are of several tasks ({tasks})")
        return rows[0].task, rows
    get_task_spec(task)
    rows = registry.recordings(task=task, status="accepted")
    if not rows:
        raise NotFoundError(f"task {task!r}: no accepted recordings in the registry")
    return task, rows
