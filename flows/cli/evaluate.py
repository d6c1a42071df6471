"""`humanego evaluate` (zero-shot trials on the simulated robot), `humanego evals`, `probe`."""

from __future__ import annotations

from typing import TYPE_CHECKING

import typer

from flows.cli.app import command, field, list_command, open_registry, overrides_option
from schemas.constants import DEFAULT_TASK

if TYPE_CHECKING:
    from storage.registry import Registry


@command("evaluate")
def evaluate_command(
    run: str = typer.Option("oracle", "--run", help="training run id (see `humanego runs`)"),
    task: str = typer.Option(DEFAULT_TASK, "--task", help="robot task name"),
    trials: int | None = typer.Option(None, "--trials", min=1, help="seeded trials [40]"),
    condition: str | None = typer.Option(None, "--condition", help="section 4.3 condition"),
    policy: str = typer.Option("trained", "--policy", help="trained | oracle (scripted)"),
    first_seed: int | None = typer.Option(None, "--first-seed", help="seeds first..+trials-1"),
    workers: int | None = typer.Option(None, "--workers", min=1, help="parallel processes"),
    overrides: list[str] = overrides_option(),
) -> None:
    """Evaluate a trained policy (or the scripted oracle) on the simulated WidowX AI rig.

    Every trial parameter is `--set`: plan_every, controller.close_gate=false,
    controller.max_step_rad, frontend.object_position, env.* ... (the options above are
    shorthands for the same keys).
    """
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from flows.evaluate import evaluate
    from flows.service.local_server import use_server
    from schemas.overrides import apply_overrides
    from sim_eval.evaluate import EvalParams, evaluation_task

    if policy not in ("trained", "oracle"):
        raise typer.BadParameter("expected trained or oracle", param_hint="--policy")
    shorthands = {"trials": trials, "condition": condition, "first_seed": first_seed,
                  "workers": workers}  # fmt: skip
    params = apply_overrides(
        EvalParams(task=task, **{k: v for k, v in shorthands.items() if v is not None}), overrides
    )
    evaluation_task(params)
    if policy == "trained":  # a bad run id fails here, before Prefect starts
        from storage.training_runs import training_run

        with open_registry() as registry:
            training_run(registry, run)
    with use_server():
        row = evaluate(run_id=run, policy=policy, params=params)
    typer.echo(
        f"evaluation {row['id']}: {row['successes']}/{row['trials']} succeeded "
        f"({100 * row['success_rate']:.1f}%, 95% Wilson CI {100 * row['ci_low']:.1f}-"
        f"{100 * row['ci_high']:.1f}%); failures {row['failures']}\n{row['out_dir']}"
    )


def _failures(row: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(row["failures"].items()))


def _evals(registry: Registry) -> list[dict]:
    from storage.evaluations import evaluations

    return [row.as_row() for row in evaluations(registry)]


def _eval(registry: Registry, evaluation_id: str) -> dict:
    from storage.evaluations import evaluation

    return evaluation(registry, evaluation_id).as_row()


list_command(
    "evals",
    "List evaluations (`evals show ID` or --json: every trial and the settings).",
    _evals,
    [
        *((c, field(c)) for c in ("id", "run_id", "task", "condition", "trials", "successes")),
        ("success", lambda r: f"{100 * r['success_rate']:.0f}%"),
        ("95% CI", lambda r: f"{100 * r['ci_low']:.0f}-{100 * r['ci_high']:.0f}%"),
        ("failures", _failures),
    ],
    _eval,
)


@command("probe")
def probe_command(
    run: str = typer.Option(..., "--run", help="training run id (see `humanego runs`)"),
    seed: int = typer.Option(0, "--seed", help="trial seed"),
    overrides: list[str] = overrides_option(),
) -> None:
    """Probe a trained policy open-loop along the scripted oracle's rollout: its predicted
    grasp and motion where the truth is known, and where each grasp rule would close
    (`--set` takes the evaluation's keys; plan_every defaults to 3 here)."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from pathlib import Path

    from schemas.constants import CHUNK_SIZE
    from schemas.overrides import apply_overrides
    from sim_eval.controller import GRASP_HORIZON
    from sim_eval.evaluate import EvalParams
    from sim_eval.probe import grasp_rule_fires, probe_policy, write_probe
    from storage.training_runs import training_run
    from tasks.policy.inference import Policy

    with open_registry() as registry:
        run_dir = Path(training_run(registry, run).run_dir)
    params = apply_overrides(EvalParams(plan_every=3), overrides)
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
