"""Settings of the service (`humanego serve`): the shared settings plus where and when it runs.

A subclass rather than new fields on `storage.settings.Settings`: the same `HUMANEGO_*`
variables and config file, without widening the contract every stage imports.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import Field, SecretStr

from schemas.errors import HumanEgoError
from storage.settings import Settings, load_settings

if TYPE_CHECKING:
    from prefect.task_runners import TaskRunner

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

    server_idle_s: float = Field(
        900.0,
        gt=0,
        description="a local server that flow-running commands started stops after this long "
        "with no flow run active and no command using it",
    )
    # Prefect's server basic auth ("user:password"): from the environment or a file, never from
    # the command line, where any user of the machine could read it in the process list.
    server_auth: SecretStr | None = Field(
        None, description="Prefect server credentials, user:password (HUMANEGO_SERVER_AUTH)"
    )
    server_auth_file: Path | None = Field(
        None, description="a file holding the Prefect server credentials, user:password"
    )

    @property
    def api_url(self) -> str:
        return f"http://{self.host}:{self.port}/api"

    @property
    def prefect_home(self) -> Path:
        """PREFECT_HOME of every server and client of this data dir (created)."""
        return self.path("prefect").resolve()

    @property
    def loopback(self) -> bool:
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return self.host == "localhost"

    def auth_string(self) -> str | None:
        """The server credentials (user:password), or None when none are configured."""
        if self.server_auth is not None:
            return self.server_auth.get_secret_value()
        if self.server_auth_file is None:
            return None
        try:
            auth = self.server_auth_file.read_text().strip()
        except OSError as error:
            raise HumanEgoError(
                f"HUMANEGO_SERVER_AUTH_FILE {self.server_auth_file}: {error.strerror}"
            ) from None
        if ":" not in auth:
            raise HumanEgoError(
                f"HUMANEGO_SERVER_AUTH_FILE {self.server_auth_file}: expected user:password"
            )
        return auth


def get_service_settings() -> ServiceSettings:
    """The service settings as the environment says now; a bad value is one line."""
    return load_settings(ServiceSettings)


def task_runner(settings: ServiceSettings, threads: int | None = None) -> TaskRunner:
    """The per-recording fan-out runner the settings select (DESIGN.md 5, scale-out): a pool of
    `threads` (default `fanout_workers`) threads, or Dask or Ray.

    Without an address, Dask and Ray start a local cluster of `fanout_workers` single-threaded
    workers and no dashboard (no port to collide with another flow run's).
    """
    from prefect.task_runners import ThreadPoolTaskRunner

    address, workers = settings.task_runner_address, settings.fanout_workers
    if settings.task_runner == "threads":
        return ThreadPoolTaskRunner(max_workers=threads or workers)
    try:
        if settings.task_runner == "dask":
            from prefect_dask import DaskTaskRunner

            if address:
                return DaskTaskRunner(address=address)
            local = {"n_workers": workers, "threads_per_worker": 1, "dashboard_address": None}
            return DaskTaskRunner(cluster_kwargs=local)
        from prefect_ray import RayTaskRunner

        if address:
            return RayTaskRunner(address=address)
        return RayTaskRunner(init_kwargs={"num_cpus": workers, "include_dashboard": False})
    except ImportError:
        name = settings.task_runner
        install = {"dask": "prefect-dask", "ray": "'.[ray]'"}[name]
        raise HumanEgoError(
            f"HUMANEGO_TASK_RUNNER={name}: needs prefect-{name} "
            f"(pip install -c requirements.lock {install})"
        ) from None


@contextmanager
def prefect_credentials(settings: ServiceSettings) -> Iterator[None]:
    """This process's Prefect client sends the configured server credentials, if any."""
    from prefect.settings import PREFECT_API_AUTH_STRING, temporary_settings

    auth = settings.auth_string()
    with temporary_settings({PREFECT_API_AUTH_STRING: auth} if auth else {}):
        yield
