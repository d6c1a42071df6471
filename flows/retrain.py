"""The nightly retrain-and-evaluate flow (DESIGN.md 1, 5): the robot task's dataset from every
accepted recording -> train -> evaluate in each condition -> registry -> the task's best run?

It composes the verbs' own flows (each publishes its artifacts) and adds one step of its own:
marking the best run, and the leaderboard that shows it.
"""

from __future__ import annotations

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from pydantic import BaseModel

from flows.evaluate import evaluate, publish_leaderboard
from flows.preprocess import preprocess
from flows.train import train
from schemas.constants import DEFAULT_TASK
from schemas.errors import HumanEgoError
from sim_eval.evaluate import EvalParams
from sim_eval.tasks import SimTaskName
from storage.best_runs import best_runs, mark_if_best
from storage.evaluations import evaluation, evaluations
from storage.registry import Registry
from storage.settings import get_settings


class RetrainSummary(BaseModel):
    task: str
    dataset_id: str
    run_id: str
    success_rate: float  # mean over the conditions
    evaluations: list[str]
    best: bool  # this run became the task's best


@task(name="mark-best", cache_policy=NO_CACHE)
def mark_best_task(task_name: str, run_id: str, evaluation_ids: list[str]) -> tuple[float, bool]:
    """The run's mean success over the conditions, and whether it became the task's best."""
    with Registry.from_settings(get_settings()) as registry:
        rates = [evaluation(registry, e).success_rate for e in evaluation_ids]
        rate = sum(rates) / len(rates)
        best = mark_if_best(registry, task_name, run_id, rate, evaluation_ids)
        publish_leaderboard(evaluations(registry), best_runs(registry))
    return rate, best


@flow(name="retrain-and-evaluate")
def retrain_and_evaluate(
    task: SimTaskName = DEFAULT_TASK,
    profile: str = "cpu-small",
    overrides: list[str] | None = None,
    conditions: list[str] | None = None,
    evaluation: EvalParams | None = None,
) -> RetrainSummary:
    """Rebuild the task's dataset from every accepted recording, train (`overrides`: config
    key=value), evaluate in each condition (default: `evaluation`'s own), and mark the run best
    when its mean success beats the previous best's."""
    built = preprocess(task=task)
    if built.dataset_id is None:
        raise HumanEgoError(f"retrain {task}: no dataset, every recording failed: {built.failures}")
    run_id = train(dataset_id=built.dataset_id, profile=profile, overrides=overrides)
    base = (evaluation or EvalParams()).model_copy(update={"task": task})
    rows = [
        evaluate(run_id=run_id, params=base.model_copy(update={"condition": c}))
        for c in conditions or [base.condition]
    ]
    evaluation_ids = [str(r["id"]) for r in rows]
    rate, best = mark_best_task(task, run_id, evaluation_ids)
    get_run_logger().info(
        "run %s: mean success %.3f%s", run_id, rate, " (new best)" if best else ""
    )
    return RetrainSummary(
        task=task,
        dataset_id=built.dataset_id,
        run_id=run_id,
        success_rate=rate,
        evaluations=evaluation_ids,
        best=best,
    )
