"""The per-recording fan-out through each task runner a setting selects: threads, Dask, Ray.

Dask and Ray run the tasks in worker processes, so these tests are also the ones that show
the tasks, their arguments (settings, registry, futures) and their results pickle.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from prefect.task_runners import ThreadPoolTaskRunner
from prefect_dask import DaskTaskRunner

from flows.ingest import ingest
from flows.preprocess import preprocess
from flows.service.settings import get_service_settings, task_runner
from schemas.errors import HumanEgoError
from storage.datasets import registered_datasets
from storage.registry import Registry
from storage.settings import Settings


def drop_upload(upload: Path, inbox: Path) -> None:
    """Copy an upload as a user would: the folder first, its `.done` marker last."""
    target = inbox / upload.parent.name
    target.mkdir(parents=True, exist_ok=True)
    shutil.copytree(upload, target / upload.name)
    (target / f"{upload.name}.done").touch()


@pytest.fixture
def local_ray(monkeypatch: pytest.MonkeyPatch) -> Iterator[type]:
    """A local Ray instance on two CPUs, a small object store, no dashboard, loopback only;
    the RayTaskRunner joins it rather than starting its own."""
    ray = pytest.importorskip("ray")
    prefect_ray = pytest.importorskip("prefect_ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(
        num_cpus=2,
        object_store_memory=100 * 2**20,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
    )
    yield prefect_ray.RayTaskRunner
    ray.shutdown()


def test_a_local_dask_cluster_has_fanout_workers_and_an_address_replaces_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HUMANEGO_TASK_RUNNER", "dask")
    monkeypatch.setenv("HUMANEGO_FANOUT_WORKERS", "3")
    local = task_runner(get_service_settings())
    assert isinstance(local, DaskTaskRunner) and local.address is None
    assert local.cluster_kwargs == {
        "n_workers": 3,
        "threads_per_worker": 1,
        "dashboard_address": None,
    }
    monkeypatch.setenv("HUMANEGO_TASK_RUNNER_ADDRESS", "tcp://10.0.0.5:8786")
    remote = task_runner(get_service_settings())
    assert remote.address == "tcp://10.0.0.5:8786" and remote.cluster_kwargs == {}


def test_the_ray_runner_joins_a_named_cluster_or_starts_a_bounded_local_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    prefect_ray = pytest.importorskip("prefect_ray")
    monkeypatch.setenv("HUMANEGO_TASK_RUNNER", "ray")
    local = task_runner(get_service_settings())
    assert isinstance(local, prefect_ray.RayTaskRunner) and local.address is None
    assert local.init_kwargs["num_cpus"] == 2 and local.init_kwargs["include_dashboard"] is False
    monkeypatch.setenv("HUMANEGO_TASK_RUNNER_ADDRESS", "ray://head:10001")
    assert task_runner(get_service_settings()).address == "ray://head:10001"


def test_a_runner_whose_package_is_missing_is_one_line_naming_the_install(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "prefect_ray", None)  # import fails
    monkeypatch.setenv("HUMANEGO_TASK_RUNNER", "ray")
    with pytest.raises(HumanEgoError, match=r"HUMANEGO_TASK_RUNNER=ray: needs prefect-ray"):
        task_runner(get_service_settings())


@pytest.mark.slow
@pytest.mark.parametrize("runner", ["threads", "dask", "ray"])
def test_uploads_fan_out_through_the_selected_runner_into_recordings_and_a_dataset(
    runner: str,
    request: pytest.FixtureRequest,
    prefect_harness: None,
    data_settings: Settings,
    synthetic_uploads: Callable[..., list[Path]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The ingest and preprocess flows with HUMANEGO_TASK_RUNNER's runner (a served flow module
    picks it when it is imported; here it is applied to the already imported flows)."""
    runner_class = {
        "threads": ThreadPoolTaskRunner,
        "dask": DaskTaskRunner,
        "ray": request.getfixturevalue("local_ray") if runner == "ray" else None,
    }[runner]
    submitted: list[str] = []
    submit = runner_class.submit

    def spy(self: object, task: object, *args: object, **kwargs: object) -> object:
        submitted.append(task.name)  # type: ignore[attr-defined]
        return submit(self, task, *args, **kwargs)

    monkeypatch.setattr(runner_class, "submit", spy)
    monkeypatch.setenv("HUMANEGO_TASK_RUNNER", runner)
    for upload in synthetic_uploads(2, seed=11):
        drop_upload(upload, data_settings.inbox_dir)

    runner = task_runner(get_service_settings())
    ingested = ingest.with_options(task_runner=runner)()
    built = preprocess.with_options(task_runner=task_runner(get_service_settings()))(
        task="serve_bread"
    )

    assert ingested.accepted == 2, ingested
    with Registry.from_settings(data_settings) as registry:
        recordings = sorted(r.id for r in registry.recordings(status="accepted"))
        (dataset,) = registered_datasets(registry)
    assert len(recordings) == 2 and built.recordings == recordings, built.failures
    assert sorted(dataset.recording_ids) == recordings and dataset.id == built.dataset_id
    assert built.episodes == 2 and built.frames > 0
    # every upload and every stage of both recordings went through the selected runner
    assert submitted.count("ingest_upload_task") == 2
    assert len(submitted) >= 2 + 2 * 6, submitted
