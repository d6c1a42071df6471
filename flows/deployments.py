"""The served deployments (DESIGN.md 5); `main()` serves them all in one process (what
`humanego serve` starts). Flow runs load their flow by module path, so a worker needs the
package installed, not a checkout at the same path.
"""

from __future__ import annotations

import logging

from prefect import Flow, serve
from prefect.client.schemas.schedules import CronSchedule
from prefect.deployments.runner import EntrypointType, RunnerDeployment

from flows.retrain import evaluate_policy, retrain_and_evaluate, train_policy
from flows.service_flows import ingest_uploads, preprocess_task
from flows.service_settings import ServiceSettings, get_service_settings


def build_deployments(settings: ServiceSettings) -> list[RunnerDeployment]:
    """Every deployment the service serves; the nightly one carries the cron schedule."""
    unscheduled: dict[str, Flow] = {
        "ingest": ingest_uploads,
        "preprocess": preprocess_task,
        "train": train_policy,
        "evaluate": evaluate_policy,
    }
    deployments = [
        f.to_deployment(name=name, entrypoint_type=EntrypointType.MODULE_PATH)
        for name, f in unscheduled.items()
    ]
    nightly = CronSchedule(cron=settings.retrain_cron, timezone=settings.retrain_timezone)
    deployments.append(
        retrain_and_evaluate.to_deployment(
            name="nightly", schedules=[nightly], entrypoint_type=EntrypointType.MODULE_PATH
        )
    )
    return deployments


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    # Schedules stay active while the service is down: a restart picks them up unchanged.
    serve(*build_deployments(get_service_settings()), pause_on_shutdown=False)
