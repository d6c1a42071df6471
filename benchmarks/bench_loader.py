"""Policy data loader throughput (issue 6: at least 1,000 samples/s with 2 workers, batch 32,
augmentations on, 50-step chunks and look-ahead targets, 240x320 JPEG images).

Builds a synthetic dataset in a temporary folder, then prints samples/s with 2 workers, with 0
workers (in-process) and with augmentations off, in the same process.
Run: `.venv/bin/python -m benchmarks.bench_loader`.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def loader_samples_per_s(
    dataset: Path, workers: int, augment: bool, batches: int = 60, batch_size: int = 32
) -> tuple[float, float]:
    """Samples per wall second and per CPU second of this process (the whole cost when
    `workers` is 0), over `batches` batches after one warm-up batch."""
    from tasks.policy.config import AugmentConfig, resolve_config
    from tasks.policy.data import EpochBatches, load_policy_data, make_loader
    from tasks.policy.processor import Normalizer

    data = load_policy_data(dataset)
    norm = Normalizer.for_data(data, resolve_config("cpu-small").model.relative_positions)
    cfg = AugmentConfig(enabled=augment)
    frames = data.frames("train")
    count, start, cpu_start = 0, None, None
    epoch = 0
    while count < batches * batch_size:
        batches_of_epoch = EpochBatches(data, norm, frames, batch_size, cfg, 0, epoch, True)
        for batch in make_loader(batches_of_epoch, workers):
            if start is None:
                start = time.perf_counter()  # after the first batch: workers are up
                cpu_start = time.process_time()
                continue
            count += len(batch["action"])
            if count >= batches * batch_size:
                break
        epoch += 1
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return count / wall, count / cpu


def main() -> None:
    import os

    from tests.fixtures.datasets import write_synthetic_dataset

    with tempfile.TemporaryDirectory() as tmp:
        dataset = write_synthetic_dataset(Path(tmp), episodes=16, length=150, val_episodes=1)
        two, _ = loader_samples_per_s(dataset, 2, True)
        zero, zero_cpu = loader_samples_per_s(dataset, 0, True, batches=20)
        plain, _ = loader_samples_per_s(dataset, 2, False)
    load = os.getloadavg()[0]
    print("policy loader, batch 32, K=50 chunks + look-ahead, 240x320 JPEG, augmentations on")
    print(
        f"  2 workers:             {two:6.0f} samples/s (target >= 1000; load average {load:.1f})"
    )
    print(f"  in-process:            {zero:6.0f} samples/s, {zero_cpu:.0f} per CPU second")
    print(f"  2 free cores would give about {2 * zero_cpu:.0f} samples/s (2 x per CPU second)")
    print(
        f"  2 workers, no augment: {plain:6.0f} samples/s (augmentation costs {plain / two:.2f}x)"
    )


if __name__ == "__main__":
    main()
