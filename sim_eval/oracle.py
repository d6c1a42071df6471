"""Scripted oracles: true object poses in, action chunks out, through the same controller.

An oracle validates a task's scene, the IK, the controller and the success check without a
trained model: if it cannot do the task, neither can a policy. Its chunks have the fields the
controller reads from `tasks.policy.inference.ActionChunk` (`sim_eval.controller.Chunk`: REF
positions, rotations, grasp values over K = 50 steps at the dataset rate), so the controller
cannot tell them apart; it does not import the policy package (torch) to build them.

A task's oracle (`SimTask.make_oracle`, e.g. sim_eval/tasks/serve_bread.py) walks through its
steps, each a goal pose in the world frame; `chunk_towards` turns the current goal into a
chunk that runs from the arm's forward-kinematics pose towards it at a fixed speed, rotating
no faster than the paper's safety cage allows, 0.02 rad per cycle (position and rotation
arrive together; ours allows more). The grasp channel is constant per chunk, so the
any-over-horizon rule closes the gripper only once the arm has arrived.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.constants import CHUNK_SIZE, POLICY_FPS
from schemas.geometry import invert_T, rotation_angle

if TYPE_CHECKING:
    from sim_eval.env import RobotEnv, RobotObservation


class OracleMotion(BaseModel):
    """How fast an oracle's chunks move, and when it counts a goal as reached."""

    speed_mps: float = Field(0.2, gt=0)
    turn_radps: float = Field(0.2, gt=0)  # 0.02 rad per 10 Hz cycle, the paper's cage
    fps: float = POLICY_FPS  # chunk step rate, as the dataset's
    chunk_size: int = CHUNK_SIZE
    position_tolerance_m: float = 0.008
    rotation_tolerance_rad: float = 0.06


@dataclass(frozen=True)
class ScriptedChunk:
    positions: np.ndarray  # (K, 2, 3) metres in REF
    rotations: np.ndarray  # (K, 2, 3, 3)
    grasp: np.ndarray  # (K, 2) 1 = closed
    hand_mask: np.ndarray  # (2,)


class Oracle(Protocol):
    """What the evaluation (sim_eval/evaluate.py) and `humanego probe` drive."""

    @property
    def phase(self) -> str:
        """The name of the step the oracle is in."""
        ...

    @property
    def closing(self) -> bool:
        """Whether its plan holds the gripper closed (the grasp was commanded)."""
        ...

    def reset(self, env: RobotEnv) -> None: ...

    def plan(self, obs: RobotObservation) -> ScriptedChunk: ...


def arrived(T_now: np.ndarray, T_goal: np.ndarray, motion: OracleMotion) -> bool:
    """The arm's pose is within the tolerances of the goal."""
    return bool(
        np.linalg.norm(T_now[:3, 3] - T_goal[:3, 3]) < motion.position_tolerance_m
        and rotation_angle(T_now[:3, :3], T_goal[:3, :3]) < motion.rotation_tolerance_rad
    )


def chunk_towards(
    obs: RobotObservation,
    T_world_cam: np.ndarray,
    side: int,
    T_world_ee: np.ndarray,
    goal: np.ndarray,
    closed: bool,
    motion: OracleMotion,
) -> ScriptedChunk:
    """A chunk that moves arm `side` from `T_world_ee` towards the world pose `goal` and holds
    the other arm where it is; the grasp channel is `closed` throughout."""
    p = motion
    # Position and rotation progress together (the slower one sets the pace), so that
    # every intermediate pose interpolates two reachable ones.
    k = np.arange(p.chunk_size) / p.fps
    delta = goal[:3, 3] - T_world_ee[:3, 3]
    rotvec = Rotation.from_matrix(T_world_ee[:3, :3].T @ goal[:3, :3]).as_rotvec()
    duration_s = max(
        float(np.linalg.norm(delta)) / p.speed_mps,
        float(np.linalg.norm(rotvec)) / p.turn_radps,
        1e-9,
    )
    frac = np.minimum(1.0, k / duration_s)
    pos_world = T_world_ee[:3, 3] + frac[:, None] * delta
    R_world = T_world_ee[:3, :3] @ Rotation.from_rotvec(frac[:, None] * rotvec).as_matrix()
    T_cam_world = invert_T(T_world_cam)

    K = p.chunk_size
    positions = np.repeat(obs.T_cam_ee[None, :, :3, 3], K, axis=0)
    rotations = np.repeat(obs.T_cam_ee[None, :, :3, :3], K, axis=0)
    positions[:, side] = pos_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    rotations[:, side] = np.einsum("ij,kjl->kil", T_cam_world[:3, :3], R_world)
    grasp = np.zeros((K, 2))
    grasp[:, side] = float(closed)
    hand_mask = np.zeros(2, dtype=bool)
    hand_mask[side] = True
    return ScriptedChunk(positions, rotations, grasp, hand_mask)
