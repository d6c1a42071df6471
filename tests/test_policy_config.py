"""Policy config: the paper's values, profiles, and `key=value` overrides either way."""

from __future__ import annotations

import pytest

from schemas.errors import HumanEgoError
from tasks.policy.config import resolve_config


def test_paper_profile_carries_appendix_i_values():
    cfg = resolve_config("paper")
    assert (cfg.model.layers, cfg.model.width, cfg.model.heads) == (6, 384, 8)
    assert (cfg.model.dropout, cfg.model.patch_size) == (0.05, 16)
    assert (cfg.train.lr, cfg.train.warmup_steps, cfg.train.min_lr_ratio) == (1e-4, 200, 0.05)
    assert (cfg.train.batch_size, cfg.train.epochs, cfg.train.grad_clip) == (32, 400, 1.0)
    assert cfg.train.ema_decay == 0.999 and cfg.train.euler_steps == 20
    assert (cfg.loss.w_pos, cfg.loss.w_rot, cfg.loss.w_grasp) == (5, 1, 10)
    assert (cfg.loss.om_pos, cfg.loss.om_rot, cfg.loss.trace_2d) == (2.5, 0.5, 20)
    assert cfg.augment.crop_scale == (0.7, 1.0) and cfg.augment.erase_holes == (3, 8)


def test_cpu_small_is_smaller_but_keeps_the_loss_weights():
    small, paper = resolve_config("cpu-small"), resolve_config("paper")
    assert small.model.width < paper.model.width and small.model.layers < paper.model.layers
    assert small.loss == paper.loss and small.profile == "cpu-small"


def test_overrides_set_nested_and_leaf_keys_and_switch_booleans_both_ways():
    cfg = resolve_config(
        "paper",
        [
            "model.region_attention=off",
            "use_image=false",
            "max_steps=12",
            "augment.enabled=no",
            "crop_scale=0.8,1.0",
            "erase_holes=[2, 4]",
        ],
    )
    assert cfg.model.region_attention is False and cfg.model.use_image is False
    assert cfg.train.max_steps == 12 and cfg.augment.enabled is False
    assert cfg.augment.crop_scale == (0.8, 1.0) and cfg.augment.erase_holes == (2, 4)
    back = resolve_config("cpu-small", ["region_attention=on", "max_steps=none", "use_image=1"])
    assert back.model.region_attention and back.model.use_image and back.train.max_steps is None


def test_unknown_override_key_is_one_clear_error():
    with pytest.raises(HumanEgoError, match=r"--set model\.nlayers: unknown key"):
        resolve_config("paper", ["model.nlayers=3"])


def test_ambiguous_leaf_name_asks_for_the_full_key():
    with pytest.raises(HumanEgoError, match=r"ambiguous key \(model.trace_2d, loss.trace_2d\)"):
        resolve_config("paper", ["trace_2d=0"])


def test_bad_override_value_and_unknown_profile_are_errors():
    with pytest.raises(HumanEgoError, match="--set layers=many"):
        resolve_config("paper", ["layers=many"])
    with pytest.raises(HumanEgoError, match="latent_consistency=5"):
        resolve_config("paper", ["loss.latent_consistency=5"])
    with pytest.raises(HumanEgoError, match="expected key=value"):
        resolve_config("paper", ["layers"])
    with pytest.raises(HumanEgoError, match="--profile huge: unknown"):
        resolve_config("huge")
