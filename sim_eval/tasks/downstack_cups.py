"""Downstack Cups (paper appendix D.2, long-horizon multi-step): push the light-blue cup off the
white cup onto the dark-blue one, grasp the white cup from above and put it on top, forming a
three-cup tower on the left.

The scene, our reading of D.2: the white and the dark-blue cups stand upside down side by side
(white right, dark blue left, a 0-1 cm gap between their rims); the light-blue cup stands
upright on the white cup's flat bottom, jittered 0-2 cm left or right. The push slides it across
the gap onto the dark-blue cup's bottom (a push, no grasp); the white cup, grasped from above
near its bottom, goes rim down onto the light-blue cup's rim: dark blue / light blue / white from
the bottom up. The cups are hollow (a base disc, a tapered wall of segments and a rounded rim
lip, as the plate's rim is built), all of one shape, so they also nest.

Everything the simulator needs of the task is one `SimTask` (`TASK`); its spec
(`schemas.task_specs.DOWNSTACK_CUPS`) names the active anchor's order: light blue, then white.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.constants import HANDS
from schemas.geometry import invert_T, make_T
from schemas.task_specs import DOWNSTACK_CUPS
from sim_eval.demonstration import (
    Demonstration,
    DemoParams,
    HandScript,
    Push,
    finish_demonstration,
    pinch_rotation,
    rotz,
    turn_between,
    walk_in_and_sweep,
)
from sim_eval.env import RobotEnv, grasp_rotation
from sim_eval.human import opening_for_tip_distance
from sim_eval.oracle import OracleMotion, StepOracle
from sim_eval.scenes import (
    CONDITIONS,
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

LIGHT, WHITE, DARK = "light_blue_cup", "white_cup", "dark_blue_cup"
CUP_RGB = {LIGHT: (0.42, 0.70, 0.93), WHITE: (0.94, 0.94, 0.92), DARK: (0.07, 0.13, 0.45)}


@dataclass(frozen=True)
class CupShape:
    """One shape for all three cups: a truncated cone, narrow at its bottom."""

    height_m: float = 0.07
    # A slight taper: the pushed cup's bottom must bridge the gap between the two others'
    # bottoms, which grows with the difference between the rim and the bottom.
    bottom_radius_m: float = 0.031  # outer
    rim_radius_m: float = 0.034  # outer, at the mouth
    wall_m: float = 0.003
    lip_radius_m: float = 0.003  # the rounded rim: capsules around the mouth
    segments: int = 12

    @property
    def lip_centre_radius_m(self) -> float:
        """The lip's ring, centred on the wall: it narrows the mouth to under the bottom's
        radius, so these cups stack rim on rim but do not nest (a mouth flush with the inner
        wall, which lets them nest, widened the gap the push crosses: 5 of 11 oracle trials)."""
        return self.rim_radius_m - self.wall_m / 2

    @property
    def footprint_radius_m(self) -> float:
        """The widest point: the rim lip's outer edge."""
        return self.lip_centre_radius_m + self.lip_radius_m


CUP = CupShape()
# Glazed: the pushed cup slides on the others' bottoms rather than tipping over (it tips when
# friction x push height exceeds its bottom radius).
# The cups' contact parameters take precedence over the fingers' (MuJoCo's geom priority): the
# fingers' grip friction of 2 would drag a pushed cup's wall up and tip it.
# Torsional friction (condim 4) keeps a pinched cup from swinging about the line between the
# fingers.
CUP_FRICTION = (0.3, 0.02, 0.0001)
CUP_PRIORITY = 1
CUP_CONDIM = 4


# --- Layout -----------------------------------------------------------------------------------


class DownstackRandomisation(BaseModel):
    """Appendix D.2, Downstack Cups: the gap, the light-blue cup's jitter, the table height and
    the group's position vary."""

    gap_m: tuple[float, float] = (0.0, 0.01)  # between the white and dark-blue rims
    light_jitter_m: tuple[float, float] = (0.0, 0.02)  # left or right, on the white cup
    table_height_m: tuple[float, float] = (0.68, 0.82)
    group_center_x_m: tuple[float, float] = (-0.06, 0.06)
    depth_m: tuple[float, float] = (0.20, 0.30)  # cup centres from the table's front edge


def sample_layout(
    rng: np.random.Generator,
    condition: SceneCondition | None = None,
    params: DownstackRandomisation | None = None,
) -> SceneLayout:
    """White right and dark blue left, upside down; light blue upright on the white one."""
    p = params or DownstackRandomisation()
    cond = condition or SceneCondition()
    table_h = uniform(rng, p.table_height_m)
    gap = uniform(rng, p.gap_m)
    spacing = 2 * CUP.footprint_radius_m + gap
    cx, depth = uniform(rng, p.group_center_x_m), uniform(rng, p.depth_m)
    jitter = uniform(rng, p.light_jitter_m) * rng.choice([-1.0, 1.0])
    yaws = rng.uniform(-np.pi, np.pi, 3)  # round cups: the yaw only turns the texture
    h, d = CUP.height_m, 2 * CUP.rim_radius_m
    size = (d, d, h)
    white = pose_on_table(cx + spacing / 2, depth, table_h + h / 2, yaws[0])
    dark = pose_on_table(cx - spacing / 2, depth, table_h + h / 2, yaws[1])
    light = pose_on_table(cx + spacing / 2 + jitter, depth, table_h + 1.5 * h, yaws[2])
    distractors = [
        (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(0.55, 0.8)))
        for _ in range(cond.distractors)
    ]
    return SceneLayout(
        task=DOWNSTACK_CUPS.name,
        table_height_m=table_h,
        table_center_xy=(0.0, TABLE_SIZE_XY[1] / 2),
        objects=[
            ObjectLayout(name=LIGHT, T_world_object=light, size_m=size),
            ObjectLayout(name=WHITE, T_world_object=white, size_m=size),
            ObjectLayout(name=DARK, T_world_object=dark, size_m=size),
        ],
        distractors_xy=distractors,
        condition=cond,
        texture_seed=int(rng.integers(0, 2**31 - 1)),
    )


# --- Scene objects ----------------------------------------------------------------------------


@cache
def _cup_texture(name: str, seed: int, size: int = 128) -> bytes:
    """The cup's colour with a faint glaze mottle, inside its HSV hint."""
    rng = np.random.default_rng(seed)
    shade = 0.94 + 0.06 * value_noise(rng, size, (6, 24))
    img = shade[..., None] * np.array(CUP_RGB[name], np.float32)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).tobytes()


def add_cup(
    spec: mujoco.MjSpec, obj: ObjectLayout, material: str, shape: CupShape, mouth_up: bool
) -> None:
    """A hollow truncated cone in the body frame (origin at mid-height): a bottom disc at the
    narrow end, `segments` wall boxes along the slant, and capsule rings rounding both edges
    (a foot ring flush with the disc, and the lip at the mouth), so that a pushed cup slides
    over another's edge instead of catching on a corner."""
    h, r0, r1, t, e = (
        shape.height_m, shape.bottom_radius_m, shape.rim_radius_m, shape.wall_m,
        shape.lip_radius_m,
    )  # fmt: skip
    up = 1.0 if mouth_up else -1.0  # where the mouth is, along the body z
    body = spec.worldbody.add_body(name=obj.name, pos=obj.T[:3, 3], quat=quat_wxyz(obj.T))
    body.add_freejoint(name=f"{obj.name}_joint")

    def part(name: str, mass: float, **geom: object) -> None:
        body.add_geom(
            name=f"{obj.name}_{name}", material=material, mass=mass, friction=CUP_FRICTION,
            priority=CUP_PRIORITY, condim=CUP_CONDIM, **geom,
        )  # fmt: skip

    part(
        "bottom",
        0.08,  # a stoneware cup's weight sits in its base: about 140 g in all
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[r0 - e, 0.002, 0],
        pos=[0, 0, -up * (h / 2 - 0.002)],
    )
    n = shape.segments
    z_end = h / 2 - e  # the rings' centre heights; the wall runs between them
    slant = np.arctan2(r1 - r0, h)  # the wall leans out towards the mouth
    r_mid = (r0 + r1) / 2 - t / 2
    half_chord = np.pi * (r_mid + t / 2) / n * 1.08
    for k in range(n):
        a = 2 * np.pi * k / n
        # Rz(a) then a tilt about the local tangent (y): the box's z follows the slant.
        qz = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])
        qy = np.array([np.cos(up * slant / 2), 0, np.sin(up * slant / 2), 0])
        quat = np.empty(4)
        mujoco.mju_mulQuat(quat, qz, qy)
        part(
            f"wall_{k}",
            0.004,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[t / 2, half_chord, z_end / np.cos(slant)],
            pos=[r_mid * np.cos(a), r_mid * np.sin(a), 0.0],
            quat=quat.tolist(),
        )
    rings = (("lip", shape.lip_centre_radius_m, up * z_end), ("foot", r0 - e, -up * z_end))
    for ring, radius, z in rings:
        for k in range(n):
            a0, a1 = 2 * np.pi * k / n, 2 * np.pi * (k + 1) / n
            part(
                f"{ring}_{k}",
                0.0005,
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[radius * np.cos(a0), radius * np.sin(a0), z,
                        radius * np.cos(a1), radius * np.sin(a1), z],
                size=[e, 0, 0],
            )  # fmt: skip


def add_objects(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """The three textured cups, in layout order."""
    for i, obj in enumerate(layout.objects):
        texture = _cup_texture(obj.name, layout.texture_seed + i)
        material = add_texture(spec, obj.name, texture, 128, 4.0)
        add_cup(spec, obj, material, CUP, mouth_up=obj.name == LIGHT)


def add_grasp_proxies(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """A box inside the white cup's upper wall, faces along the world axes: the gripper's pads
    (jaws along the table's depth) pinch its flat faces, where the wall's rounded, slanted
    segments let the cup swing in the pinch."""
    obj = layout.object(WHITE)
    yaw = float(np.arctan2(obj.T[1, 0], obj.T[0, 0]))
    half = CUP.bottom_radius_m - 0.001
    spec.body(WHITE).add_geom(
        name=f"{WHITE}_proxy",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[half, half, 0.018],
        pos=[0.0, 0.0, CUP.height_m / 2 - 0.024],
        quat=[np.cos(-yaw / 2), 0.0, 0.0, np.sin(-yaw / 2)],
        group=3,
        mass=0.0,
        friction=CUP_FRICTION,
        priority=CUP_PRIORITY,
        condim=CUP_CONDIM,
        rgba=[0, 0, 0, 0],
    )


# --- The synthetic human ----------------------------------------------------------------------


class DownstackHandParams(BaseModel):
    """The push and the place (the rest of the hand's variability is `HandParams`')."""

    push_height_m: tuple[float, float] = (0.015, 0.03)  # pinch point above the supporting top
    push_start_gap_m: tuple[float, float] = (0.02, 0.04)  # hand beside the cup before the push
    push_speed_mps: tuple[float, float] = (0.04, 0.07)
    push_tip_distance_m: float = 0.015  # thumb to index while pushing: closed
    grasp_below_top_m: tuple[float, float] = (0.012, 0.02)  # pinch under the white cup's bottom
    place_clearance_m: float = 0.004  # white rim above the light-blue rim at release
    place_offset_m: float = 0.003  # release point around the light-blue cup's axis


def script(
    layout: SceneLayout, rng: np.random.Generator, params: DemoParams | None = None
) -> Demonstration:
    """One Downstack Cups demonstration: reach beside the light-blue cup, push it left onto the
    dark-blue cup with the closed hand, lift away, grasp the white cup from above, lift it over
    the stack, lower it onto the light-blue rim, release, retreat and rest."""
    p, dp = params or DemoParams(), DownstackHandParams()
    tl, hp = p.timeline, p.hand
    light, white, dark = (layout.object(n).T for n in (LIGHT, WHITE, DARK))
    table_h, h = layout.table_height_m, CUP.height_m
    head = walk_in_and_sweep(0.5 * (white[:3, 3] + dark[:3, 3]), table_h, rng, tl)
    speed = uniform(rng, hp.speed_scale)
    hand = HandScript(head, table_h, rng, hp, speed)

    # Push with the closed hand (thumb on the index, as the robot's closed fingers do), closed
    # far from every cup so that no grasp is latched (tasks/latching.py: onsets only), beside
    # the cup's right side, fingers down.
    top = table_h + h  # the bottoms the light-blue cup slides on
    push_z = top + uniform(rng, dp.push_height_m)
    R_push = pinch_rotation(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.15, -1.0]))
    side = CUP.rim_radius_m + uniform(rng, dp.push_start_gap_m)
    start = np.array([light[0, 3] + side, light[1, 3], push_z])
    # The pinch point touches the cup `contact` right of its axis, and the push ends with it
    # that far right of the dark-blue cup's axis: the light-blue cup then stands on it.
    contact = CUP.rim_radius_m + 0.012
    touch = np.array([light[0, 3] + contact, light[1, 3], push_z])
    end = np.array([dark[0, 3] + contact, dark[1, 3], push_z])
    hand.rest(head.t_manip_s)
    hand.pause(rng.uniform(0.0, 0.3))
    fist = opening_for_tip_distance(dp.push_tip_distance_m)
    via = hand.via_in_front_of_table(start + np.array([0, 0, 0.08]), 0.16)
    hand.move(via, turn_between(hand.R_rest, R_push, 0.6), fist, 0.35, 0.7)
    hand.move(start + np.array([0.0, 0.0, 0.07]), R_push, fist, 0.3, 0.6)
    hand.move(start, R_push, fist, 0.08, 0.5)
    hand.move(touch, R_push, fist, 0.05, 0.3)
    t_push = hand.t
    hand.move(end, R_push, fist, uniform(rng, dp.push_speed_mps), 0.8)
    t_pushed = hand.t
    hand.move(end + np.array([0.03, 0.0, 0.0]), R_push, fist, 0.08, 0.3)  # off the cup, then up
    hand.move(end + np.array([0.03, 0.0, 0.09]), R_push, fist, 0.15, 0.5)

    # Grasp the white cup from above, just under its bottom (its top, upside down).
    jaw = rotz(np.deg2rad(rng.normal(0.0, hp.grasp_yaw_jitter_deg))) @ np.array([0.0, 1.0, 0.0])
    lean = np.deg2rad(uniform(rng, hp.finger_pitch_deg))
    R_grasp = pinch_rotation(jaw, np.array([0.0, np.sin(lean), -np.cos(lean)]))
    below = uniform(rng, dp.grasp_below_top_m)
    grasp = np.array([white[0, 3], white[1, 3], top - below])
    width = 2 * (CUP.bottom_radius_m + below * (CUP.rim_radius_m - CUP.bottom_radius_m) / h)
    opening = opening_for_tip_distance(width * uniform(rng, hp.squeeze))
    pre = grasp + np.array([*rng.uniform(-0.02, 0.02, 2), uniform(rng, hp.approach_height_m)])
    hand.move(pre, R_grasp, opening + 0.3, 0.2, 0.6)
    hand.move(grasp, R_grasp, opening + 0.25, 0.06, 0.8)
    t_attach = hand.pause(rng.uniform(0.35, 0.6) / speed, opening)

    # Over the stack: the white rim just above the light-blue rim (light blue now on dark).
    light_end = light[:3, 3] + end - touch
    rim = light_end[2] + h / 2 + dp.place_clearance_m
    place = np.array([*light_end[:2], rim + h - below])
    place[:2] += rng.uniform(-dp.place_offset_m, dp.place_offset_m, 2)
    lift = grasp + np.array([0.0, 0.0, place[2] - grasp[2] + uniform(rng, (0.03, 0.05))])
    hand.move(lift, R_grasp, opening, 0.08, 0.7)
    above = np.array([*place[:2], lift[2]])
    hand.move(above, R_grasp, opening, uniform(rng, hp.transport_speed_mps), 0.9)
    hand.move(place, R_grasp, opening, 0.05, 0.8)
    t_detach = hand.pause(rng.uniform(0.15, 0.35))
    hand.pause(rng.uniform(0.35, 0.55) / speed, 1.0)
    up = place + np.array([0.0, -0.03, 0.08])
    hand.move(up, R_grasp, 1.0, 0.1, 0.6)
    back = hand.via_in_front_of_table(up, 0.12)
    hand.move(back, turn_between(R_grasp, hand.R_rest, 0.5), 0.85, 0.3, 0.6)
    hand.move(hand.rest_pos, hand.R_rest, hp.rest_opening, 0.35, 0.7)
    pushes = (Push(LIGHT, t_push, t_pushed),)
    return finish_demonstration(layout, head, hand, WHITE, t_attach, t_detach, tl, pushes)


# --- The scripted oracle ----------------------------------------------------------------------


class OracleParams(BaseModel):
    motion: OracleMotion = Field(default_factory=OracleMotion)
    push_speed_mps: float = Field(0.05, gt=0)
    push_height_m: float = 0.022  # fingertips above the bottoms the light-blue cup slides on
    push_start_gap_m: float = 0.025
    push_tilt_deg: float = 15.0  # fingertips lead: they touch the cup low, where it slides
    finger_half_m: float = 0.013  # the closed fingers' half thickness along the jaw
    push_done_m: float = 0.003  # the light-blue axis this close to the dark-blue one: pushed
    approach_height_m: float = 0.08
    # Fingertips under the white cup's top (its bottom): a shallow grasp keeps the wrist above
    # the light-blue cup beside it.
    grasp_below_top_m: float = 0.02
    place_clearance_m: float = 0.004  # white rim above the light-blue rim at release
    lift_clearance_m: float = 0.04  # white rim above the stack's top while carried
    dwell_s: float = 0.8
    phase_timeout_s: float = 6.0
    grasp_tilts_deg: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)


# Where a step's arrival differs from `OracleMotion`'s: transit steps need the position only
# (the arm's IK trades a little orientation for position up there), and the white rim must be
# right over the light-blue rim, still in the air, before the fingers let go.
ARRIVAL: dict[str, dict[str, float]] = {
    "above_push": {"rotation_tolerance_rad": np.pi},
    "clear": {"rotation_tolerance_rad": np.pi},
    "lift": {"rotation_tolerance_rad": np.pi},
    "carry": {"rotation_tolerance_rad": np.pi},
    "lower": {"position_tolerance_m": 0.003, "rotation_tolerance_rad": 0.2},
}
PHASES = ("above_push", "beside", "push", "back", "clear", "above", "down", "close", "lift",
          "carry", "lower", "open", "retreat", "done")  # fmt: skip
GRASP_CLOSED = {"above_push", "beside", "push", "back", "clear", "close", "lift", "carry", "lower"}


class DownstackOracle(StepOracle):
    """Closed fingers beside the light-blue cup, push it left until it stands on the dark-blue
    one (true poses every plan), back off and rise; then grasp the white cup from above, lift
    it over the stack, lower it onto the light-blue rim and open. A step ends when the arm is
    there or after its time limit."""

    steps = PHASES
    closed_steps = frozenset(GRASP_CLOSED)
    hold_after = frozenset({"push", "back", "down", "lift", "carry", "lower"})

    def __init__(self, params: OracleParams | None = None) -> None:
        super().__init__(params or OracleParams())

    def reset(self, env: RobotEnv) -> None:
        super().reset(env)
        self._R_grasp: np.ndarray | None = None

    def _push_R(self) -> np.ndarray:
        """Fingers down and leaning into the push, jaw along it: the closed fingers' narrow
        side leads, and their tips touch the cup low (its wall leans out towards the rim)."""
        t = np.deg2rad(self.params.push_tilt_deg)
        fingers = np.array([-np.sin(t), 0.0, -np.cos(t)])  # down, leaning left (-x)
        jaw = np.array([-np.cos(t), 0.0, np.sin(t)])
        return np.stack([jaw, fingers, np.cross(jaw, fingers)], axis=-1)

    def _grasp_R(self, T_white: np.ndarray) -> np.ndarray:
        """Jaws along the table's depth (the open fingers straddle the white cup, clear of the
        stack beside it), fingers down and leaning towards the stack so that the wrist leans
        away from it; more lean only where the arm cannot reach."""
        if self._R_grasp is not None:
            return self._R_grasp
        p = self.params
        away = np.array([-1.0, 0.0, 0.0])  # the fingertips lean left, the wrist right
        for tilt in p.grasp_tilts_deg:
            R = grasp_rotation(0.0, np.deg2rad(tilt), away)
            self._R_grasp = R
            if self._reachable([self._white_grasp(T_white, R, z) for z in (0.0, 0.1)]):
                break
        return self._R_grasp

    def _white_grasp(self, T_white: np.ndarray, R: np.ndarray, up: float) -> np.ndarray:
        top = T_white[2, 3] + CUP.height_m / 2
        return make_T(R, np.array([*T_white[:2, 3], top - self.params.grasp_below_top_m + up]))

    def _ee_for_white(
        self, T_world_ee: np.ndarray, T_white: np.ndarray, xy: np.ndarray, rim_z: float
    ) -> np.ndarray:
        """EE pose that holds the white cup level, its rim at `rim_z` and its axis through `xy`,
        from where the cup (`T_white`, true) sits in the gripper now (it may have tilted in the
        pinch)."""
        T_ee_white = invert_T(T_world_ee) @ T_white
        R_white = T_world_ee[:3, :3] @ T_ee_white[:3, :3]
        level = Rotation.align_vectors([[0.0, 0.0, 1.0]], [R_white[:, 2]])[0].as_matrix()
        T_goal = make_T(level @ R_white, np.array([*xy, rim_z + CUP.height_m / 2]))
        return T_goal @ invert_T(T_ee_white)

    def _goal(self, name: str, T_world_ee: np.ndarray) -> np.ndarray:
        p, env = self.params, self.env
        poses = env.object_poses_world()
        light, white, dark = poses[LIGHT], poses[WHITE], poses[DARK]
        top = env.robot.layout.table_height_m + CUP.height_m  # the bottoms it slides on
        # The closed fingers' leading face this far right of the cup's wall, fingertips just
        # above the bottoms.
        start_x = light[0, 3] + CUP.footprint_radius_m + p.finger_half_m + p.push_start_gap_m
        beside = np.array([start_x, light[1, 3], top + p.push_height_m])
        if name == "above_push":
            return make_T(self._push_R(), beside + np.array([0.0, 0.0, p.approach_height_m]))
        if name == "beside":
            return make_T(self._push_R(), beside)
        if name == "push":  # move the fingers by what the cup still has to travel
            x = T_world_ee[0, 3] + dark[0, 3] - light[0, 3]
            return make_T(self._push_R(), np.array([x, dark[1, 3], top + p.push_height_m]))
        if name == "back":  # off the cup before rising, so as not to drag it
            return make_T(self._hold[:3, :3], self._hold[:3, 3] + [p.push_start_gap_m, 0.0, 0.0])
        if name == "clear":
            up = [p.push_start_gap_m, 0.0, p.approach_height_m]
            return make_T(self._hold[:3, :3], self._hold[:3, 3] + up)
        if name in ("above", "down"):
            R = self._grasp_R(white)
            return self._white_grasp(white, R, p.approach_height_m if name == "above" else 0.0)
        if name in ("close", "open"):
            return self._hold
        stack_rim = env.robot.layout.table_height_m + 2 * CUP.height_m
        if name == "lift":  # straight up from the table until its rim clears the stack
            rise = 2 * CUP.height_m + p.lift_clearance_m
            return make_T(self._hold[:3, :3], self._hold[:3, 3] + [0.0, 0.0, rise])
        if name in ("carry", "lower"):
            clearance = p.lift_clearance_m if name == "carry" else p.place_clearance_m
            return self._ee_for_white(T_world_ee, white, light[:2, 3], stack_rim + clearance)
        return make_T(self._hold[:3, :3], self._hold[:3, 3] + [0, 0, p.approach_height_m])

    def _arrival(self, name: str) -> OracleMotion:
        return self.params.motion.model_copy(update=ARRIVAL.get(name, {}))

    def _finished(
        self, name: str, T_world_ee: np.ndarray, goal: np.ndarray, elapsed: float
    ) -> bool:
        if name != "push":
            return super()._finished(name, T_world_ee, goal, elapsed)
        poses = self.env.object_poses_world()
        left = poses[LIGHT][0, 3] - poses[DARK][0, 3]  # still to travel
        return left < self.params.push_done_m or elapsed > self.params.phase_timeout_s

    def _motion(self, name: str) -> OracleMotion:
        if name == "push":
            return self.params.motion.model_copy(update={"speed_mps": self.params.push_speed_mps})
        return self.params.motion


# --- Success ----------------------------------------------------------------------------------

FAILURE_MODES = ("light_blue_never_contacted", "toppled_off_target", "white_not_grasped",
                 "white_not_placed")  # fmt: skip


@dataclass(frozen=True)
class CupsSnapshot:
    """The cups' state at one control cycle."""

    time_s: float
    positions: dict[str, np.ndarray]  # (3,) world centre per cup
    up_z: dict[str, float]  # the cup axis' world z component: 1 standing as it was placed
    touching: frozenset[tuple[str, str]]  # sorted pairs among the cups, "table", "gripper"
    speeds_mps: dict[str, float]
    gripper_closed: bool


def cups_snapshot(env: RobotEnv) -> CupsSnapshot:
    """The cups' poses, contacts and speeds in the environment's current state."""
    robot, d = env.robot, env.data
    owner: dict[int, str] = {}
    for name in (LIGHT, WHITE, DARK):
        owner.update(dict.fromkeys(robot.object_geoms[name].tolist(), name))
    owner.update(dict.fromkeys(env.table_geoms, "table"))
    owner.update(dict.fromkeys(env.arm_geoms, "gripper"))
    touching = set()
    for c in d.contact[: d.ncon]:
        a, b = owner.get(int(c.geom1)), owner.get(int(c.geom2))
        if a and b and a != b:
            touching.add(tuple(sorted((a, b))))
    positions, up_z, speeds = {}, {}, {}
    for name in (LIGHT, WHITE, DARK):
        b = env.object_bodies[name]
        positions[name] = d.xpos[b].copy()
        up_z[name] = float(d.xmat[b].reshape(3, 3)[2, 2])
        adr = env.model.body_dofadr[b]
        speeds[name] = float(np.linalg.norm(d.qvel[adr : adr + 3]))
    side = HANDS.index(env.task_spec.arms[0])
    return CupsSnapshot(
        time_s=float(d.time),
        positions=positions,
        up_z=up_z,
        touching=frozenset(touching),
        speeds_mps=speeds,
        gripper_closed=bool(env.gripper_closed[side]),
    )


class DownstackParams(BaseModel):
    hold_s: float = Field(1.0, gt=0)  # D.2 via the issue: the tower stands for 1 s
    axis_tolerance_m: float = Field(0.015, gt=0)  # centres this close horizontally = stacked
    level_min: float = Field(0.97, gt=0)  # |cup axis z| at least this: standing, not tipped
    rest_speed_mps: float = Field(0.03, gt=0)
    lift_m: float = Field(0.015, gt=0)  # white this far up in the gripper = grasped


def _on(s: CupsSnapshot, upper: str, lower: str, p: DownstackParams) -> bool:
    """`upper` stands on `lower`: touching, coaxial, a cup height above it, both level."""
    du = s.positions[upper] - s.positions[lower]
    return (
        tuple(sorted((upper, lower))) in s.touching
        and float(np.linalg.norm(du[:2])) < p.axis_tolerance_m
        and 0.8 * CUP.height_m < du[2] < 1.2 * CUP.height_m
        and s.up_z[upper] > p.level_min
        and s.up_z[lower] > p.level_min
    )


class DownstackCheck:
    """Succeeds when dark blue / light blue / white stand as a tower (each on the one below,
    coaxial within 1.5 cm, level), nothing touches the gripper and all are at rest, for 1 s.

    Failures, as D.2 names them: `light_blue_never_contacted` (the arm never touched it),
    `toppled_off_target` (moved, but it did not come to rest on the dark-blue cup),
    `white_not_grasped` (never lifted in the gripper), `white_not_placed` (grasped, but no
    tower: missed, toppled it, or off-axis)."""

    def __init__(self, params: DownstackParams | None = None) -> None:
        self.params = params or DownstackParams()
        self.light_contacted = False
        self.light_on_dark = False  # the last time the light-blue cup was at rest
        self.white_grasped = False
        self._start: dict[str, np.ndarray] | None = None
        self._tower_since: float | None = None
        self.last_time_s = 0.0

    def step(self, env: RobotEnv) -> Outcome | None:
        return self.update(cups_snapshot(env))

    def update(self, s: CupsSnapshot) -> Outcome | None:
        """An outcome once the episode is decided, else None (tests call it with snapshots)."""
        p = self.params
        self.last_time_s = s.time_s
        if self._start is None:
            self._start = {k: v.copy() for k, v in s.positions.items()}
        self.light_contacted |= ("gripper", LIGHT) in s.touching
        in_gripper = ("gripper", WHITE) in s.touching
        table_top = self._start[WHITE][2] - CUP.height_m / 2
        if in_gripper and s.positions[WHITE][2] - CUP.height_m / 2 - table_top > p.lift_m:
            self.white_grasped = True
        if s.speeds_mps[LIGHT] < p.rest_speed_mps:
            self.light_on_dark = _on(s, LIGHT, DARK, p)
        at_rest = all(v < p.rest_speed_mps for v in s.speeds_mps.values())
        free = not any("gripper" in pair for pair in s.touching)
        tower = at_rest and free and _on(s, LIGHT, DARK, p) and _on(s, WHITE, LIGHT, p)
        if not tower:
            self._tower_since = None
            return None
        if self._tower_since is None:
            self._tower_since = s.time_s
        if s.time_s - self._tower_since >= p.hold_s:
            return Outcome(True, None, s.time_s)
        return None

    def finish(self) -> Outcome:
        if not self.light_contacted:
            mode = "light_blue_never_contacted"
        elif not self.light_on_dark:
            mode = "toppled_off_target"
        elif not self.white_grasped:
            mode = "white_not_grasped"
        else:
            mode = "white_not_placed"
        return Outcome(False, mode, self.last_time_s)


TASK = SimTask(
    spec=DOWNSTACK_CUPS,
    sample_layout=sample_layout,
    add_objects=add_objects,
    add_grasp_proxies=add_grasp_proxies,
    script=script,
    make_oracle=DownstackOracle,
    make_check=DownstackCheck,
    failure_modes=FAILURE_MODES,
    # Three cups of one shape: section 4.3's novel instance (a rescaled anchor) would no longer
    # stack on the others, so the task leaves that condition out.
    conditions=tuple(c for c in CONDITIONS if c != "novel_object"),
)
