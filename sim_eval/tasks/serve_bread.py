"""Serve Bread (paper appendix D.2, pick-and-place): grasp the croissant from above, carry it over
the plate and release it there.

Everything the simulator needs of the task, in one `SimTask` (`TASK`): the spec (objects,
prompts, hints, arms, time limit: `schemas.task_specs.SERVE_BREAD`, which preprocessing reads
without the simulator), the layout randomisation, the croissant and plate bodies, the human
script, the scripted oracle and the success check with its named failure modes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import HANDS
from schemas.geometry import invert_T, make_T, rotation_angle
from schemas.task_specs import SERVE_BREAD
from sim_eval.demonstration import (
    Demonstration,
    DemoParams,
    HandScript,
    finish_demonstration,
    plan_top_grasp,
    rotz,
    turn_between,
    walk_in_and_sweep,
)
from sim_eval.env import RobotEnv, grasp_rotation
from sim_eval.oracle import OracleMotion, StepOracle
from sim_eval.scenes import (
    TABLE_SIZE_XY,
    ObjectLayout,
    SceneCondition,
    SceneLayout,
    add_texture,
    pose_on_table,
    quat_wxyz,
    uniform,
    value_noise,
)
from sim_eval.success import Outcome
from sim_eval.task import SimTask

PLATE_THICKNESS = 0.018
RIM_SEGMENTS = 10
CROISSANT_RGB = (0.80, 0.52, 0.20)  # golden brown: OpenCV HSV about (16, 191, 204)
CROISSANT_DARK_RGB = (0.58, 0.33, 0.11)
PLATE_RGB = (0.95, 0.95, 0.93)


# --- Layout -----------------------------------------------------------------------------------


class ServeBreadRandomisation(BaseModel):
    """Appendix D.2, Serve Bread: gap and depths independent, so the pair is rarely colinear."""

    # The lateral gap between the plate's rim and the croissant's nearest point (D.2: 0-50 cm).
    lateral_gap_m: tuple[float, float] = (0.0, 0.5)
    depth_m: tuple[float, float] = (0.18, 0.40)  # object centre distance from the front edge
    min_depth_difference_m: float = 0.03
    table_height_m: tuple[float, float] = (0.68, 0.82)
    pair_center_x_m: tuple[float, float] = (-0.05, 0.05)
    croissant_yaw_deg: tuple[float, float] = (-40.0, 40.0)  # long axis about the table's x
    croissant_size_m: tuple[tuple[float, float], ...] = (
        (0.11, 0.13),
        (0.055, 0.065),
        (0.035, 0.045),
    )
    plate_diameter_m: tuple[float, float] = (0.25, 0.27)


def sample_layout(
    rng: np.random.Generator,
    condition: SceneCondition | None = None,
    params: ServeBreadRandomisation | None = None,
) -> SceneLayout:
    """A croissant right of a dinner plate at independent depths (appendix D.2)."""
    p = params or ServeBreadRandomisation()
    cond = condition or SceneCondition()
    table_h = uniform(rng, p.table_height_m)
    size = tuple(
        uniform(rng, b) * k for b, k in zip(p.croissant_size_m, cond.anchor_scale, strict=True)
    )
    plate_d = uniform(rng, p.plate_diameter_m)
    gap = uniform(rng, p.lateral_gap_m)
    yaw = np.deg2rad(uniform(rng, p.croissant_yaw_deg))
    # Lateral half-extent of the yawed croissant's footprint.
    half_x = 0.5 * (abs(np.cos(yaw)) * size[0] + abs(np.sin(yaw)) * size[1])
    centre_dx = plate_d / 2 + gap + half_x
    cx = uniform(rng, p.pair_center_x_m)
    depth_plate = uniform(rng, p.depth_m)
    while True:
        depth_bread = uniform(rng, p.depth_m)
        if abs(depth_bread - depth_plate) >= p.min_depth_difference_m:
            break
    plate = ObjectLayout(
        name="plate",
        T_world_object=pose_on_table(
            cx - centre_dx / 2, depth_plate, table_h + PLATE_THICKNESS / 2, 0.0
        ),
        size_m=(plate_d, plate_d, PLATE_THICKNESS),
    )
    croissant = ObjectLayout(
        name="croissant",
        T_world_object=pose_on_table(cx + centre_dx / 2, depth_bread, table_h + size[2] / 2, yaw),
        size_m=size,
    )
    distractors = [
        (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(0.55, 0.8)))
        for _ in range(cond.distractors)
    ]
    return SceneLayout(
        task=SERVE_BREAD.name,
        table_height_m=table_h,
        table_center_xy=(0.0, TABLE_SIZE_XY[1] / 2),
        objects=[croissant, plate],
        distractors_xy=distractors,
        condition=cond,
        texture_seed=int(rng.integers(0, 2**31 - 1)),
    )


# --- Scene objects ----------------------------------------------------------------------------


@cache
def _croissant_texture(seed: int, size: int = 256) -> bytes:
    """Golden crust with darker flaky streaks, all inside the croissant's HSV hint."""
    rng = np.random.default_rng(seed)
    streaks = 0.5 + 0.5 * np.sin(np.linspace(0, 18 * np.pi, size))[None, :]
    mix = np.clip(0.55 * streaks + 0.45 * value_noise(rng, size, (16, 64)), 0, 1)
    dark, light = np.array(CROISSANT_DARK_RGB, np.float32), np.array(CROISSANT_RGB, np.float32)
    img = dark + (light - dark) * mix[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).tobytes()


@cache
def _plate_texture(seed: int, size: int = 256) -> bytes:
    """Near-white glaze with faint grey speckle (stays within the plate's low-saturation hint)."""
    rng = np.random.default_rng(seed)
    shade = (
        0.93 + 0.05 * value_noise(rng, size, (8, 48)) - 0.12 * (rng.random((size, size)) > 0.985)
    )
    img = np.repeat(shade[..., None], 3, axis=-1) * np.array(PLATE_RGB, np.float32) / 0.95
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).tobytes()


def _add_croissant(spec: mujoco.MjSpec, obj: ObjectLayout, material: str) -> None:
    """A crescent of five ellipsoids: a fat middle and two tapering, bent horns."""
    length, width, height = obj.size_m
    body = spec.worldbody.add_body(name=obj.name, pos=obj.T[:3, 3], quat=quat_wxyz(obj.T))
    body.add_freejoint(name=f"{obj.name}_joint")
    pieces = (  # (x, y offset as fractions of length/width, half-sizes as fractions, yaw)
        (0.0, 0.0, (0.22, 0.5, 0.5), 0.0),
        (0.2, -0.08, (0.16, 0.4, 0.4), 0.35),
        (-0.2, -0.08, (0.16, 0.4, 0.4), -0.35),
        (0.36, -0.22, (0.12, 0.26, 0.27), 0.7),
        (-0.36, -0.22, (0.12, 0.26, 0.27), -0.7),
    )
    for i, (fx, fy, (sx, sy, sz), yaw) in enumerate(pieces):
        body.add_geom(
            name=f"{obj.name}_{i}",
            type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            size=[sx * length, sy * width, sz * height],
            pos=[fx * length, fy * width, (sz - 0.5) * height],
            quat=[np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)],
            material=material,
            mass=0.04,
            friction=[1.0, 0.01, 0.001],
        )


def _add_plate(spec: mujoco.MjSpec, obj: ObjectLayout, material: str) -> None:
    """A flat disc with a raised rim ring."""
    diameter, _, thickness = obj.size_m
    body = spec.worldbody.add_body(name=obj.name, pos=obj.T[:3, 3], quat=quat_wxyz(obj.T))
    body.add_freejoint(name=f"{obj.name}_joint")
    body.add_geom(
        name=f"{obj.name}_base",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[diameter / 2 * 0.97, thickness / 2 * 0.6, 0],
        pos=[0, 0, -thickness * 0.2],
        material=material,
        mass=0.4,
    )
    for k in range(RIM_SEGMENTS):  # the rim as a ring of short capsules
        a0, a1 = 2 * np.pi * k / RIM_SEGMENTS, 2 * np.pi * (k + 1) / RIM_SEGMENTS
        r = diameter / 2 * 0.95
        body.add_geom(
            name=f"{obj.name}_rim_{k}",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[r * np.cos(a0), r * np.sin(a0), 0.0, r * np.cos(a1), r * np.sin(a1), 0.0],
            size=[thickness / 2, 0, 0],
            material=material,
            mass=0.01,
        )


def add_objects(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """The textured croissant and plate, in layout order."""
    seed = layout.texture_seed
    croissant_mat = add_texture(spec, "croissant", _croissant_texture(seed + 2), 256, 12.0)
    plate_mat = add_texture(spec, "plate", _plate_texture(seed + 3), 256, 6.0)
    for obj in layout.objects:
        if obj.name == "croissant":
            _add_croissant(spec, obj, croissant_mat)
        elif obj.name == "plate":
            _add_plate(spec, obj, plate_mat)


def add_grasp_proxies(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """Box proxy for the croissant's ellipsoids (they roll out of a parallel grasp)."""
    obj = layout.object("croissant")
    body = spec.body("croissant")
    for geom in body.geoms:
        geom.contype, geom.conaffinity = 0, 0
    length, width, height = obj.size_m
    body.add_geom(
        name="croissant_proxy",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.34 * length, 0.42 * width, 0.5 * height],
        group=3,
        mass=0.0,
        friction=[1.0, 0.01, 0.001],
        condim=4,
        rgba=[0, 0, 0, 0],
    )


# --- The synthetic human ----------------------------------------------------------------------


def script(
    layout: SceneLayout, rng: np.random.Generator, params: DemoParams | None = None
) -> Demonstration:
    """One Serve Bread demonstration (D.2): reach over the croissant, grasp it from above, lift,
    carry it over the plate, lower, release, and retreat to rest. Draws in a fixed order: the
    same rng gives the same demonstration."""
    p = params or DemoParams()
    tl, hp = p.timeline, p.hand
    croissant, plate = layout.object("croissant"), layout.object("plate")
    table_h = layout.table_height_m
    head = walk_in_and_sweep(0.5 * (croissant.T[:3, 3] + plate.T[:3, 3]), table_h, rng, tl)
    speed = uniform(rng, hp.speed_scale)
    grasp = plan_top_grasp(croissant, rng, hp)
    hand = HandScript(head, table_h, rng, hp, speed)
    via = hand.via_in_front_of_table(grasp.pre, 0.16)
    lift = grasp.point + np.array([0.0, 0.0, uniform(rng, hp.lift_height_m)])
    place_xy = plate.T[:2, 3] + rng.uniform(-hp.place_offset_m, hp.place_offset_m, 2)
    place_z = table_h + 0.6 * PLATE_THICKNESS + croissant.size_m[2] / 2 + 0.002
    place = np.array([*place_xy, place_z])
    above_place = place + np.array([0.0, 0.0, lift[2] - grasp.point[2]])
    R_place = rotz(np.deg2rad(uniform(rng, hp.place_yaw_deg))) @ grasp.R
    v_transport = uniform(rng, hp.transport_speed_mps)

    # Reach: from rest, up past the table's edge, to the hover above the croissant.
    hand.rest(head.t_manip_s)
    hand.pause(rng.uniform(0.0, 0.3))
    hand.move(via, turn_between(hand.R_rest, grasp.R_pre, 0.6), 0.9, 0.35, 0.7)
    hand.move(grasp.pre, grasp.R_pre, 1.0, 0.3, 0.6)
    # Grasp: descend around it, then close the fingers.
    hand.move(grasp.point, grasp.R, grasp.opening + 0.25, 0.08, 0.8)
    t_attach = hand.pause(rng.uniform(0.35, 0.6) / speed, grasp.opening)
    # Lift, carry over the plate, lower onto it and settle.
    hand.move(lift, grasp.R, grasp.opening, 0.08, 0.7)
    hand.move(above_place, R_place, grasp.opening, v_transport, 1.0)
    hand.move(place, R_place, grasp.opening, 0.06, 0.8)
    t_detach = hand.pause(rng.uniform(0.15, 0.35))
    # Release, retreat up and back past the table's edge, and rest.
    hand.pause(rng.uniform(0.35, 0.55) / speed, 1.0)
    up = place + np.array([0.0, -0.03, 0.08])
    hand.move(up, R_place, 1.0, 0.1, 0.6)
    back = hand.via_in_front_of_table(up, 0.12)
    hand.move(back, turn_between(R_place, hand.R_rest, 0.5), 0.85, 0.3, 0.6)
    hand.move(hand.rest_pos, hand.R_rest, hp.rest_opening, 0.35, 0.7)
    return finish_demonstration(layout, head, hand, "croissant", t_attach, t_detach, tl)


# --- The scripted oracle ----------------------------------------------------------------------


class OracleParams(BaseModel):
    motion: OracleMotion = Field(default_factory=OracleMotion)
    grasp_height_m: float = 0.0205  # EE point above the table: fingertips 7 mm clear of it
    approach_height_m: float = 0.10
    lift_height_m: float = 0.12
    place_clearance_m: float = 0.015  # bread bottom above the plate at release
    dwell_s: float = 0.8  # gripper closing / opening time
    phase_timeout_s: float = 6.0
    # Fingers pitched away from the base (far objects) or towards it (near ones: the elbow
    # cannot fold far enough to hold the gripper vertical right in front of the base).
    grasp_tilts_deg: tuple[float, ...] = (0.0, 20.0, -20.0, 40.0, -40.0, 60.0)
    place_tilts_deg: tuple[float, ...] = (0.0, 20.0, 40.0, 60.0, 75.0)
    place_shifts_m: tuple[float, ...] = (0.0, 0.03)  # release point towards the arm, on the plate


PHASES = ("above", "down", "close", "lift", "carry", "lower", "open", "retreat", "done")
GRASP_CLOSED = {"close", "lift", "carry", "lower"}


class ServeBreadOracle(StepOracle):
    """Above the bread -> down around it -> close -> lift -> above the plate -> lower -> open
    -> retreat, reading the true croissant and plate poses every plan. A step ends when the arm
    is there (or after its time limit); grasp and placement pitch the fingers (and move the
    release point towards the arm, within the plate) only when a vertical gripper cannot
    reach."""

    steps = PHASES
    closed_steps = frozenset(GRASP_CLOSED)
    hold_after = frozenset({"down", "lift", "carry", "lower"})

    def __init__(self, params: OracleParams | None = None) -> None:
        super().__init__(params or OracleParams())

    def reset(self, env: RobotEnv) -> None:
        super().reset(env)
        self._R_grasp: np.ndarray | None = None
        self._T_ee_bread: np.ndarray | None = None
        self._place: tuple[np.ndarray, np.ndarray] | None = None  # R_ee, bread xy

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

    def _on_done(self, name: str, T_world_ee: np.ndarray) -> None:
        if name == "close":  # the bread's pose in the gripper, for the placement
            anchor = self.env.object_poses_world()[self.env.task_spec.anchor]
            self._T_ee_bread = invert_T(T_world_ee) @ anchor


# --- Success ----------------------------------------------------------------------------------

FAILURE_MODES = ("never_grasped", "dropped_in_transport", "off_plate", "timeout")


@dataclass(frozen=True)
class ContactSnapshot:
    """The bread's state at one control cycle."""

    time_s: float
    bread_on_plate: bool  # a bread geom touches a plate geom
    bread_on_table: bool  # a bread geom touches the table (or the floor)
    bread_in_gripper: bool  # a bread geom touches a gripper or arm geom
    bread_lift_m: float  # height of the bread's lowest point above the table top
    bread_speed_mps: float
    gripper_closed: bool  # the command to the arm carrying out the task


def bread_snapshot(env: RobotEnv) -> ContactSnapshot:
    """The croissant's contacts and motion in the environment's current state."""
    robot, d, spec = env.robot, env.data, env.task_spec
    bread = set(robot.object_geoms[spec.anchor].tolist())
    plate = {
        int(g) for o in spec.objects if o.name != spec.anchor for g in robot.object_geoms[o.name]
    }
    on_plate = on_table = in_gripper = False
    for c in d.contact[: d.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        other = g2 if g1 in bread else g1 if g2 in bread else None
        if other is None:
            continue
        on_plate |= other in plate
        on_table |= other in env.table_geoms
        in_gripper |= other in env.arm_geoms
    b = env.object_bodies[spec.anchor]
    size = robot.layout.object(spec.anchor).size_m
    adr = env.model.body_dofadr[b]
    side = HANDS.index(spec.arms[0])
    return ContactSnapshot(
        time_s=float(d.time),
        bread_on_plate=on_plate,
        bread_on_table=on_table,
        bread_in_gripper=in_gripper,
        bread_lift_m=float(d.xpos[b, 2] - size[2] / 2 - robot.layout.table_height_m),
        bread_speed_mps=float(np.linalg.norm(d.qvel[adr : adr + 3])),
        gripper_closed=bool(env.gripper_closed[side]),
    )


class ServeBreadParams(BaseModel):
    hold_s: float = Field(0.5, gt=0)  # "for a short hold"
    lift_m: float = Field(0.015, gt=0)  # bread this far above the table in the gripper = grasped
    rest_speed_mps: float = Field(0.03, gt=0)
    slip_cycles: int = Field(2, ge=1)  # cycles without contact while closed before a drop counts


class ServeBreadCheck:
    """Succeeds when the bread rests on the plate, touching it, with no gripper contact and no
    table contact (draped over the rim is a failure), for a short hold (DESIGN.md 10).
    Failures: `never_grasped` (never lifted in the gripper), `dropped_in_transport` (it left
    the gripper while the gripper was still closed: a slip), `off_plate` (released and at rest
    elsewhere), `timeout` (none of these by the time limit, e.g. still carried)."""

    def __init__(self, params: ServeBreadParams | None = None) -> None:
        self.params = params or ServeBreadParams()
        self.ever_grasped = False
        self.carrying = False
        self.dropped = False
        self._lost_cycles = 0
        self._rest_since: float | None = None
        self._rest_kind: str | None = None
        self.last_time_s = 0.0

    def step(self, env: RobotEnv) -> Outcome | None:
        return self.update(bread_snapshot(env))

    def update(self, s: ContactSnapshot) -> Outcome | None:
        """An outcome once the episode is decided, else None (tests call it with snapshots)."""
        p = self.params
        self.last_time_s = s.time_s
        # Lifted in a closed gripper and clear of the table: fingers that tip the bread up on
        # one end while reaching for it (or close on it tipped) have not grasped it, and the
        # trial goes on.
        lifted = s.bread_lift_m > p.lift_m and not s.bread_on_table
        if s.bread_in_gripper and s.gripper_closed and lifted:
            self.ever_grasped = self.carrying = True
            self._lost_cycles = 0
        elif self.carrying and not s.bread_in_gripper:
            if s.gripper_closed:
                self._lost_cycles += 1
                if self._lost_cycles >= p.slip_cycles:
                    self.dropped, self.carrying = True, False
            else:
                self.carrying = False  # released on purpose
        at_rest = s.bread_speed_mps < p.rest_speed_mps and not s.bread_in_gripper
        kind = None
        if at_rest and s.bread_on_plate and not s.bread_on_table:
            kind = "plate"
        elif at_rest and self.ever_grasped and not self.carrying and s.bread_on_table:
            kind = "off"
        if kind != self._rest_kind:
            self._rest_kind, self._rest_since = kind, s.time_s
        if kind is None or s.time_s - self._rest_since < p.hold_s:
            return None
        if kind == "plate":
            return Outcome(True, None, s.time_s)
        mode = "dropped_in_transport" if self.dropped else "off_plate"
        return Outcome(False, mode, s.time_s)

    def finish(self) -> Outcome:
        if not self.ever_grasped:
            mode = "never_grasped"
        elif self.dropped:
            mode = "dropped_in_transport"
        elif not self.carrying and self._rest_kind == "off":
            mode = "off_plate"
        else:
            mode = "timeout"
        return Outcome(False, mode, self.last_time_s)


TASK = SimTask(
    spec=SERVE_BREAD,
    sample_layout=sample_layout,
    add_objects=add_objects,
    add_grasp_proxies=add_grasp_proxies,
    script=script,
    make_oracle=ServeBreadOracle,
    make_check=ServeBreadCheck,
    failure_modes=FAILURE_MODES,
)
