"""The feature declaration drives both sides: training batches and the inference inputs."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from schemas.constants import TOKEN_DIM
from schemas.errors import HumanEgoError
from tasks.policy.checkpoint import CHECKPOINT, save_checkpoint
from tasks.policy.config import AugmentConfig, resolve_config
from tasks.policy.data import decode_jpeg, make_batch
from tasks.policy.features import FEATURES, INPUT_FEATURES, Norm, batch_keys
from tasks.policy.flow_matching import training_loss
from tasks.policy.inference import Observation, Policy
from tasks.policy.model import PolicyModel
from tasks.policy.processor import Normalizer

TINY = ["model.layers=1", "model.width=32", "model.heads=2", "model.encoder_layers=1"]


@pytest.fixture(scope="module")
def norm(policy_data):
    return Normalizer.for_data(policy_data, relative=False)


def _observation(policy_data, row: int, anchor_seen: bool = True) -> Observation:
    uv = policy_data.keypoints_2d[row, 2] if anchor_seen else None
    return Observation(
        decode_jpeg(policy_data, row), policy_data.ict[row], policy_data.ict_mask[row], uv
    )


def _assert_declared(batch, features, size: int) -> None:
    declared = batch_keys(features)
    assert batch.keys() == declared.keys()
    for key, (shape, dtype) in declared.items():
        value = np.asarray(batch[key])
        assert value.shape == (size, *shape) and value.dtype == dtype, key


@pytest.mark.parametrize("augmented", [False, True])
def test_training_batch_holds_exactly_the_declared_features(policy_data, norm, augmented):
    rng = np.random.default_rng(0) if augmented else None
    batch = make_batch(policy_data, norm, policy_data.frames("train")[:6], rng, AugmentConfig())
    _assert_declared(batch, FEATURES, 6)


def test_policy_inputs_are_the_declared_input_features(policy_data, norm):
    cfg = resolve_config("cpu-small", TINY)
    policy = Policy(PolicyModel(cfg.model), cfg, norm, torch.device("cpu"))
    fields = {f"observation.{f.name}" for f in dataclasses.fields(Observation)}
    assert fields <= batch_keys(INPUT_FEATURES).keys()
    for seen in (True, False):
        inputs = policy.inputs(_observation(policy_data, 10, seen))
        _assert_declared({k: v.numpy() for k, v in inputs.items()}, INPUT_FEATURES, 1)
        assert bool(inputs["observation.anchor_uv_mask"]) is seen
    # Training and inference hand the network the same values for the same frame.
    batch = make_batch(policy_data, norm, np.array([10]), None, AugmentConfig())
    inputs = policy.inputs(_observation(policy_data, 10))
    for key in inputs:
        np.testing.assert_array_equal(inputs[key].numpy(), batch[key], err_msg=key)
    # The network and the losses read nothing but declared features.
    torch_batch = {k: torch.from_numpy(v) for k, v in batch.items()}
    training_loss(policy.model, torch_batch, cfg.loss)


def test_only_features_declared_mean_std_are_standardised(policy_data, norm):
    """A normaliser of zero mean and unit spread changes exactly the MEAN_STD features."""
    unit = Normalizer(
        hand_pos_mean=np.zeros((2, 3), np.float32),
        hand_pos_std=np.ones((2, 3), np.float32),
        anchor_pos_mean=np.zeros(3, np.float32),
        anchor_pos_std=np.ones(3, np.float32),
        relative=False,
    )
    frames = policy_data.frames("train")[::11]
    fitted = make_batch(policy_data, norm, frames, None, AugmentConfig())
    raw = make_batch(policy_data, unit, frames, None, AugmentConfig())
    changed = {k for k in FEATURES if not np.array_equal(fitted[k], raw[k])}
    assert changed == {k for k, f in FEATURES.items() if f.norm is Norm.MEAN_STD}


@pytest.fixture(scope="module")
def checkpoint(policy_data, norm, tmp_path_factory):
    """An untrained tiny policy saved as a checkpoint."""
    cfg = resolve_config("cpu-small", TINY)
    model = PolicyModel(cfg.model)
    optimizer = torch.optim.AdamW(model.parameters())
    state = {"config": cfg.model_dump(mode="json"), "normalizer": norm.to_json()}
    return save_checkpoint(tmp_path_factory.mktemp("run"), model, model, optimizer, state)


def test_checkpoint_of_the_declared_features_loads_and_plans(checkpoint, policy_data):
    chunk = Policy.load(checkpoint).plan(_observation(policy_data, 10))
    assert chunk.positions.shape == (50, 2, 3)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda w: w | {"ict_proj.weight": torch.zeros(32, TOKEN_DIM + 1)},
            r"ema\.safetensors: ict_proj\.weight: shape \(32, 30\), this code's features give "
            r"\(32, 29\) \(a checkpoint written for other features\?\)$",
        ),
        (
            lambda w: {k: v for k, v in w.items() if k != "action_out.bias"},
            r"ema\.safetensors: action_out\.bias: missing \(a checkpoint of another code",
        ),
    ],
    ids=["token-width", "missing-weight"],
)
def test_checkpoint_whose_features_do_not_match_is_one_clear_error(
    checkpoint, tmp_path, change, message
):
    folder = tmp_path / CHECKPOINT
    shutil.copytree(checkpoint, folder)
    save_file(change(load_file(folder / "ema.safetensors")), folder / "ema.safetensors")
    with pytest.raises(HumanEgoError, match=message) as error:
        Policy.load(folder)
    assert "\n" not in str(error.value)
