"""The training loop (appendix F.1 "Optimization recipe"): AdamW, linear warm-up then cosine
decay to a floor, gradient clipping, an EMA of the weights (evaluated and saved), bf16 autocast
on CUDA and fp32 on CPU; a checkpoint with offline validation metrics at every epoch end.

Reproducible and resumable: the batches of step s depend only on (seed, epoch, batch index),
and the torch RNG (flow noise, flow times, dropout) is reseeded from (seed, step) before every
step, so a run resumed from a checkpoint takes exactly the steps an uninterrupted run takes.
On several processes (DDP, tasks/policy/distributed.py) a run takes the same steps, to float
rounding, and resumes as exactly.
"""

from __future__ import annotations

import copy
import logging
import math
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
import torch

from schemas.errors import HumanEgoError
from tasks.policy.checkpoint import (
    CHECKPOINT,
    STATE,
    read_training_state,
    restore_training_state,
    save_checkpoint,
)
from tasks.policy.config import LossConfig, PolicyConfig, TrainConfig
from tasks.policy.data import (
    EpochBatches,
    PolicyData,
    load_policy_data,
    make_batch,
    make_loader,
    validation_frames,
)
from tasks.policy.distributed import (
    Ranks,
    StepLoss,
    check_nproc,
    joined,
    spawned,
    torchrun_rank,
    torchrun_world,
)
from tasks.policy.flow_matching import sample_chunk, training_loss
from tasks.policy.metrics import chunk_metrics
from tasks.policy.model import PolicyModel
from tasks.policy.processor import Normalizer

log = logging.getLogger(__name__)

EVAL_NOISE_SEED = 1234  # the fixed noise of the offline metrics


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warm-up to 1 over `warmup` steps, then cosine to `min_ratio` at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def code_version() -> str:
    """`git describe` of the checkout when there is one, else the package version."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).parent,
            check=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return version("humanego")


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _autocast(device: torch.device):
    return torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda")


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def new_optimizer(model: PolicyModel, tc: TrainConfig) -> torch.optim.AdamW:
    """AdamW in one fused kernel per step rather than a dozen ops per parameter tensor: the
    same update, 1.1x a `cpu-small` step on CPU (`humanego bench train_step`)."""
    return torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay, fused=True)


@torch.no_grad()
def update_ema(ema: PolicyModel, model: PolicyModel, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * model, every parameter in one foreach call."""
    torch._foreach_lerp_(list(ema.parameters()), list(model.parameters()), 1 - decay)


@torch.no_grad()
def offline_metrics(
    model: PolicyModel,
    data: PolicyData,
    norm: Normalizer,
    frames: np.ndarray,
    cfg: PolicyConfig,
    device: torch.device,
) -> dict[str, float]:
    """Offline metrics at `frames` (no augmentation, `euler_steps` steps): from noise drawn with
    a fixed seed (the issue's metric), and as `plan_*` from x0 = 0, the plan the robot executes
    (`tasks.policy.inference.Policy`)."""
    model.eval()
    generator = torch.Generator().manual_seed(EVAL_NOISE_SEED)
    preds: dict[str, list[np.ndarray]] = {"": [], "plan_": []}
    trues, masks = [], []
    for start in range(0, len(frames), cfg.train.batch_size):
        batch = make_batch(
            data, norm, frames[start : start + cfg.train.batch_size], None, cfg.augment
        )
        inputs = _to({k: torch.from_numpy(v) for k, v in batch.items()}, device)
        hands = batch["observation.hand_pos"]  # the origin of relative actions
        x0 = torch.randn(inputs["action"].shape, generator=generator).to(device)
        with _autocast(device):
            ctx = model.encode_context(inputs)
            for prefix, noise in (("", x0), ("plan_", torch.zeros_like(x0))):
                chunk = sample_chunk(model, ctx, noise, cfg.train.euler_steps).float().cpu()
                preds[prefix].append(norm.denormalise_actions(chunk.numpy(), hands))
        trues.append(norm.denormalise_actions(batch["action"], hands))
        masks.append(batch["action_mask"])
    true, mask = np.concatenate(trues), np.concatenate(masks)
    out: dict[str, float] = {}
    for prefix, pred in preds.items():
        metrics = chunk_metrics(np.concatenate(pred), true, mask, cfg.train.grasp_threshold)
        out |= {prefix + key: value for key, value in metrics.items()}
    return out


@dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Path
    step: int
    metrics: list[dict[str, Any]] = field(default_factory=list)


StepCallback = Callable[[int, int, dict[str, float]], None]  # (step, total steps, losses)
CheckpointCallback = Callable[[Path, dict[str, Any]], None]  # (checkpoint, metrics row)


def fit_policy(
    dataset_dir: Path,
    cfg: PolicyConfig,
    run_dir: Path,
    *,
    device: torch.device | None = None,
    on_step: StepCallback | None = None,
    on_checkpoint: CheckpointCallback | None = None,
    nproc: int = 1,
) -> TrainResult:
    """Train (or resume, when `run_dir` holds a checkpoint) a policy on one dataset: in this
    process, in `nproc` DDP processes, or as rank 0 of the group torchrun started
    (tasks/policy/distributed.py). The callbacks run here, on rank 0."""
    device = device or default_device()
    check_nproc(nproc, cfg, device)
    if nproc == 1 and torchrun_world() == 1:
        return _fit(Path(dataset_dir), cfg, Path(run_dir), device, on_step, on_checkpoint)
    if torchrun_rank() != 0:
        raise HumanEgoError(
            f"torchrun rank {torchrun_rank()}: fit_policy runs on rank 0; the other ranks run "
            "tasks.policy.train.fit_policy_worker (humanego train does)"
        )
    group = joined(device.type) if nproc == 1 else spawned(nproc, device.type, fit_policy_worker)
    with group as ranks:
        ranks.from_writer({"dataset_dir": str(dataset_dir), "config": cfg.model_dump(mode="json")})
        result = _fit(
            Path(dataset_dir), cfg, Path(run_dir), ranks.device, on_step, on_checkpoint, ranks
        )
    assert result is not None  # rank 0 writes
    return result


def fit_policy_worker(device_type: str | None = None) -> None:
    """A rank other than 0 (spawned by `fit_policy`, or started by torchrun): join the group,
    take the job (dataset path, config) from rank 0 and train; it never writes a file."""
    with joined(device_type or default_device().type) as ranks:
        job = ranks.from_writer(None)
        cfg = PolicyConfig.model_validate(job["config"])
        _fit(Path(job["dataset_dir"]), cfg, None, ranks.device, None, None, ranks)


def _fit(
    dataset_dir: Path,
    cfg: PolicyConfig,
    run_dir: Path | None,
    device: torch.device,
    on_step: StepCallback | None,
    on_checkpoint: CheckpointCallback | None,
    ranks: Ranks | None = None,
) -> TrainResult | None:
    """The training loop; with `ranks`, one rank's part of a DDP run (None on ranks but 0)."""
    writer = ranks is None or ranks.writer
    if writer:
        run_dir.mkdir(parents=True, exist_ok=True)
    tc = cfg.train
    if tc.torch_threads:
        torch.set_num_threads(tc.torch_threads)
    data = load_policy_data(dataset_dir)
    norm = Normalizer.for_data(data, cfg.model.relative_positions)
    train_frames, val_frames = data.frames("train"), validation_frames(data, tc.val_max_samples)
    per_epoch = len(train_frames) // tc.batch_size
    if per_epoch == 0:
        raise HumanEgoError(
            f"dataset {data.dataset_id}: {len(train_frames)} training frames, fewer than "
            f"train.batch_size={tc.batch_size}"
        )
    total = (
        tc.epochs * per_epoch if tc.max_steps is None else min(tc.max_steps, tc.epochs * per_epoch)
    )

    torch.manual_seed(tc.seed)
    model = PolicyModel(cfg.model).to(device)
    ema = copy.deepcopy(model).requires_grad_(False)
    optimizer = new_optimizer(model, tc)
    step, metrics = 0, []
    saved = (
        read_training_state(run_dir)
        if writer and (run_dir / CHECKPOINT / STATE).is_file()
        else None
    )
    if ranks is not None:
        saved = ranks.from_writer(saved)  # the others never read the run folder
    if saved is not None:
        state = restore_training_state(saved, model, ema, optimizer)
        if state["dataset_id"] != data.dataset_id:
            raise HumanEgoError(
                f"{run_dir}: checkpoint of dataset {state['dataset_id']!r}, "
                f"not {data.dataset_id!r}; use a new run folder"
            )
        step, metrics = state["step"], state["metrics"]
        log.info("resuming %s at step %d of %d", run_dir, step, total)
    if ranks is None:
        step_loss = _local_loss(model, cfg.loss)
        share = slice(None)
    else:
        step_loss = ranks.step_loss(model, cfg.loss, tc.batch_size, tc.seed)
        share = ranks.share(tc.batch_size)

    def checkpoint(epoch: int, losses: list[float]) -> Path | None:
        if not writer:
            losses.clear()
            return None
        row = {
            "epoch": epoch,
            "step": step,
            "train_loss": float(np.mean(losses)) if losses else None,
        }
        row |= offline_metrics(ema, data, norm, val_frames, cfg, device)
        metrics.append(row)
        losses.clear()  # train_loss is the mean since the previous checkpoint
        state = {
            "step": step,
            "total_steps": total,
            "scheduler": {
                "step": step,
                "lr_factor": lr_factor(step, tc.warmup_steps, total, tc.min_lr_ratio),
            },
            "config": cfg.model_dump(mode="json"),
            "dataset_id": data.dataset_id,
            "stats": data.stats,
            "normalizer": norm.to_json(),
            "metrics": metrics,
            "code_version": code_version(),
        }
        path = save_checkpoint(run_dir, model, ema, optimizer, state)
        log.info("step %d: %s", step, row)
        if on_checkpoint is not None:
            on_checkpoint(path, row)
        return path

    def stop_now() -> bool:
        late = tc.time_limit_s is not None and time.monotonic() - started > tc.time_limit_s
        # Every rank stops at rank 0's step: their clocks differ, their collectives must not.
        return late if ranks is None or tc.time_limit_s is None else ranks.from_writer(late)

    started, path = time.monotonic(), None if run_dir is None else run_dir / CHECKPOINT
    out_of_time = False
    while step < total and not out_of_time:
        epoch, first = divmod(step, per_epoch)
        batches = EpochBatches(
            data, norm, train_frames, tc.batch_size, cfg.augment, tc.seed, epoch, True, share
        )
        losses: list[float] = []
        for batch in make_loader(batches, tc.num_workers, start=first):
            for group in optimizer.param_groups:
                group["lr"] = tc.lr * lr_factor(step, tc.warmup_steps, total, tc.min_lr_ratio)
            torch.manual_seed(tc.seed * 1_000_003 + step)
            model.train()
            with _autocast(device):
                loss, loss_value, parts = step_loss(_to(batch, device), step)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            optimizer.step()
            # EMA with the usual warm-up, so early checkpoints are not dominated by the init.
            update_ema(ema, model, min(tc.ema_decay, (1 + step) / (10 + step)))
            step += 1
            losses.append(loss_value)
            if on_step is not None:
                on_step(step, total, parts)
            out_of_time = stop_now()
            epoch_end = step % per_epoch == 0 and (epoch + 1) % tc.eval_every_epochs == 0
            every = tc.checkpoint_every_steps
            if step >= total or out_of_time or epoch_end or (every and step % every == 0):
                path = checkpoint(epoch, losses)
            if step >= total or out_of_time:
                break
    if not writer:
        return None
    return TrainResult(run_dir=run_dir, checkpoint=path, step=step, metrics=metrics)


def _local_loss(model: PolicyModel, cfg: LossConfig) -> StepLoss:
    """The 1-process step loss: the whole batch here, its noise drawn inside."""

    def step_loss(
        batch: dict[str, torch.Tensor], step: int
    ) -> tuple[torch.Tensor, float, dict[str, float]]:
        loss, parts = training_loss(model, batch, cfg)
        return loss, float(loss.detach()), parts

    return step_loss
