"""`humanego study data-efficiency | ablation | conditions`: the paper's studies (flows/study.py).

`--set` overrides the policy config of every training, as `humanego train --set` does;
`--eval-set` the evaluation's parameters, as `humanego evaluate --set`; `--synth-set` the
synthetic demonstrations', as `humanego synth --set`. Rerunning a command resumes its study.
"""

from __future__ import annotations

from typing import Any

import typer

from flows.cli.app import SET_HELP, app, one_line_errors, open_registry
from schemas.constants import DEFAULT_TASK
from schemas.errors import HumanEgoError

study_app = typer.Typer(
    help="The paper's studies: train and evaluate each point, plot success with 95% Wilson "
    "intervals (PNG, SVG) and write a CSV; a rerun resumes without redoing finished points.",
    no_args_is_help=True,
)
app.add_typer(study_app, name="study")


def _train_set_option() -> Any:
    return typer.Option([], "--set", help=f"policy config, as `train --set`: {SET_HELP}")


def _trials_option() -> Any:
    return typer.Option(None, "--trials", min=1, help="evaluation trials per point [40]")


def _eval_set_option() -> Any:
    return typer.Option([], "--eval-set", help=f"evaluation parameters: {SET_HELP}")


def _profile_option() -> Any:
    return typer.Option("cpu-small", "--profile", help="paper | cpu-small")


def _synth_seed_option() -> Any:
    return typer.Option(0, "--synth-seed", help="the synthetic uploads' --seed")


def _synth_set_option() -> Any:
    return typer.Option([], "--synth-set", help=f"synthetic demonstrations: {SET_HELP}")


def _minutes(raw: str) -> list[float]:
    try:
        minutes = [float(part) for part in raw.split(",") if part.strip()]
    except ValueError:
        minutes = []
    if not minutes or min(minutes) <= 0:
        raise HumanEgoError(f"--minutes {raw}: expected positive numbers separated by commas")
    return minutes


def _evaluation(task: str | None, trials: int | None, overrides: list[str]):
    """The trials' parameters; a bad key, condition or task fails here, before Prefect starts."""
    from schemas.overrides import apply_overrides
    from sim_eval.evaluate import EvalParams, evaluation_task

    params = apply_overrides(EvalParams(**({"trials": trials} if trials else {})), overrides)
    if task is not None:
        evaluation_task(params.model_copy(update={"task": task}))
    return params


def _training(profile: str, overrides: list[str], synth_seed: int, synth_overrides: list[str]):
    from flows.study import Demonstrations, Training
    from schemas.overrides import apply_overrides
    from sim_eval.synth import SynthParams
    from tasks.policy.config import resolve_config

    resolve_config(profile, overrides)  # a bad key or value fails here, in one line
    synth = apply_overrides(SynthParams(), synth_overrides)
    return Training(profile=profile, overrides=overrides,
                    demonstrations=Demonstrations(seed=synth_seed, synth=synth))  # fmt: skip


def _run(study_flow: Any, **parameters: Any) -> None:
    """Run the study on the local Prefect server; print its table and files."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from rich.console import Console
    from rich.table import Table

    from flows.service.local_server import use_server

    with use_server():
        summary = study_flow(**parameters)
    table = Table("group", "point", "successes", "success", "95% Wilson", "per training seed")
    for r in summary.rows:
        table.add_row(
            r["group"], r["label"], f"{r['successes']}/{r['trials']}",
            f"{100 * r['success_rate']:.1f}%",
            f"{100 * r['ci_low']:.1f}-{100 * r['ci_high']:.1f}%",
            " ".join(f"{100 * rate:.0f}%" for rate in r["seed_rates"]),
        )  # fmt: skip
    Console(stderr=True).print(table)
    typer.echo(
        f"study {summary.study_id}: {summary.points} points ({summary.reused} reused)\n"
        f"{summary.png}\n{summary.svg}\n{summary.csv}"
    )


@study_app.command("data-efficiency")
@one_line_errors
def data_efficiency_command(
    task: str = typer.Option(DEFAULT_TASK, "--task", help="robot task name"),
    minutes: str = typer.Option("4,8,15,30", "--minutes", help="minutes of demonstration"),
    seeds: int = typer.Option(3, "--seeds", min=1, help="training seeds per point"),
    trials: int | None = _trials_option(),
    overrides: list[str] = _train_set_option(),
    eval_overrides: list[str] = _eval_set_option(),
    profile: str = _profile_option(),
    synth_seed: int = _synth_seed_option(),
    synth_overrides: list[str] = _synth_set_option(),
) -> None:
    """Success against minutes of human demonstration: per point, a dataset of that many
    minutes (synthetic uploads made or reused), a training per seed, an evaluation."""
    from flows.study import data_efficiency_study

    _run(data_efficiency_study, task=task, minutes=_minutes(minutes), seeds=seeds,
         training=_training(profile, overrides, synth_seed, synth_overrides),
         evaluation=_evaluation(task, trials, eval_overrides))  # fmt: skip


@study_app.command("ablation")
@one_line_errors
def ablation_command(
    task: str = typer.Option(DEFAULT_TASK, "--task", help="robot task name"),
    representation_minutes: float = typer.Option(
        30.0, "--representation-minutes", min=0.01, help="data of the representation study"
    ),
    auxiliary_minutes: float = typer.Option(
        15.0, "--auxiliary-minutes", min=0.01, help="data of the auxiliary-head study"
    ),
    seeds: int = typer.Option(1, "--seeds", min=1, help="training seeds per variant"),
    trials: int | None = _trials_option(),
    overrides: list[str] = _train_set_option(),
    eval_overrides: list[str] = _eval_set_option(),
    profile: str = _profile_option(),
    synth_seed: int = _synth_seed_option(),
    synth_overrides: list[str] = _synth_set_option(),
) -> None:
    """Section 4.4: image only, ICT only and both; no auxiliary head, each head alone and all
    three (model.use_image, use_ict, object_motion, trace_2d, latent_consistency)."""
    from flows.study import ablation_study

    _run(ablation_study, task=task, representation_minutes=representation_minutes,
         auxiliary_minutes=auxiliary_minutes, seeds=seeds,
         training=_training(profile, overrides, synth_seed, synth_overrides),
         evaluation=_evaluation(task, trials, eval_overrides))  # fmt: skip


@study_app.command("conditions")
@one_line_errors
def conditions_command(
    run: str = typer.Option(..., "--run", help="training run id (see `humanego runs`)"),
    trials: int | None = _trials_option(),
    eval_overrides: list[str] = _eval_set_option(),
) -> None:
    """A run's success under each evaluation condition of its task, the nominal one beside."""
    from flows.study import conditions_study
    from storage.training_runs import training_run

    with open_registry() as registry:  # a bad run id fails here, before Prefect starts
        training_run(registry, run)
    _run(conditions_study, run_id=run, evaluation=_evaluation(None, trials, eval_overrides))
