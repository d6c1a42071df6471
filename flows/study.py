"""The study flows (issue 35; paper sections 4.2-4.4): each of the paper's figures as one flow.

    data-efficiency  minutes -> demonstrations (synthesised where missing) -> ingest -> preprocess
                     (those recordings) -> train per training seed -> evaluate -> plot
    ablation         the same at the paper's minutes, a training per input or auxiliary variant
    conditions       a run -> evaluate in each condition its task supports -> plot

A point trains and evaluates through the verbs' own flows (train, evaluate), so its run and its
evaluation are ordinary registry rows; the study records each point (storage/studies.py) under a
key of what it trains and evaluates (tasks/study.py). Rerun with the same parameters, a killed
study is the same study: its finished points are read back, a trained but unevaluated point is
only evaluated. A progress artifact counts the finished points; the last task writes the plot
(PNG, SVG), the CSV and a markdown artifact with both.
"""

from __future__ import annotations

from pathlib import Path
from uuid import UUID

from prefect import flow, get_run_logger, task, unmapped
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    update_progress_artifact,
)
from prefect.cache_policies import NO_CACHE
from pydantic import BaseModel, Field
from tqdm import tqdm

from flows.evaluate import evaluate
from flows.ingest import ingest
from flows.preprocess import preprocess
from flows.service.settings import get_service_settings, task_runner
from flows.train import train
from schemas.constants import DEFAULT_TASK
from schemas.errors import HumanEgoError
from sim_eval.evaluate import EvalParams, evaluation_task, wilson_interval
from sim_eval.synth import SynthParams, episode_name, generate_upload
from sim_eval.tasks import SimTaskName, get_task
from storage.datasets import registered_dataset
from storage.registry import Registry
from storage.registry.models import StudyPoint
from storage.settings import get_settings
from storage.studies import (
    Reusable,
    finish_study,
    open_study,
    reusable,
    save_point,
    study,
    study_id,
    study_points,
)
from storage.training_runs import training_run
from tasks.artifacts import artifact_key, study_markdown
from tasks.pipeline import PreprocessParams
from tasks.plots import study_plots
from tasks.policy.config import resolve_config
from tasks.study import (
    PointPlan,
    ablation_plan,
    conditions_plan,
    data_efficiency_plan,
    episodes_for,
    episodes_missing,
    point_key,
    rows_csv,
    summarise,
)

NOMINAL_DEMONSTRATION_S = 21.0  # a default synthetic Serve Bread upload; only sizes batches
STUDIES = "studies"  # <data_dir>/studies/<study id>/ and the synthetic uploads' inbox/


class Demonstrations(BaseModel):
    """Where a study's minutes come from: the uploads `humanego synth --seed SEED` writes
    (synth_<task>_s<SEED>_e<i>, in that order), synthesised where the registry lacks them. The
    names key the stream: an upload registered under one is reused whatever `synth` made it."""

    seed: int = 0
    synth: SynthParams = Field(default_factory=SynthParams)


class Training(BaseModel):
    """How a study's points are trained: the train flow's profile and overrides (the study adds
    each point's variant and `train.seed`), and the data they train on."""

    profile: str = "cpu-small"
    overrides: list[str] = []  # policy config key=value, as `humanego train --set`
    demonstrations: Demonstrations = Field(default_factory=Demonstrations)
    preprocessing: PreprocessParams = Field(default_factory=PreprocessParams)


class StudySummary(BaseModel):
    study_id: str
    kind: str
    task: str
    points: int  # evaluated points
    reused: int  # of them, taken from an earlier run of a point with the same key
    png: str
    svg: str
    csv: str
    rows: list[dict]  # the CSV's rows


# --- demonstrations and datasets ----------------------------------------------------------------


@task(name="registered-demonstrations", cache_policy=NO_CACHE)
def registered_demonstrations_task(task_name: str, seed: int) -> list[tuple[str, float]]:
    """(recording id, duration_s) of the synthetic stream's leading uploads in the registry."""
    with Registry.from_settings(get_settings()) as registry:
        rows = registry.recordings(task=task_name, status="accepted")
    by_name = {r.original_name: r for r in rows}
    found: list[tuple[str, float]] = []
    while (row := by_name.get(episode_name(task_name, seed, len(found)))) is not None:
        found.append((row.id, row.duration_s or 0.0))
    return found


@task(name="synthesise-demonstration", cache_policy=NO_CACHE,
      task_run_name="synthesise {task_name} #{index}")  # fmt: skip
def synthesise_task(task_name: str, seed: int, index: int, inbox: str, params: SynthParams) -> str:
    """One upload of the stream into the studies' inbox, marked complete for ingest; what a
    killed run left of it is replaced."""
    import shutil

    folder = Path(inbox) / task_name
    folder.mkdir(parents=True, exist_ok=True)
    name = episode_name(task_name, seed, index)
    shutil.rmtree(folder / name, ignore_errors=True)
    (folder / f"{name}.done").unlink(missing_ok=True)
    # sim_eval's writer of one complete upload (a hidden folder renamed into place, then its
    # .done marker): private there, used here rather than copied.
    return str(generate_upload(task_name, seed, index, folder, params))


def minutes_dataset(
    task_name: str, minutes: float, source: Demonstrations, params: PreprocessParams
) -> str:
    """The dataset of the stream's first `minutes` of demonstration; uploads are synthesised
    and ingested only where missing, and its stages are cached per recording, so a longer
    point builds only what the shorter ones did not."""
    inbox = str(get_settings().path(STUDIES) / "inbox")
    while True:
        found = registered_demonstrations_task(task_name, source.seed)
        durations = [d for _, d in found]
        missing = episodes_missing(durations, minutes, NOMINAL_DEMONSTRATION_S)
        if not missing:
            break
        get_run_logger().info("%g min: synthesising %d demonstration(s)", minutes, missing)
        indices = range(len(found), len(found) + missing)
        synthesise_task.map(
            task_name, source.seed, indices, unmapped(inbox), unmapped(source.synth)
        ).result()
        if not ingest(inbox=inbox).accepted:
            name = episode_name(task_name, source.seed, len(found))
            raise HumanEgoError(f"study: upload {name} was not accepted (`humanego recordings`)")
    count = episodes_for(durations, minutes)
    built = preprocess(recording_ids=[rid for rid, _ in found[:count]], params=params)
    if built.dataset_id is None:
        raise HumanEgoError(f"study: {minutes:g} min of {task_name}: {built.failures}")
    if built.failures:  # a study of hours goes on; its dataset is that much shorter
        get_run_logger().warning(
            "%g min: %d recording(s) left out of %s: %s", minutes, len(built.failures),
            built.dataset_id, built.failures,
        )  # fmt: skip
    return built.dataset_id


# --- points -------------------------------------------------------------------------------------


@task(name="find-point", cache_policy=NO_CACHE)
def find_point_task(key: str) -> Reusable | None:
    with Registry.from_settings(get_settings()) as registry:
        return reusable(registry, key)


@task(name="record-point", cache_policy=NO_CACHE)
def record_point_task(point: StudyPoint) -> None:
    with Registry.from_settings(get_settings()) as registry:
        save_point(registry, point)


def run_point(
    sid: str, plan: PointPlan, key: str, dataset_id: str | None, run_id: str | None,
    train_args: dict | None, params: EvalParams,
) -> bool:  # fmt: skip
    """Train (with `train_args`, else evaluate `run_id`) and evaluate one point, or take what an
    earlier point with its key finished; True when its evaluation was reused."""
    found = find_point_task(key)
    if found is not None:
        run_id = found.run_id
    elif train_args is not None:
        run_id = train(**train_args)
    point = StudyPoint(study_id=sid, name=plan.name, key=key, group=plan.group,
                       label=plan.label, x=plan.x, seed=plan.seed, dataset_id=dataset_id,
                       run_id=run_id,
                       evaluation_id=None if found is None else found.evaluation_id)  # fmt: skip
    record_point_task(point)  # killed from here on, a rerun keeps the run
    if point.evaluation_id is None:
        point.evaluation_id = str(evaluate(run_id=run_id, params=params)["id"])
        record_point_task(point)
        return False
    return True


# --- the study ----------------------------------------------------------------------------------


@task(name="open-study", cache_policy=NO_CACHE)
def open_study_task(kind: str, task_name: str, params: dict) -> str:
    settings = get_settings()
    sid = study_id(kind, task_name, params)
    with Registry.from_settings(settings) as registry:
        open_study(registry, sid, kind, task_name, params, str(settings.path(STUDIES) / sid))
    return sid


@task(name="fail-study", cache_policy=NO_CACHE)
def fail_study_task(sid: str, error: str) -> None:
    with Registry.from_settings(get_settings()) as registry:
        finish_study(registry, sid, error)


@task(name="publish-study", cache_policy=NO_CACHE)
def publish_study_task(sid: str, title: str, reused: int) -> StudySummary:
    """The plot (PNG, SVG), the CSV and the markdown artifact of the study's points."""
    with Registry.from_settings(get_settings()) as registry:
        row, points = study(registry, sid), study_points(registry, sid)
        rows = summarise(points, wilson_interval)
        png, svg = study_plots(rows, title)
        out = Path(row.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"png": out / "study.png", "svg": out / "study.svg", "csv": out / "study.csv"}
        for suffix, data in (("png", png), ("svg", svg), ("csv", rows_csv(rows).encode())):
            partial = paths[suffix].with_suffix(".partial")
            partial.write_bytes(data)
            partial.replace(paths[suffix])  # atomic: a reader sees the old file or the new
        create_markdown_artifact(
            key=artifact_key("study", sid),
            markdown=study_markdown(title, sid, rows, png, {k: str(p) for k, p in paths.items()}),
            description=title,
        )
        finish_study(registry, sid)
    return StudySummary(
        study_id=sid, kind=row.kind, task=row.task, points=len(points), reused=reused,
        rows=[r.as_row() for r in rows], **{k: str(p) for k, p in paths.items()},
    )  # fmt: skip


def run_study(
    kind: str, task_name: str, params: dict, plans: list[PointPlan], title: str,
    evaluation: EvalParams, training: Training | None = None, run_id: str | None = None,
) -> StudySummary:  # fmt: skip
    """Every point of `plans` in order (trained with `training`, else evaluating `run_id`), a
    progress artifact and a bar counting them, then the plot."""
    sid = open_study_task(kind, task_name, params)
    progress: UUID = create_progress_artifact(
        0.0, key=artifact_key("study-progress", sid), description=f"{title}: points done"
    )
    try:
        reused = run_points(sid, plans, progress, evaluation, training, run_id, task_name)
    except Exception as error:  # a kill cannot be caught: its study stays "running"
        fail_study_task(sid, f"{type(error).__name__}: {error}")
        raise
    summary = publish_study_task(sid, title, reused)
    get_run_logger().info("study %s: %d points (%d reused)", sid, summary.points, reused)
    return summary


def run_points(
    sid: str, plans: list[PointPlan], progress: UUID, evaluation: EvalParams,
    training: Training | None, run_id: str | None, task_name: str,
) -> int:  # fmt: skip
    """Every point in order; how many were reused."""
    datasets: dict[float, str] = {}  # minutes -> dataset id
    reused = 0
    for done, plan in enumerate(tqdm(plans, desc=sid, unit="point", disable=None), start=1):
        dataset_id = config = train_args = None
        if training is not None:
            if plan.minutes not in datasets:
                datasets[plan.minutes] = minutes_dataset(
                    task_name, plan.minutes, training.demonstrations, training.preprocessing
                )
            dataset_id = datasets[plan.minutes]
            overrides = [*training.overrides, *plan.overrides]
            config = resolve_config(training.profile, overrides).model_dump(mode="json")
            train_args = {"dataset_id": dataset_id, "profile": training.profile,
                          "overrides": overrides}  # fmt: skip
        params = evaluation.model_copy(update={"task": task_name, "condition": plan.condition})
        key = point_key(dataset_id, run_id, config, params.model_dump(mode="json"))
        reused += run_point(sid, plan, key, dataset_id, run_id, train_args, params)
        update_progress_artifact(progress, 100.0 * done / len(plans))
    return reused


def _evaluation(task_name: str, evaluation: EvalParams | None) -> EvalParams:
    """The study's evaluation settings on its task; an unknown task or condition fails here,
    before anything runs."""
    evaluation = (evaluation or EvalParams()).model_copy(update={"task": task_name})
    evaluation_task(evaluation)
    return evaluation


def _trials(evaluation: EvalParams) -> str:
    last = evaluation.first_seed + evaluation.trials - 1
    return f"{evaluation.trials} trials per point (seeds {evaluation.first_seed}-{last})"


_RUNNER = task_runner(get_service_settings())  # synthesis fans out over it, as preprocessing


@flow(name="study-data-efficiency", task_runner=_RUNNER)
def data_efficiency_study(
    task: SimTaskName = DEFAULT_TASK,
    minutes: tuple[float, ...] = (4.0, 8.0, 15.0, 30.0),
    seeds: int = 3,
    training: Training | None = None,
    evaluation: EvalParams | None = None,
) -> StudySummary:
    """Success against minutes of human demonstration (paper 4.2, its data-efficiency figure):
    per minutes, a dataset of that many minutes, `seeds` trainings (train.seed 0..) and their
    evaluations; the plot pools the trials over training seeds."""
    evaluation, training = _evaluation(task, evaluation), training or Training()
    resolve_config(training.profile, training.overrides)  # a bad override fails here
    params = {"minutes": sorted(minutes), "seeds": seeds,
              "training": training.model_dump(mode="json"),
              "evaluation": evaluation.model_dump(mode="json")}  # fmt: skip
    title = f"Data efficiency: {task}\n{seeds} training seed(s), {_trials(evaluation)}"
    plans = data_efficiency_plan(minutes, seeds)
    return run_study("data-efficiency", task, params, plans, title, evaluation, training)


@flow(name="study-ablation", task_runner=_RUNNER)
def ablation_study(
    task: SimTaskName = DEFAULT_TASK,
    representation_minutes: float = 30.0,
    auxiliary_minutes: float = 15.0,
    seeds: int = 1,
    training: Training | None = None,
    evaluation: EvalParams | None = None,
) -> StudySummary:
    """The paper's section 4.4: the representation study (image only, ICT only, both) at
    `representation_minutes` and the auxiliary study (no head, each head alone, all three) at
    `auxiliary_minutes`, each variant trained `seeds` times and evaluated."""
    evaluation, training = _evaluation(task, evaluation), training or Training()
    resolve_config(training.profile, training.overrides)  # a bad override fails here
    params = {"representation_minutes": representation_minutes, "seeds": seeds,
              "auxiliary_minutes": auxiliary_minutes, "training": training.model_dump(mode="json"),
              "evaluation": evaluation.model_dump(mode="json")}  # fmt: skip
    title = f"Ablations: {task}\n{seeds} training seed(s), {_trials(evaluation)}"
    plans = ablation_plan(representation_minutes, auxiliary_minutes, seeds)
    return run_study("ablation", task, params, plans, title, evaluation, training)


@flow(name="study-conditions", task_runner=_RUNNER)
def conditions_study(run_id: str, evaluation: EvalParams | None = None) -> StudySummary:
    """A run's success under each evaluation condition its task supports (paper 4.3), the
    nominal one first and drawn as a line beside the others."""
    with Registry.from_settings(get_settings()) as registry:
        task_name = registered_dataset(registry, training_run(registry, run_id).dataset_id).task
    evaluation = _evaluation(task_name, evaluation)
    params = {"run_id": run_id, "evaluation": evaluation.model_dump(mode="json")}
    title = f"Conditions: {run_id} on {task_name}\n{_trials(evaluation)}"
    plans = conditions_plan(get_task(task_name).conditions)
    return run_study("conditions", task_name, params, plans, title, evaluation, run_id=run_id)
