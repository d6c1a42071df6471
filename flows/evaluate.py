"""The evaluate flow: a trained run (or the scripted oracle) -> N simulated trials of a robot task
under one condition -> one evaluation in the registry (DESIGN.md 1, 4.6; paper section 4.3),
published with a plot of the run's success per condition and the leaderboard of every
evaluated run.

The work is `sim_eval.evaluate.run_evaluation`; its tasks are its own steps (the rule:
tasks/pipeline.py). Every parameter of the trials is one model, `EvalParams`, which the CLI's
`--set` and the deployment's form both fill.
"""

from __future__ import annotations

from typing import Literal

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE
from tqdm import tqdm

from sim_eval.evaluate import AgentSpec, EvalParams, EvaluationSummary, run_evaluation
from storage.best_runs import best_runs
from storage.evaluations import evaluation, evaluations, new_evaluation_id, save_evaluation
from storage.registry import Registry
from storage.registry.models import BestRun, Evaluation
from storage.settings import get_settings
from storage.training_runs import training_run
from tasks.artifacts import artifact_key, evaluation_markdown, evaluation_rows, leaderboard_rows

ORACLE_RUN_ID = "oracle"
PolicyKind = Literal["trained", "oracle"]


@task(name="simulate-trials", cache_policy=NO_CACHE)
def simulate_trials_task(spec: AgentSpec, params: EvalParams, out_dir: str) -> EvaluationSummary:
    from pathlib import Path

    # A progress bar on a terminal (the CLI); none in a served deployment's logs.
    bar = tqdm(
        total=params.trials, desc=f"{params.task}/{params.condition}", unit="trial", disable=None
    )
    logger = get_run_logger()

    def on_trial(result) -> None:
        bar.update(1)
        logger.info("seed %d: %s", result.seed, result.failure_mode or "success")

    try:
        return run_evaluation(spec, params, Path(out_dir), on_trial)
    finally:
        bar.close()


@task(name="register-evaluation", cache_policy=NO_CACHE)
def register_evaluation_task(
    evaluation_id: str, run_id: str, spec: AgentSpec, params: EvalParams, out_dir: str,
    summary: EvaluationSummary,
) -> dict:  # fmt: skip
    row = Evaluation(
        id=evaluation_id,
        run_id=run_id,
        policy=spec.kind,
        task=params.task,
        condition=params.condition,
        seeds=params.seeds,
        trials_detail=[
            {k: v for k, v in vars(t).items() if k != "times_s"} for t in summary.trials
        ],
        trials=len(summary.trials),
        successes=summary.successes,
        success_rate=summary.success_rate,
        ci_low=summary.ci[0],
        ci_high=summary.ci[1],
        failures=summary.failures,
        settings=params.model_dump(
            mode="json",
            include={
                "plan_every": True,
                "controller": True,
                "env": True,
                "frontend": {"object_position": True},
            },
        ),
        out_dir=out_dir,
    )
    with Registry.from_settings(get_settings()) as registry:
        save_evaluation(registry, row)
    return row.as_row()


@task(name="publish-evaluation", cache_policy=NO_CACHE)
def publish_evaluation_task(evaluation_id: str) -> None:
    with Registry.from_settings(get_settings()) as registry:
        row = evaluation(registry, evaluation_id)
        everything, best = evaluations(registry), best_runs(registry)
    create_table_artifact(
        key=artifact_key("evaluation", row.task),
        table=evaluation_rows([row]),
        description=f"simulated evaluation of {row.run_id} ({row.condition})",
    )
    of_run = [e for e in everything if e.run_id == row.run_id]
    create_markdown_artifact(
        key=artifact_key("evaluations", row.run_id),
        markdown=evaluation_markdown(row.run_id, of_run),
        description=f"success per condition of {row.run_id}",
    )
    publish_leaderboard(everything, best)


def publish_leaderboard(everything: list[Evaluation], best: dict[str, BestRun]) -> None:
    create_table_artifact(
        key="leaderboard",
        table=leaderboard_rows(everything, best),
        description="every evaluated run of the registry, by mean success over conditions",
    )


@flow(name="evaluate")
def evaluate(
    run_id: str = ORACLE_RUN_ID,
    policy: PolicyKind = "trained",
    params: EvalParams | None = None,
) -> dict:
    """Evaluate a run's policy (or the scripted oracle: policy="oracle") zero-shot on the
    simulated robot (`params`: robot task, condition, trials, seeds, controller, frontend);
    returns the registry row."""
    settings = get_settings()
    params = params or EvalParams()
    if policy == "oracle":
        spec = AgentSpec(kind="oracle")
    else:
        with Registry.from_settings(settings) as registry:
            spec = AgentSpec(kind="trained", run_dir=training_run(registry, run_id).run_dir)
    evaluation_id = new_evaluation_id()
    out_dir = str(settings.path("evals") / evaluation_id)
    summary = simulate_trials_task(spec, params, out_dir)
    row = register_evaluation_task(evaluation_id, run_id, spec, params, out_dir, summary)
    get_run_logger().info(
        "%s: %d/%d (%.1f%%, 95%% CI %.1f-%.1f%%), failures %s", evaluation_id,
        row["successes"], row["trials"], 100 * row["success_rate"], 100 * row["ci_low"],
        100 * row["ci_high"], row["failures"],
    )  # fmt: skip
    publish_evaluation_task(evaluation_id)
    return row
