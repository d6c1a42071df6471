"""Differential inverse kinematics: an end-effector pose target -> joint position targets.

Damped least squares on the 6 arm joints (DESIGN.md 10 allows mink or DLS; six joints and one
frame task need nothing more): iterate dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e on a scratch `MjData`, where
e stacks the EE point's position error and the rotation error (axis-angle), clamp to the joint
limits, stop when both are below tolerance. A target that cannot be met whole is solved again
with the fingers' tilt nearly free (`IKParams.tilt_weight_m`): position and jaw yaw come first.
The EE frame is `RobotModel.T_site_ee` on the arm's `ee_site` (sim_eval/robot.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import BaseModel, Field

from schemas.geometry import invert_T, make_T
from sim_eval.robot import ArmIndex, RobotModel

# (joint_1, joint_2) restarts of a stuck solve: elbow up, near, mid and far reach.
NOMINAL_ELBOWS = ((1.0, 1.0), (1.5, 1.6), (0.6, 0.5))


class IKParams(BaseModel):
    damping: float = Field(0.03, gt=0)  # λ of damped least squares
    rotation_weight_m: float = Field(0.03, gt=0)  # metres per radian in the error norm
    # A pose the arm cannot meet whole (a near bread, fingers leaning as a human's do, the
    # elbow at its limit) is solved again with the fingers' tilt (rotation about horizontal
    # axes) weighted this little, keeping the position and the jaw's yaw, which decide a
    # top-down grasp. With one weight of 0.1 for all axes, the arm stalled 3.5-4.9 cm short
    # of such targets; with 0.03, 1.2-3.3 cm short and 2-7 degrees of yaw off; relaxed, under
    # 1 mm and 0 degrees, giving up 8-20 degrees of tilt.
    tilt_weight_m: float = Field(0.005, gt=0)
    max_iterations: int = Field(60, ge=1)
    position_tolerance_m: float = Field(5e-4, gt=0)
    rotation_tolerance_rad: float = Field(5e-3, gt=0)
    max_step_rad: float = Field(0.3, gt=0)  # per iteration and joint


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray  # (6,) joint positions
    position_error_m: float
    rotation_error_rad: float
    converged: bool


def ee_pose_world(robot: RobotModel, data: mujoco.MjData, arm: ArmIndex) -> np.ndarray:
    """T_world_ee (4, 4) by forward kinematics (needs `mj_kinematics` done on `data`)."""
    T_world_site = make_T(data.site_xmat[arm.site].reshape(3, 3), data.site_xpos[arm.site])
    return T_world_site @ robot.T_site_ee


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """World-frame axis-angle (3,) that rotates R onto R_target (MuJoCo's C routines: fast)."""
    quat, err = np.empty(4), np.empty(3)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R_target @ R.T).ravel())
    mujoco.mju_quat2Vel(err, quat, 1.0)
    return err


class ArmIK:
    """DLS solver for one arm, on its own scratch data so the simulation state is untouched."""

    def __init__(self, robot: RobotModel, side: str, params: IKParams | None = None) -> None:
        self.robot, self.arm = robot, robot.arms[side]
        self.params = params or IKParams()
        self.data = mujoco.MjData(robot.model)
        self._body = robot.model.site_bodyid[self.arm.site]
        self._jacp = np.zeros((3, robot.model.nv))
        self._jacr = np.zeros((3, robot.model.nv))

    def solve(
        self, T_world_ee_target: np.ndarray, q_start: np.ndarray, restarts: bool = True
    ) -> IKResult:
        """Joint positions whose EE frame reaches the world target, starting from `q_start`;
        when that start is stuck (joint limits, a far-off branch), again from nominal
        elbow-up poses turned towards the target; the best result is returned. Tracking a
        stream of targets passes `restarts=False`: a restart may jump to another branch."""
        result = self._solve(T_world_ee_target, q_start)
        if not result.converged:
            relaxed = self._solve(T_world_ee_target, result.q, self.params.tilt_weight_m)
            if relaxed.position_error_m < result.position_error_m:
                result = relaxed
        if result.converged or not restarts:
            return result
        p_base = invert_T(self.arm.T_world_base) @ np.append(T_world_ee_target[:3, 3], 1.0)
        yaw = np.arctan2(p_base[1], p_base[0])
        w = self.params.rotation_weight_m
        for shoulder, elbow in NOMINAL_ELBOWS:
            retry = self._solve(T_world_ee_target, np.array([yaw, shoulder, elbow, 0, 0, 0.0]))
            if retry.position_error_m + w * retry.rotation_error_rad < (
                result.position_error_m + w * result.rotation_error_rad
            ):
                result = retry
            if result.converged:
                break
        return result

    def _solve(
        self, T_world_ee_target: np.ndarray, q_start: np.ndarray, tilt_weight_m: float | None = None
    ) -> IKResult:
        """DLS from `q_start`; rotation about the world's horizontal axes weighted
        `tilt_weight_m` (default: as the vertical, `rotation_weight_m`)."""
        p, arm, model, data = self.params, self.arm, self.robot.model, self.data
        q = np.clip(np.asarray(q_start, dtype=np.float64), arm.q_lower, arm.q_upper)
        R_target = T_world_ee_target[:3, :3]
        tilt = p.rotation_weight_m if tilt_weight_m is None else tilt_weight_m
        w = np.array([tilt, tilt, p.rotation_weight_m])
        pos_err, rot_err = np.inf, np.inf
        for _ in range(p.max_iterations):
            data.qpos[arm.qpos] = q
            mujoco.mj_kinematics(model, data)
            T = ee_pose_world(self.robot, data, arm)
            e_pos = T_world_ee_target[:3, 3] - T[:3, 3]
            e_rot = rotation_error(R_target, T[:3, :3])
            pos_err, rot_err = float(np.linalg.norm(e_pos)), float(np.linalg.norm(e_rot))
            if pos_err < p.position_tolerance_m and rot_err < p.rotation_tolerance_rad:
                break
            mujoco.mj_comPos(model, data)
            mujoco.mj_jac(model, data, self._jacp, self._jacr, T[:3, 3], self._body)
            J = np.vstack([self._jacp[:, arm.dof], w[:, None] * self._jacr[:, arm.dof]])
            e = np.concatenate([e_pos, w * e_rot])
            dq = J.T @ np.linalg.solve(J @ J.T + p.damping**2 * np.eye(6), e)
            dq = np.clip(dq, -p.max_step_rad, p.max_step_rad)
            q = np.clip(q + dq, arm.q_lower, arm.q_upper)
        converged = pos_err < p.position_tolerance_m and rot_err < p.rotation_tolerance_rad
        return IKResult(q, pos_err, rot_err, converged)
