"""Training on several processes (issue 34 item 4): steps per second of `cpu-small` (batch 32)
on 1 process against 2 DDP processes (gloo) of the same global batch, in the same run, on a
synthetic dataset (16 episodes x 150 frames, built in a temporary folder).

Each run is `fit_policy` as the train flow calls it; its rate is timed on rank 0 between the
`--warmup`th step and the last, so process start-up, the first batches and the final checkpoint
are left out. The 2-process runs go once with cpu-small's loader worker per process and once
decoding in-process (one process per core). Each run's last loss is printed beside the
1-process run's: the same steps, to float rounding.
Run: `humanego bench ddp [--steps 40] [--warmup 5]`.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def steps_per_s(
    dataset: Path, run_dir: Path, nproc: int, steps: int, warmup: int, overrides: list[str]
) -> tuple[float, float]:
    """(steps per second after `warmup` steps, the last step's loss) of one training."""
    from tasks.policy.config import resolve_config
    from tasks.policy.train import fit_policy

    cfg = resolve_config("cpu-small", [f"train.max_steps={steps}", *overrides])
    times: list[float] = []
    last: list[float] = []

    def on_step(step: int, total: int, parts: dict[str, float]) -> None:
        times.append(time.perf_counter())
        last[:] = [sum(parts.values())]

    fit_policy(dataset, cfg, run_dir, on_step=on_step, nproc=nproc)
    return (steps - warmup) / (times[-1] - times[warmup - 1]), last[0]


def main() -> None:
    from tests.fixtures.datasets import write_synthetic_dataset

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--warmup", type=int, default=5)
    args = parser.parse_args()
    runs = [
        ("1 process, 1 loader worker", 1, []),
        ("2 processes, 1 loader worker each", 2, []),
        ("2 processes, decoding in-process", 2, ["train.num_workers=0"]),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        dataset = write_synthetic_dataset(Path(tmp), episodes=16, length=150, val_episodes=1)
        results = [
            (name, *steps_per_s(dataset, Path(tmp) / f"run{i}", n, args.steps, args.warmup, o))
            for i, (name, n, o) in enumerate(runs)
        ]
    load = os.getloadavg()[0]
    cpus = os.cpu_count()
    print(f"cpu-small, batch 32, {args.steps} steps (timed after {args.warmup}), {cpus} CPUs")
    base_rate, base_loss = results[0][1:]
    for name, rate, loss in results:
        print(
            f"  {name:34s} {rate:5.2f} steps/s ({rate / base_rate:.2f}x)"
            f"  last loss {loss:.6f} (1 process: {base_loss:.6f})"
        )
    print(f"  load average {load:.1f}")


if __name__ == "__main__":
    main()
