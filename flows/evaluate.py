"""The evaluate flow: a trained run (or the scripted oracle) -> N simulated trials of a task
under one condition -> one evaluation in the registry (DESIGN.md 1, 4.6; paper section 4.3).
The work is `sim_eval.evaluate.run_evaluation`; this flow resolves the run, runs the trials and
writes the row.
"""

from __future__ import annotations

from prefect import flow, get_run_logger, task
from tqdm import tqdm

from sim_eval.controller import ControllerParams
from sim_eval.evaluate import AgentSpec, EvalParams, EvaluationSummary, run_evaluation
from sim_eval.frontend import FrontendParams
from storage.evaluations import new_evaluation_id, save_evaluation
from storage.registry import Registry
from storage.registry.models import Evaluation
from storage.settings import get_settings
from storage.training_runs import training_run

ORACLE_RUN_ID = "oracle"


@task(name="simulate-trials")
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


@task(name="register-evaluation")
def register_evaluation_task(
    evaluation_id: str, run_id: str, spec: AgentSpec, params: EvalParams, out_dir: str,
    summary: EvaluationSummary,
) -> dict:  # fmt: skip
    registry = Registry.from_settings(get_settings())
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
    save_evaluation(registry, row)
    out = row.as_row()
    registry.close()
    return out


@flow(name="evaluate")
def evaluate(
    run_id: str = ORACLE_RUN_ID,
    task_name: str = "serve_bread",
    trials: int = 40,
    condition: str = "nominal",
    policy: str = "trained",
    first_seed: int = 0,
    workers: int = 1,
    plan_every: int = 1,
    controller: ControllerParams | None = None,
    frontend: FrontendParams | None = None,
) -> dict:
    """Evaluate a run's policy (or the oracle: policy="oracle") zero-shot on the simulated
    robot, through `controller` and `frontend` (default: their defaults); returns the registry
    row."""
    settings = get_settings()
    if policy == "oracle":
        spec = AgentSpec(kind="oracle")
    else:
        registry = Registry.from_settings(settings)
        run = training_run(registry, run_id)
        registry.close()
        spec = AgentSpec(kind="trained", run_dir=run.run_dir)
    params = EvalParams(
        task=task_name,
        condition=condition,
        trials=trials,
        first_seed=first_seed,
        workers=workers,
        plan_every=plan_every,
        controller=controller or ControllerParams(),
        frontend=frontend or FrontendParams(),
    )
    evaluation_id = new_evaluation_id()
    out_dir = str(settings.path("evals") / evaluation_id)
    summary = simulate_trials_task(spec, params, out_dir)
    row = register_evaluation_task(evaluation_id, run_id, spec, params, out_dir, summary)
    get_run_logger().info(
        "%s: %d/%d (%.1f%%, 95%% CI %.1f-%.1f%%), failures %s", evaluation_id,
        row["successes"], row["trials"], 100 * row["success_rate"], 100 * row["ci_low"],
        100 * row["ci_high"], row["failures"],
    )  # fmt: skip
    return row
