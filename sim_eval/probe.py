"""Open-loop probe: what a trained policy predicts along a rollout whose truth is known.

The task's scripted oracle drives the robot through a trial; every `plan_every` cycles the
trained policy plans from the same frontend inputs as in a real trial, but its chunk is not
executed. Each row pairs the policy's beliefs with the ground truth: the gripper's distance
to the anchor (the bread), whether the oracle has closed, the predicted grasp value at every
chunk step and the planned motion at the controller's look-ahead step. `grasp_rule_fires`
answers the question a closed-loop failure raises: how far from the anchor would the
any-over-horizon grasp rule (sim_eval/controller.py) close, for a given horizon?

`humanego probe --run ID --seed N` writes the rows as CSV and a plot next to the run.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from schemas.constants import HANDS
from schemas.geometry import invert_T
from sim_eval.controller import ChunkController
from sim_eval.env import RobotCommand
from sim_eval.evaluate import EvalParams, TrainedAgent, frontend_step, make_env, start_frontend
from sim_eval.success import Outcome

if TYPE_CHECKING:  # torch loads only when a trained policy runs
    from tasks.policy.inference import Policy

STEPS_SHOWN = (0, 10, 25, 49)  # chunk steps the CSV and the plot show


@dataclass(frozen=True)
class ProbeRow:
    time_s: float
    phase: str  # the oracle's step (`Oracle.phase`)
    bread_distance_m: float  # true anchor centre to the driven arm's end effector
    oracle_closed: bool
    oracle_closing: bool  # the oracle's plan holds the gripper closed (`Oracle.closing`)
    grasp: np.ndarray  # (K,) the policy's grasp value per chunk step, driven arm
    planned_motion_m: np.ndarray  # (3,) REF: chunk step `look_ahead` minus the current EE


def probe_policy(
    policy: Policy, seed: int, params: EvalParams | None = None
) -> tuple[list[ProbeRow], Outcome]:
    """One oracle-driven trial with the policy planning alongside every `plan_every` cycles."""
    params = params or EvalParams()
    env = make_env(params)
    try:
        env.segmentation = True
        obs = env.reset(seed)
        oracle = env.task.make_oracle()
        oracle.reset(env)
        arm = HANDS.index(env.task_spec.arms[0])
        controller = ChunkController(params.controller)
        controller.reset(obs.T_cam_ee)
        frontend = start_frontend(env, params.frontend)
        agent = TrainedAgent(policy)
        rows: list[ProbeRow] = []
        cycle, done, info = 0, False, {}
        while not done:
            inputs = frontend_step(frontend, obs)
            targets = controller.update(oracle.plan(obs), obs.T_cam_ee)
            if cycle % params.plan_every == 0:
                chunk = agent.plan(obs, inputs)
                T_cam_bread = (
                    invert_T(env.robot.T_world_cam) @ env.object_poses_world()[env.task_spec.anchor]
                )
                ee = obs.T_cam_ee[arm, :3, 3]
                rows.append(
                    ProbeRow(
                        time_s=obs.time_s,
                        phase=oracle.phase,
                        bread_distance_m=float(np.linalg.norm(T_cam_bread[:3, 3] - ee)),
                        oracle_closed=bool(obs.gripper_closed[arm]),
                        oracle_closing=oracle.closing,
                        grasp=np.asarray(chunk.grasp)[:, arm].copy(),
                        planned_motion_m=np.asarray(chunk.positions)[
                            params.controller.look_ahead, arm
                        ]
                        - ee,
                    )
                )
            q = env.ik_targets(targets.T_ref_ee, targets.active)
            obs, done, info = env.step(RobotCommand(q, targets.closed))
            cycle += 1
        return rows, info["outcome"]
    finally:
        env.close()


def grasp_rule_fires(rows: list[ProbeRow], horizon: int, threshold: float) -> ProbeRow | None:
    """The first row, before the oracle closes, where the any-over-horizon rule reading chunk
    steps 0 .. horizon - 1 would close (None: it would not close before the oracle does)."""
    for row in rows:
        if row.oracle_closed or row.oracle_closing:
            return None
        if np.any(row.grasp[:horizon] > threshold):
            return row
    return None


def write_probe(rows: list[ProbeRow], out_dir: Path, seed: int) -> tuple[Path, Path]:
    """`probe-<seed>.csv` and `probe-<seed>.png` (distance and grasp at chunk steps vs time)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out_dir / f"probe-{seed:04d}.csv", out_dir / f"probe-{seed:04d}.png"
    with csv_path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["time_s", "phase", "bread_distance_m", "oracle_closed"]
            + [f"grasp_step_{k}" for k in STEPS_SHOWN]
            + ["planned_dx_m", "planned_dy_m", "planned_dz_m"]
        )
        for r in rows:
            writer.writerow(
                [f"{r.time_s:.2f}", r.phase, f"{r.bread_distance_m:.4f}", int(r.oracle_closed)]
                + [f"{r.grasp[k]:.3f}" for k in STEPS_SHOWN]
                + [f"{v:.4f}" for v in r.planned_motion_m]
            )
    t = [r.time_s for r in rows]
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    top.plot(t, [100 * r.bread_distance_m for r in rows], color="black")
    top.set_ylabel("EE to bread (cm)")
    for k in STEPS_SHOWN:
        bottom.plot(t, [r.grasp[k] for r in rows], label=f"step {k}")
    bottom.plot(t, [float(r.oracle_closed) for r in rows], "k--", label="oracle closed")
    bottom.set_ylabel("predicted grasp")
    bottom.set_xlabel("simulated time (s)")
    bottom.legend(loc="center right", fontsize=8)
    fig.suptitle(f"policy probe along the oracle's rollout, seed {seed}")
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return csv_path, png_path
