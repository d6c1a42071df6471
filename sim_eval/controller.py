"""Action chunk -> per-cycle end-effector targets (appendix G.3, "Action chunking and control").

The policy re-plans every control cycle (10 Hz of simulated time; 20 Euler steps inside
`Policy.plan`) and returns K = 50 steps sampled at the dataset rate. How the paper's
constants apply here, precisely:
- **Look-ahead offset 25 and stride 2**: a chunk becomes the waypoints
  `W[j] = chunk[25 + 2 j]`, j = 0..12 (13 waypoints, the chunk's second half sub-sampled by 2).
  Querying from step 25 rather than 0 masks the planning and tracking latency; one waypoint is
  executed per cycle, so the executed trajectory advances 2 chunk steps per cycle.
- **History of one prediction and the trajectory-overlap blend (smoothing 12)**: the
  controller keeps the previous blended waypoints, advanced by the one it executed. On the
  overlap with the new waypoints, the new plan's weight ramps linearly, `b_j = min(1, (j + 1) /
  12)`: the executed point moves smoothly from the old plan to the new instead of jumping
  between consecutive chunks. Positions blend linearly, rotations by SLERP.
- **EMA 0.5 on positions, SLERP 0.5 on rotations** between the previous target and the executed
  waypoint.
- **Safety cage**: each cycle's target moves at most 0.08 m and `max_step_rad` from the previous
  one. The paper gives 0.08 m and 0.02 rad and observed no clamp in normal rollouts; here 0.02
  rad (11.5 degrees/s at 10 Hz, where the demonstrated hands turn the jaw up to 40 degrees in a
  1.6 s descent) clamped in most cycles before the first close, and through the coupled cut
  below it slowed the position too: the arm lagged the plan, and the grasp rule, which reads
  the plan's timing, closed above the bread. Our default is 0.15 rad, a guard against outliers
  as the paper describes it, which seldom clamps (docs/results.md, "Safety cage").
  The paper gives the two limits, not how a step that exceeds one is cut. By default
  (`couple_cage`) the whole step shrinks by the same fraction, so the target stays on the path
  from the previous target to the wanted pose; cut independently, a position step the cage
  lets through while it holds the rotation back arrives at a pose no plan contained: a
  policy whose plan turned the jaw 30 degrees on the way down put the open fingers on the
  croissant with the jaw still 15-25 degrees off.
- **Grasp**: an arm closes when *any* of the first `grasp_horizon` steps of the current chunk
  has a grasp value above 0.6 (any-over-horizon rule); with `grasp_latch` it then stays closed
  for the episode (off by default: Serve Bread must release the bread). The paper reads the
  whole chunk (`grasp_horizon=50`); our default reads steps 0-10 (0.37 s ahead). Over the whole
  chunk the rule closes at the start pose, far above the bread: a human hand that far from it
  closes within the 1.67 s the chunk spans. A shorter horizon closes nearer to where the oracle
  closes (`humanego probe` shows where each horizon closes; docs/results.md, "Grasp horizon").
- **Release** (`release_at_waypoint`, ours: the paper states the closing rule only): a closed
  arm opens when the step being executed (the first waypoint, chunk step 25) plans it open. By
  the any-rule it would open only when all of steps 0-10 did, and step 0 restates the observed
  closed state: a policy holding the bread over the plate planned the release past step 10 at
  every cycle, and the gripper never opened.
- **Close gate** (`close_gate`, ours, on by default; the paper states the any-rule alone):
  the rule fires while the arm is still descending fast. The plan closes 0-0.37 s ahead, the
  tracked target lags the plan and the gripper shuts in 0.1 s, so the fingers closed above
  where the plan put them and pinched the bread's top; it slipped out or dropped in transport.
  With the gate, an open arm whose plan closes first goes to the plan's close pose (its first
  closed step, not the lift after it), and closes when its measured EE is within 1 cm of that
  pose, has stopped (a finger resting on the bread), or after 1 s. The EE then closes at the
  bread's centre height, and fewer trials drop the bread (docs/results.md, "Close gate").
- **Release gate** (`release_gate`, ours, on by default): the release, too, can stay ahead of
  the arm. Policies that had brought the croissant down over the plate held it there, the
  executed step planning it closed, until the trial timed out. A closed arm held for
  `release_gate_min_s` whose plan opens anywhere from the executed step on opens once the arm
  has stopped or reached the plan's release pose (the close gate's speed and distance).
  Paired figures: docs/results.md, "Release gate".
Targets are in REF (the static camera frame); an absent hand's arm is left to hold its home pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.constants import CHUNK_SIZE
from schemas.geometry import make_T

GRASP_HORIZON = 11  # chunk steps the grasp rule reads by default (module docstring)
LOOK_AHEAD = 25  # chunk step of the first executed waypoint (appendix I, "Look-ahead offset")
MAX_STEP_RAD = 0.15  # safety cage: most rotation per cycle (module docstring; paper: 0.02)


class ControllerParams(BaseModel):
    """Appendix G.3 / I (Inference) values."""

    control_hz: float = Field(10.0, gt=0)
    stride: int = Field(2, ge=1)
    look_ahead: int = Field(LOOK_AHEAD, ge=0)
    chunk_size: int = Field(CHUNK_SIZE, ge=1)
    grasp_threshold: float = 0.6
    grasp_latch: bool = False
    grasp_horizon: int = Field(GRASP_HORIZON, ge=1, le=CHUNK_SIZE)  # steps the any-rule reads
    release_at_waypoint: bool = True  # a closed arm opens by the executed step (docstring)
    ema_alpha: float = Field(0.5, gt=0, le=1)
    overlap_smoothing: float = Field(12.0, gt=0)
    max_step_m: float = Field(0.08, gt=0)
    max_step_rad: float = Field(MAX_STEP_RAD, gt=0)
    couple_cage: bool = True  # one shrink factor for position and rotation (docstring)
    # Close gate (ours; module docstring): an open arm whose plan closes first goes to the
    # plan's close pose and closes once its measured EE is within `close_gate_m` of it, or has
    # stopped (under `close_gate_speed_mps`), or after `close_gate_max_s`.
    close_gate: bool = True
    close_gate_m: float = Field(0.01, gt=0)
    close_gate_speed_mps: float = Field(0.02, gt=0)
    close_gate_max_s: float = Field(1.0, gt=0)
    # Release gate (ours; module docstring).
    release_gate: bool = True
    release_gate_min_s: float = Field(1.0, ge=0)


@dataclass
class ControlTargets:
    T_ref_ee: np.ndarray  # (2, 4, 4) per-arm EE targets in REF
    closed: np.ndarray  # (2,) gripper commands
    active: np.ndarray  # (2,) arms the policy drives (others hold home)
    caged: np.ndarray  # (2,) whether the safety cage clamped this cycle's step


class Chunk(Protocol):
    """What the controller reads of `tasks.policy.inference.ActionChunk` (and the oracle's)."""

    positions: np.ndarray  # (K, 2, 3) metres in REF, left hand first
    rotations: np.ndarray  # (K, 2, 3, 3)
    grasp: np.ndarray  # (K, 2) grasp value, 1 = closed
    hand_mask: np.ndarray  # (2,) hands the policy drives


def _slerp(R_a: np.ndarray, R_b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Rotations from R_a (..., 3, 3) towards R_b by fractions t (broadcast)."""
    delta = Rotation.from_matrix(np.einsum("...ji,...jk->...ik", R_a, R_b)).as_rotvec()
    t = np.asarray(t, dtype=np.float64)
    step = Rotation.from_rotvec(delta * t[..., None]).as_matrix()
    return np.einsum("...ij,...jk->...ik", R_a, step)


def waypoint_indices(params: ControllerParams) -> np.ndarray:
    """Chunk steps executed, one per cycle: look_ahead, look_ahead + stride, ... < K."""
    start = min(params.look_ahead, params.chunk_size - 1)
    return np.arange(start, params.chunk_size, params.stride)


class ChunkController:
    """Stateful per-episode controller; `reset` with the current EE poses, `update` per plan."""

    def __init__(self, params: ControllerParams | None = None) -> None:
        self.params = params or ControllerParams()
        self._index = waypoint_indices(self.params)

    def reset(self, T_ref_ee: np.ndarray) -> None:
        self.target_p = np.asarray(T_ref_ee, dtype=np.float64)[:, :3, 3].copy()  # (2, 3)
        self.target_R = np.asarray(T_ref_ee, dtype=np.float64)[:, :3, :3].copy()  # (2, 3, 3)
        self._traj_p: np.ndarray | None = None  # (J, 2, 3) blended waypoints
        self._traj_R: np.ndarray | None = None
        self._latched = np.zeros(2, dtype=bool)
        self._closed = np.zeros(2, dtype=bool)
        self._active = np.zeros(2, dtype=bool)
        self._wants_close = np.zeros(2, dtype=bool)  # close gate state (ControllerParams)
        self._pending_s = np.zeros(2)
        self._last_ee = self.target_p.copy()
        self._held_s = np.zeros(2)  # how long each arm has been commanded closed
        self._close_p, self._close_R = self.target_p.copy(), self.target_R.copy()

    def _blend(self, new_p: np.ndarray, new_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Blend the new waypoints (J, 2, ...) with the remaining old ones on their overlap."""
        if self._traj_p is None or len(self._traj_p) <= 1:
            return new_p, new_R
        old_p, old_R = self._traj_p[1:], self._traj_R[1:]  # the executed waypoint is dropped
        n = min(len(old_p), len(new_p))
        b = np.minimum(1.0, (np.arange(n) + 1) / self.params.overlap_smoothing)
        p, R = new_p.copy(), new_R.copy()
        p[:n] = (1 - b[:, None, None]) * old_p[:n] + b[:, None, None] * new_p[:n]
        R[:n] = _slerp(old_R[:n], new_R[:n], np.broadcast_to(b[:, None], (n, 2)))
        return p, R

    def update(self, chunk: Chunk, T_ref_ee: np.ndarray) -> ControlTargets:
        """One cycle's targets from a new plan; `T_ref_ee` (2, 4, 4): the measured EE poses
        (the close gate reads them)."""
        p = self.params
        new_p = np.asarray(chunk.positions, dtype=np.float64)[self._index]
        new_R = np.asarray(chunk.rotations, dtype=np.float64)[self._index]
        self._traj_p, self._traj_R = self._blend(new_p, new_R)
        self._active = np.asarray(chunk.hand_mask, dtype=bool)
        grasp = np.asarray(chunk.grasp)
        above = grasp[: p.grasp_horizon] > p.grasp_threshold  # (horizon, 2)
        closed = np.any(above, axis=0)
        if p.close_gate:
            first = np.argmax(above, axis=0)  # the plan's first closed step per arm
            self._close_p = np.asarray(chunk.positions, dtype=np.float64)[first, [0, 1]]
            self._close_R = np.asarray(chunk.rotations, dtype=np.float64)[first, [0, 1]]
            self._wants_close = closed & ~self._closed & self._active
        if p.release_at_waypoint:
            holding = grasp[self._index[0]] > p.grasp_threshold
            closed = np.where(self._closed, holding, closed)
            if p.release_gate:
                later = grasp[self._index[0] :] <= p.grasp_threshold  # (K - look_ahead, 2)
                first = self._index[0] + np.argmax(later, axis=0)
                release_p = np.asarray(chunk.positions, dtype=np.float64)[first, [0, 1]]
                opens = self._closed & later.any(axis=0) & self._settled(T_ref_ee, release_p)
                closed &= ~(opens & (self._held_s >= p.release_gate_min_s - 1e-9))
        closed &= self._active
        if p.grasp_latch:
            self._latched |= closed
            closed = closed | self._latched
        self._closed = closed
        return self._track(T_ref_ee)

    def advance(self, T_ref_ee: np.ndarray) -> ControlTargets:
        """One cycle without a new plan: execute the stored trajectory's next waypoint (a
        plan slower than the control rate; the paper plans every cycle)."""
        if len(self._traj_p) > 1:
            self._traj_p, self._traj_R = self._traj_p[1:], self._traj_R[1:]
        return self._track(T_ref_ee)

    def _settled(self, T_ref_ee: np.ndarray, pose_p: np.ndarray) -> np.ndarray:
        """(2,) arms whose measured EE is within `close_gate_m` of `pose_p` (2, 3) or has moved
        under `close_gate_speed_mps` since the last cycle: where either gate lets go."""
        p = self.params
        ee = np.asarray(T_ref_ee, dtype=np.float64)[:, :3, 3]
        speed = np.linalg.norm(ee - self._last_ee, axis=-1) * p.control_hz
        arrived = np.linalg.norm(ee - pose_p, axis=-1) < p.close_gate_m
        return arrived | (speed < p.close_gate_speed_mps)

    def _gate_close(self, T_ref_ee: np.ndarray) -> None:
        """Hold back a close the plan wants until the arm has arrived or stopped; meanwhile
        aim the arm at the plan's close pose instead of the waypoints after it."""
        p = self.params
        waiting = self._wants_close
        self._pending_s = np.where(waiting, self._pending_s + 1.0 / p.control_hz, 0.0)
        release = self._settled(T_ref_ee, self._close_p) | (self._pending_s > p.close_gate_max_s)
        hold = waiting & ~release
        self._closed = np.where(waiting, ~hold, self._closed)
        self._latched &= ~hold
        self._traj_p = np.where(hold[None, :, None], self._close_p[None], self._traj_p)
        self._traj_R = np.where(hold[None, :, None, None], self._close_R[None], self._traj_R)
        self._wants_close = hold

    def _track(self, T_ref_ee: np.ndarray) -> ControlTargets:
        """EMA / SLERP towards the trajectory's first waypoint, inside the safety cage."""
        p, active = self.params, self._active
        if p.close_gate:
            self._gate_close(T_ref_ee)
        self._last_ee = np.asarray(T_ref_ee, dtype=np.float64)[:, :3, 3].copy()  # gates' speed
        self._held_s = np.where(self._closed, self._held_s + 1.0 / p.control_hz, 0.0)
        want_p = p.ema_alpha * self._traj_p[0] + (1 - p.ema_alpha) * self.target_p
        want_R = _slerp(self.target_R, self._traj_R[0], p.ema_alpha)
        step = want_p - self.target_p
        dist = np.linalg.norm(step, axis=-1)
        scale_p = np.minimum(1.0, p.max_step_m / np.maximum(dist, 1e-12))
        angle = np.linalg.norm(
            Rotation.from_matrix(np.einsum("hji,hjk->hik", self.target_R, want_R)).as_rotvec(),
            axis=-1,
        )
        scale_R = np.minimum(1.0, p.max_step_rad / np.maximum(angle, 1e-12))
        if p.couple_cage:
            scale_p = scale_R = np.minimum(scale_p, scale_R)
        self.target_p = np.where(
            active[:, None], self.target_p + step * scale_p[:, None], self.target_p
        )
        caged_R = _slerp(self.target_R, want_R, scale_R)
        self.target_R = np.where(active[:, None, None], caged_R, self.target_R)
        return ControlTargets(
            T_ref_ee=make_T(self.target_R, self.target_p),
            closed=self._closed.copy(),
            active=active.copy(),
            caged=active & ((scale_p < 1.0) | (scale_R < 1.0)),
        )
