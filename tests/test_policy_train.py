"""Training loop, checkpoints and the inference API on the small synthetic dataset."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from tasks.policy.checkpoint import CHECKPOINT, STATE
from tasks.policy.config import resolve_config
from tasks.policy.data import decode_jpeg, load_policy_data
from tasks.policy.inference import Observation, Policy
from tasks.policy.train import fit_policy, lr_factor
from tests.fixtures.datasets import TINY_TRAINING, TrainingKilledError, kill_at

TINY = [*TINY_TRAINING, "train.num_workers=1"]


@pytest.fixture(scope="module")
def uninterrupted(small_dataset, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "full"
    result = fit_policy(small_dataset, resolve_config("cpu-small", TINY), run_dir)
    return result


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    assert lr_factor(0, 200, 1000, 0.05) == pytest.approx(1 / 200)
    assert lr_factor(199, 200, 1000, 0.05) == pytest.approx(1.0)
    assert lr_factor(600, 200, 1000, 0.05) == pytest.approx(0.525)
    assert lr_factor(1000, 200, 1000, 0.05) == pytest.approx(0.05)


def test_checkpoint_is_safetensors_and_json_with_metrics_per_checkpoint(uninterrupted):
    folder = uninterrupted.run_dir / CHECKPOINT
    assert sorted(p.name for p in folder.iterdir()) == [
        "ema.safetensors",
        "model.safetensors",
        "optimizer.safetensors",
        "state.json",
    ]
    state = json.loads((folder / "state.json").read_text())
    assert state["step"] == 6 and state["dataset_id"].startswith("synthetic-")
    assert state["config"]["model"]["width"] == 32 and "action" in state["stats"]
    assert [m["step"] for m in state["metrics"]] == [2, 4, 6]
    last = state["metrics"][-1]
    for key in ("position_error_mm", "rotation_error_deg", "grasp_f1"):
        assert np.isfinite(last[key]) and np.isfinite(last["plan_" + key])
    assert last["plan_position_error_mm"] != last["position_error_mm"]  # x0 = 0 vs drawn noise
    raw, ema = load_file(folder / "model.safetensors"), load_file(folder / "ema.safetensors")
    assert not torch.equal(raw["action_out.weight"], ema["action_out.weight"])


def test_resumed_run_matches_an_uninterrupted_one(small_dataset, tmp_path, uninterrupted):
    run_dir = tmp_path / "resumed"
    cfg = resolve_config("cpu-small", TINY)

    with pytest.raises(TrainingKilledError):
        fit_policy(small_dataset, cfg, run_dir, on_step=kill_at(5))
    assert json.loads((run_dir / CHECKPOINT / "state.json").read_text())["step"] == 4
    resumed = fit_policy(small_dataset, cfg, run_dir)
    assert resumed.step == 6 and resumed.metrics == uninterrupted.metrics
    for name in ("model", "ema", "optimizer"):
        a = load_file(uninterrupted.run_dir / CHECKPOINT / f"{name}.safetensors")
        b = load_file(run_dir / CHECKPOINT / f"{name}.safetensors")
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6)


def test_policy_plans_a_denormalised_chunk_from_one_observation(small_dataset, uninterrupted):
    data = load_policy_data(small_dataset)
    policy = Policy.load(uninterrupted.run_dir)
    obs = Observation(
        image=decode_jpeg(data, 10),
        ict=data.ict[10],
        ict_mask=data.ict_mask[10],
        anchor_uv=data.keypoints_2d[10, 2],
    )
    chunk = policy.plan(obs)
    assert chunk.positions.shape == (50, 2, 3) and chunk.rotations.shape == (50, 2, 3, 3)
    eye = np.einsum("thji,thjk->thik", chunk.rotations, chunk.rotations)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(chunk.rotations), 1.0, atol=1e-6)
    assert np.array_equal(chunk.closed, chunk.grasp > 0.6)
    assert list(chunk.hand_mask) == [False, True]
    assert np.all(np.abs(chunk.positions[:, 1]) < 5.0)  # metres in REF, not normalised units
    again = policy.plan(obs)  # the plan noise is fixed at load time
    np.testing.assert_array_equal(again.positions, chunk.positions)
    assert not policy.noise.any()  # x0 = 0 by default; the paper's one draw on request
    drawn = Policy.load(uninterrupted.run_dir, noise_seed=0)
    assert drawn.noise.abs().mean() > 0.5
    assert not np.allclose(drawn.plan(obs).positions, chunk.positions)


def test_observation_with_a_wrong_shape_is_one_clear_error(uninterrupted):
    from schemas.errors import HumanEgoError

    policy = Policy.load(uninterrupted.run_dir / CHECKPOINT)
    bad = Observation(
        image=np.zeros((480, 640, 3), np.uint8), ict=np.zeros((8, 29)), ict_mask=np.zeros(8, bool)
    )
    with pytest.raises(HumanEgoError, match=r"image: expected shape \(240, 320, 3\)"):
        policy.plan(bad)


def test_checkpoint_with_an_unknown_config_field_is_one_clear_error(uninterrupted, tmp_path):
    """A checkpoint from another code version names the file and the field, not a traceback."""
    from schemas.errors import HumanEgoError

    folder = tmp_path / CHECKPOINT
    shutil.copytree(uninterrupted.run_dir / CHECKPOINT, folder)
    state = json.loads((folder / STATE).read_text())
    state["config"]["loss"]["w_close"] = 16.0
    (folder / STATE).write_text(json.dumps(state))
    with pytest.raises(HumanEgoError, match=r"state\.json: config\.loss\.w_close: Extra inputs"):
        Policy.load(tmp_path)
