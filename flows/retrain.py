"""Train, evaluate and the nightly retrain-and-evaluate, as served deployment flows.

Each wraps the policy and evaluation areas' flows (flows/train.py, flows/evaluate.py), shows
the results as artifacts, and keeps the leaderboard artifact current. Retrain-and-evaluate:
dataset from every accepted recording -> train -> evaluate per condition -> registry -> best?
"""

from __future__ import annotations

from typing import Literal

from prefect import flow, get_run_logger
from pydantic import BaseModel

from flows.artifacts import publish_evaluations, publish_leaderboard, publish_training
from flows.evaluate import evaluate
from flows.service_flows import preprocess_task
from flows.train import train
from schemas.errors import HumanEgoError
from storage.best_runs import mark_if_best
from storage.evaluations import evaluation
from storage.registry import Registry
from storage.settings import get_settings
from storage.training_runs import training_run

DEFAULT_CONDITIONS = ["nominal"]


class RetrainSummary(BaseModel):
    task: str
    dataset_id: str
    run_id: str
    success_rate: float  # mean over the conditions
    evaluations: list[str]
    best: bool  # this run became the task's best


@flow(name="train-policy")
def train_policy(
    dataset_id: str, profile: str = "cpu-small", overrides: list[str] | None = None
) -> str:
    """Train a policy on a registered dataset (`overrides`: key=value config changes)."""
    run_id = train(dataset_id=dataset_id, profile=profile, overrides=overrides)
    registry = Registry.from_settings(get_settings())
    try:
        publish_training(training_run(registry, run_id))
    finally:
        registry.close()
    return run_id


@flow(name="evaluate-policy")
def evaluate_policy(
    run_id: str,
    task: str = "serve_bread",
    trials: int = 20,
    conditions: list[str] | None = None,
    policy: Literal["trained", "oracle"] = "trained",
) -> list[str]:
    """Evaluate a run on the simulated robot in each condition (default: nominal); returns the
    evaluation ids and refreshes the leaderboard."""
    rows = [
        evaluate(run_id=run_id, task_name=task, trials=trials, condition=c, policy=policy)
        for c in conditions or DEFAULT_CONDITIONS
    ]
    registry = Registry.from_settings(get_settings())
    try:
        publish_evaluations([evaluation(registry, str(r["id"])) for r in rows])
        publish_leaderboard(registry)
    finally:
        registry.close()
    return [str(r["id"]) for r in rows]


@flow(name="retrain-and-evaluate")
def retrain_and_evaluate(
    task: str = "serve_bread",
    profile: str = "cpu-small",
    overrides: list[str] | None = None,
    trials: int = 20,
    conditions: list[str] | None = None,
) -> RetrainSummary:
    """Rebuild the task's dataset from every accepted recording, train, evaluate, and mark the
    run best when its mean success beats the previous best's."""
    built = preprocess_task(task=task)
    if built.dataset_id is None:
        raise HumanEgoError(f"retrain {task}: no dataset, every recording failed: {built.failures}")
    run_id = train_policy(built.dataset_id, profile, overrides)
    evaluation_ids = evaluate_policy(run_id, task, trials, conditions)
    registry = Registry.from_settings(get_settings())
    try:
        rates = [evaluation(registry, e).success_rate for e in evaluation_ids]
        rate = sum(rates) / len(rates)
        best = mark_if_best(registry, task, run_id, rate, evaluation_ids)
        publish_leaderboard(registry)
    finally:
        registry.close()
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
