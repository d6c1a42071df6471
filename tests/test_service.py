"""The service end to end: `humanego serve` as a user starts it, uploads dropped into its inbox.

The slow tests start the real thing (Prefect server, served deployments, watcher) on a
temporary data dir and a free port; the fast ones check the watcher and the deployments alone.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import psutil
import pytest
import yaml
from prefect.deployments import run_deployment
from prefect.settings import PREFECT_API_URL, temporary_settings
from prefect.utilities.callables import parameter_schema

from flows.deployments import (
    EVALUATE,
    INGEST,
    NIGHTLY,
    PREPROCESS,
    STUDIES,
    TRAIN,
    build_deployments,
)
from flows.evaluate import evaluate
from flows.preprocess import preprocess
from flows.retrain import retrain_and_evaluate
from flows.service.local_server import free_port
from flows.service.settings import ServiceSettings
from flows.service.watcher import InboxWatcher, unbuilt_tasks
from storage.best_runs import best_runs
from storage.datasets import registered_datasets
from storage.evaluations import evaluations
from storage.registry import RecordingRow, Registry
from tasks.ingest import Upload
from tests.fixtures.browser import chromium

ROOT = Path(__file__).parents[1]
TINY_TRAINING = [  # a policy in seconds: the service is under test here, not the model
    "model.layers=1",
    "model.width=32",
    "model.heads=2",
    "model.encoder_layers=1",
    "train.batch_size=8",
    "train.max_steps=4",
    "train.checkpoint_every_steps=2",
    "train.val_max_samples=8",
    "train.euler_steps=4",
    "train.warmup_steps=2",
    "train.num_workers=1",
]
HUMANEGO = str(Path(sys.executable).parent / "humanego")
SERVICE_TIMEOUT_S = 900.0


def drop_upload(upload: Path, inbox: Path) -> None:
    """Copy an upload as a user would: the folder first, its `.done` marker last."""
    target = inbox / upload.parent.name
    target.mkdir(parents=True, exist_ok=True)
    shutil.copytree(upload, target / upload.name)
    (target / f"{upload.name}.done").touch()


@dataclass
class Service:
    data_dir: Path
    port: int
    env: dict[str, str]
    process: subprocess.Popen | None = None

    @property
    def api(self) -> str:
        return f"http://127.0.0.1:{self.port}/api"

    def start(self) -> None:
        log = (self.data_dir / "service.log").open("ab")
        self.process = subprocess.Popen(
            [HUMANEGO, "serve", "--port", str(self.port)],
            env=self.env,
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        log.close()
        wait_for(lambda: self._deployment_ready(), "deployments served", 600)

    def _deployment_ready(self) -> bool:
        assert self.process is not None
        if self.process.poll() is not None:
            raise AssertionError(f"humanego serve exited:\n{self.log()[-3000:]}")
        return "serving; dashboard" in self.log()

    def log(self) -> str:
        return (self.data_dir / "service.log").read_text(errors="replace")

    def tree(self) -> list[psutil.Process]:
        assert self.process is not None
        root = psutil.Process(self.process.pid)
        return [root, *root.children(recursive=True)]

    def stop(self) -> list[psutil.Process]:
        """SIGTERM, as a process manager would; returns the processes that were running."""
        assert self.process is not None
        tree = self.tree()
        self.process.send_signal(signal.SIGTERM)
        self.process.wait(timeout=120)
        return tree

    def kill(self) -> None:
        """SIGKILL to every process of the service at once: a power cut, in effect."""
        for process in self.tree():
            with contextlib.suppress(psutil.NoSuchProcess):
                process.kill()
        assert self.process is not None
        self.process.wait(timeout=30)


def wait_for(condition: Callable[[], object], what: str, timeout_s: float) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(2)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def service_env(data_dir: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "HUMANEGO_"))}
    env.update(
        HUMANEGO_DATA_DIR=str(data_dir),
        HUMANEGO_RESCAN_S="2",
        MUJOCO_GL="egl",
        **extra,
    )
    return env


@pytest.fixture
def service(tmp_path: Path) -> Iterator[Service]:
    svc = Service(tmp_path / "data", free_port(), service_env(tmp_path / "data"))
    svc.data_dir.mkdir()
    yield svc
    if svc.process is not None and svc.process.poll() is None:
        svc.kill()


def registry_state(registry: Registry) -> tuple[list[RecordingRow], list]:
    return registry.recordings(status="accepted"), registered_datasets(registry)


def full_dataset(registry: Registry, n: int) -> object:
    recordings, datasets = registry_state(registry)
    return len(recordings) == n and any(len(d.recording_ids) == n for d in datasets)


def schedules(api: str, name: str) -> list[dict]:
    deployment = httpx.get(f"{api}/deployments/name/{name}", timeout=30).json()
    return deployment["schedules"]


# --- fast: the watcher and the deployments without a server ---------------------------------


def test_watcher_starts_one_ingest_per_batch_of_complete_uploads(tmp_path: Path) -> None:
    inbox = tmp_path / "inbox"
    (inbox / "serve_bread" / "a").mkdir(parents=True)
    (inbox / "serve_bread" / "a.done").touch()
    (inbox / "serve_bread" / "b").mkdir()  # no marker, just written: not complete yet
    started: list[list[Upload]] = []
    watcher = InboxWatcher(inbox, tmp_path / "ingesting", started.append, 30.0, 1.0, 300.0)

    now = time.time()
    assert [u.name for u in watcher.scan(now)] == ["a"]
    assert watcher.scan(now + 1) == []  # its ingest is running: not started again
    assert [u.name for u in watcher.scan(now + 40)] == ["b"]  # quiet for 30 s: complete
    assert [u.name for u in watcher.scan(now + 400)] == ["a", "b"]  # still there: retried
    shutil.rmtree(inbox / "serve_bread" / "a")
    (inbox / "serve_bread" / "a.done").unlink()
    assert watcher.scan(now + 401) == []
    assert len(started) == 3


def test_deployments_have_typed_parameter_forms() -> None:
    deployments = {d.name: d for d in build_deployments(ServiceSettings())}
    names = {f"{d.flow_name}/{d.name}" for d in deployments.values()}
    assert names == {INGEST, PREPROCESS, TRAIN, EVALUATE, NIGHTLY, *STUDIES}
    assert deployments["ingest"].parameters == {"preprocess_after": True}
    # The forms are the same parameter models that `--set` fills on the command line.
    form = parameter_schema(preprocess.fn).model_dump()
    assert set(form["properties"]) == {"task", "recording_ids", "params"}
    stages = form["definitions"]["PreprocessParams"]["properties"]
    assert set(stages) == {"decode", "phases", "retarget", "objects", "rows", "visual", "dataset"}
    trials = parameter_schema(evaluate.fn).model_dump()["definitions"]
    assert trials["EvalParams"]["properties"]["trials"]["default"] == 40
    assert "close_gate" in trials["ControllerParams"]["properties"]
    nightly = parameter_schema(retrain_and_evaluate.fn).model_dump()
    assert nightly["properties"]["task"]["default"] == "serve_bread"
    assert "EvalParams" in nightly["definitions"]
    (schedule,) = deployments["nightly"].schedules
    assert schedule.schedule.cron == "0 2 * * *"


def test_tasks_whose_recordings_are_in_no_dataset_are_found(tmp_path: Path) -> None:
    with Registry(f"sqlite:///{tmp_path / 'registry.db'}") as registry:
        registry.save_recording(
            RecordingRow(
                id="a" * 64, task="serve_bread", status="accepted", original_name="a", raw_path="a"
            )
        )
        assert unbuilt_tasks(registry) == ["serve_bread"]


def test_compose_file_names_server_database_workers_watcher_and_volumes() -> None:
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    assert {"postgres", "prefect-server", "worker", "watcher"} <= set(compose["services"])
    assert {"data", "pgdata"} <= set(compose["volumes"])
    for name in ("worker", "watcher"):
        assert any(v.startswith("data:") for v in compose["services"][name]["volumes"])


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="no docker-compose client")
def test_compose_config_accepts_the_compose_file() -> None:
    """`docker-compose config` validates without an engine (scripts/setup.sh installs it)."""
    result = subprocess.run(
        ["docker-compose", "-p", "humanego", "-f", str(ROOT / "docker" / "compose.yaml"), "config"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "prefect-server" in result.stdout


# --- slow: the real service ------------------------------------------------------------------


def run_three_uploads(service: Service, synthetic_uploads: Callable[..., list[Path]]) -> float:
    uploads = synthetic_uploads(3, seed=11)
    service.start()
    started = time.monotonic()
    for upload in uploads:
        drop_upload(upload, service.data_dir / "inbox")
    url = (
        service.env.get("HUMANEGO_DATABASE_URL") or f"sqlite:///{service.data_dir / 'registry.db'}"
    )
    with Registry(url) as registry:
        wait_for(
            lambda: full_dataset(registry, 3), "3 recordings and their dataset", SERVICE_TIMEOUT_S
        )
    return time.monotonic() - started


@pytest.mark.slow
def test_three_uploads_become_recordings_and_a_dataset_with_no_other_action(
    service: Service, synthetic_uploads: Callable[..., list[Path]]
) -> None:
    took = run_three_uploads(service, synthetic_uploads)
    print(f"3 uploads -> 3 recordings + dataset in {took:.0f} s")
    (nightly,) = [s for s in schedules(service.api, NIGHTLY)]
    assert nightly["schedule"]["cron"] == "0 2 * * *"

    # A manual run of the nightly deployment: trains, evaluates, registers, marks the best.
    with temporary_settings({PREFECT_API_URL: service.api}):
        run = run_deployment(
            NIGHTLY,
            parameters={"overrides": TINY_TRAINING, "evaluation": {"trials": 1}},
            timeout=900,
        )
    assert run.state is not None and run.state.is_completed(), run.state
    with Registry(f"sqlite:///{service.data_dir / 'registry.db'}") as registry:
        (best,) = best_runs(registry).values()
        assert [e.run_id for e in evaluations(registry)] == [best.run_id]
    board = httpx.post(
        f"{service.api}/artifacts/latest/filter",
        json={"artifacts": {"key": {"any_": ["leaderboard"]}}},
        timeout=30,
    ).json()
    assert best.run_id in str(board[0]["data"])
    tree = service.stop()
    assert service.process.returncode == 0
    assert not [p.pid for p in tree if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


@pytest.fixture
def postgres_databases() -> Iterator[tuple[str, str]]:
    """Two fresh databases on the local PostgreSQL (Prefect's, the registry's); dropped after."""
    psycopg = pytest.importorskip("psycopg")
    try:
        admin = psycopg.connect(PG_ADMIN, autocommit=True, connect_timeout=3)
    except psycopg.OperationalError:
        pytest.skip("no PostgreSQL server answers on 127.0.0.1:5432")
    names = [f"humanego_test_{uuid.uuid4().hex[:8]}_{part}" for part in ("prefect", "registry")]
    for name in names:
        admin.execute(f'CREATE DATABASE "{name}"')
    yield (
        f"postgresql+asyncpg://postgres@127.0.0.1:5432/{names[0]}",
        f"postgresql+psycopg://postgres@127.0.0.1:5432/{names[1]}",
    )
    for name in names:
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    admin.close()


PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"


@pytest.mark.slow
def test_three_uploads_on_postgresql(
    tmp_path: Path,
    postgres_databases: tuple[str, str],
    synthetic_uploads: Callable[..., list[Path]],
) -> None:
    prefect_url, registry_url = postgres_databases
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    env = service_env(
        data_dir,
        PREFECT_SERVER_DATABASE_CONNECTION_URL=prefect_url,
        HUMANEGO_DATABASE_URL=registry_url,
    )
    service = Service(data_dir, free_port(), env)
    try:
        took = run_three_uploads(service, synthetic_uploads)
        print(f"PostgreSQL: 3 uploads -> 3 recordings + dataset in {took:.0f} s")
        assert not (data_dir / "registry.db").exists()
        assert not (data_dir / "prefect" / "prefect.db").exists()
        assert schedules(service.api, NIGHTLY)
        service.stop()
    finally:
        if service.process is not None and service.process.poll() is None:
            service.kill()


def stage_artefacts(data_dir: Path) -> dict[Path, float]:
    """Every finished stage artefact folder, with its modification time."""
    root = data_dir / "artefacts"
    return {
        p: p.stat().st_mtime for p in root.glob("*/*") if p.is_dir() and not p.name.startswith(".")
    }


@pytest.mark.slow
def test_a_service_killed_mid_preprocessing_finishes_from_cached_stages_after_a_restart(
    service: Service, synthetic_uploads: Callable[..., list[Path]]
) -> None:
    uploads = synthetic_uploads(3, seed=11)
    service.start()
    for upload in uploads:
        drop_upload(upload, service.data_dir / "inbox")
    with Registry(f"sqlite:///{service.data_dir / 'registry.db'}") as registry:
        wait_for(lambda: len(stage_artefacts(service.data_dir)) >= 3, "some stages done", 600)
        assert not registered_datasets(registry)
        service.kill()
        before = stage_artefacts(service.data_dir)

        service.start()
        wait_for(
            lambda: full_dataset(registry, 3), "the dataset after the restart", SERVICE_TIMEOUT_S
        )
        after = stage_artefacts(service.data_dir)
        assert {p: after[p] for p in before} == before  # finished stages were reused, not redone
        assert len(registry.recordings()) == 3
        assert len(list((service.data_dir / "raw").iterdir())) == 3
        assert len({d.id for d in registered_datasets(registry) if len(d.recording_ids) == 3}) == 1
    service.stop()


def finished_run(api: str, inbox: str) -> dict | None:
    """The deployment's run started with `inbox` as its parameter (not the ingest subflow it
    calls with the same parameter), once it has finished."""
    runs = httpx.post(f"{api}/flow_runs/filter", json={}, timeout=30).json()
    for run in runs:
        started_here = run["deployment_id"] is not None and run["parameters"].get("inbox") == inbox
        if started_here and run["state_type"] in FINAL_STATES:
            return run
    return None


FINAL_STATES = ("COMPLETED", "FAILED", "CRASHED", "CANCELLED")


@pytest.mark.slow
def test_the_dashboard_lists_deployments_and_runs_one_started_from_its_form(
    service: Service, tmp_path: Path
) -> None:
    empty_inbox = tmp_path / "empty_inbox"
    empty_inbox.mkdir()
    with chromium(tmp_path / "chromium-profile") as (sync_api, browser):
        sync_api.expect.set_options(timeout=120_000)  # the UI loads slowly on two busy cores
        service.start()
        ui = f"http://127.0.0.1:{service.port}"
        page = browser.new_page()
        page.set_viewport_size({"width": 1800, "height": 1000})  # narrower folds the schedule
        page.set_default_timeout(120_000)
        page.goto(f"{ui}/deployments")
        with contextlib.suppress(sync_api.TimeoutError):  # "Join the Prefect Community"
            page.get_by_role("button", name="Skip").click(timeout=30_000)  # first visit only
        for name in ("ingest", "preprocess", "train", "evaluate", "nightly"):
            sync_api.expect(page.get_by_role("link", name=name, exact=True).first).to_be_visible()
        schedule = page.get_by_text("At 02:00 AM every day").filter(visible=True).first
        sync_api.expect(schedule).to_be_visible()

        page.get_by_role("link", name="ingest", exact=True).first.click()
        page.get_by_role("button", name="Run", exact=True).first.click()
        page.get_by_role("button", name="Custom run").click()
        page.get_by_role("button", name="str", exact=True).first.click()  # inbox: str | None
        page.get_by_role("group").get_by_role("textbox").first.fill(str(empty_inbox))
        page.get_by_role("button", name="Submit").click()
        page.wait_for_url("**/deployments/deployment/*?tab=Runs")
        run = wait_for(lambda: finished_run(service.api, str(empty_inbox)), "the run", 300)
        assert run["state_type"] == "COMPLETED"
        page.goto(f"{ui}/runs/flow-run/{run['id']}")
        sync_api.expect(page.get_by_text("Completed").first).to_be_visible()
        page.get_by_role("listitem").filter(has_text="Artifacts").first.click()
        summary = page.get_by_text("accepted 0, rejected 0").first  # the ingest artifact
        sync_api.expect(summary).to_be_visible()
    service.stop()


def test_a_setting_selects_the_fan_out_task_runner(monkeypatch: pytest.MonkeyPatch) -> None:
    from prefect.task_runners import ThreadPoolTaskRunner
    from prefect_dask import DaskTaskRunner

    from flows.service.settings import get_service_settings, task_runner

    monkeypatch.setenv("HUMANEGO_FANOUT_WORKERS", "3")
    threads = task_runner(get_service_settings())
    assert isinstance(threads, ThreadPoolTaskRunner) and threads._max_workers == 3
    monkeypatch.setenv("HUMANEGO_TASK_RUNNER", "dask")
    monkeypatch.setenv("HUMANEGO_TASK_RUNNER_ADDRESS", "tcp://10.0.0.5:8786")
    dask = task_runner(get_service_settings())
    assert isinstance(dask, DaskTaskRunner) and dask.address == "tcp://10.0.0.5:8786"
