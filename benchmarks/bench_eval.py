"""Simulated evaluation throughput: trials per minute, and where the time goes.

Runs a few trials of one task (Serve Bread unless `--task` names another) with the scripted
oracle (no frontend, no network) and with a `cpu-small` policy behind the full robot frontend
(random weights unless HUMANEGO_BENCH_RUN names a trained run folder: the cost is the same),
and prints trials per minute and the share
of wall time spent in physics, rendering, frontend (mask, inpaint, render, tokens), policy
(20 Euler steps) and control (controller + IK), plus logging (MP4 + MCAP). The capped policy
run's trials per minute are projected to episodes as long as the oracle's.

    .venv/bin/python -m benchmarks.bench_eval [--task downstack_cups]
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

PARTS = ("physics_s", "render_s", "frontend_s", "policy_s", "control_s", "logging_s")
ORACLE_TRIALS = 3
POLICY_TRIALS = 1
POLICY_EPISODE_S = 3.0  # a random policy never finishes: cap its episode (30 plans)


def _cpu_small_agent():
    import numpy as np
    import torch

    from sim_eval.evaluate import EvalParams, TrainedAgent
    from tasks.policy.config import resolve_config
    from tasks.policy.inference import Policy
    from tasks.policy.model import PolicyModel
    from tasks.policy.processor import Normalizer

    threads = EvalParams().torch_threads
    if threads:
        torch.set_num_threads(threads)  # as an evaluation's trial processes run
    run = os.environ.get("HUMANEGO_BENCH_RUN")
    if run:
        return TrainedAgent.load(Path(run))
    config = resolve_config("cpu-small")
    norm = Normalizer(
        hand_pos_mean=np.zeros((2, 3), np.float32),
        hand_pos_std=np.full((2, 3), 0.1, np.float32),
        anchor_pos_mean=np.zeros(3, np.float32),
        anchor_pos_std=np.full(3, 0.1, np.float32),
        relative=config.model.relative_positions,
    )
    return TrainedAgent(Policy(PolicyModel(config.model), config, norm, torch.device("cpu")))


def _run(
    label: str, agent, trials: int, params, out: Path, episode_s: float | None = None
) -> float:
    """Run and print one agent's trials; returns the mean simulated episode length.

    `episode_s` projects trials per minute to episodes of that length (a capped run)."""
    from sim_eval.evaluate import make_env, run_trial

    env = make_env(params)
    totals = dict.fromkeys(PARTS, 0.0)
    sim_s, cycles = 0.0, 0
    start = time.perf_counter()
    for seed in range(trials):
        result = run_trial(env, agent, seed, out / label, params)
        sim_s += result.duration_s
        cycles += result.cycles
        for part in PARTS:
            totals[part] += result.times_s[part]
    wall = time.perf_counter() - start
    env.close()
    per_cycle = wall / cycles
    rate = 60 * trials / wall
    if episode_s is not None:
        rate = 60 / (per_cycle * episode_s * params.controller.control_hz)
    shares = ", ".join(f"{p[:-2]} {100 * totals[p] / wall:.0f}%" for p in PARTS)
    print(
        f"{label}: {trials} trials, {cycles} cycles in {wall:.1f} s ({1e3 * per_cycle:.0f} ms "
        f"per 100 ms cycle, {sim_s / wall:.2f}x real time) = {rate:.2f} trials/min"
        + (f" at {episode_s:.1f} s episodes" if episode_s else "")
        + f"; {shares}; other {100 * (1 - sum(totals.values()) / wall):.0f}% (scene build, reset)"
    )
    return sim_s / trials


def main(argv: list[str] | None = None) -> None:
    import argparse

    from schemas.constants import DEFAULT_TASK
    from sim_eval.env import EnvParams
    from sim_eval.evaluate import EvalParams, OracleAgent

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default=DEFAULT_TASK, help="simulated task")
    task = parser.parse_args(argv).task
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        episode_s = _run("oracle", OracleAgent(), ORACLE_TRIALS, EvalParams(task=task), out)
        capped = EvalParams(task=task, env=EnvParams(max_episode_s=POLICY_EPISODE_S))
        _run("cpu-small", _cpu_small_agent(), POLICY_TRIALS, capped, out, episode_s)


if __name__ == "__main__":
    main()
