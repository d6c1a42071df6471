"""Conditional flow matching on action chunks (section 3.4 eq. fm_loss, appendix F.1) and the
Euler sampler of appendix G.3, plus the auxiliary losses of eq. total_loss.

Grasp space: the grasp channel is trained by the velocity MSE directly on the dataset's grasp
value in {0 open, 1 closed}, and decoded as that same value: the Euler sample's grasp channel is
the quantity the 0.6 threshold is applied to (no sigmoid; a predicted 0 is clearly open).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from schemas.constants import ACTION_DIM
from tasks.policy.config import LossConfig
from tasks.policy.features import GRASP_DIMS, POS_DIMS, ROT_DIMS
from tasks.policy.model import Context, PolicyModel


def dimension_weights(cfg: LossConfig) -> Tensor:
    """(20,) w_p on positions, w_r on 6D rotations, w_g on grasp."""
    w = torch.empty(ACTION_DIM)
    w[POS_DIMS], w[ROT_DIMS], w[GRASP_DIMS] = cfg.w_pos, cfg.w_rot, cfg.w_grasp
    return w


MaskedMean = Callable[[Tensor, Tensor], Tensor]
"""(sum of masked errors, element count) -> their mean. Under DDP each rank's share of the
whole batch's mean, so that averaged gradients are the 1-process gradient
(tasks/policy/distributed.py)."""


def local_mean(total: Tensor, count: Tensor) -> Tensor:
    return total / count.clamp_min(1.0)


def masked_mse(
    pred: Tensor,
    target: Tensor,
    mask: Tensor,
    weights: Tensor | None = None,
    mean: MaskedMean = local_mean,
) -> Tensor:
    """Mean of (weighted) squared errors over the elements where `mask` (broadcast) is True."""
    err = (pred.float() - target).square()
    if weights is not None:
        err = err * weights
    m = mask.to(err.dtype).expand_as(err)
    return mean((err * m).sum(), m.sum())


FlowNoise = tuple[Tensor, Tensor]  # x0 (B, K, 20) and flow times t (B,)


def flow_noise(shape: torch.Size, device: torch.device) -> FlowNoise:
    """x0 ~ N(0, I) of `shape` (B, K, 20), then t ~ U(0, 1) of (B,), from the torch RNG."""
    return torch.randn(shape, device=device), torch.rand(shape[0], device=device)


def flow_matching_loss(
    model: PolicyModel,
    ctx: Context,
    x1: Tensor,
    mask: Tensor,
    weights: Tensor,
    mean: MaskedMean = local_mean,
    noise: FlowNoise | None = None,
) -> Tensor:
    """Velocity MSE along x_t = (1 - t) x0 + t x1; (x0, t) drawn here unless given."""
    x0, t = flow_noise(x1.shape, x1.device) if noise is None else noise
    x_t = (1 - t[:, None, None]) * x0 + t[:, None, None] * x1
    return masked_mse(model.velocity(x_t, t, ctx), x1 - x0, mask, weights, mean)


def training_loss(
    model: PolicyModel,
    batch: dict[str, Tensor],
    cfg: LossConfig,
    mean: MaskedMean = local_mean,
    noise: FlowNoise | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """Eq. total_loss: flow matching plus the enabled auxiliary objectives, each masked."""
    ctx = model.encode_context(batch)
    weights = dimension_weights(cfg).to(batch["action"].device)
    fm = flow_matching_loss(model, ctx, batch["action"], batch["action_mask"], weights, mean, noise)
    parts = {"fm": fm}
    aux = model.auxiliary(ctx)
    if "object_motion" in aux:
        w = torch.tensor([cfg.om_pos] * 3 + [cfg.om_rot] * 6, device=fm.device)
        mask = batch["object_motion_mask"][..., None]
        parts["om"] = masked_mse(aux["object_motion"], batch["object_motion"], mask, w, mean)
    if "trace_2d" in aux:
        mask = batch["trace_2d_mask"][..., None]
        trace = masked_mse(aux["trace_2d"], batch["trace_2d"], mask, mean=mean)
        parts["trace"] = cfg.trace_2d * trace
    if "future_hands" in aux:
        mask = batch["future_hands_mask"][..., None]
        lc = masked_mse(aux["future_hands"], batch["future_hands"], mask, mean=mean)
        parts["lc"] = cfg.latent_consistency * lc
    loss = sum(parts.values())
    return loss, {k: float(v.detach()) for k, v in parts.items()}


@torch.no_grad()
def sample_chunk(model: PolicyModel, ctx: Context, x0: Tensor, steps: int = 20) -> Tensor:
    """Fixed-step Euler from noise x0 (B, K, 20) at t = 0 to the action chunk at t = 1."""
    x, dt = x0, 1.0 / steps
    for i in range(steps):
        t = torch.full((x.shape[0],), i * dt, device=x.device)
        x = x + model.velocity(x, t, ctx).float() * dt
    return x
