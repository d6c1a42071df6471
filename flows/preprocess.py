"""The preprocess flow: registered recordings of a task -> one Parquet dataset (DESIGN.md 1, 3).

Per recording: decode -> phases, retarget -> objects -> rows (latching, tokens) -> visual,
each a cached task (tasks/pipeline.py); then one dataset over every recording that got
through. A recording whose stage raises a HumanEgoError (no manipulation phase, hands never
tracked, an object not found) is reported with its reason and left out. Recordings fan out
over the task runner the settings select (HUMANEGO_TASK_RUNNER: threads, Dask or Ray).
"""

from __future__ import annotations

import logging

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture

from flows.service.settings import get_service_settings, task_runner
from schemas.errors import HumanEgoError, StorageError
from schemas.task_specs import OptionalTaskName, get_task_spec
from storage.artefacts import ArtefactStore
from storage.datasets import open_stored_dataset, register_dataset
from storage.registry import Registry
from storage.registry.models import RecordingRow
from storage.settings import get_settings
from tasks.artifacts import artifact_key, dataset_markdown
from tasks.pipeline import (
    STAGES,
    VISUAL,
    ObjectStageParams,
    PreprocessParams,
    PreprocessSummary,
    RowStageParams,
    dataset_task,
    decode_task,
    objects_task,
    phases_task,
    retarget_task,
    rows_task,
    select_recordings,
    visual_task,
)


class _NoTracebackForBadInput(logging.Filter):
    """A stage's HumanEgoError is logged as its one line: tracebacks are for bugs (STYLE.md)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and isinstance(record.exc_info[1], HumanEgoError):
            record.exc_info = None
            record.exc_text = None
        return True


_BAD_INPUT_FILTER = _NoTracebackForBadInput()


def submit_stages(
    recording: RecordingRow, params: PreprocessParams, store: ArtefactStore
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
            if isinstance(error, StorageError):
                raise error  # a full or read-only disk stops the run: no recording's fault
            if isinstance(error, HumanEgoError):
                return str(error)
            if isinstance(error, BaseException):
                raise error  # a bug, not bad input
            return future.state.message or "failed"
    return {stage.name: f.result() for stage, f in zip(STAGES, futures, strict=True)}


@task(name="publish-dataset", cache_policy=NO_CACHE)
def publish_dataset_task(summary: PreprocessSummary) -> None:
    create_markdown_artifact(
        key=artifact_key("dataset", summary.task),
        markdown=dataset_markdown(summary),
        description=f"{summary.episodes} episodes from {len(summary.recordings)} recordings",
    )


@flow(name="preprocess", task_runner=task_runner(get_service_settings()))
def preprocess(
    task: OptionalTaskName = None,
    recording_ids: list[str] | None = None,
    params: PreprocessParams | None = None,
) -> PreprocessSummary:
    """Build (or find) the dataset of a robot task's accepted recordings, or of the recordings
    named (`params`: every stage's parameters; a change reruns that stage and those after it)."""
    logging.getLogger("prefect.task_runs").addFilter(_BAD_INPUT_FILTER)  # once: same object
    params = params or PreprocessParams()
    summary = build_dataset(task, recording_ids, params)
    publish_dataset_task(summary)
    return summary


def build_dataset(
    task: str | None, recording_ids: list[str] | None, params: PreprocessParams
) -> PreprocessSummary:
    logger = get_run_logger()
    settings = get_settings()
    store = ArtefactStore.from_settings(settings)
    with Registry.from_settings(settings) as registry:
        task_name, recordings = select_recordings(registry, task, recording_ids)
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
