"""`humanego evaluate` (zero-shot trials on the simulated robot) and `humanego evals`."""

from __future__ import annotations

import typer

from flows.cli_app import command, print_rows
from storage.registry import Registry
from storage.settings import get_settings

EVAL_COLUMNS = ("id", "run_id", "task", "condition", "trials", "successes", "success_rate")


@command("evaluate")
def evaluate_command(
    run: str = typer.Option("oracle", "--run", help="training run id (see `humanego runs`)"),
    task: str = typer.Option("serve_bread", "--task", help="task name"),
    trials: int = typer.Option(40, "--trials", min=1, help="seeded trials"),
    condition: str = typer.Option("nominal", "--condition", help="section 4.3 condition"),
    policy: str = typer.Option("trained", "--policy", help="trained | oracle (scripted)"),
    first_seed: int = typer.Option(0, "--first-seed", help="seeds first_seed .. +trials-1"),
    workers: int = typer.Option(1, "--workers", min=1, help="parallel processes"),
    plan_every: int = typer.Option(
        1, "--plan-every", min=1, help="control cycles per plan (1 = every cycle, paper G.3)"
    ),
    grasp_horizon: int | None = typer.Option(
        None, "--grasp-horizon", min=1, help="chunk steps the any-over-horizon grasp rule reads"
    ),
) -> None:
    """Evaluate a trained policy (or the scripted oracle) on the simulated WidowX AI rig."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from flows.evaluate import evaluate
    from flows.prefect_local import local_prefect
    from sim_eval.evaluate import get_condition

    if policy not in ("trained", "oracle"):
        raise typer.BadParameter("expected trained or oracle", param_hint="--policy")
    get_condition(condition)
    settings = get_settings()
    if policy == "trained":  # a bad run id fails here, before Prefect starts
        from storage.training_runs import training_run

        registry = Registry.from_settings(settings)
        try:
            training_run(registry, run)
        finally:
            registry.close()
    with local_prefect(settings):
        row = evaluate(
            run_id=run,
            task_name=task,
            trials=trials,
            condition=condition,
            policy=policy,
            first_seed=first_seed,
            workers=workers,
            plan_every=plan_every,
            grasp_horizon=grasp_horizon,
        )
    typer.echo(
        f"evaluation {row['id']}: {row['successes']}/{row['trials']} succeeded "
        f"({100 * row['success_rate']:.1f}%, 95% Wilson CI {100 * row['ci_low']:.1f}-"
        f"{100 * row['ci_high']:.1f}%); failures {row['failures']}\n{row['out_dir']}"
    )


@command("evals")
def evals_command(
    as_json: bool = typer.Option(False, "--json", help="print a JSON list and nothing else"),
) -> None:
    """List evaluations."""
    from storage.evaluations import evaluations

    registry = Registry.from_settings(get_settings())
    rows = [row.as_row() for row in evaluations(registry)]
    registry.close()
    print_rows(rows, as_json, EVAL_COLUMNS)
