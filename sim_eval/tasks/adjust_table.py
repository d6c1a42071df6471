"""Adjust Table (paper appendix D.2, sustained rotational control): grasp the handle of the crank
on the lift table's front and turn it counter-clockwise three full revolutions without letting
go; the table top rises with the crank.

The scene, our reading of D.2: a lift table stands on the workspace table, a steel column with
a gearbox on its front and a wooden top on a telescoping slide. The crank turns on the
gearbox's face about a roughly horizontal axis pointing at the operator, its red handle at its
end: counter-clockwise as the operator and the robot's camera see it raises the top by
`LEAD_M_PER_REV` per revolution (a slide coupled to the crank's hinge, so a turn is visible).
The crank and the top are articulated parts (sim_eval/articulation.py): their joint positions
are in the ground truth, the success check and the MCAP log, never the policy's inputs. The
handle's angle about the axis is jittered by +-10 degrees around horizontal (D.2).

On the robot the handle carries a sleeve that spins freely on it, as a real crank's handle
does, so the gripper holds it at a fixed orientation while the hand's path is the crank's
circle; the human's pinch turns the crank the same way (`JointDrive`: the handle follows the
hand on the circle).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.geometry import make_T
from schemas.task_specs import ADJUST_TABLE
from sim_eval.articulation import ArticulatedJoint, add_joint
from sim_eval.controller import LOOK_AHEAD
from sim_eval.demonstration import (
    Demonstration,
    DemoParams,
    HandScript,
    JointDrive,
    finish_demonstration,
    pinch_rotation,
    turn_between,
    walk_in_and_sweep,
)
from sim_eval.env import RobotEnv
from sim_eval.human import opening_for_tip_distance
from sim_eval.oracle import OracleMotion, ScriptedChunk, StepOracle, chunk_along
from sim_eval.scenes import (
    CONDITIONS,
    TABLE_SIZE_XY,
    ObjectLayout,
    SceneCondition,
    SceneLayout,
    add_box,
    add_texture,
    mottled_texture,
    quat_wxyz,
    uniform,
)
from sim_eval.success import Outcome, gripper_holds
from sim_eval.task import SimTask

HANDLE = "crank_handle"  # the object entity: the crank's arm and handle, one body
CRANK = f"{HANDLE}_crank"  # the crank's hinge: its angle is the handle's about the axis
TOP = "lift_table_top"
LIFT = "lift_table_lift"  # the top's slide, coupled to the crank
FRAME = "lift_table_frame"  # fixed: the column, its foot, the gearbox and the hub
# The crank's axis points out of the gearbox's face towards the operator (-y): a positive angle
# is counter-clockwise as the operator sees it; zero is the handle level, right of the axis.
AXIS_WORLD = (0.0, -1.0, 0.0)
CRANK_RADIUS_M = 0.065  # the axis to the handle's axis
HANDLE_RADIUS_M = 0.012
HANDLE_LENGTH_M = 0.075  # from the crank arm's front face towards the operator
ARM_THICKNESS_M = 0.012  # the crank arm, along the axis
HUB_STANDOFF_M = 0.02  # the crank arm's back face in front of the gearbox's face
LEAD_M_PER_REV = 0.01  # the top rises 1 cm per counter-clockwise revolution
GEARBOX_SIZE_M = (0.09, 0.06, 0.09)  # full extents x, y (depth), z
COLUMN_HALF_M = 0.035
TOP_SIZE_M = (0.36, 0.22, 0.02)
HANDLE_RGB = (0.78, 0.09, 0.07)  # red: OpenCV HSV about (1, 232, 199)
WOOD_RGB = (0.70, 0.56, 0.40)  # saturation about 110: outside the handle's hint
STEEL_RGB = (0.55, 0.56, 0.58)
_Y_AXIS_QUAT = [np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0]  # a cylinder's z along the world y


# --- Layout -----------------------------------------------------------------------------------


class AdjustTableRandomisation(BaseModel):
    """Appendix D.2, Adjust Table: the handle's angle about the crank's axis jitters by
    +-10 degrees around horizontal; the table height and the lift table's place vary."""

    handle_angle_deg: tuple[float, float] = (-10.0, 10.0)
    table_height_m: tuple[float, float] = (0.68, 0.82)
    axis_x_m: tuple[float, float] = (-0.02, 0.06)  # the crank's axis, right of the table centre
    # The gearbox's face from the table's front edge: a nearer crank makes the arm fold its
    # elbow past its limit to hold the fingers level (a reach study, 2-3 cm short at 0.30 m).
    face_depth_m: tuple[float, float] = (0.44, 0.50)
    axis_height_m: tuple[float, float] = (0.15, 0.19)  # the crank's axis above the table top


def sample_layout(
    rng: np.random.Generator,
    condition: SceneCondition | None = None,
    params: AdjustTableRandomisation | None = None,
) -> SceneLayout:
    """The lift table with its crank, the handle at its jittered angle (appendix D.2)."""
    p = params or AdjustTableRandomisation()
    cond = condition or SceneCondition()
    table_h = uniform(rng, p.table_height_m)
    x, face = uniform(rng, p.axis_x_m), uniform(rng, p.face_depth_m)
    arm_y = face - HUB_STANDOFF_M - ARM_THICKNESS_M / 2
    hub = np.array([x, arm_y, table_h + uniform(rng, p.axis_height_m)])
    q0 = float(np.deg2rad(uniform(rng, p.handle_angle_deg)))
    # The handle's frame: its centre, turned by q0 about the axis (its y along the handle).
    centre = handle_point(hub, q0, ARM_THICKNESS_M / 2 + HANDLE_LENGTH_M / 2)
    R = Rotation.from_rotvec(q0 * np.asarray(AXIS_WORLD)).as_matrix()
    d = 2 * HANDLE_RADIUS_M
    handle = ObjectLayout(
        name=HANDLE, T_world_object=make_T(R, centre).tolist(), size_m=(d, HANDLE_LENGTH_M, d)
    )
    crank = ArticulatedJoint(
        name=CRANK, kind="hinge", body=HANDLE, object=HANDLE, axis_world=AXIS_WORLD,
        anchor_world=tuple(hub.tolist()), q0=q0, range=(-8 * np.pi, 12 * np.pi),
        # Dry friction and damping: a crank that turns smoothly but does not run on.
        damping=0.02, frictionloss=0.12, armature=0.002,
    )  # fmt: skip
    lift = ArticulatedJoint(
        name=LIFT, kind="slide", body=TOP, axis_world=(0.0, 0.0, 1.0), range=(-0.05, 0.07),
        damping=1.0, follows=CRANK, ratio=LEAD_M_PER_REV / (2 * np.pi),
    )  # fmt: skip
    distractors = [  # left of the lift table, clear of the crank and the arm
        (float(rng.uniform(-0.6, -0.25)), float(rng.uniform(0.55, 0.8)))
        for _ in range(cond.distractors)
    ]
    return SceneLayout(
        task=ADJUST_TABLE.name,
        table_height_m=table_h,
        table_center_xy=(0.0, TABLE_SIZE_XY[1] / 2),
        objects=[handle],
        distractors_xy=distractors,
        condition=cond,
        texture_seed=int(rng.integers(0, 2**31 - 1)),
        joints=[crank, lift],
    )


def handle_point(hub: np.ndarray, angle: np.ndarray | float, depth_m: float) -> np.ndarray:
    """(..., 3) the point on the handle's axis `depth_m` in front of the crank arm's centre
    plane, the crank at `angle` (radians, counter-clockwise from the axis' right)."""
    a = np.asarray(angle, dtype=np.float64)
    return np.stack(
        [
            hub[0] + CRANK_RADIUS_M * np.cos(a),
            np.full_like(a, hub[1] - depth_m),
            hub[2] + CRANK_RADIUS_M * np.sin(a),
        ],
        axis=-1,
    )


def crank_hub(layout: SceneLayout) -> np.ndarray:
    """(3,) the crank's axis at the crank arm's centre plane."""
    return np.asarray(layout.joint(CRANK).anchor_world)


# --- Scene objects ----------------------------------------------------------------------------


def add_objects(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """The lift table: the fixed frame (foot, column, gearbox, hub), the wooden top on its
    slide, and the crank (arm and handle, one body on the hinge, frame at the handle's centre)."""
    crank, lift = layout.joint(CRANK), layout.joint(LIFT)
    hub, table_h = crank_hub(layout), layout.table_height_m
    face_y = hub[1] + ARM_THICKNESS_M / 2 + HUB_STANDOFF_M
    gx, gy, gz = GEARBOX_SIZE_M
    col_x, col_y = hub[0], face_y + gy + COLUMN_HALF_M
    col_top = hub[2] + gz / 2 + 0.03
    steel = {"rgba": [*STEEL_RGB, 1.0]}
    frame = spec.worldbody.add_body(name=FRAME)
    half_h = (col_top - table_h) / 2
    add_box(
        frame, f"{FRAME}_foot", (0.12, 0.09, 0.008), (col_x, col_y, table_h + 0.008), 2.0, **steel
    )
    column = (COLUMN_HALF_M, COLUMN_HALF_M, half_h)
    add_box(frame, f"{FRAME}_column", column, (col_x, col_y, table_h + half_h), 2.0, **steel)
    add_box(frame, f"{FRAME}_gearbox", (gx / 2, gy / 2, gz / 2), (hub[0], face_y + gy / 2, hub[2]),
         0.5, **steel)  # fmt: skip
    frame.add_geom(
        name=f"{FRAME}_hub", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.014, HUB_STANDOFF_M / 2, 0], pos=[hub[0], face_y - HUB_STANDOFF_M / 2, hub[2]],
        quat=_Y_AXIS_QUAT, mass=0.05, **steel,
    )  # fmt: skip
    # The top, flush with the gearbox's face: an arm that starts in front of the handle
    # (`TASK.start_offset_m`) is clear of it.
    T_top = make_T(np.eye(3), np.array([col_x, face_y + TOP_SIZE_M[1] / 2, col_top + 0.03]))
    top = spec.worldbody.add_body(name=TOP, pos=T_top[:3, 3], gravcomp=1.0)
    add_joint(top, lift, T_top)
    wood = add_texture(spec, TOP, mottled_texture(WOOD_RGB, layout.texture_seed), 64, 3.0)
    tx, ty, tz = TOP_SIZE_M
    add_box(top, f"{TOP}_board", (tx / 2, ty / 2, tz / 2), (0.0, 0.0, 0.0), 1.0, material=wood)
    inner = (COLUMN_HALF_M - 0.006, COLUMN_HALF_M - 0.006, 0.05)
    add_box(top, f"{TOP}_inner", inner, (0.0, col_y - T_top[1, 3], -0.05), 0.2, **steel)
    # The telescoping column slides, and the crank turns, through the fixed frame.
    for moving in (TOP, HANDLE):
        spec.add_exclude(bodyname1=FRAME, bodyname2=moving)
    obj = layout.object(HANDLE)
    # Counterweighted (gravity compensated), as a crank that stays where it is let go is.
    body = spec.worldbody.add_body(
        name=HANDLE, pos=obj.T[:3, 3], quat=quat_wxyz(obj.T), gravcomp=1.0
    )
    add_joint(body, crank, obj.T)
    red = add_texture(spec, HANDLE, mottled_texture(HANDLE_RGB, layout.texture_seed + 1), 64, 2.0)
    arm_y = HANDLE_LENGTH_M / 2 + ARM_THICKNESS_M / 2  # the arm behind the handle (+y)
    add_box(body, f"{HANDLE}_arm", (CRANK_RADIUS_M / 2 + 0.012, ARM_THICKNESS_M / 2, 0.012),
         (-CRANK_RADIUS_M / 2, arm_y, 0.0), 0.05, material=red)  # fmt: skip
    body.add_geom(
        name=f"{HANDLE}_grip", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[HANDLE_RADIUS_M, HANDLE_LENGTH_M / 2, 0], quat=_Y_AXIS_QUAT, material=red,
        mass=0.03,
    )  # fmt: skip


def add_grasp_proxies(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """A sleeve around the handle on a free hinge (robot only: the human hand is kinematic):
    the gripper holds the sleeve at a fixed orientation while the crank carries it round."""
    body = spec.body(HANDLE)
    grip = next(g for g in body.geoms if g.name == f"{HANDLE}_grip")
    grip.contype, grip.conaffinity = 0, 0
    sleeve = body.add_body(name=f"{HANDLE}_sleeve", gravcomp=1.0)
    sleeve.add_joint(
        name=f"{HANDLE}_spin", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0], damping=0.0005
    )
    sleeve.add_geom(
        name=f"{HANDLE}_sleeve", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[HANDLE_RADIUS_M, HANDLE_LENGTH_M / 2 - 0.002, 0], quat=_Y_AXIS_QUAT, group=3,
        mass=0.02, friction=[1.0, 0.01, 0.001], condim=4, rgba=[0, 0, 0, 0],
    )  # fmt: skip


# --- The synthetic human ----------------------------------------------------------------------


class CrankHandParams(BaseModel):
    """The grasp and the turn (the rest of the hand's variability is `HandParams`')."""

    grasp_depth_m: tuple[float, float] = (0.02, 0.035)  # pinch point in front of the crank arm
    approach_back_m: tuple[float, float] = (0.06, 0.10)  # the pre-grasp in front of the handle
    approach_up_m: tuple[float, float] = (0.03, 0.08)  # ... first above it
    grasp_tilt_deg: float = 10.0  # the jaw's roll and the fingers' yaw and pitch off level
    revolutions: tuple[float, float] = (3.02, 3.08)  # turned before letting go
    # Mean crank speed; within a turn it swings by `speed_swing` (a fraction) twice per
    # revolution at a random phase. The fastest hand (0.28 rev/s x 1.3 x 6.5 cm) stays
    # under E.2's 0.15 m/s hand speed.
    speed_revps: tuple[float, float] = (0.20, 0.28)
    speed_swing: tuple[float, float] = (0.1, 0.3)
    ease_rad: float = 0.8  # the speed ramps up after the grasp and down before the release
    wrist_wobble_deg: tuple[float, float] = (2.0, 6.0)  # slow regrasp-free wrist adjustments
    key_step_deg: float = 6.0  # keys along the circle (chords sag under 0.1 mm)


def _turn_times(angles: np.ndarray, speed_radps: np.ndarray) -> np.ndarray:
    """(M,) seconds between consecutive angles (M + 1,) at the speeds (M + 1,) at each."""
    return np.abs(np.diff(angles)) / (0.5 * (speed_radps[1:] + speed_radps[:-1]))


def script(
    layout: SceneLayout, rng: np.random.Generator, params: DemoParams | None = None
) -> Demonstration:
    """One Adjust Table demonstration: reach in front of the handle, grasp it, turn the crank
    counter-clockwise three full revolutions on its circle holding the grasp (the speed
    changing within each turn, the wrist adjusting a little), release and withdraw."""
    p, cp = params or DemoParams(), CrankHandParams()
    tl, hp = p.timeline, p.hand
    hub, q0 = crank_hub(layout), layout.joint(CRANK).q0
    table_h = layout.table_height_m
    head = walk_in_and_sweep(handle_point(hub, q0, 0.03), table_h, rng, tl)
    speed = uniform(rng, hp.speed_scale)
    hand = HandScript(head, table_h, rng, hp, speed)

    # Fingers along the handle towards the crank, jaws across it, tilted a little.
    tilt = np.deg2rad(rng.uniform(-cp.grasp_tilt_deg, cp.grasp_tilt_deg, 3))
    R_level = pinch_rotation(np.array([-1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    R_grasp = Rotation.from_rotvec(tilt).as_matrix() @ R_level
    depth = ARM_THICKNESS_M / 2 + uniform(rng, cp.grasp_depth_m)
    grasp = handle_point(hub, q0, depth)
    back = uniform(rng, cp.approach_back_m)
    pre = grasp + np.array([0.0, -back, 0.0])
    opening = opening_for_tip_distance(2 * HANDLE_RADIUS_M * uniform(rng, hp.squeeze))

    hand.rest(head.t_manip_s)
    hand.pause(rng.uniform(0.0, 0.3))
    via = hand.via_in_front_of_table(pre, 0.12)
    hand.move(via, turn_between(hand.R_rest, R_grasp, 0.6), 0.9, 0.35, 0.7)
    hand.move(pre + np.array([0.0, 0.0, uniform(rng, cp.approach_up_m)]), R_grasp, 1.0, 0.3, 0.5)
    hand.move(pre, R_grasp, 1.0, 0.15, 0.4)
    hand.move(grasp, R_grasp, opening + 0.3, 0.08, 0.6)
    t_attach = hand.pause(rng.uniform(0.35, 0.6) / speed, opening)

    # The turn: keys along the circle at a speed that swings within each revolution and
    # ramps at both ends; the wrist wanders slowly about its grasp orientation.
    total = 2 * np.pi * uniform(rng, cp.revolutions)
    step = np.deg2rad(cp.key_step_deg)
    turned = np.linspace(0.0, total, int(np.ceil(total / step)) + 1)
    mean = 2 * np.pi * uniform(rng, cp.speed_revps)
    swing, phase = uniform(rng, cp.speed_swing), rng.uniform(0, 2 * np.pi)
    ramp = np.clip(np.minimum(turned, total - turned) / cp.ease_rad, 0.15, 1.0)
    omega = mean * (1 + swing * np.sin(2 * turned + phase)) * np.sin(0.5 * np.pi * ramp)
    dts = _turn_times(turned, omega)
    wobble = np.deg2rad(uniform(rng, cp.wrist_wobble_deg))
    freqs, phases = rng.uniform(0.3, 0.8, 3), rng.uniform(0, 2 * np.pi, 3)
    rise = np.clip(turned / cp.ease_rad, 0.0, 1.0)  # no wobble at the grasp
    for k in range(1, len(turned)):
        rotvec = wobble * rise[k] * np.sin(freqs * turned[k] + phases)
        R = Rotation.from_rotvec(rotvec).as_matrix() @ R_grasp
        hand.key(dts[k - 1], handle_point(hub, q0 + turned[k], depth), R, opening, linear=True)
    t_detach = hand.pause(rng.uniform(0.15, 0.3))

    # Release, withdraw along the handle, and rest.
    hand.pause(rng.uniform(0.35, 0.55) / speed, 1.0)
    end = hand.keys[-1].T_world_pinch
    out = end[:3, 3] + np.array([0.0, -back, 0.02])
    hand.move(out, end[:3, :3], 1.0, 0.15, 0.5)
    withdraw = hand.via_in_front_of_table(out, 0.1)
    hand.move(withdraw, turn_between(end[:3, :3], hand.R_rest, 0.5), 0.85, 0.3, 0.6)
    hand.move(hand.rest_pos, hand.R_rest, hp.rest_opening, 0.35, 0.7)
    drives = (JointDrive(CRANK, t_attach, t_detach),)
    return finish_demonstration(layout, head, hand, HANDLE, t_attach, t_detach, tl, drives=drives)


# --- The scripted oracle ----------------------------------------------------------------------


class OracleParams(BaseModel):
    # The turn to the grasp orientation (fingers level) is 90 degrees from the start's
    # fingers-down: at 0.6 rad/s it takes 2.6 s, well inside the controller's cage.
    motion: OracleMotion = Field(default_factory=lambda: OracleMotion(turn_radps=0.6))
    grasp_depth_m: float = 0.025  # the fingertips in front of the crank arm, along the handle
    approach_back_m: float = 0.07  # the pre-grasp in front of the grasp point
    approach_up_m: float = 0.05  # ... first above it
    turn_radps: float = Field(1.2, gt=0)  # the plan's crank speed (the crank lags it)
    # The executed waypoint (chunk step LOOK_AHEAD) leads the handle by this much on its circle.
    turn_lead_rad: float = 0.25
    direction: float = 1.0  # +1 counter-clockwise (the task); -1 a test's wrong way
    revolutions: float = Field(3.1, gt=0)  # turned before letting go: a margin over three
    dwell_s: float = 0.8
    phase_timeout_s: float = 6.0
    turn_timeout_s: float = 35.0


PHASES = ("front", "approach", "insert", "close", "turn", "open", "retreat", "done")


def grasp_R() -> np.ndarray:
    """R_world_ee of the grasp: fingers along the handle towards the crank (+y), jaws across it
    (along -x: the wrist's last joint then sits mid-range, at 0 rather than its pi limit)."""
    return np.diag([-1.0, 1.0, -1.0])


class AdjustTableOracle(StepOracle):
    """Above and in front of the handle -> in front of it -> fingers around it -> close ->
    turn the crank on its circle (true crank angle every plan) for three revolutions and a
    margin -> open -> back off. The turn's chunks follow the circle, laid out so that the
    step the controller executes (LOOK_AHEAD) leads the handle by `turn_lead_rad`."""

    steps = PHASES
    closed_steps = frozenset({"close", "turn"})
    hold_after = frozenset({"insert", "turn"})

    def __init__(self, params: OracleParams | None = None) -> None:
        super().__init__(params or OracleParams())

    def reset(self, env: RobotEnv) -> None:
        super().reset(env)
        self._turn_start: float | None = None

    def _angle(self) -> float:
        return self.env.joint_positions()[CRANK]

    def _point(self, angle: np.ndarray | float) -> np.ndarray:
        depth = ARM_THICKNESS_M / 2 + self.params.grasp_depth_m
        return handle_point(crank_hub(self.env.robot.layout), angle, depth)

    def _goal(self, name: str, T_world_ee: np.ndarray) -> np.ndarray:
        p = self.params
        grasp = self._point(self._angle())
        if name == "front":
            return make_T(grasp_R(), grasp + np.array([0.0, -p.approach_back_m, p.approach_up_m]))
        if name == "approach":
            return make_T(grasp_R(), grasp + np.array([0.0, -p.approach_back_m, 0.0]))
        if name == "insert":
            return make_T(grasp_R(), grasp)
        if name in ("close", "open"):
            return self._hold
        if name == "turn":
            return make_T(grasp_R(), self._point(self._angle() + p.direction * p.turn_lead_rad))
        return make_T(self._hold[:3, :3], self._hold[:3, 3] + [0.0, -p.approach_back_m, 0.0])

    def _finished(
        self, name: str, T_world_ee: np.ndarray, goal: np.ndarray, elapsed: float
    ) -> bool:
        if name != "turn":
            return super()._finished(name, T_world_ee, goal, elapsed)
        if self._turn_start is None:
            self._turn_start = self._angle()
        turned = self.params.direction * (self._angle() - self._turn_start)
        return turned >= 2 * np.pi * self.params.revolutions or elapsed > self.params.turn_timeout_s

    def _chunk(self, obs, T_world_ee: np.ndarray, goal: np.ndarray) -> ScriptedChunk:
        if self.phase != "turn":
            return super()._chunk(obs, T_world_ee, goal)
        p = self.params
        k = np.arange(p.motion.chunk_size) - LOOK_AHEAD
        ahead = p.turn_lead_rad + p.turn_radps * k / p.motion.fps
        positions = self._point(self._angle() + p.direction * ahead)
        R = np.broadcast_to(grasp_R(), (len(k), 3, 3))
        return chunk_along(obs, self.env.robot.T_world_cam, self.side, positions, R, True)


# --- Success ----------------------------------------------------------------------------------

FAILURE_MODES = ("handle_never_grasped", "slipped", "wrong_direction", "timeout")


@dataclass(frozen=True)
class CrankSnapshot:
    """The crank and the grasp at one control cycle."""

    time_s: float
    angle_rad: float  # the crank's hinge (counter-clockwise positive)
    holding: bool  # the gripper is commanded closed and both fingers touch the handle


def crank_snapshot(env: RobotEnv) -> CrankSnapshot:
    """The crank's angle and whether the task arm holds the handle, in the current state."""
    side = env.task_spec.arms[0]
    holds = gripper_holds(env, side, HANDLE)
    return CrankSnapshot(float(env.data.time), env.joint_positions()[CRANK], holds)


class AdjustTableParams(BaseModel):
    revolutions: float = Field(3.0, gt=0)  # D.2: three full revolutions
    wrong_way_rev: float = Field(0.25, gt=0)  # turned this far clockwise while held
    slip_cycles: int = Field(3, ge=1)  # cycles without the handle before a slip counts


class AdjustTableCheck:
    """Succeeds when the crank has turned three full revolutions counter-clockwise since the
    gripper took hold of the handle, holding it throughout (D.2).

    Failures: `handle_never_grasped`; `slipped` (the hold was lost, by a slip or a release,
    before three revolutions: `details["revolutions"]` is the count at the slip);
    `wrong_direction` (turned a quarter revolution clockwise while held); `timeout` (still
    held at the time limit, under three revolutions). Every verdict records the revolutions
    counted from the grasp."""

    def __init__(self, params: AdjustTableParams | None = None) -> None:
        self.params = params or AdjustTableParams()
        self.grasp_angle: float | None = None  # the crank's angle when the hold began
        self.held_angle = 0.0  # its angle at the last cycle held
        self._lost_cycles = 0
        self.last_time_s = 0.0

    def step(self, env: RobotEnv) -> Outcome | None:
        return self.update(crank_snapshot(env))

    def revolutions(self, angle_rad: float) -> float:
        return (angle_rad - self.grasp_angle) / (2 * np.pi)

    def update(self, s: CrankSnapshot) -> Outcome | None:
        """An outcome once the episode is decided, else None (tests call it with snapshots)."""
        p = self.params
        self.last_time_s = s.time_s
        if not s.holding:
            if self.grasp_angle is None:
                return None
            self._lost_cycles += 1
            if self._lost_cycles < p.slip_cycles:
                return None
            return self._verdict("slipped", s.time_s, self.held_angle)
        if self.grasp_angle is None:
            self.grasp_angle = s.angle_rad
        self.held_angle, self._lost_cycles = s.angle_rad, 0
        turned = self.revolutions(s.angle_rad)
        if turned >= p.revolutions:
            return self._verdict(None, s.time_s, s.angle_rad)
        if turned <= -p.wrong_way_rev:
            return self._verdict("wrong_direction", s.time_s, s.angle_rad)
        return None

    def _verdict(self, mode: str | None, time_s: float, angle_rad: float) -> Outcome:
        return Outcome(mode is None, mode, time_s, {"revolutions": self.revolutions(angle_rad)})

    def finish(self) -> Outcome:
        if self.grasp_angle is None:
            return Outcome(False, "handle_never_grasped", self.last_time_s, {"revolutions": 0.0})
        return self._verdict("timeout", self.last_time_s, self.held_angle)


TASK = SimTask(
    spec=ADJUST_TABLE,
    sample_layout=sample_layout,
    add_objects=add_objects,
    add_grasp_proxies=add_grasp_proxies,
    script=script,
    make_oracle=AdjustTableOracle,
    make_check=AdjustTableCheck,
    failure_modes=FAILURE_MODES,
    # One handle on a fixed crank: section 4.3's novel instance (a rescaled anchor) would
    # change the crank's circle, which the scene does not model.
    conditions=tuple(c for c in CONDITIONS if c != "novel_object"),
    # The arm's start region in front of the handle: above it, the table top is in the way.
    start_offset_m=(0.0, -0.10, 0.0),
)
