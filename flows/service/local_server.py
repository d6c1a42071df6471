"""The Prefect server that flow-running commands use, so that no command pays a server start.

In order: a Prefect API already set (`PREFECT_API_URL`, or a test harness) is used as it is;
else the server named by `<data_dir>/prefect/server.json`, which `humanego serve` writes while it
runs and a local server writes while it lives; else a local server is started for the data dir
(`python -m flows.service.local_server`, in a session of its own) and later commands reuse it.
The local server stops itself once no flow run has been active and no command has used it for
`server_idle_s`; `humanego server stop` stops it at once. Its database lives in the data dir's
Prefect home, so the dashboard of a later `humanego serve` shows the runs it recorded.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass

from flows.service.settings import ServiceSettings, get_service_settings, prefect_credentials
from flows.service.supervise import SERVER_START_TIMEOUT_S, Child, prefect_env, wait_healthy
from schemas.errors import HumanEgoError
from storage.raw_store import write_json_atomic

log = logging.getLogger(__name__)
SERVER_FILE = "server.json"
LEASE_FILE = "server.lease"  # its mtime: when a command last used the local server
POLL_S = 15.0


@dataclass(frozen=True)
class ServerInfo:
    url: str  # the API, http://host:port/api
    pid: int  # the process that owns the server: `humanego serve` or the local supervisor
    kind: str  # "serve" | "local"


def read_server(settings: ServiceSettings) -> ServerInfo | None:
    """The server the data dir's `server.json` names, if its owner lives and it answers."""
    import httpx
    import psutil

    path = settings.prefect_home / SERVER_FILE
    try:
        info = ServerInfo(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        return None
    if not psutil.pid_exists(info.pid):
        return None
    try:
        response = httpx.get(f"{info.url}/health", timeout=5, headers=auth_headers(settings))
    except httpx.HTTPError:
        return None
    return info if response.status_code == 200 else None


def write_server(settings: ServiceSettings, info: ServerInfo) -> None:
    """Atomically: a reader sees the old file or the new one, never half of one."""
    write_json_atomic(settings.prefect_home / SERVER_FILE, asdict(info))


def remove_server(settings: ServiceSettings, pid: int) -> None:
    """Remove `server.json` if it still names `pid`'s server."""
    path = settings.prefect_home / SERVER_FILE
    with contextlib.suppress(OSError, ValueError, TypeError):
        if json.loads(path.read_text())["pid"] == pid:
            path.unlink()


def auth_headers(settings: ServiceSettings) -> dict[str, str]:
    import base64

    auth = settings.auth_string()
    return {"Authorization": f"Basic {base64.b64encode(auth.encode()).decode()}"} if auth else {}


def ensure_server(settings: ServiceSettings) -> str:
    """The API URL of a running server for this data dir, starting a local one if none runs."""
    if (info := read_server(settings)) is not None:
        return info.url
    home = settings.prefect_home
    # One starter at a time: two commands started together share one server.
    with (home / "server.start.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (info := read_server(settings)) is not None:
            return info.url
        log_path = home / "local-server.log"
        with log_path.open("ab") as out:
            starter = subprocess.Popen(
                [sys.executable, "-m", "flows.service.local_server"],
                env=os.environ | {"HUMANEGO_DATA_DIR": str(settings.data_dir)},
                start_new_session=True,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while time.monotonic() < deadline:
            if (info := read_server(settings)) is not None:
                return info.url
            if starter.poll() is not None:
                raise HumanEgoError(
                    f"local prefect server exited with {starter.returncode} (log: {log_path})"
                )
            time.sleep(0.5)
        starter.terminate()
        raise HumanEgoError(f"local prefect server: not up after {SERVER_START_TIMEOUT_S:.0f} s")


@contextlib.contextmanager
def use_server(settings: ServiceSettings | None = None, heartbeats: bool = True) -> Iterator[str]:
    """Prefect settings for this process's flow runs: the data dir's Prefect home, a running
    server (started if need be), its credentials, analytics off (no network here).

    Without `heartbeats` the flow runs send none: they let the server notice a crashed run, which
    matters for a long one, but a run's end waits up to a second for the heartbeat thread.
    """
    from prefect.settings import (
        PREFECT_API_URL,
        PREFECT_FLOWS_HEARTBEAT_FREQUENCY,
        PREFECT_HOME,
        PREFECT_SERVER_ANALYTICS_ENABLED,
        temporary_settings,
    )

    settings = settings or get_service_settings()
    url = PREFECT_API_URL.value() or ensure_server(settings)
    home = settings.prefect_home
    lease = home / LEASE_FILE
    update = {
        PREFECT_HOME: home,
        PREFECT_API_URL: url,
        PREFECT_SERVER_ANALYTICS_ENABLED: False,
    }
    if not heartbeats:
        update[PREFECT_FLOWS_HEARTBEAT_FREQUENCY] = None
    lease.touch()
    try:
        with temporary_settings(update), prefect_credentials(settings):
            yield url
    finally:
        lease.touch()


def stop_server(settings: ServiceSettings) -> ServerInfo | None:
    """Stop the data dir's local server (None: none runs); `humanego serve`'s is refused."""
    import psutil

    info = read_server(settings)
    if info is None:
        return None
    if info.kind != "local":
        raise HumanEgoError(
            f"the server at {info.url} belongs to `humanego serve` (pid {info.pid}): stop that"
        )
    with contextlib.suppress(psutil.NoSuchProcess):
        process = psutil.Process(info.pid)
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=60)
    return info


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def active_flow_runs(url: str, settings: ServiceSettings) -> int:
    """Flow runs that are pending or running on the server (a command's flow, or a served one)."""
    import httpx

    body = {"flow_runs": {"state": {"type": {"any_": ["PENDING", "RUNNING", "CANCELLING"]}}}}
    response = httpx.post(
        f"{url}/flow_runs/count", json=body, timeout=10, headers=auth_headers(settings)
    )
    response.raise_for_status()
    return int(response.json())


def run_local_server(settings: ServiceSettings) -> None:
    """Start a server on a free loopback port, publish it, and stop it once idle or signalled."""
    local = settings.model_copy(update={"host": "127.0.0.1", "port": free_port()})
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    home = settings.prefect_home
    lease = home / LEASE_FILE
    server = Child(
        "prefect server",
        [sys.executable, "-m", "prefect", "server", "start", "--host", local.host,
         "--port", str(local.port)],
        prefect_env(local),
        home / "server.log",
    )  # fmt: skip
    try:
        wait_healthy(local.api_url, server, SERVER_START_TIMEOUT_S, auth_headers(settings))
        write_server(settings, ServerInfo(url=local.api_url, pid=os.getpid(), kind="local"))
        log.info("local prefect server on %s; idle stop after %.0f s", local.api_url,
                 settings.server_idle_s)  # fmt: skip
        while not stop.wait(POLL_S) and server.alive():
            try:
                busy = active_flow_runs(local.api_url, settings) > 0
            except Exception:  # a busy server answering slowly is not idle
                busy = True
            quiet_s = time.time() - (lease.stat().st_mtime if lease.exists() else 0)
            if not busy and quiet_s > settings.server_idle_s:
                log.info("idle for %.0f s: stopping", quiet_s)
                break
    finally:
        remove_server(settings, os.getpid())
        server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    run_local_server(get_service_settings())


if __name__ == "__main__":
    main()
