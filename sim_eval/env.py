"""A gymnasium-style environment of the simulated bimanual WidowX AI rig (appendix G.2).

    env = RobotEnv(get_task(name))              # sim_eval.tasks
    obs = env.reset(seed)                       # a fresh layout (appendix D.2) per seed
    obs, done, info = env.step(RobotCommand(q_target, gripper_closed))

One `step` is one control cycle (10 Hz of simulated time, appendix G.3): the joint position
targets are interpolated linearly across the cycle's physics steps, then the static camera
renders RGB and a segmentation (depth on request: the frontend needs it once per episode).
`reset` also leaves `scene_observation`, an RGB-D frame of the settled scene with the arms at
home, taken before the task arm moves to its start pose above the anchor: the frontend finds and
lifts the objects in it, as the human side triangulates them from a sweep that no hand hides
(appendix E.1). Lifted from the first observation instead, the bread was 2.7-4.4 cm off in 3 of
10 seeds where the gripper hid part of it.
`info["outcome"]` is the task check's verdict once the episode is decided (sim_eval/success.py).
The environment also exposes the true object poses, contacts and the articulated parts' joint
positions; only the scripted oracle, the success check and the MCAP log read them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import HANDS
from schemas.geometry import invert_T, make_T
from schemas.task_specs import TaskSpec
from sim_eval.articulation import ArticulatedJoint, detent_force
from sim_eval.ik import ArmIK, ee_pose_world
from sim_eval.robot import GRIPPER_MAX_M, RobotModel, RobotSceneParams, build_robot_model
from sim_eval.scenes import SceneCondition
from sim_eval.task import SimTask

START_POSE_TRIES = 20


class EnvParams(BaseModel):
    control_hz: float = Field(10.0, gt=0)  # appendix G.3: the loop runs at ~10 Hz
    settle_s: float = Field(0.3, ge=0)  # objects settle before the first observation
    # D.2: "the right arm starts from an arbitrary, non-aligned pose above the bread" (above
    # the task's anchor).
    start_height_m: tuple[float, float] = (0.095, 0.155)  # EE point above the bread centre
    start_offset_m: float = Field(0.05, ge=0)  # horizontal jitter of the start point
    start_yaw_deg: tuple[float, float] = (-50.0, 50.0)  # jaw axis relative to the bread's
    start_tilt_deg: tuple[float, float] = (0.0, 15.0)
    max_episode_s: float | None = None  # None: the task spec's limit


@dataclass
class RobotCommand:
    q_target: np.ndarray  # (2, 6) joint position targets, left arm first
    gripper_closed: np.ndarray  # (2,) bool


@dataclass
class RobotObservation:
    time_s: float
    rgb: np.ndarray  # (H, W, 3) uint8, the static camera
    segmentation: np.ndarray  # (H, W) uint8 labels (sim_eval/robot.py SEG_*); zeros when off
    depth_m: np.ndarray | None  # (H, W) metres along the optical axis, when requested
    q: np.ndarray  # (2, 6) arm joint positions
    gripper_opening: np.ndarray  # (2,) in [0, 1]: 0 closed, 1 fully open
    gripper_closed: np.ndarray  # (2,) the commanded closed flags
    T_cam_ee: np.ndarray  # (2, 4, 4) forward kinematics in the static camera frame (REF)


@dataclass
class StepTimes:
    """Wall-clock seconds spent per part of the loop (benchmarks/bench_eval.py)."""

    physics_s: float = 0.0
    render_s: float = 0.0


def _rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def grasp_rotation(long_axis_yaw: float, tilt_rad: float = 0.0, toward: np.ndarray | None = None):
    """R_world_ee for a grasp from above: jaws across an object whose long axis has the given
    world yaw, fingers (ee y) pointing down, pitched by `tilt_rad` toward `toward` (3,)."""
    jaw = np.array([-np.sin(long_axis_yaw), np.cos(long_axis_yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    forward = down
    if tilt_rad and toward is not None:
        h = np.array([toward[0], toward[1], 0.0])
        h = h - (h @ jaw) * jaw
        if np.linalg.norm(h) > 1e-6:
            forward = np.cos(tilt_rad) * down + np.sin(tilt_rad) * h / np.linalg.norm(h)
    return np.stack([jaw, forward, np.cross(jaw, forward)], axis=-1)


class RobotEnv:
    """One task scene with the rig; `reset(seed)` rebuilds it for a new randomised layout."""

    def __init__(
        self,
        task: SimTask,
        condition: SceneCondition | None = None,
        scene_params: RobotSceneParams | None = None,
        params: EnvParams | None = None,
    ) -> None:
        self.task = task
        self.task_spec: TaskSpec = task.spec
        self.condition = condition or SceneCondition()
        self.scene_params = scene_params or RobotSceneParams()
        self.params = params or EnvParams()
        self.robot: RobotModel | None = None
        self.times = StepTimes()
        self.segmentation = True  # the frontend's arm mask; the oracle does without
        self.ik_error_m = np.zeros(2)  # the last `ik_targets` call's position residual per arm
        self.scene_observation: RobotObservation | None = None  # `reset`, with segmentation
        self._renderer: mujoco.Renderer | None = None

    # --- episode -------------------------------------------------------------------------------
    def reset(self, seed: int) -> RobotObservation:
        rng = np.random.default_rng(seed)
        layout = self.task.sample_layout(rng, self.condition)
        self.close()
        self.robot = robot = build_robot_model(self.task, layout, self.scene_params)
        self.model, self.data = robot.model, mujoco.MjData(robot.model)
        self._renderer = mujoco.Renderer(self.model, robot.height, robot.width)
        self.ik = {side: ArmIK(robot, side) for side in HANDS}
        self.gripper_closed = np.zeros(2, dtype=bool)  # the commanded closed flags
        q_home = {side: arm.home_q for side, arm in robot.arms.items()}
        q_start = dict(q_home)
        for side in self.task_spec.arms:
            q_start[side] = self._start_pose(side, rng)
        # The objects settle with the arms at home, where the scene capture sees them whole.
        self._place_arms(q_home)
        self._simulate(self._q_target, self.params.settle_s)
        # Only the frontend reads it (the oracle, without segmentation, does not).
        self.scene_observation = self.observe(depth=True) if self.segmentation else None
        self._place_arms(q_start)
        self.data.time = 0.0
        self.check = self.task.make_check()
        # What the success check reads of contacts: the objects' bodies, the table (and the
        # floor) and every geom of either arm.
        self.object_bodies = {o.name: self.model.body(o.name).id for o in layout.objects}
        self.table_geoms = {self.model.geom("table_top").id, self.model.geom("floor").id}
        self.arm_geoms = set(np.nonzero(robot.geom_labels == 1)[0]) | set(
            np.nonzero(robot.geom_labels == 2)[0]
        )
        self.joint_qpos = {j.name: self.model.joint(j.name).qposadr[0] for j in layout.joints}
        return self.observe()

    def _detents(self) -> list[tuple[ArticulatedJoint, int, int]]:
        """(joint, qpos address, dof address) of each articulated joint with detents."""
        return [
            (j, self.model.joint(j.name).qposadr[0], self.model.joint(j.name).dofadr[0])
            for j in self.robot.layout.joints
            if j.detents
        ]

    def _place_arms(self, q: dict[str, np.ndarray]) -> None:
        """Put each arm at rest at joint positions `q`, grippers open."""
        for side, arm in self.robot.arms.items():
            self.data.qpos[arm.qpos] = q[side]
            self.data.qvel[arm.dof] = 0.0
            self.data.ctrl[arm.actuators] = q[side]
            self.data.qpos[arm.gripper_qpos] = GRIPPER_MAX_M
            self.data.ctrl[arm.gripper_actuator] = GRIPPER_MAX_M
        mujoco.mj_forward(self.model, self.data)
        self._q_target = np.stack([q[s] for s in HANDS])

    def _start_pose(self, side: str, rng: np.random.Generator) -> np.ndarray:
        """IK for a random reachable pose above the anchor object (appendix D.2; or the arm's
        own part, `SimTask.start_above`); a far object needs the fingers pitched away from the
        base, 5° more per failed try."""
        p = self.params
        above = self.task.start_above.get(side, self.task_spec.anchor)
        anchor = self.robot.layout.object(above).T
        away = anchor[:3, 3] - self.robot.arms[side].T_world_base[:3, 3]
        q0 = np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        for attempt in range(START_POSE_TRIES):
            yaw = np.arctan2(anchor[1, 0], anchor[0, 0]) + np.deg2rad(rng.uniform(*p.start_yaw_deg))
            tilt = np.deg2rad(rng.uniform(*p.start_tilt_deg) + 5.0 * attempt)
            toward = _rotz(rng.uniform(-0.5, 0.5)) @ away
            R = grasp_rotation(yaw, tilt, toward)
            offset = rng.uniform(-p.start_offset_m, p.start_offset_m, 2)
            pos = anchor[:3, 3] + np.array([*offset, rng.uniform(*p.start_height_m)])
            pos = pos + np.asarray(self.task.start_offset_m)
            result = self.ik[side].solve(make_T(R, pos), q0)
            if result.converged:
                break
        return result.q  # after the last try: the nearest pose to an unreachable one

    def step(self, command: RobotCommand) -> tuple[RobotObservation, bool, dict]:
        """One control cycle: track the joint targets, advance physics, score, observe."""
        self.gripper_closed = np.asarray(command.gripper_closed, dtype=bool)
        for side, arm in zip(HANDS, self.robot.arms.values(), strict=True):
            h = HANDS.index(side)
            self.data.ctrl[arm.gripper_actuator] = 0.0 if self.gripper_closed[h] else GRIPPER_MAX_M
        self._simulate(np.asarray(command.q_target, dtype=np.float64), 1.0 / self.params.control_hz)
        outcome = self.check.step(self)
        limit = self.params.max_episode_s or self.task_spec.max_episode_s
        if outcome is None and self.data.time >= limit - 1e-9:
            outcome = self.check.finish()
        return self.observe(), outcome is not None, {"outcome": outcome}

    def _simulate(self, q_target: np.ndarray, duration_s: float) -> None:
        start = time.perf_counter()
        n = max(1, round(duration_s / self.model.opt.timestep))
        q_from = self._q_target
        detents = self._detents()
        for i in range(n):
            q = q_from + (q_target - q_from) * (i + 1) / n
            for h, arm in enumerate(self.robot.arms.values()):
                self.data.ctrl[arm.actuators] = q[h]
            for joint, qadr, dof in detents:
                self.data.qfrc_applied[dof] = detent_force(joint, self.data.qpos[qadr])
            mujoco.mj_step(self.model, self.data)
        self._q_target = q_target.copy()
        self.times.physics_s += time.perf_counter() - start

    # --- observation ---------------------------------------------------------------------------
    def observe(self, depth: bool = False) -> RobotObservation:
        start = time.perf_counter()
        robot, r = self.robot, self._renderer
        r.update_scene(self.data, camera="static")
        rgb = r.render().copy()
        labels = np.zeros(rgb.shape[:2], dtype=np.uint8)
        if self.segmentation or depth:
            r.enable_segmentation_rendering()
            r.update_scene(self.data, camera="static")
            seg = r.render()
            r.disable_segmentation_rendering()
            geom = seg[..., 0].astype(np.int64)
            is_geom = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (geom >= 0)
            labels = np.where(is_geom, robot.geom_labels[np.clip(geom, 0, None)], 0)
            labels = labels.astype(np.uint8)
        depth_m = None
        if depth:
            r.enable_depth_rendering()
            r.update_scene(self.data, camera="static")
            depth_m = r.render().copy()
            r.disable_depth_rendering()
        self.times.render_s += time.perf_counter() - start
        mujoco.mj_kinematics(self.model, self.data)
        T_cam_world = invert_T(robot.T_world_cam)
        arms = list(robot.arms.values())
        return RobotObservation(
            time_s=float(self.data.time),
            rgb=rgb,
            segmentation=labels,
            depth_m=depth_m,
            q=np.stack([self.data.qpos[a.qpos] for a in arms]),
            gripper_opening=np.array(
                [self.data.qpos[a.gripper_qpos] / GRIPPER_MAX_M for a in arms]
            ),
            gripper_closed=self.gripper_closed.copy(),
            T_cam_ee=np.stack([T_cam_world @ ee_pose_world(robot, self.data, a) for a in arms]),
        )

    def object_poses_world(self) -> dict[str, np.ndarray]:
        """True T_world_object of each task object (privileged: oracle and checks only)."""
        return {
            name: make_T(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])
            for name, b in self.object_bodies.items()
        }

    def joint_positions(self) -> dict[str, float]:
        """Each articulated joint's position (sim_eval/articulation.py; privileged: oracle,
        checks and the log only)."""
        return {name: float(self.data.qpos[adr]) for name, adr in self.joint_qpos.items()}

    def ik_targets(self, T_cam_ee: np.ndarray, active: np.ndarray) -> np.ndarray:
        """(2, 6) joint targets: camera-frame EE targets through each arm's hand–eye extrinsic
        to its base, then DLS IK from the last joint targets; an inactive arm holds home."""
        q = np.empty((2, 6))
        self.ik_error_m = np.zeros(2)
        for h, (side, arm) in enumerate(self.robot.arms.items()):
            if not active[h]:
                q[h] = arm.home_q
                continue
            T_base_ee = self.robot.T_base_cam(side) @ T_cam_ee[h]
            T_world_ee = arm.T_world_base @ T_base_ee  # the IK works in the model's world
            result = self.ik[side].solve(T_world_ee, self._q_target[h], restarts=False)
            q[h], self.ik_error_m[h] = result.q, result.position_error_m
        return q

    def ground_truth(self, obs: RobotObservation) -> dict[str, object]:
        """The MCAP log's `/ground_truth` message (sim_eval/mcap_log.py) for this cycle."""
        T_cam_world = invert_T(self.robot.T_world_cam)
        objects = {name: T_cam_world @ T for name, T in self.object_poses_world().items()}
        truth = {"T_ref_objects": objects, "T_ref_ee": obs.T_cam_ee, "ik_error_m": self.ik_error_m}
        if self.joint_qpos:  # a scene with articulated parts
            truth["joint_positions"] = self.joint_positions()
        return truth

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
