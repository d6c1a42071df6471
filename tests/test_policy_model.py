"""Policy model and flow matching: context reuse, fitting one batch, multi-modal sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasks.policy.config import AugmentConfig, LossConfig, ModelConfig
from tasks.policy.data import load_policy_data, make_batch
from tasks.policy.flow_matching import (
    dimension_weights,
    flow_matching_loss,
    sample_chunk,
    training_loss,
)
from tasks.policy.model import PolicyModel, conv_patch_embedding
from tasks.policy.processor import Normalizer

TINY = {"layers": 1, "heads": 2, "width": 32, "dropout": 0.0, "encoder_layers": 1}


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def batch(small_dataset):
    data = load_policy_data(small_dataset)
    norm = Normalizer.for_data(data, relative=True)
    frames = np.array([3, 40, 100, 170, 300])
    raw = make_batch(data, norm, frames, np.random.default_rng(0), AugmentConfig())
    return {k: torch.from_numpy(v) for k, v in raw.items()}


def test_reused_context_plans_exactly_like_reencoding_every_step(batch):
    torch.manual_seed(0)
    model = PolicyModel(ModelConfig(**TINY, patch_size=40)).eval()
    x0 = torch.randn(batch["action"].shape, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        reused = sample_chunk(model, model.encode_context(batch), x0, steps=20)
        x = x0
        for i in range(20):
            t = torch.full((x.shape[0],), i / 20)
            x = x + model.velocity(x, t, model.encode_context(batch)) / 20
    torch.testing.assert_close(reused, x, rtol=0, atol=1e-6)


@pytest.mark.parametrize("patch_size", [40, 16, 36])  # 36 divides neither side: a cropped edge
def test_patch_matmul_equals_the_patch_convolution_and_its_gradient(batch, patch_size):
    torch.manual_seed(0)
    model = PolicyModel(ModelConfig(**TINY, patch_size=patch_size))
    image = batch["observation.image"]
    fast, slow = model.embed_patches(image), conv_patch_embedding(model, image)
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-4)
    grads = []
    for out in (fast, slow):
        model.zero_grad()
        (out * torch.linspace(-1, 1, out.shape[-1])).square().sum().backward()
        grads.append((model.patch.weight.grad.clone(), model.patch.bias.grad.clone()))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)


def test_every_head_and_ablation_switch_runs_and_masks(batch):
    for switches in (
        {},
        {"use_image": False},
        {"use_ict": False, "region_attention": False},
        {"object_motion": False, "trace_2d": False, "latent_consistency": False},
    ):
        model = PolicyModel(ModelConfig(**TINY, patch_size=40, **switches))
        loss, parts = training_loss(model, batch, LossConfig())
        loss.backward()
        assert torch.isfinite(loss)
        heads = {"om", "trace", "lc"} & parts.keys()
        assert heads == (set() if "object_motion" in switches else {"om", "trace", "lc"})


def test_region_attention_sigma_is_learned(batch):
    model = PolicyModel(ModelConfig(**TINY, patch_size=40, region_attention=True))
    loss, _ = training_loss(model, batch, LossConfig())
    loss.backward()
    assert model.log_sigma.grad is not None and model.log_sigma.grad.abs() > 0


def test_single_batch_is_fitted_to_near_zero_loss(batch):
    """The classic sanity check: one batch with the same noise and flow times at every step."""
    torch.manual_seed(0)
    model = PolicyModel(ModelConfig(**{**TINY, "width": 64}, use_image=False))
    inputs = {k: v[:4] for k, v in batch.items()}
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    weights = dimension_weights(LossConfig())
    losses = []
    for _ in range(150):
        torch.manual_seed(1)  # the same x0 and t every step
        ctx = model.encode_context(inputs)
        loss = flow_matching_loss(model, ctx, inputs["action"], inputs["action_mask"], weights)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.01 * losses[0]


@pytest.mark.slow  # about a minute per case on the shared 2-core machine
@pytest.mark.parametrize("dims", [1, 2])
def test_two_mode_actions_are_sampled_in_proportion_not_averaged(dims):
    """Actions +c (70 %) or -c (30 %) for one observation: sampling must return both modes."""
    torch.manual_seed(0)
    heads = {"object_motion": False, "trace_2d": False, "latent_consistency": False}
    cfg = ModelConfig(**{**TINY, "width": 64, "layers": 2, "encoder_layers": 0}, **heads)
    model = PolicyModel(cfg.model_copy(update={"use_image": False}), horizon=2)
    obs = {
        "observation.ict": torch.zeros(1, 8, 29),
        "observation.ict_mask": torch.ones(1, 8, dtype=torch.bool),
    }
    centre = torch.zeros(20)
    centre[:dims] = torch.tensor([1.0, 0.5])[:dims] * 3.0
    mask = torch.zeros(1, 2, 20, dtype=torch.bool)
    mask[..., :dims] = True
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    B = 64
    batch_obs = {k: v.expand(B, *v.shape[1:]) for k, v in obs.items()}
    for _ in range(400):
        sign = torch.where(torch.rand(B) < 0.7, 1.0, -1.0)
        x1 = sign[:, None, None] * centre
        ctx = model.encode_context(batch_obs)
        loss = flow_matching_loss(model, ctx, x1, mask.expand(B, -1, -1), torch.ones(20))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    model.eval()
    N = 1000
    x0 = torch.randn(N, 2, 20, generator=torch.Generator().manual_seed(2))
    many = {k: v.expand(N, *v.shape[1:]) for k, v in obs.items()}
    samples = sample_chunk(model, model.encode_context(many), x0)
    # Each sample projected on the mode axis: +1 and -1 are the modes, 0.4 is their mean.
    proj = (samples[..., :dims] * centre[:dims]).sum(-1).mean(-1) / centre[:dims].square().sum()
    assert abs(float((proj > 0).float().mean()) - 0.7) < 0.1
    assert float(((proj - 0.4).abs() < 0.2).float().mean()) < 0.1
    assert float(((proj.abs() - 1).abs() < 0.5).float().mean()) > 0.8
