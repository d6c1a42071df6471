"""`humanego train` and `humanego runs`."""

from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Any

import typer

from flows.cli.app import command, field, list_command, open_registry, overrides_option

if TYPE_CHECKING:
    from storage.registry import Registry


@command("train")
def train_command(
    dataset: str = typer.Option(..., "--dataset", help="a registered dataset id"),
    profile: str = typer.Option("cpu-small", "--profile", help="paper | cpu-small"),
    overrides: list[str] = overrides_option(),
    nproc: int = typer.Option(
        1, "--nproc", help="DDP processes on this machine (under torchrun: leave it out)"
    ),
) -> None:
    """Train a flow-matching policy on a dataset; prints the run id and its checkpoint."""
    from tasks.policy.distributed import check_nproc, torchrun_rank

    if torchrun_rank() != 0:  # the job, and every write, are rank 0's (README: several machines)
        from tasks.policy.train import fit_policy_worker

        fit_policy_worker()
        return
    from flows.service.local_server import use_server
    from flows.train import train
    from storage.training_runs import training_run
    from tasks.policy.config import resolve_config

    check_nproc(nproc, resolve_config(profile, overrides))  # bad input fails here, in one line
    with use_server():
        run_id = train(dataset_id=dataset, profile=profile, overrides=overrides, nproc=nproc)
    with open_registry() as registry:
        run = training_run(registry, run_id)
    last = run.metrics[-1] if run.metrics else {}
    typer.echo(f"run {run.id}: {run.status}, {last}\n{run.checkpoint}")


def _runs(registry: Registry) -> list[dict]:
    from storage.training_runs import training_runs

    return [run.as_row() for run in training_runs(registry)]


def _run(registry: Registry, run_id: str) -> dict:
    from storage.training_runs import training_run

    return training_run(registry, run_id).as_row()


def _metric(key: str) -> Any:
    return lambda row: (row["metrics"] or {}).get(key)


def _wall_time(row: dict) -> str:
    seconds = (
        datetime.fromisoformat(row["updated_at"]) - datetime.fromisoformat(row["created_at"])
    ).total_seconds()
    return f"{seconds / 60:.1f} min"


list_command(
    "runs",
    "List training runs: status, steps, held-out errors, grasp F1, wall time "
    "(`runs show ID` or --json: every metric and the config).",
    _runs,
    [
        ("id", field("id")),
        ("dataset", field("dataset_id")),
        ("status", field("status")),
        ("steps", _metric("step")),
        ("held-out mm", _metric("position_error_mm")),
        ("plan mm", _metric("plan_position_error_mm")),
        ("grasp F1", _metric("grasp_f1")),
        ("wall", _wall_time),
    ],
    _run,
)
