"""Training on two CPU processes (DDP over gloo, tasks/policy/distributed.py) against one
process of the same global batch, on the small synthetic dataset."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from schemas.errors import HumanEgoError
from tasks.policy.checkpoint import CHECKPOINT
from tasks.policy.config import resolve_config
from tasks.policy.distributed import check_nproc
from tasks.policy.train import TrainResult, fit_policy
from tests.fixtures.datasets import TINY_TRAINING, TrainingKilledError, kill_at

ROOT = Path(__file__).resolve().parents[1]
TINY = [*TINY_TRAINING, "train.num_workers=0"]  # two ranks already fill the two cores
LR = 1e-3  # cpu-small's


def _train(dataset: Path, run_dir: Path, **kwargs) -> tuple[TrainResult, list[dict]]:
    """A TINY training and the loss parts of every step (on rank 0: the whole batch's)."""
    losses: list[dict] = []
    result = fit_policy(
        dataset,
        resolve_config("cpu-small", TINY),
        run_dir,
        on_step=lambda step, total, parts: losses.append(parts),
        **kwargs,
    )
    return result, losses


@pytest.fixture(scope="module")
def one_process(small_dataset, tmp_path_factory):
    return _train(small_dataset, tmp_path_factory.mktemp("one") / "run")


@pytest.fixture(scope="module")
def under_torchrun(small_dataset, tmp_path_factory):
    """Two ranks with torchrun's environment: rank 0 here (fit_policy joins the group), rank 1 a
    process that runs in an empty folder, as `humanego train` runs a rank other than 0."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    env = {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": port, "WORLD_SIZE": "2"}
    rank_1_dir = tmp_path_factory.mktemp("rank_1")
    code = "from tasks.policy.train import fit_policy_worker; fit_policy_worker('cpu')"
    rank_1 = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=rank_1_dir,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "HOME": str(rank_1_dir)}
        | env
        | {"RANK": "1", "LOCAL_RANK": "1"},
    )
    with pytest.MonkeyPatch.context() as patch:
        for key, value in (env | {"RANK": "0", "LOCAL_RANK": "0"}).items():
            patch.setenv(key, value)
        try:
            trained = _train(small_dataset, tmp_path_factory.mktemp("torchrun") / "run")
        finally:
            assert rank_1.wait(timeout=120) == 0
    return trained, rank_1_dir


def _tensors(result: TrainResult, name: str) -> dict[str, torch.Tensor]:
    return load_file(result.run_dir / CHECKPOINT / f"{name}.safetensors")


def test_two_processes_take_the_steps_of_one_process_of_the_same_global_batch(
    one_process, under_torchrun
):
    (one, one_losses), ((two, two_losses), _) = one_process, under_torchrun
    assert len(two_losses) == len(one_losses) == 6
    for a, b in zip(one_losses, two_losses, strict=True):
        assert a.keys() == b.keys() and a == pytest.approx(b, rel=1e-5)
    assert [m["step"] for m in two.metrics] == [2, 4, 6]
    for a, b in zip(one.metrics, two.metrics, strict=True):
        assert a.keys() == b.keys() and a == pytest.approx(b, rel=1e-5, abs=1e-9)
    for name in ("model", "ema"):
        a, b = _tensors(one, name), _tensors(two, name)
        for key in a:
            # Adam turns the rounding noise of gradients that are zero in exact arithmetic
            # (attention key biases) into steps of up to lr: atol is a small share of lr.
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=0.05 * LR, msg=key)


def test_only_rank_0_writes(one_process, under_torchrun):
    (one, _), ((two, _), rank_1_dir) = one_process, under_torchrun
    assert sorted(p.name for p in two.run_dir.rglob("*")) == sorted(
        p.name for p in one.run_dir.rglob("*")
    )
    assert list(rank_1_dir.iterdir()) == []  # its working folder and home


def test_two_process_training_resumes_exactly(small_dataset, tmp_path, under_torchrun):
    """Killed at step 5 (after the checkpoint of step 4), resumed: the uninterrupted run."""
    (uninterrupted, _), _ = under_torchrun
    run_dir = tmp_path / "resumed"
    cfg = resolve_config("cpu-small", TINY)

    with pytest.raises(TrainingKilledError):
        fit_policy(small_dataset, cfg, run_dir, on_step=kill_at(5), nproc=2)
    assert json.loads((run_dir / CHECKPOINT / "state.json").read_text())["step"] == 4
    resumed = fit_policy(small_dataset, cfg, run_dir, nproc=2)
    assert resumed.step == 6 and resumed.metrics == uninterrupted.metrics
    for name in ("model", "ema", "optimizer"):
        a, b = (
            _tensors(uninterrupted, name),
            load_file(run_dir / CHECKPOINT / f"{name}.safetensors"),
        )
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), (name, key)


@pytest.mark.parametrize(
    ("nproc", "env", "message"),
    [
        (0, {}, "--nproc 0: at least 1 process expected"),
        (9, {}, "--nproc 9: more processes than train.batch_size=8"),
        (2, {"WORLD_SIZE": "4"}, r"--nproc 2: torchrun started this process \(WORLD_SIZE=4\)"),
        (1, {"WORLD_SIZE": "16"}, "--nproc 16: more processes than train.batch_size=8"),
    ],
)
def test_a_process_count_that_cannot_train_is_one_clear_error(nproc, env, message, monkeypatch):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    with pytest.raises(HumanEgoError, match=message):
        check_nproc(nproc, resolve_config("cpu-small", TINY))


def test_cli_refuses_nproc_0_in_one_line():
    from flows.cli import app

    result = CliRunner().invoke(app, ["train", "--dataset", "x", "--nproc", "0"])
    assert result.exit_code == 1
    assert result.stderr == "error: --nproc 0: at least 1 process expected\n"


def test_training_deployment_form_takes_nproc():
    from prefect.utilities.callables import parameter_schema

    from flows.train import train

    nproc = parameter_schema(train.fn).model_dump()["properties"]["nproc"]
    assert (nproc["type"], nproc["default"]) == ("integer", 1)


def test_cli_trains_on_two_processes_and_registers_one_run(
    prefect_harness: None, data_settings, small_dataset: Path
) -> None:
    from flows.cli import app
    from storage.datasets import open_dataset, register_dataset
    from storage.registry import Registry

    dataset = open_dataset(small_dataset)
    with Registry.from_settings(data_settings) as registry:
        register_dataset(registry, dataset)
    args = ["train", "--dataset", dataset.info.id, "--nproc", "2"]
    for item in [*TINY, "train.max_steps=4"]:
        args += ["--set", item]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    [row] = json.loads(CliRunner().invoke(app, ["runs", "--json"]).stdout)
    assert row["status"] == "completed"
    assert [m["step"] for m in row["metrics_per_epoch"]] == [2, 4]
