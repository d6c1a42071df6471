"""Run flows from the command line without a Prefect server of one's own.

With no `PREFECT_API_URL` set, Prefect 3 starts a temporary (ephemeral) server for the run; its
database lives in `<data_dir>/prefect/` (DESIGN.md 5). A set `PREFECT_API_URL` (a server that
`humanego serve` started) is used as it is. Analytics are off: there is no network here.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from prefect.settings import (
    PREFECT_HOME,
    PREFECT_SERVER_ANALYTICS_ENABLED,
    PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS,
    temporary_settings,
)

from storage.settings import Settings


@contextmanager
def local_prefect(settings: Settings) -> Iterator[None]:
    with temporary_settings(
        {
            PREFECT_HOME: settings.path("prefect").resolve(),
            PREFECT_SERVER_ANALYTICS_ENABLED: False,
            # The temporary server needs 10-20 s to start on two busy cores (20 s is the default).
            PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS: 180,
        }
    ):
        yield
