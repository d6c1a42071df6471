"""The policy network (paper section 3.4, appendix F.1), the whole model in one file.

Context: a learned null token, the ICT tokens (linearly projected, padding masked out of
attention) and the image (a patch embedding of the 240x320 frame with a fixed 2D sin-cos
position embedding), mixed by a small transformer encoder. The velocity field is a transformer
decoder over K = 50 action queries (learned positions + the flow time through a sinusoidal
embedding and an MLP): self-attention over the chunk, cross-attention to the context. Region
attention adds log w(u, v) of eq. region_attention (a Gaussian spotlight on the anchor's 2D
position, learnable sigma) to the image logits, i.e. it multiplies the attention weights by w.
The auxiliary heads (object motion, 2D trace, latent consistency) read the same encoded context.

`encode_context` runs once per plan; it also projects every decoder layer's cross-attention keys
and values, so each of the 20 Euler steps of `velocity` costs only the decoder over 50 queries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from schemas.constants import (
    ACTION_DIM,
    CHUNK_SIZE,
    NUM_TRACE_KEYPOINTS,
    POLICY_IMAGE_HEIGHT,
    POLICY_IMAGE_WIDTH,
    POSE9,
    TOKEN_DIM,
)
from tasks.policy.config import ModelConfig
from tasks.policy.features import IMAGE_MEAN, IMAGE_STD


@dataclass
class Context:
    """The encoded observation, reused by every Euler step of one plan."""

    tokens: Tensor  # (B, S, D) encoded context
    pad_bias: Tensor  # (B, 1, 1, S) 0 or -inf: padding masked out of attention
    cross_bias: Tensor  # (B, 1, 1, S) pad_bias plus the region-attention spotlight
    cross_kv: list[tuple[Tensor, Tensor]]  # per decoder layer: keys, values (B, H, S, D/H)


def sincos_2d(rows: int, cols: int, width: int) -> Tensor:
    """(rows * cols, width) fixed 2D sin-cos position embedding (half for y, half for x)."""
    quarter = width // 4
    freq = 1.0 / (10000 ** (torch.arange(quarter) / quarter))
    y, x = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
    parts = []
    for coord in (y.flatten(), x.flatten()):
        angle = coord[:, None].float() * freq[None]
        parts += [angle.sin(), angle.cos()]
    emb = torch.cat(parts, dim=1)
    return F.pad(emb, (0, width - emb.shape[1]))


def sinusoidal_time(t: Tensor, width: int) -> Tensor:
    """(B,) flow times in [0, 1] -> (B, width) sinusoidal features."""
    half = width // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    angle = 1000.0 * t[:, None].float() * freq[None]
    return torch.cat([angle.sin(), angle.cos()], dim=1)


class Attention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def keys_values(self, source: Tensor) -> tuple[Tensor, Tensor]:
        B, S, D = source.shape
        k, v = self.kv(source).view(B, S, 2, self.heads, D // self.heads).unbind(2)
        return k.transpose(1, 2), v.transpose(1, 2)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], bias: Tensor | None) -> Tensor:
        B, N, D = x.shape
        q = self.q(x).view(B, N, self.heads, D // self.heads).transpose(1, 2)
        k, v = kv
        mask = None if bias is None else bias.to(q.dtype)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        return self.out(y.transpose(1, 2).reshape(B, N, D))


class MLP(nn.Sequential):
    def __init__(self, width: int, hidden: int, out: int, dropout: float = 0.0) -> None:
        super().__init__(
            nn.Linear(width, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, out)
        )


class EncoderLayer(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        D = cfg.width
        self.ln1, self.ln2 = nn.LayerNorm(D), nn.LayerNorm(D)
        self.attn = Attention(D, cfg.heads, cfg.dropout)
        self.mlp = MLP(D, cfg.ff_mult * D, D, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:
        h = self.ln1(x)
        x = x + self.drop(self.attn(h, self.attn.keys_values(h), bias))
        return x + self.drop(self.mlp(self.ln2(x)))


class DecoderLayer(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        D = cfg.width
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(D), nn.LayerNorm(D), nn.LayerNorm(D)
        self.self_attn = Attention(D, cfg.heads, cfg.dropout)
        self.cross_attn = Attention(D, cfg.heads, cfg.dropout)
        self.mlp = MLP(D, cfg.ff_mult * D, D, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, ctx_kv: tuple[Tensor, Tensor], bias: Tensor) -> Tensor:
        h = self.ln1(x)
        x = x + self.drop(self.self_attn(h, self.self_attn.keys_values(h), None))
        x = x + self.drop(self.cross_attn(self.ln2(x), ctx_kv, bias))
        return x + self.drop(self.mlp(self.ln3(x)))


class DeconvHead(nn.Module):
    """(B, D) -> (B, K, out): a linear seed of K/2 steps, one transposed conv doubling it
    (the "shallow deconvolution stack" of appendix F.1)."""

    def __init__(self, width: int, out: int, horizon: int) -> None:
        super().__init__()
        self.channels, self.seed_len, self.horizon = width // 2, math.ceil(horizon / 2), horizon
        self.seed = nn.Linear(width, self.channels * self.seed_len)
        self.up = nn.ConvTranspose1d(self.channels, self.channels, 4, stride=2, padding=1)
        self.proj = nn.Conv1d(self.channels, out, 3, padding=1)

    def forward(self, pooled: Tensor) -> Tensor:
        x = self.seed(pooled).view(-1, self.channels, self.seed_len)
        x = self.proj(F.gelu(self.up(F.gelu(x))))
        return x[..., : self.horizon].transpose(1, 2)


class PolicyModel(nn.Module):
    def __init__(self, cfg: ModelConfig, horizon: int = CHUNK_SIZE) -> None:
        super().__init__()
        if cfg.width % cfg.heads:
            raise ValueError(f"model.width {cfg.width} must be a multiple of model.heads")
        self.cfg, self.horizon = cfg, horizon
        D = cfg.width
        self.null_token = nn.Parameter(torch.zeros(1, 1, D))
        self.ict_proj = nn.Linear(TOKEN_DIM, D)
        self.stream = nn.Parameter(torch.zeros(3, D))  # null, ICT, image stream embeddings
        P = cfg.patch_size
        rows, cols = POLICY_IMAGE_HEIGHT // P, POLICY_IMAGE_WIDTH // P
        self.patch = nn.Conv2d(3, D, P, stride=P)
        self.register_buffer("image_pos", sincos_2d(rows, cols, D), persistent=False)
        # Patch centres in image heights (u scaled by W/H) for the region-attention distance.
        v, u = torch.meshgrid(
            (torch.arange(rows) + 0.5) / rows, (torch.arange(cols) + 0.5) / cols, indexing="ij"
        )
        aspect = POLICY_IMAGE_WIDTH / POLICY_IMAGE_HEIGHT
        centres = torch.stack([u.flatten() * aspect, v.flatten()], dim=1)
        self.register_buffer("patch_centres", centres, persistent=False)
        self.log_sigma = nn.Parameter(torch.tensor(math.log(cfg.region_sigma_init)))
        self.encoder = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.encoder_layers))
        self.ctx_norm = nn.LayerNorm(D)

        self.action_in = nn.Linear(ACTION_DIM, D)
        self.query_pos = nn.Parameter(torch.randn(horizon, D) * 0.02)
        self.time_mlp = MLP(D, 4 * D, D)
        self.decoder = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.layers))
        self.out_norm = nn.LayerNorm(D)
        self.action_out = nn.Linear(D, ACTION_DIM)

        self.pool_query = nn.Parameter(torch.randn(1, 1, D) * 0.02)
        self.pool = Attention(D, cfg.heads, 0.0)
        self.pool_norm = nn.LayerNorm(D)
        self.object_motion = DeconvHead(D, POSE9, horizon) if cfg.object_motion else None
        self.trace_2d = DeconvHead(D, NUM_TRACE_KEYPOINTS * 2, horizon) if cfg.trace_2d else None
        self.latent = MLP(D, 2 * D, 2 * TOKEN_DIM) if cfg.latent_consistency else None

    def encode_context(self, obs: dict[str, Tensor]) -> Context:
        """obs: the observation features (tasks/policy/features.py): observation.image
        (B, 240, 320, 3) uint8 RGB, observation.ict (B, E, 29) and its mask (B, E), and for
        region attention only observation.anchor_uv (B, 2) normalised and its mask (B,)."""
        B = obs["observation.ict"].shape[0]
        device = self.null_token.device
        tokens = [self.null_token.expand(B, 1, -1) + self.stream[0]]
        valid = [torch.ones(B, 1, dtype=torch.bool, device=device)]
        spotlight = [torch.zeros(B, 1, device=device)]
        if self.cfg.use_ict:
            tokens.append(self.ict_proj(obs["observation.ict"]) + self.stream[1])
            valid.append(obs["observation.ict_mask"])
            spotlight.append(torch.zeros(obs["observation.ict_mask"].shape, device=device))
        if self.cfg.use_image:
            patches = self.embed_patches(obs["observation.image"])
            tokens.append(patches + self.image_pos + self.stream[2])
            valid.append(torch.ones(patches.shape[:2], dtype=torch.bool, device=device))
            spotlight.append(self._spotlight(obs))
        x = torch.cat(tokens, dim=1)
        neg_inf = torch.tensor(float("-inf"), device=device)
        pad_bias = torch.where(torch.cat(valid, dim=1), 0.0, neg_inf)[:, None, None, :]
        for layer in self.encoder:
            x = layer(x, pad_bias)
        x = self.ctx_norm(x)
        cross_bias = pad_bias + torch.cat(spotlight, dim=1)[:, None, None, :]
        kv = [layer.cross_attn.keys_values(x) for layer in self.decoder]
        return Context(tokens=x, pad_bias=pad_bias, cross_bias=cross_bias, cross_kv=kv)

    def embed_patches(self, image: Tensor) -> Tensor:
        """(B, H, W, 3) uint8 -> (B, rows * cols, D): `conv_patch_embedding`, computed as one
        matmul of the raw patches with the standardisation folded into the weights. A
        convolution whose stride is its size is a matmul over non-overlapping patches, and
        standardising by scalars is affine: this skips three float passes over the image and
        oneDNN's slow backward for large kernels (docs/results.md, "Training step")."""
        P, D = self.cfg.patch_size, self.cfg.width
        B, rows, cols = image.shape[0], POLICY_IMAGE_HEIGHT // P, POLICY_IMAGE_WIDTH // P
        # (x / 255 - mean) / std = scale * x + shift, per pixel value x.
        scale, shift = 1.0 / (255.0 * IMAGE_STD), -IMAGE_MEAN / IMAGE_STD
        patches = (
            image[:, : rows * P, : cols * P]
            .reshape(B, rows, P, cols, P * 3)
            .transpose(2, 3)
            .reshape(B * rows * cols, P * P * 3)
            .float()
        )
        weight = self.patch.weight  # (D, 3, P, P), permuted to the patches' (P, P, 3) order
        folded = (weight * scale).permute(0, 2, 3, 1).reshape(D, P * P * 3)
        bias = self.patch.bias + shift * weight.sum((1, 2, 3))
        return torch.addmm(bias, patches, folded.t()).view(B, rows * cols, D)

    def _spotlight(self, obs: dict[str, Tensor]) -> Tensor:
        """(B, patches) log w(u, v) of eq. region_attention; 0 when off or no anchor."""
        if not self.cfg.region_attention:
            ict = obs["observation.ict"]
            return torch.zeros(ict.shape[0], len(self.patch_centres), device=ict.device)
        uv = obs["observation.anchor_uv"]
        aspect = POLICY_IMAGE_WIDTH / POLICY_IMAGE_HEIGHT
        anchor = uv * torch.tensor([aspect, 1.0], device=uv.device)
        d2 = (self.patch_centres[None] - anchor[:, None]).square().sum(-1)
        log_w = -d2 / (2 * torch.exp(2 * self.log_sigma))
        return log_w * obs["observation.anchor_uv_mask"][:, None].to(log_w.dtype)

    def velocity(self, x_t: Tensor, t: Tensor, ctx: Context) -> Tensor:
        """v_theta(x_t, t, s): (B, K, 20) noisy chunk, (B,) flow times -> (B, K, 20)."""
        time = self.time_mlp(sinusoidal_time(t, self.cfg.width))
        x = self.action_in(x_t) + self.query_pos + time[:, None]
        for layer, kv in zip(self.decoder, ctx.cross_kv, strict=True):
            x = layer(x, kv, ctx.cross_bias)
        return self.action_out(self.out_norm(x))

    def auxiliary(self, ctx: Context) -> dict[str, Tensor]:
        """The enabled auxiliary predictions from an attention-pooled context."""
        B = ctx.tokens.shape[0]
        kv = self.pool.keys_values(ctx.tokens)
        pooled = self.pool_norm(self.pool(self.pool_query.expand(B, 1, -1), kv, ctx.pad_bias)[:, 0])
        out = {}
        if self.object_motion is not None:
            out["object_motion"] = self.object_motion(pooled)  # (B, K, 9)
        if self.trace_2d is not None:
            out["trace_2d"] = self.trace_2d(pooled).view(B, self.horizon, NUM_TRACE_KEYPOINTS, 2)
        if self.latent is not None:
            out["future_hands"] = self.latent(pooled).view(B, 2, TOKEN_DIM)
        return out


def conv_patch_embedding(model: PolicyModel, image: Tensor) -> Tensor:
    """The definition `PolicyModel.embed_patches` computes faster: the patch convolution of the
    standardised image (tests/test_policy_model.py; the baseline of `humanego bench
    train_step`)."""
    x = (image.permute(0, 3, 1, 2).float() / 255.0 - IMAGE_MEAN) / IMAGE_STD
    return model.patch(x).flatten(2).transpose(1, 2)
