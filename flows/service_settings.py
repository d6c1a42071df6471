"""Settings of the service (`humanego serve`): the shared settings plus where and when it runs.

A subclass rather than new fields on `storage.settings.Settings`: the same `HUMANEGO_*`
variables and config file, without widening the contract every stage imports.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from storage.settings import Settings, load_settings

TaskRunnerName = Literal["threads", "dask", "ray"]


class ServiceSettings(Settings):
    host: str = Field("127.0.0.1", description="the Prefect server binds here (DESIGN.md 7)")
    port: int = Field(4200, ge=1, le=65535, description="Prefect server and UI port")
    retrain_cron: str = Field("0 2 * * *", description="nightly retrain-and-evaluate (cron)")
    retrain_timezone: str = Field("UTC", description="time zone of retrain_cron")
    rescan_s: float = Field(
        5.0, gt=0, description="the watcher rescans the inbox this often (filesystem events aside)"
    )
    retrigger_s: float = Field(
        300.0,
        gt=0,
        description="an upload still in the inbox this long after its ingest is retried",
    )
    task_runner: TaskRunnerName = Field(
        "threads", description="per-recording fan-out: bounded threads, or Dask / Ray"
    )
    task_runner_address: str | None = Field(
        None,
        description="an existing Dask scheduler (tcp://host:8786) or Ray cluster "
        "(ray://host:10001, or auto); none: a local cluster of fanout_workers",
    )
    fanout_workers: int = Field(
        2, ge=1, description="per-recording threads, or workers of the local Dask / Ray cluster"
    )

    @property
    def api_url(self) -> str:
        return f"http://{self.host}:{self.port}/api"


def get_service_settings() -> ServiceSettings:
    """The service settings as the environment says now; a bad value is one line."""
    return load_settings(ServiceSettings)
