"""The preprocess flow: registered recordings of a task -> one Parquet dataset (DESIGN.md 1, 3).

Per recording: decode -> phases, retarget -> objects -> rows (latching, tokens) -> visual,
each a cached task (tasks/pipeline.py); then one dataset over every recording that got
through. A recording whose stage raises a HumanEgoError (no manipulation phase, hands never
tracked, an object not found) is reported with its reason and left out.
"""

from __future__ import annotations

import logging

from prefect import flow, get_run_logger
from prefect.futures import PrefectFuture
from prefect.task_runners import ThreadPoolTaskRunner
from pydantic import BaseModel, Field

from schemas.errors import HumanEgoError, NotFoundError
from schemas.task_specs import get_task_spec
from storage.artefacts import ArtefactStore
from storage.datasets import open_stored_dataset, register_dataset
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
    dataset_task,
    decode_task,
    objects_task,
    phases_task,
    retarget_task,
    rows_task,
    visual_task,
)
from tasks.retarget import RetargetParams
from tasks.visual import VisualParams

# Two cores here; recordings fan out over this many threads (DESIGN.md 11: bound the pool).
MAX_WORKERS = 2


class _NoTracebackForBadInput(logging.Filter):
    """A stage's HumanEgoError is logged as its one line: tracebacks are for bugs (STYLE.md)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and isinstance(record.exc_info[1], HumanEgoError):
            record.exc_info = None
            record.exc_text = None
        return True


_BAD_INPUT_FILTER = _NoTracebackForBadInput()


class PreprocessParams(BaseModel, frozen=True):
    """Every stage's parameters (paper defaults); a change reruns that stage and later ones."""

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


def submit_stages(
    recording: Recording, params: PreprocessParams, store: ArtefactStore
) -> list[PrefectFuture]:
    """One recording's stage tasks, in STAGES order, each fed its inputs' futures."""
    spec = get_task_spec(recording.task)
    decode, phases, retarget, objects, rows, visual = (
        store.bind(t)
        for t in (decode_task, phases_task, retarget_task, objects_task, rows_task, visual_task)
    )
    d = decode.submit(recording.id, recording.raw_path, params.decode)
    p = phases.submit(d, params.phases)
    r = retarget.submit(d, params.retarget)
    o = objects.submit(d, p, ObjectStageParams(task_spec=spec, objects=params.objects))
    w = rows.submit(d, p, r, o, RowStageParams(task_spec=spec, rows=params.rows))
    return [d, p, r, o, w, visual.submit(d, o, w, params.visual)]


def stage_keys_or_reason(futures: list[PrefectFuture]) -> dict[str, str] | str:
    """Every stage's artefact key, or the first failing stage's reason (bad input only)."""
    for future in futures:
        future.wait()
        if future.state.is_failed() or future.state.is_crashed():
            error = future.result(raise_on_failure=False)
            if isinstance(error, HumanEgoError):
                return str(error)
            if isinstance(error, BaseException):
                raise error  # a bug, not bad input
            return future.state.message or "failed"
    return {stage.name: f.result() for stage, f in zip(STAGES, futures, strict=True)}


@flow(name="preprocess", task_runner=ThreadPoolTaskRunner(max_workers=MAX_WORKERS))
def preprocess(
    task: str | None = None,
    recording_id: str | None = None,
    params: PreprocessParams | None = None,
) -> PreprocessSummary:
    """Build (or find) the dataset of a task's recordings, or of one recording."""
    logging.getLogger("prefect.task_runs").addFilter(_BAD_INPUT_FILTER)  # once: same object
    logger = get_run_logger()
    params = params or PreprocessParams()
    settings = get_settings()
    store = ArtefactStore.from_settings(settings)
    registry = Registry.from_settings(settings)
    try:
        task_name, recordings = select_recordings(registry, task, recording_id)
        chains = {rec.id: submit_stages(rec, params, store) for rec in recordings}
        keys: dict[str, dict[str, str]] = {}
        failures: dict[str, str] = {}
        for rid, chain in chains.items():
            outcome = stage_keys_or_reason(chain)
            if isinstance(outcome, str):
                logger.warning("recording %s left out: %s", rid, outcome)
                failures[rid] = outcome
            else:
                keys[rid] = outcome
        if not keys:
            return PreprocessSummary(task=task_name, failures=failures)

        datasets = settings.store("datasets")
        build = dataset_task.with_options(
            result_storage=datasets.result_storage(), persist_result=True
        )
        dataset_id = build(
            task_name,
            {rid: k[VISUAL.name] for rid, k in keys.items()},
            keys,
            params.model_dump(mode="json"),
            params.dataset,
        )
        dataset = open_stored_dataset(datasets, dataset_id)
        register_dataset(registry, dataset)
        logger.info(
            "dataset %s: %d episodes, %d frames from %d recordings (%d left out)",
            dataset_id,
            dataset.info.num_episodes,
            dataset.info.num_frames,
            len(keys),
            len(failures),
        )
        return PreprocessSummary(
            task=task_name,
            dataset_id=dataset_id,
            dataset_path=dataset.uri,
            episodes=dataset.info.num_episodes,
            frames=dataset.info.num_frames,
            recordings=sorted(keys),
            failures=failures,
        )
    finally:
        registry.close()
