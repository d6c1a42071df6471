"""Scripted oracles: true object poses in, action chunks out, through the same controller.

An oracle validates a task's scene, the IK, the controller and the success check without a
trained model: if it cannot do the task, neither can a policy. Its chunks have the fields the
controller reads from `tasks.policy.inference.ActionChunk` (`sim_eval.controller.Chunk`: REF
positions, rotations, grasp values over K = 50 steps at the dataset rate), so the controller
cannot tell them apart; it does not import the policy package (torch) to build them.

A task's oracle (`SimTask.make_oracle`, e.g. sim_eval/tasks/serve_bread.py) is a `StepOracle`:
it walks through its named steps, each a goal pose in the world frame; `chunk_towards` turns
the current goal into a
chunk that runs from the arm's forward-kinematics pose towards it at a fixed speed, rotating
no faster than the paper's safety cage allows, 0.02 rad per cycle (position and rotation
arrive together; ours allows more). The grasp channel is constant per chunk, so the
any-over-horizon rule closes the gripper only once the arm has arrived.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Protocol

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
    return chunk_along(obs, T_world_cam, side, pos_world, R_world, closed)


def chunk_along(
    obs: RobotObservation,
    T_world_cam: np.ndarray,
    side: int,
    pos_world: np.ndarray,
    R_world: np.ndarray,
    closed: bool,
) -> ScriptedChunk:
    """A chunk that moves arm `side` along the world poses `pos_world` (K, 3), `R_world`
    (K, 3, 3) and holds the other arm where it is; the grasp channel is `closed` throughout."""
    T_cam_world = invert_T(T_world_cam)
    K = len(pos_world)
    positions = np.repeat(obs.T_cam_ee[None, :, :3, 3], K, axis=0)
    rotations = np.repeat(obs.T_cam_ee[None, :, :3, :3], K, axis=0)
    positions[:, side] = pos_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    rotations[:, side] = np.einsum("ij,kjl->kil", T_cam_world[:3, :3], R_world)
    grasp = np.zeros((K, 2))
    grasp[:, side] = float(closed)
    hand_mask = np.zeros(2, dtype=bool)
    hand_mask[side] = True
    return ScriptedChunk(positions, rotations, grasp, hand_mask)


class StepParams(Protocol):
    """What `StepOracle` reads of a task oracle's parameters."""

    motion: OracleMotion
    dwell_s: float  # a dwell step's length (the gripper closing or opening)
    phase_timeout_s: float  # any other step ends after this long, arrived or not


class StepOracle:
    """A scripted oracle as named steps, each a goal pose in the world frame; the step machine,
    the arm it drives and the planning towards the current goal, which every task's oracle
    shares. A task names its `steps` (the last one, "done", holds), the ones that keep the
    gripper closed and the ones whose end pose the next steps hold (`_hold`), and gives
    `_goal`; `_arrival`, `_finished` and `_on_done` refine when a step ends and what it
    records, `_motion` how fast a step's chunks move."""

    steps: ClassVar[tuple[str, ...]]
    closed_steps: ClassVar[frozenset[str]]
    hold_after: ClassVar[frozenset[str]]
    dwell_steps: ClassVar[frozenset[str]] = frozenset({"close", "open"})

    def __init__(self, params: StepParams) -> None:
        self.params = params

    @property
    def phase(self) -> str:
        return self.steps[self._step]

    @property
    def closing(self) -> bool:
        return self.phase in self.closed_steps

    def reset(self, env: RobotEnv) -> None:
        from schemas.constants import HANDS

        self.env = env
        self.side = HANDS.index(env.task_spec.arms[0])
        self.ik = env.ik[env.task_spec.arms[0]]
        self._step = 0
        self.phase_start_s = 0.0
        self._hold = np.eye(4)

    def _reachable(self, poses: list[np.ndarray]) -> bool:
        seed = np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        return all(self.ik.solve(T, seed).converged for T in poses)

    def _goal(self, name: str, T_world_ee: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _motion(self, name: str) -> OracleMotion:
        return self.params.motion

    def _arrival(self, name: str) -> OracleMotion:
        return self.params.motion

    def _finished(self, name: str, T_world_ee: np.ndarray, goal: np.ndarray, elapsed: float):
        if name in self.dwell_steps:
            return elapsed >= self.params.dwell_s
        return (
            arrived(T_world_ee, goal, self._arrival(name)) or elapsed > self.params.phase_timeout_s
        )

    def _on_done(self, name: str, T_world_ee: np.ndarray) -> None:
        """What a step records as it ends (e.g. the object's pose in the gripper)."""

    def _advance(self, obs: RobotObservation, T_world_ee: np.ndarray, goal: np.ndarray) -> None:
        name = self.phase
        if name == "done" or not self._finished(
            name, T_world_ee, goal, obs.time_s - self.phase_start_s
        ):
            return
        if name in self.hold_after:
            self._hold = T_world_ee.copy()
        self._on_done(name, T_world_ee)
        self._step += 1
        self.phase_start_s = obs.time_s

    def plan(self, obs: RobotObservation) -> ScriptedChunk:
        T_world_cam = self.env.robot.T_world_cam
        T_world_ee = T_world_cam @ obs.T_cam_ee[self.side]
        self._advance(obs, T_world_ee, self._goal(self.phase, T_world_ee))
        goal = self._goal(self.phase, T_world_ee)
        return self._chunk(obs, T_world_ee, goal)

    def _chunk(self, obs: RobotObservation, T_world_ee: np.ndarray, goal: np.ndarray):
        """The current step's chunk: straight towards its goal (a task may follow a path)."""
        motion = self._motion(self.phase)
        T_world_cam = self.env.robot.T_world_cam
        return chunk_towards(obs, T_world_cam, self.side, T_world_ee, goal, self.closing, motion)
