"""Policy speed (issue 6): one plan's latency for both profiles on CPU, reusing the encoded
context for the 20 Euler steps against re-encoding it every step (reuse must be >= 1.5x
faster), and loader samples/s against training-step samples/s (the loader must be faster).
Run: `.venv/bin/python -m benchmarks.bench_policy`.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def plan_latencies(
    profile: str, batch: dict[str, torch.Tensor], repeats: int
) -> tuple[float, float]:
    """(reuse, re-encode) seconds of one 20-step plan for one observation."""
    from schemas.constants import ACTION_DIM, CHUNK_SIZE
    from tasks.policy.config import resolve_config
    from tasks.policy.flow_matching import sample_chunk
    from tasks.policy.model import PolicyModel

    cfg = resolve_config(profile)
    model = PolicyModel(cfg.model).eval()
    obs = {k: v[:1] for k, v in batch.items()}
    x0 = torch.randn(1, CHUNK_SIZE, ACTION_DIM)
    steps = cfg.train.euler_steps

    @torch.no_grad()
    def reuse() -> None:
        sample_chunk(model, model.encode_context(obs), x0, steps)

    @torch.no_grad()
    def reencode() -> None:
        x = x0
        for i in range(steps):
            t = torch.full((1,), i / steps)
            x = x + model.velocity(x, t, model.encode_context(obs)) / steps

    return _median_s(reuse, repeats), _median_s(reencode, repeats)


def train_samples_per_s(batch: dict[str, torch.Tensor], steps: int = 10) -> float:
    """cpu-small optimisation steps (forward, backward, AdamW) on a ready batch of 32."""
    from tasks.policy.config import resolve_config
    from tasks.policy.flow_matching import training_loss
    from tasks.policy.model import PolicyModel

    cfg = resolve_config("cpu-small")
    model = PolicyModel(cfg.model)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step() -> None:
        loss, _ = training_loss(model, batch, cfg.loss)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return len(batch["action"]) / _median_s(step, steps)


def main() -> None:
    from benchmarks.bench_loader import loader_samples_per_s
    from tasks.policy.config import AugmentConfig, resolve_config
    from tasks.policy.data import load_policy_data, make_batch
    from tasks.policy.processor import Normalizer
    from tests.fixtures.datasets import write_synthetic_dataset

    torch.set_num_threads(1)  # the cpu-small setting (see tasks/policy/config.py)
    with tempfile.TemporaryDirectory() as tmp:
        dataset = write_synthetic_dataset(Path(tmp), episodes=4, length=120, val_episodes=1)
        data = load_policy_data(dataset)
        norm = Normalizer.for_data(data, resolve_config("cpu-small").model.relative_positions)
        frames = data.frames("train")[:32]
        raw = make_batch(data, norm, frames, np.random.default_rng(0), AugmentConfig())
        batch = {k: torch.from_numpy(v) for k, v in raw.items()}
        print(f"policy plan latency, 1 observation, CPU, {torch.get_num_threads()} torch thread")
        for profile, repeats in (("cpu-small", 5), ("paper", 2)):
            reuse, reencode = plan_latencies(profile, batch, repeats)
            print(
                f"  {profile:9s}: reuse {reuse * 1000:7.1f} ms, re-encode every step "
                f"{reencode * 1000:7.1f} ms: reuse {reencode / reuse:.2f}x faster (target >= 1.5x)",
                flush=True,
            )
        train = train_samples_per_s(batch)
        loader, _ = loader_samples_per_s(dataset, 2, True, batches=15)
    print(
        f"loader (2 workers, augmented) {loader:.0f} samples/s vs cpu-small training "
        f"{train:.0f} samples/s: loader {loader / train:.1f}x faster (target > 1x)"
    )


if __name__ == "__main__":
    main()
