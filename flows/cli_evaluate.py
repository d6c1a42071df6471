"""`humanego evaluate` (zero-shot trials on the simulated robot) and `humanego evals`."""

from __future__ import annotations

from typing import get_args

import typer

from flows.cli_app import command, print_rows
from schemas.constants import CHUNK_SIZE
from sim_eval.controller import GRASP_HORIZON, LOOK_AHEAD, MAX_STEP_RAD, ControllerParams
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
    grasp_horizon: int = typer.Option(
        GRASP_HORIZON,
        "--grasp-horizon",
        min=1,
        max=CHUNK_SIZE,
        help=f"chunk steps the any-over-horizon grasp rule reads ({CHUNK_SIZE}: the paper's)",
    ),
    look_ahead: int = typer.Option(
        LOOK_AHEAD,
        "--look-ahead",
        min=0,
        max=CHUNK_SIZE - 1,
        help=f"chunk step the first executed waypoint is read from ({LOOK_AHEAD}: the paper's)",
    ),
    max_step_rad: float = typer.Option(
        MAX_STEP_RAD,
        "--max-step-rad",
        min=1e-6,
        help="safety cage: most rotation per cycle, radians (the paper's: 0.02)",
    ),
    independent_cage: bool = typer.Option(
        False,
        "--independent-cage",
        help="cut position and rotation steps separately in the safety cage (default: together)",
    ),
    close_gate: bool = typer.Option(
        True,
        "--close-gate/--no-close-gate",
        help="hold a planned close until the arm reaches the plan's close pose or stops "
        "(--no-close-gate: the paper's any-over-horizon rule alone)",
    ),
    release_gate: bool = typer.Option(
        True,
        "--release-gate/--no-release-gate",
        help="open a held arm whose plan releases later in the chunk once it has stopped "
        "(--no-release-gate: the executed step's grasp alone)",
    ),
    object_position: str = typer.Option(
        "extent_centre",
        "--object-position",
        help="lifted objects' position: extent_centre | keypoint_centroid (the training estimator)",
    ),
) -> None:
    """Evaluate a trained policy (or the scripted oracle) on the simulated WidowX AI rig."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from flows.evaluate import evaluate
    from flows.prefect_local import local_prefect
    from sim_eval.evaluate import get_condition
    from sim_eval.frontend import FrontendParams, ObjectPosition

    if policy not in ("trained", "oracle"):
        raise typer.BadParameter("expected trained or oracle", param_hint="--policy")
    if object_position not in get_args(ObjectPosition):
        expected = " or ".join(get_args(ObjectPosition))
        raise typer.BadParameter(f"expected {expected}", param_hint="--object-position")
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
            controller=ControllerParams(
                grasp_horizon=grasp_horizon,
                couple_cage=not independent_cage,
                look_ahead=look_ahead,
                max_step_rad=max_step_rad,
                close_gate=close_gate,
                release_gate=release_gate,
            ),
            frontend=FrontendParams(object_position=object_position),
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


@command("probe")
def probe_command(
    run: str = typer.Option(..., "--run", help="training run id (see `humanego runs`)"),
    seed: int = typer.Option(0, "--seed", help="trial seed"),
    plan_every: int = typer.Option(3, "--plan-every", min=1, help="control cycles per plan"),
) -> None:
    """Probe a trained policy open-loop along the scripted oracle's rollout: its predicted
    grasp and motion where the truth is known, and where each grasp rule would close."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from pathlib import Path

    from sim_eval.evaluate import EvalParams
    from sim_eval.probe import grasp_rule_fires, probe_policy, write_probe
    from storage.training_runs import training_run
    from tasks.policy.inference import Policy

    registry = Registry.from_settings(get_settings())
    try:
        run_dir = Path(training_run(registry, run).run_dir)
    finally:
        registry.close()
    params = EvalParams(plan_every=plan_every)
    rows, outcome = probe_policy(Policy.load(run_dir), seed, params)
    csv_path, png_path = write_probe(rows, run_dir / "probe", seed)
    closes = next((r for r in rows if r.oracle_closed), None)
    if closes is not None:
        distance = 100 * closes.bread_distance_m
        typer.echo(f"oracle closes at {closes.time_s:.1f} s, {distance:.1f} cm from the bread")
    threshold = params.controller.grasp_threshold
    for horizon in (GRASP_HORIZON, params.controller.look_ahead + 1, CHUNK_SIZE):
        row = grasp_rule_fires(rows, horizon, threshold)
        steps = f"steps 0-{horizon - 1}"
        where = (
            "not before the oracle"
            if row is None
            else f"at {row.time_s:.1f} s, {100 * row.bread_distance_m:.1f} cm from the bread"
        )
        typer.echo(f"grasp rule over {steps}: closes {where}")
    typer.echo(f"oracle outcome: {outcome.failure_mode or 'success'}\n{csv_path}\n{png_path}")
