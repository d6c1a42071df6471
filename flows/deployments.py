"""The served deployments (DESIGN.md 5): one per verb, the nightly retrain-and-evaluate on its
cron schedule, and one per study. `main()` serves them all in one process (what `humanego serve`
starts). Flow runs load their flow by module path, so a worker needs the package installed, not
a checkout at the same path. Each deployment's form is its flow's typed parameters (pydantic
models included).
"""

from __future__ import annotations

import logging

from prefect import serve
from prefect.client.schemas.schedules import CronSchedule
from prefect.deployments.runner import EntrypointType, RunnerDeployment

from flows.evaluate import evaluate
from flows.ingest import ingest
from flows.preprocess import preprocess
from flows.retrain import retrain_and_evaluate
from flows.service.settings import ServiceSettings, get_service_settings, prefect_credentials
from flows.study import ablation_study, conditions_study, data_efficiency_study
from flows.train import train

# Deployment names (flow/deployment), as `run_deployment` and the watcher name them.
INGEST = "ingest/ingest"
PREPROCESS = "preprocess/preprocess"
TRAIN = "train/train"
EVALUATE = "evaluate/evaluate"
NIGHTLY = "retrain-and-evaluate/nightly"
STUDIES = (
    "study-data-efficiency/data-efficiency",
    "study-ablation/ablation",
    "study-conditions/conditions",
)


def build_deployments(settings: ServiceSettings) -> list[RunnerDeployment]:
    """Every deployment the service serves; the nightly one carries the cron schedule."""
    module = EntrypointType.MODULE_PATH
    nightly = CronSchedule(cron=settings.retrain_cron, timezone=settings.retrain_timezone)
    return [
        # The service's ingest hands each robot task that gained recordings on to preprocess.
        ingest.to_deployment(
            name="ingest", parameters={"preprocess_after": True}, entrypoint_type=module
        ),
        preprocess.to_deployment(name="preprocess", entrypoint_type=module),
        train.to_deployment(name="train", entrypoint_type=module),
        evaluate.to_deployment(name="evaluate", entrypoint_type=module),
        retrain_and_evaluate.to_deployment(
            name="nightly", schedules=[nightly], entrypoint_type=module
        ),
        data_efficiency_study.to_deployment(name="data-efficiency", entrypoint_type=module),
        ablation_study.to_deployment(name="ablation", entrypoint_type=module),
        conditions_study.to_deployment(name="conditions", entrypoint_type=module),
    ]


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    settings = get_service_settings()
    # Schedules stay active while the service is down: a restart picks them up unchanged.
    with prefect_credentials(settings):
        serve(*build_deployments(settings), pause_on_shutdown=False)
