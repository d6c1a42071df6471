"""A scripted oracle policy: true object poses in, action chunks out, through the same controller.

It validates the scene, the IK, the controller and the success check without a trained model:
if the oracle cannot serve the bread, neither can a policy. Its chunks have the fields the
controller reads from `tasks.policy.inference.ActionChunk` (`sim_eval.controller.Chunk`: REF
positions, rotations, grasp values over K = 50 steps at the dataset rate), so the controller
cannot tell them apart; it does not import the policy package (torch) to build them.

Serve Bread script (world frame, then REF): above the bread -> down around it -> close ->
lift -> above the plate -> lower -> open -> retreat. Each chunk runs from the arm's current
forward-kinematics pose towards the phase's goal at a fixed speed, rotating no faster than the
paper's safety cage allows, 0.02 rad per cycle (position and rotation arrive together; ours
allows more); a phase ends when the arm is there (or after its time limit). The grasp channel
is constant per phase, so the any-over-horizon rule closes the gripper only once the arm has
arrived. Grasp and placement pitch the fingers (and move the release point towards the arm,
within the plate) only when a vertical gripper cannot reach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.constants import CHUNK_SIZE, HANDS, POLICY_FPS
from schemas.geometry import invert_T, make_T, rotation_angle
from sim_eval.env import RobotEnv, RobotObservation, grasp_rotation
from sim_eval.scenes import PLATE_THICKNESS


class OracleParams(BaseModel):
    speed_mps: float = Field(0.2, gt=0)
    turn_radps: float = Field(0.2, gt=0)  # 0.02 rad per 10 Hz cycle, the paper's cage
    fps: float = POLICY_FPS  # chunk step rate, as the dataset's
    chunk_size: int = CHUNK_SIZE
    grasp_height_m: float = 0.0205  # EE point above the table: fingertips 7 mm clear of it
    approach_height_m: float = 0.10
    lift_height_m: float = 0.12
    place_clearance_m: float = 0.015  # bread bottom above the plate at release
    position_tolerance_m: float = 0.008
    rotation_tolerance_rad: float = 0.06
    dwell_s: float = 0.8  # gripper closing / opening time
    phase_timeout_s: float = 6.0
    # Fingers pitched away from the base (far objects) or towards it (near ones: the elbow
    # cannot fold far enough to hold the gripper vertical right in front of the base).
    grasp_tilts_deg: tuple[float, ...] = (0.0, 20.0, -20.0, 40.0, -40.0, 60.0)
    place_tilts_deg: tuple[float, ...] = (0.0, 20.0, 40.0, 60.0, 75.0)
    place_shifts_m: tuple[float, ...] = (0.0, 0.03)  # release point towards the arm, on the plate


@dataclass(frozen=True)
class ScriptedChunk:
    positions: np.ndarray  # (K, 2, 3) metres in REF
    rotations: np.ndarray  # (K, 2, 3, 3)
    grasp: np.ndarray  # (K, 2) 1 = closed
    hand_mask: np.ndarray  # (2,)


PHASES = ("above", "down", "close", "lift", "carry", "lower", "open", "retreat", "done")
GRASP_CLOSED = {"close", "lift", "carry", "lower"}


class ServeBreadOracle:
    """Reads the true croissant and plate poses from the environment every plan."""

    def __init__(self, params: OracleParams | None = None) -> None:
        self.params = params or OracleParams()

    def reset(self, env: RobotEnv) -> None:
        self.env = env
        self.side = HANDS.index(env.task_spec.arms[0])
        self.ik = env.ik[env.task_spec.arms[0]]
        self.phase = 0
        self.phase_start_s = 0.0
        self._R_grasp: np.ndarray | None = None
        self._T_ee_bread: np.ndarray | None = None
        self._place: tuple[np.ndarray, np.ndarray] | None = None  # R_ee, bread xy

    def _reachable(self, poses: list[np.ndarray]) -> bool:
        return all(
            self.ik.solve(T, np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0])).converged for T in poses
        )

    # --- goals (world frame) -------------------------------------------------------------------
    def _grasp_R(self, T_bread: np.ndarray, R_now: np.ndarray) -> np.ndarray:
        """Jaws across the bread, fingers down, pitched away from the base only if needed;
        of the two symmetric jaw directions, the one nearer the current orientation."""
        if self._R_grasp is not None:
            return self._R_grasp
        p = self.params
        yaw = float(np.arctan2(T_bread[1, 0], T_bread[0, 0]))
        if rotation_angle(grasp_rotation(yaw + np.pi), R_now) < rotation_angle(
            grasp_rotation(yaw), R_now
        ):
            yaw += np.pi
        toward = T_bread[:3, 3] - self.env.robot.arms[HANDS[self.side]].T_world_base[:3, 3]
        table = self.env.robot.layout.table_height_m
        for tilt in p.grasp_tilts_deg:
            R = grasp_rotation(yaw, np.deg2rad(tilt), toward)
            poses = [
                make_T(R, np.array([*T_bread[:2, 3], table + p.grasp_height_m + h]))
                for h in (0.0, p.approach_height_m)
            ]
            self._R_grasp = R
            if self._reachable(poses):
                break
        return self._R_grasp

    def _place_pose(self, T_plate: np.ndarray, R_grasp: np.ndarray, height_m: float) -> np.ndarray:
        """EE pose that holds the bread `height_m` above the plate, pitched towards the plate
        and moved towards the arm (within the plate) only when needed to reach."""
        p = self.params
        if self._place is None:
            base = self.env.robot.arms[HANDS[self.side]].T_world_base[:3, 3]
            toward = T_plate[:3, 3] - base
            back = -np.array([toward[0], toward[1], 0.0]) / np.linalg.norm(toward[:2])
            yaw = float(np.arctan2(-R_grasp[0, 0], R_grasp[1, 0]))  # jaw = (-sin, cos, 0)
            for shift in p.place_shifts_m:
                for tilt in p.place_tilts_deg:
                    R = grasp_rotation(yaw, np.deg2rad(tilt), toward)
                    xy = T_plate[:2, 3] + shift * back[:2]
                    self._place = (R, xy)
                    heights = (p.place_clearance_m, p.lift_height_m)
                    if self._reachable([self._ee_for_bread(xy, R, h) for h in heights]):
                        return self._ee_for_bread(xy, R, height_m)
        R, xy = self._place
        return self._ee_for_bread(xy, R, height_m)

    def _ee_for_bread(self, xy: np.ndarray, R_ee: np.ndarray, clearance: float) -> np.ndarray:
        size = self.env.robot.layout.object(self.env.task_spec.anchor).size_m
        bottom_z = self.env.robot.layout.table_height_m + PLATE_THICKNESS + clearance
        bread_centre = np.array([*xy, bottom_z + size[2] / 2])
        offset = self._T_ee_bread[:3, 3] if self._T_ee_bread is not None else np.zeros(3)
        return make_T(R_ee, bread_centre - R_ee @ offset)

    def _goal(self, name: str, T_world_ee: np.ndarray) -> np.ndarray:
        p, env = self.params, self.env
        poses = env.object_poses_world()
        T_bread, T_plate = poses[env.task_spec.anchor], poses["plate"]
        table = env.robot.layout.table_height_m
        if name in ("above", "down"):
            R = self._grasp_R(T_bread, T_world_ee[:3, :3])
            z = table + p.grasp_height_m + (p.approach_height_m if name == "above" else 0.0)
            return make_T(R, np.array([*T_bread[:2, 3], z]))
        if name == "close":
            return self._hold
        if name == "lift":
            return make_T(self._hold[:3, :3], self._hold[:3, 3] + [0, 0, p.lift_height_m])
        if name in ("carry", "lower"):
            height = p.lift_height_m if name == "carry" else p.place_clearance_m
            return self._place_pose(T_plate, self._hold[:3, :3], height)
        if name == "open":
            return self._hold
        return make_T(self._hold[:3, :3], self._hold[:3, 3] + [0, 0, p.approach_height_m])

    # --- planning ------------------------------------------------------------------------------
    def _arrived(self, T_now: np.ndarray, T_goal: np.ndarray) -> bool:
        p = self.params
        return bool(
            np.linalg.norm(T_now[:3, 3] - T_goal[:3, 3]) < p.position_tolerance_m
            and rotation_angle(T_now[:3, :3], T_goal[:3, :3]) < p.rotation_tolerance_rad
        )

    def _advance(self, obs: RobotObservation, T_world_ee: np.ndarray, goal: np.ndarray) -> None:
        name = PHASES[self.phase]
        elapsed = obs.time_s - self.phase_start_s
        if name in ("close", "open"):
            done = elapsed >= self.params.dwell_s
        elif name == "done":
            return
        else:
            done = self._arrived(T_world_ee, goal) or elapsed > self.params.phase_timeout_s
        if not done:
            return
        if name in ("down", "lift", "carry", "lower"):
            self._hold = T_world_ee.copy()
        if name == "close":  # the bread's pose in the gripper, for the placement
            anchor = self.env.object_poses_world()[self.env.task_spec.anchor]
            self._T_ee_bread = invert_T(T_world_ee) @ anchor
        self.phase += 1
        self.phase_start_s = obs.time_s

    def plan(self, obs: RobotObservation, policy_obs: object = None) -> ScriptedChunk:
        p, env = self.params, self.env
        T_world_cam = env.robot.T_world_cam
        T_world_ee = T_world_cam @ obs.T_cam_ee[self.side]
        goal = self._goal(PHASES[self.phase], T_world_ee)
        self._advance(obs, T_world_ee, goal)
        goal = self._goal(PHASES[self.phase], T_world_ee)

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
        positions[:, self.side] = pos_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        rotations[:, self.side] = np.einsum("ij,kjl->kil", T_cam_world[:3, :3], R_world)
        grasp = np.zeros((K, 2))
        grasp[:, self.side] = float(PHASES[self.phase] in GRASP_CLOSED)
        hand_mask = np.zeros(2, dtype=bool)
        hand_mask[self.side] = True
        return ScriptedChunk(positions, rotations, grasp, hand_mask)
