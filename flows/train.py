"""The train flow: a registered dataset -> a trained policy checkpoint, recorded in the registry
(DESIGN.md 1). The work is `tasks.policy.train.fit_policy`; this flow resolves the config,
registers the run, records every checkpoint's metrics and the final status, and publishes the
training curves.

Its tasks are its own steps (the rule: tasks/pipeline.py).
"""

from __future__ import annotations

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from tqdm import tqdm

from storage.datasets import open_registered_dataset
from storage.registry import Registry
from storage.settings import get_settings
from storage.training_runs import (
    finish_run,
    new_run_id,
    record_checkpoint,
    start_run,
    training_run,
)
from tasks.artifacts import artifact_key, training_markdown
from tasks.policy.config import resolve_config
from tasks.policy.distributed import check_nproc
from tasks.policy.train import code_version, fit_policy


@task(name="fit-policy", cache_policy=NO_CACHE)
def fit_policy_task(
    dataset_id: str, profile: str, overrides: list[str], run_id: str, nproc: int = 1
) -> str:
    settings = get_settings()
    cfg = resolve_config(profile, overrides)
    run_dir = settings.path("runs") / run_id
    logger = get_run_logger()
    # A progress bar on a terminal (the CLI); none in a served deployment's logs.
    bar = tqdm(desc=f"train {run_id}", unit="step", disable=None)

    def on_step(step: int, total: int, losses: dict[str, float]) -> None:
        bar.total = total
        bar.update(step - bar.n)
        bar.set_postfix(loss=f"{sum(losses.values()):.3f}")

    with Registry.from_settings(settings) as registry:
        dataset = open_registered_dataset(registry, dataset_id)
        config = cfg.model_dump(mode="json")
        start_run(registry, run_id, dataset_id, profile, config, code_version(), run_dir)

        def on_checkpoint(path, row) -> None:
            record_checkpoint(registry, run_id, path, row)
            logger.info("checkpoint at step %s: %s", row["step"], row)

        try:
            result = fit_policy(
                dataset.path,
                cfg,
                run_dir,
                on_step=on_step,
                on_checkpoint=on_checkpoint,
                nproc=nproc,
            )
        except BaseException as error:
            finish_run(registry, run_id, error=f"{type(error).__name__}: {error}")
            raise
        finally:
            bar.close()
        finish_run(registry, run_id)
    return str(result.checkpoint)


@task(name="publish-training", cache_policy=NO_CACHE)
def publish_training_task(run_id: str) -> None:
    with Registry.from_settings(get_settings()) as registry:
        run = training_run(registry, run_id)
    create_markdown_artifact(
        key=artifact_key("training", run.id),
        markdown=training_markdown(run),
        description=f"training curves of {run.id}",
    )


@flow(name="train")
def train(
    dataset_id: str,
    profile: str = "cpu-small",
    overrides: list[str] | None = None,
    nproc: int = 1,
) -> str:
    """Train a policy on a registered dataset (`overrides`: key=value config changes, as
    `humanego train --set`; `nproc`: DDP processes on this machine, as `--nproc`); returns the
    run id."""
    # Bad overrides or process counts fail before anything is registered.
    check_nproc(nproc, resolve_config(profile, overrides))
    run_id = new_run_id()
    fit_policy_task(dataset_id, profile, list(overrides or []), run_id, nproc)
    publish_training_task(run_id)
    return run_id
