"""The preprocess flow: registered recordings of a task -> one Parquet dataset (DESIGN.md 1, 3).

Per recording: decode -> phases, retarget -> objects -> rows (latching, tokens) -> visual,
each a cached task (tasks/pipeline.py); then one dataset over every recording that got
through. A recording whose stage raises a HumanEgoError (no manipulation phase, hands never
tracked, an object not found) is reported with its reason and left out.
"""

from __future__ import annotations

from prefect import flow, get_run_logger
from prefect.futures import PrefectFuture
from prefect.task_runners import ThreadPoolTaskRunner
from pydantic import BaseModel, Field

from schemas.errors import HumanEgoError, NotFoundError
from schemas.task_specs import get_task_spec
from storage.artefacts import ArtefactStore
from storage.datasets import open_dataset, register_dataset
from storage.registry import Registry
from storage.registry.models import Recording
from storage.settings import get_settings
from tasks.decode import DecodeParams
from tasks.objects import ObjectParams
from tasks.phases import PhaseParams
from tasks.pipeline import (
    STAGES,
    VISUAL,
    DatasetParams,
    ObjectStageParams,
    RowParams,
    RowStageParams,
    VisualStageParams,
    dataset_task,
    decode_task,
    objects_task,
    phases_task,
    retarget_task,
    rows_task,
    visual_task,
)
from tasks.retarget import RetargetParams

# Two cores here; recordings fan out over this many threads (DESIGN.md 11: bound the pool).
MAX_WORKERS = 2


class PreprocessParams(BaseModel, frozen=True):
    """Every stage's parameters (paper defaults); a change reruns that stage and later ones."""

    decode: DecodeParams = Field(default_factory=DecodeParams)
    phases: PhaseParams = Field(default_factory=PhaseParams)
    retarget: RetargetParams = Field(default_factory=RetargetParams)
    objects: ObjectParams = Field(default_factory=ObjectParams)
    rows: RowParams = Field(default_factory=RowParams)
    visual: VisualStageParams = Field(default_factory=VisualStageParams)
    dataset: DatasetParams = Field(default_factory=DatasetParams)


class PreprocessSummary(BaseModel):
    task: str
    dataset_id: str | None
    dataset_path: str | None
    episodes: int
    frames: int
    recordings: list[str]  # the recordings in the dataset
    failures: dict[str, str]  # recording id -> reason it was left out


def select_recordings(
    registry: Registry, task: str | None, recording_id: str | None
) -> tuple[str, list[Recording]]:
    """The accepted recordings of a task, or the one recording asked for."""
    if (task is None) == (recording_id is None):
        raise HumanEgoError("preprocess: give exactly one of --task or --recording")
    if recording_id is not None:
        row = registry.recording(recording_id)
        if row is None:
            raise NotFoundError(f"recording {recording_id!r}: not in the registry")
        if row.status != "accepted":
            raise HumanEgoError(f"recording {recording_id!r}: {row.status} ({row.error})")
        return row.task, [row]
    get_task_spec(task)
    rows = registry.recordings(task=task, status="accepted")
    if not rows:
        raise NotFoundError(f"task {task!r}: no accepted recordings in the registry")
    return task, rows


def _reason(futures: list[PrefectFuture]) -> str | None:
    """The first stage failure of a recording's chain, or None when all completed."""
    for future in futures:
        future.wait()
        if future.state.is_failed() or future.state.is_crashed():
            error = future.result(raise_on_failure=False)
            if isinstance(error, HumanEgoError):
                return str(error)
            if isinstance(error, BaseException):
                raise error
            return future.state.message or "failed"
    return None


@flow(name="preprocess", task_runner=ThreadPoolTaskRunner(max_workers=MAX_WORKERS))
def preprocess(
    task: str | None = None,
    recording_id: str | None = None,
    params: PreprocessParams | None = None,
) -> PreprocessSummary:
    """Build (or find) the dataset of a task's recordings, or of one recording."""
    logger = get_run_logger()
    params = params or PreprocessParams()
    settings = get_settings()
    registry = Registry.from_settings(settings)
    try:
        task_name, recordings = select_recordings(registry, task, recording_id)
        spec = get_task_spec(task_name)
        store = ArtefactStore.from_settings(settings)
        decode, phases, retarget = (
            store.bind(t) for t in (decode_task, phases_task, retarget_task)
        )
        objects, rows, visual = (store.bind(t) for t in (objects_task, rows_task, visual_task))
        object_params = ObjectStageParams(task_spec=spec, objects=params.objects)
        row_params = RowStageParams(task_spec=spec, rows=params.rows)

        chains: dict[str, list[PrefectFuture]] = {}
        for recording in recordings:
            d = decode.submit(recording.id, recording.raw_path, params.decode)
            p = phases.submit(d, params.phases)
            r = retarget.submit(d, params.retarget)
            o = objects.submit(d, p, object_params)
            w = rows.submit(d, p, r, o, row_params)
            chains[recording.id] = [d, p, r, o, w, visual.submit(d, o, w, params.visual)]

        failures: dict[str, str] = {}
        keys: dict[str, dict[str, str]] = {}
        for recording_id_, chain in chains.items():
            reason = _reason(chain)
            if reason is not None:
                failures[recording_id_] = reason
                logger.warning("recording %s left out: %s", recording_id_, reason)
                continue
            keys[recording_id_] = {s.name: f.result() for s, f in zip(STAGES, chain, strict=True)}
        if not keys:
            return PreprocessSummary(
                task=task_name,
                dataset_id=None,
                dataset_path=None,
                episodes=0,
                frames=0,
                recordings=[],
                failures=failures,
            )

        dataset = dataset_task.with_options(
            result_storage=settings.path("datasets"), persist_result=True
        )
        dataset_id = dataset(
            task_name,
            {rid: k[VISUAL.name] for rid, k in keys.items()},
            keys,
            params.model_dump(mode="json"),
            params.dataset,
        )
        opened = open_dataset(settings.path("datasets") / dataset_id)
        register_dataset(registry, opened)
        logger.info(
            "dataset %s: %d episodes, %d frames from %d recordings (%d left out)",
            dataset_id,
            opened.info.num_episodes,
            opened.info.num_frames,
            len(keys),
            len(failures),
        )
        return PreprocessSummary(
            task=task_name,
            dataset_id=dataset_id,
            dataset_path=str(opened.path),
            episodes=opened.info.num_episodes,
            frames=opened.info.num_frames,
            recordings=sorted(keys),
            failures=failures,
        )
    finally:
        registry.close()
