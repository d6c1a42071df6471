"""Training step speed of `cpu-small` on one thread (issue 34): today's step against the training
loop's, in the same process, interleaved step by step, from the same weights on the same batches.

Today's step: the patch convolution of the standardised image (`conv_patch_embedding`), AdamW's
per-parameter loop and a per-parameter EMA. The training loop's: `PolicyModel.embed_patches`,
`tasks.policy.train.new_optimizer` (fused AdamW) and `update_ema` (one foreach call). A step is
the forward, the backward, clipping, the optimiser and the EMA; making the batch is not timed.

Prints the median step time of each and their ratio, both loss curves and, as the run-to-run
spread they are compared with, today's step again with other flow noise and flow times.
Run: `humanego bench train_step [--steps 200]`.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

Step = Callable[[int, dict[str, torch.Tensor]], float]


def _step_fn(path: str, cfg, total: int, noise_offset: int = 0) -> Step:
    """One training step of a fresh `cpu-small` model (seed 0) by `path` ("today" or "now")."""
    from tasks.policy.flow_matching import training_loss
    from tasks.policy.model import PolicyModel, conv_patch_embedding
    from tasks.policy.train import lr_factor, new_optimizer, update_ema

    tc = cfg.train
    torch.manual_seed(tc.seed)
    model = PolicyModel(cfg.model)
    if path == "today":
        model.embed_patches = lambda image: conv_patch_embedding(model, image)
        optimizer = torch.optim.AdamW(
            model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay, foreach=False
        )
    else:
        optimizer = new_optimizer(model, tc)
    ema = copy.deepcopy(model).requires_grad_(False)

    def step(i: int, batch: dict[str, torch.Tensor]) -> float:
        for group in optimizer.param_groups:
            group["lr"] = tc.lr * lr_factor(i, tc.warmup_steps, total, tc.min_lr_ratio)
        torch.manual_seed(tc.seed * 1_000_003 + i + noise_offset)
        model.train()
        loss, _ = training_loss(model, batch, cfg.loss)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        optimizer.step()
        decay = min(tc.ema_decay, (1 + i) / (10 + i))
        if path == "today":
            with torch.no_grad():
                for e, p in zip(ema.parameters(), model.parameters(), strict=True):
                    e.lerp_(p, 1 - decay)
        else:
            update_ema(ema, model, decay)
        return float(loss.detach())

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--every", type=int, default=20, help="print the losses every N steps")
    args = parser.parse_args()

    from tasks.policy.config import resolve_config
    from tasks.policy.data import EpochBatches, load_policy_data
    from tasks.policy.processor import Normalizer
    from tests.fixtures.datasets import write_synthetic_dataset

    torch.set_num_threads(1)
    cfg = resolve_config("cpu-small")
    with tempfile.TemporaryDirectory() as tmp:
        dataset = write_synthetic_dataset(Path(tmp), episodes=16, length=150, val_episodes=1)
        data = load_policy_data(dataset)
    norm = Normalizer.for_data(data, cfg.model.relative_positions)
    frames = data.frames("train")
    per_epoch = len(frames) // cfg.train.batch_size
    paths = {
        "today": _step_fn("today", cfg, args.steps),
        "now": _step_fn("now", cfg, args.steps),
        "spread": _step_fn("today", cfg, args.steps, noise_offset=7_777),
    }
    times: dict[str, list[float]] = {name: [] for name in paths}
    losses: dict[str, list[float]] = {name: [] for name in paths}
    for i in range(args.steps):
        epoch, b = divmod(i, per_epoch)
        batches = EpochBatches(
            data, norm, frames, cfg.train.batch_size, cfg.augment, cfg.train.seed, epoch, True
        )
        batch = batches[b]
        for name, step in paths.items():
            start = time.perf_counter()
            losses[name].append(step(i, batch))
            times[name].append(time.perf_counter() - start)

    today, now = (float(np.median(times[k][5:])) for k in ("today", "now"))
    gap = np.abs(np.subtract(losses["now"], losses["today"]))
    spread = np.abs(np.subtract(losses["spread"], losses["today"]))
    print(f"cpu-small training step, one thread, batch {cfg.train.batch_size}, {args.steps} steps")
    print(f"  today's step: {today * 1e3:6.1f} ms (median)")
    print(f"  the loop's:   {now * 1e3:6.1f} ms (median)   ratio {today / now:.2f}x (target >= 2)")
    print(
        f"  |loss now - today|: max {gap.max():.2e}, mean {gap.mean():.2e};"
        f" run-to-run spread (other flow noise): max {spread.max():.2e}, mean {spread.mean():.2e}"
    )
    print("  step   today      now   spread")
    for i in range(0, args.steps, args.every):
        row = (losses[k][i] for k in ("today", "now", "spread"))
        print(f"  {i:4d}" + "".join(f" {v:8.4f}" for v in row))


if __name__ == "__main__":
    main()
