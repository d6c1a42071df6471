"""`humanego serve` on one machine (DESIGN.md 5): the Prefect server, the process serving every
deployment, and the inbox watcher, started in that order and stopped in reverse.

The server and the serving process each run in a session of their own, so a Ctrl-C in the
terminal reaches only this process, which then stops them (their whole process trees, flow runs
included) in order; SIGTERM does the same. The server's database lives under the data dir, so a
restart finds the deployments and schedules where it left them.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from types import FrameType

import httpx
import psutil

from flows.service.settings import ServiceSettings, prefect_credentials
from schemas.errors import HumanEgoError
from storage.location import absolute

log = logging.getLogger(__name__)
SERVER_START_TIMEOUT_S = 240.0  # two busy cores: the server's first start migrates its database
STOP_TIMEOUT_S = 20.0
# Not `-m flows.deployments`: its flows would be `__main__`'s, and runs load them by module path.
SERVE_DEPLOYMENTS = "from flows.deployments import main; main()"


def prefect_env(settings: ServiceSettings) -> dict[str, str]:
    """The environment of every child: one Prefect home, one API, analytics off (no network)."""
    env = dict(os.environ)
    env.update(
        PREFECT_HOME=str(settings.prefect_home),
        PREFECT_API_URL=settings.api_url,
        PREFECT_SERVER_API_HOST=settings.host,
        PREFECT_SERVER_API_PORT=str(settings.port),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        PREFECT_UI_API_URL=settings.api_url,
        HUMANEGO_DATA_DIR=absolute(settings.data_dir),
        HUMANEGO_LOCAL_DIR=str(settings.local_root.resolve()),
    )
    if auth := settings.auth_string():  # the server checks it; its clients send it
        env.update(PREFECT_SERVER_API_AUTH_STRING=auth, PREFECT_API_AUTH_STRING=auth)
    return env


class Child:
    """A child process in its own session; `stop` ends its whole tree."""

    def __init__(self, name: str, args: list[str], env: dict[str, str], log_file: Path | None):
        self.name = name
        out = log_file.open("ab") if log_file is not None else None
        self.process = subprocess.Popen(
            args,
            env=env,
            start_new_session=True,
            stdout=out,
            stderr=subprocess.STDOUT if out else None,
        )
        if out is not None:
            out.close()

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self) -> None:
        try:
            tree = [
                psutil.Process(self.process.pid),
                *psutil.Process(self.process.pid).children(True),
            ]
        except psutil.NoSuchProcess:
            tree = []
        for process in tree:
            _signal(process, signal.SIGTERM)
        _, left = psutil.wait_procs(tree, timeout=STOP_TIMEOUT_S)
        for process in left:
            log.warning("%s: pid %d did not stop, killing it", self.name, process.pid)
            _signal(process, signal.SIGKILL)
        psutil.wait_procs(left, timeout=STOP_TIMEOUT_S)
        self.process.wait()


def _signal(process: psutil.Process, sig: int) -> None:
    with suppress(psutil.NoSuchProcess):
        process.send_signal(sig)


def wait_healthy(
    url: str,
    server: Child,
    timeout_s: float = SERVER_START_TIMEOUT_S,
    headers: dict[str, str] | None = None,
) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not server.alive():
            raise HumanEgoError(
                f"prefect server exited with {server.process.returncode} (see its log)"
            )
        try:
            if httpx.get(f"{url}/health", timeout=5, headers=headers).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(1)
    raise HumanEgoError(f"prefect server at {url}: not healthy after {timeout_s:.0f} s")


def wait_deployment(
    url: str, name: str, serving: Child, timeout_s: float, headers: dict[str, str]
) -> None:
    """Until the serving process has registered deployment `name` (`flow/deployment`)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not serving.alive():
            raise HumanEgoError(f"serving process exited with {serving.process.returncode}")
        try:
            response = httpx.get(f"{url}/deployments/name/{name}", timeout=5, headers=headers)
            if response.status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(1)
    raise HumanEgoError(f"deployment {name}: not registered after {timeout_s:.0f} s")


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGTERM and SIGINT set `stop` instead of killing this process mid-cleanup."""

    def handle(signum: int, _frame: FrameType | None) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, handle) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def watch_children(children: list[Child], stop: threading.Event, failures: list[str]) -> None:
    """Stop the service when a child dies: a half-running service would look healthy."""
    while not stop.wait(1):
        for child in children:
            if not child.alive():
                failures.append(f"{child.name} exited with {child.process.returncode}")
                stop.set()


def watch_inbox(settings: ServiceSettings, stop: threading.Event) -> None:
    """Rerun what an interruption left unbuilt, then start ingests as uploads complete, until
    `stop` (the API is the current Prefect settings' PREFECT_API_URL)."""
    from prefect.deployments import run_deployment

    from flows.deployments import INGEST, PREPROCESS
    from flows.service.watcher import InboxWatcher, unbuilt_tasks
    from storage.registry import Registry
    from tasks.ingest import STAGING, Upload

    with Registry.from_settings(settings) as registry:
        unbuilt = unbuilt_tasks(registry)
    for task in unbuilt:
        log.info("recordings of %s are in no dataset yet: preprocessing", task)
        run_deployment(PREPROCESS, parameters={"task": task}, timeout=0)

    def start_ingest(uploads: list[Upload]) -> None:
        names = ", ".join(f"{u.task}/{u.name}" for u in uploads)
        log.info("complete upload(s): %s: starting ingest", names)
        run_deployment(INGEST, timeout=0)

    InboxWatcher(
        settings.inbox_dir,
        settings.path(STAGING),
        start_ingest,
        quiet_s=settings.upload_quiet_s,
        rescan_s=settings.rescan_s,
        retrigger_s=settings.retrigger_s,
    ).run(stop)


def run_watcher(settings: ServiceSettings) -> None:
    """The watcher alone, against an existing server (`humanego watch`; docker/compose.yaml)."""
    stop = threading.Event()
    with stop_on_signals(stop), prefect_credentials(settings):
        watch_inbox(settings, stop)


def check_exposure(settings: ServiceSettings) -> None:
    """A server reachable from other machines must ask for credentials (DESIGN.md 7)."""
    if not settings.loopback and settings.auth_string() is None:
        raise HumanEgoError(
            f"serve --host {settings.host}: not a loopback address, and no credentials: set "
            "HUMANEGO_SERVER_AUTH_FILE (a file holding user:password) or HUMANEGO_SERVER_AUTH"
        )


def run_service(settings: ServiceSettings) -> None:
    """Start server, deployments and watcher; return once stopped by a signal."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.deployments import INGEST, NIGHTLY, PREPROCESS
    from flows.service.local_server import (
        ServerInfo,
        auth_headers,
        remove_server,
        stop_server,
        write_server,
    )

    check_exposure(settings)
    if (stopped := stop_server(settings)) is not None:
        log.info("stopped the local server at %s: this service's replaces it", stopped.url)
    stop = threading.Event()
    env = prefect_env(settings)
    headers = auth_headers(settings)
    logs = settings.path("prefect")
    children: list[Child] = []
    failures: list[str] = []
    with (
        stop_on_signals(stop),
        temporary_settings({PREFECT_API_URL: settings.api_url}),
        prefect_credentials(settings),
    ):
        try:
            server_args = ["server", "start", "--host", settings.host, "--port", str(settings.port)]
            server = Child(
                "prefect server",
                [sys.executable, "-m", "prefect", *server_args],
                env,
                logs / "server.log",
            )
            children.append(server)
            log.info(
                "prefect server starting on %s (log: %s)", settings.api_url, logs / "server.log"
            )
            wait_healthy(settings.api_url, server, headers=headers)
            # Flow-running commands on this machine use this server while it runs.
            write_server(settings, ServerInfo(url=settings.api_url, pid=os.getpid(), kind="serve"))
            serving = Child("deployments", [sys.executable, "-c", SERVE_DEPLOYMENTS], env, None)
            children.append(serving)
            for name in (INGEST, PREPROCESS, NIGHTLY):
                wait_deployment(settings.api_url, name, serving, SERVER_START_TIMEOUT_S, headers)
            log.info("serving; dashboard at http://%s:%d", settings.host, settings.port)
            monitor = threading.Thread(
                target=watch_children, args=(children, stop, failures), daemon=True
            )
            monitor.start()
            watch_inbox(settings, stop)  # in the main thread: Prefect's settings are context-local
        finally:
            stop.set()
            remove_server(settings, os.getpid())
            for child in reversed(children):
                child.stop()
            log.info("stopped")
    if failures:
        raise HumanEgoError("; ".join(failures))
