"""Water Flowers (paper appendix D.2, bimanual with strict ordering): the left arm pulls the
spray head down out of the faucet and holds its nozzle 3-5 cm above the flower pot, pointing
down; only then does the right arm, which has waited at a pre-grasp by the valve handle, grasp
the handle and flick it 3-5 cm to the right to open the valve.

The scene, our reading of D.2: a counter stands on the workspace table with a sink basin cut
into it, so that the sink's floor (the table's top) lies `SINK_DEPTH_M` below the counter top.
A backsplash rises behind the sink; on it the faucet: a fixed wall plate, a spout on a swivel
(a hinge about the vertical, its angle sampled in +-15 degrees and held there by friction),
and the spray head in the spout's socket. The head hangs on its hose: a slide pulls it down
out of the socket against a return spring, two horizontal slides with centring springs (the
hose's slack) let the pulled head move over the pot, and two hinges at its top let it tilt
(springing back to pointing down). The hose's joints act in the socket too: nothing but their
springs holds the head there sideways (its contacts with the spout, its parent, are filtered).
The valve handle is a lever on the backsplash right of the faucet, on a hinge about the
vertical with detents at closed and open (sim_eval/articulation.py); the valve counts as open
past `VALVE_OPEN_RAD`, the lever's tip 3 cm to the right. The flower pot stands in the sink at
one of D.2's three places.

The articulated parts' joint positions are in the ground truth, the success check and the MCAP
log, never the policy's inputs. Water is not drawn: the check does not depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.constants import HANDS
from schemas.geometry import make_T, rotation_angle
from schemas.task_specs import WATER_FLOWERS
from sim_eval.articulation import ArticulatedJoint, add_joint
from sim_eval.demonstration import (
    Demonstration,
    DemoParams,
    HandScript,
    JointDrive,
    SecondHand,
    finish_demonstration,
    pinch_rotation,
    turn_between,
    walk_in_and_sweep,
)
from sim_eval.env import RobotEnv, RobotObservation
from sim_eval.human import opening_for_tip_distance
from sim_eval.oracle import OracleMotion, ScriptedChunk, StepOracle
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

HEAD = "spray_head"
HANDLE = "valve_handle"
POT = "flower_pot"
SPOUT = "faucet_spout"  # the swivelling spout: a body, not an entity
SWIVEL = "faucet_swivel"
PULL = f"{HEAD}_pull"  # the head's pull-out slide: positive = pulled down, metres
HOSE_X = f"{HEAD}_hose_x"  # the hose's slack along the spout's x and y
HOSE_Y = f"{HEAD}_hose_y"
TILT_X = f"{HEAD}_tilt_x"  # the head tilting on its hose, about the spout's x and y
TILT_Y = f"{HEAD}_tilt_y"
HEAD_JOINTS = (PULL, HOSE_X, HOSE_Y, TILT_X, TILT_Y)  # in declaration order, the pull first
VALVE = f"{HANDLE}_valve"  # the handle's hinge: positive = the tip to the right
FAUCET = "faucet_base"  # fixed: the wall plate and the valve's housing
SINK = "sink"  # fixed: the counter around the basin, its floor and the backsplash

SINK_DEPTH_M = 0.10  # D.2: recessed about 10 cm below the tabletop
SINK_HALF_M = (0.19, 0.13)  # the basin's inner half extents, x and y
COUNTER_RIM_M = 0.05  # the counter strip in front of and behind the basin
COUNTER_SIDE_M = 0.17  # ... and beside it
SPLASH_HEIGHT_M = 0.45
SWIVEL_HEIGHT_M = 0.40  # the spout's arm above the sink floor
SWIVEL_FROM_WALL_M = 0.035
SOCKET_BOTTOM_M = 0.34  # the socket's mouth above the sink floor
SOCKET_RADIUS_M = 0.022
HEAD_RADIUS_M = 0.014
HEAD_HALF_LENGTH_M = 0.055
HEAD_IN_SOCKET_M = 0.03  # the head's top inside the socket at rest
NOZZLE_RADIUS_M = 0.019
# The nozzle's outlet in the head's frame (centre of the head, z along it, up at rest).
NOZZLE_LOCAL = np.array([0.0, 0.0, -HEAD_HALF_LENGTH_M])
PULL_RANGE_M = (0.0, 0.20)
HOSE_RANGE_M = 0.17
TILT_RANGE_RAD = np.deg2rad(60.0)
LEVER_LENGTH_M = 0.09  # the pivot to the lever's tip
LEVER_HALF_M = (0.007, 0.006)  # the lever's half width (x) and height (z)
LEVER_PIVOT_HEIGHT_M = 0.17  # above the sink floor (7 cm above the counter)
LEVER_PIVOT_X_M = 0.20  # right of the basin's centre
# D.2: the handle flicks 3-5 cm to the right. Open once the tip has moved 3 cm (a chord of
# 3 cm on the tip's 9 cm circle); the open detent sits at 4.4 cm.
VALVE_OPEN_RAD = 2 * np.arcsin(0.03 / (2 * LEVER_LENGTH_M))
VALVE_DETENTS_RAD = (0.0, 0.5)
VALVE_RANGE_RAD = (-0.05, 0.65)
POT_RADIUS_M = 0.045
POT_HEIGHT_M = 0.075
SINK_FLOOR_M = 0.004  # the basin's steel floor plate on the table
# D.2's three pot places in the sink, from the basin's centre (x right, y away from the
# operator: "top" is the far side, as the robot's camera sees it).
POT_PLACES = {"top_left": (-0.07, 0.05), "middle": (0.0, 0.0), "bottom_right": (0.07, -0.05)}

HEAD_RGB = (0.10, 0.58, 0.62)  # teal plastic: OpenCV HSV about (92, 214, 158)
HANDLE_RGB = (0.78, 0.09, 0.07)  # red
POT_RGB = (0.72, 0.33, 0.16)  # terracotta: about (11, 198, 184)
STEEL_RGB = (0.55, 0.56, 0.58)
COUNTER_RGB = (0.62, 0.55, 0.46)  # a stone counter, saturation under the pot's hint
SPLASH_RGB = (0.50, 0.52, 0.50)
SOIL_RGB = (0.22, 0.15, 0.10)
FLOWER_RGBS = ((0.85, 0.80, 0.20), (0.80, 0.35, 0.60), (0.95, 0.95, 0.90))
LEAF_RGB = (0.20, 0.45, 0.18)


# --- Layout -----------------------------------------------------------------------------------


class WaterFlowersRandomisation(BaseModel):
    """Appendix D.2, Water Flowers: the pot at one of three places in the sink, the faucet
    turned within +-15 degrees about its vertical axis; the table height and the pot's exact
    place jitter a little."""

    swivel_deg: tuple[float, float] = (-15.0, 15.0)
    table_height_m: tuple[float, float] = (0.72, 0.80)
    sink_x_m: tuple[float, float] = (-0.175, -0.145)  # between the two arms' bases
    sink_y_m: tuple[float, float] = (0.31, 0.33)
    pot_jitter_m: float = 0.01


class Faucet(BaseModel):
    """Where the faucet's parts stand in a layout (world frame, metres)."""

    hub: tuple[float, float, float]  # the swivel's axis at the spout's arm
    socket: tuple[float, float, float]  # the socket's mouth at the layout's swivel angle
    pivot: tuple[float, float, float]  # the valve lever's hinge, at the lever's mid-height
    wall_y: float  # the backsplash's face


def faucet(layout: SceneLayout) -> Faucet:
    """The faucet of a layout, from its joints (the swivel's and the valve's anchors)."""
    swivel, valve = layout.joint(SWIVEL), layout.joint(VALVE)
    hub = np.asarray(swivel.anchor_world)
    arm = np.array([np.sin(swivel.q0), -np.cos(swivel.q0), 0.0])  # the spout's direction
    length = hub[1] - sink_centre(layout)[1]
    socket = hub + length * arm
    socket[2] = layout.table_height_m + SOCKET_BOTTOM_M
    wall_y = hub[1] + SWIVEL_FROM_WALL_M
    return Faucet(
        hub=tuple(hub), socket=tuple(socket), pivot=valve.anchor_world, wall_y=float(wall_y)
    )


def sink_centre(layout: SceneLayout) -> np.ndarray:
    """(3,) the basin's centre on its floor (the table's top)."""
    hub = np.asarray(layout.joint(SWIVEL).anchor_world)
    y = hub[1] + SWIVEL_FROM_WALL_M - SINK_HALF_M[1] - COUNTER_RIM_M
    return np.array([hub[0], y, layout.table_height_m])


def sample_layout(
    rng: np.random.Generator,
    condition: SceneCondition | None = None,
    params: WaterFlowersRandomisation | None = None,
) -> SceneLayout:
    """The sink, the faucet at its swivel angle and the pot at one of its places (D.2)."""
    p = params or WaterFlowersRandomisation()
    cond = condition or SceneCondition()
    table_h = uniform(rng, p.table_height_m)
    xc, yc = uniform(rng, p.sink_x_m), uniform(rng, p.sink_y_m)
    psi = float(np.deg2rad(uniform(rng, p.swivel_deg)))
    place = list(POT_PLACES)[int(rng.integers(len(POT_PLACES)))]
    jitter = rng.uniform(-p.pot_jitter_m, p.pot_jitter_m, 2)
    wall_y = yc + SINK_HALF_M[1] + COUNTER_RIM_M
    hub = np.array([xc, wall_y - SWIVEL_FROM_WALL_M, table_h + SWIVEL_HEIGHT_M])
    length = hub[1] - yc
    R_spout = Rotation.from_rotvec([0.0, 0.0, psi]).as_matrix()
    socket = hub + R_spout @ np.array([0.0, -length, 0.0])
    centre = np.array([socket[0], socket[1], table_h + SOCKET_BOTTOM_M])
    centre[2] += HEAD_IN_SOCKET_M - HEAD_HALF_LENGTH_M
    head = ObjectLayout(
        name=HEAD,
        T_world_object=make_T(R_spout, centre).tolist(),
        size_m=(2 * NOZZLE_RADIUS_M, 2 * NOZZLE_RADIUS_M, 2 * HEAD_HALF_LENGTH_M),
    )
    pivot = np.array([xc + LEVER_PIVOT_X_M, wall_y, table_h + LEVER_PIVOT_HEIGHT_M])
    lever_centre = pivot + np.array([0.0, -LEVER_LENGTH_M / 2, 0.0])
    handle = ObjectLayout(
        name=HANDLE,
        T_world_object=make_T(np.eye(3), lever_centre).tolist(),
        size_m=(2 * LEVER_HALF_M[0], LEVER_LENGTH_M, 2 * LEVER_HALF_M[1]),
    )
    dx, dy = np.asarray(POT_PLACES[place]) + jitter
    pot_centre = np.array([xc + dx, yc + dy, table_h + SINK_FLOOR_M + POT_HEIGHT_M / 2])
    yaw = rng.uniform(-np.pi, np.pi)
    pot = ObjectLayout(
        name=POT,
        T_world_object=make_T(Rotation.from_rotvec([0, 0, yaw]).as_matrix(), pot_centre).tolist(),
        size_m=(2 * POT_RADIUS_M, 2 * POT_RADIUS_M, POT_HEIGHT_M),
    )
    x_axis, y_axis = tuple(R_spout[:, 0].tolist()), tuple(R_spout[:, 1].tolist())
    head_joint = {"body": HEAD, "object": HEAD, "kind": "slide"}
    hose_end = centre + np.array([0.0, 0.0, HEAD_HALF_LENGTH_M])  # the head's top
    joints = [
        ArticulatedJoint(
            name=SWIVEL, kind="hinge", body=SPOUT, axis_world=(0.0, 0.0, 1.0),
            anchor_world=tuple(hub.tolist()), q0=psi, range=tuple(np.deg2rad(p.swivel_deg)),
            # Held by friction: the hose's springs pulling on the spout do not turn it.
            damping=0.5, frictionloss=0.6, armature=0.002,
        ),
        # The pull-out: a return spring whose rest lies above the socket, so that the head
        # sits pressed into it (gravity compensated: the spring alone sets the force).
        ArticulatedJoint(
            name=PULL, **head_joint, axis_world=(0.0, 0.0, -1.0), range=PULL_RANGE_M,
            stiffness=10.0, springref=-0.05, damping=2.0,
        ),
        ArticulatedJoint(
            name=HOSE_X, **head_joint, axis_world=x_axis, range=(-HOSE_RANGE_M, HOSE_RANGE_M),
            stiffness=8.0, damping=1.0,
        ),
        ArticulatedJoint(
            name=HOSE_Y, **head_joint, axis_world=y_axis, range=(-HOSE_RANGE_M, HOSE_RANGE_M),
            stiffness=8.0, damping=1.0,
        ),
        # The head tilts about the hose's end at its top; the hose's stiffness turns it back
        # to pointing down once let go. A grasp sets its tilt (the check's 20 degrees).
        *(
            ArticulatedJoint(
                name=name, **{**head_joint, "kind": "hinge"}, axis_world=axis,
                anchor_world=tuple(hose_end.tolist()),
                range=(-TILT_RANGE_RAD, TILT_RANGE_RAD), stiffness=0.2, damping=0.02,
                armature=0.0005,
            )
            for name, axis in ((TILT_X, x_axis), (TILT_Y, y_axis))
        ),
        ArticulatedJoint(
            name=VALVE, kind="hinge", body=HANDLE, object=HANDLE, axis_world=(0.0, 0.0, 1.0),
            anchor_world=tuple(pivot.tolist()), range=VALVE_RANGE_RAD,
            damping=0.005, frictionloss=0.01, armature=0.0005,
            detents=VALVE_DETENTS_RAD, detent_force=0.06, detent_width=0.08,
        ),
    ]  # fmt: skip
    distractors = [  # on the counter's left, clear of the basin and both arms' paths
        (float(xc - SINK_HALF_M[0] - 0.09), float(yc + rng.uniform(-0.1, 0.1)))
        for _ in range(min(cond.distractors, 1))
    ]
    return SceneLayout(
        task=WATER_FLOWERS.name,
        table_height_m=table_h,
        table_center_xy=(0.0, TABLE_SIZE_XY[1] / 2),
        objects=[head, handle, pot],
        distractors_xy=distractors,
        condition=cond,
        texture_seed=int(rng.integers(0, 2**31 - 1)),
        joints=joints,
    )


def counter_height(layout: SceneLayout) -> float:
    """The counter's top: the workspace surface the sink is recessed into."""
    return layout.table_height_m + SINK_DEPTH_M


# --- Scene objects ----------------------------------------------------------------------------


def _cylinder(body: mujoco.MjsBody, name: str, radius: float, half: float, pos, **kw) -> None:
    body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, half, 0], pos=list(pos),
        **kw,
    )  # fmt: skip


def _add_sink(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """The counter around the basin, the basin's floor plate and the backsplash (fixed)."""
    c, h = sink_centre(layout), layout.table_height_m
    sx, sy = SINK_HALF_M
    body = spec.worldbody.add_body(name=SINK)
    stone = {
        "material": add_texture(
            spec, SINK, mottled_texture(COUNTER_RGB, layout.texture_seed), 64, 4.0
        )
    }
    zc, hz = h + SINK_DEPTH_M / 2, SINK_DEPTH_M / 2
    outer_x = sx + COUNTER_SIDE_M
    for name, half, dy in (  # front and back strips, the full width
        ("front", (outer_x, COUNTER_RIM_M / 2, hz), -(sy + COUNTER_RIM_M / 2)),
        ("back", (outer_x, COUNTER_RIM_M / 2, hz), sy + COUNTER_RIM_M / 2),
    ):
        add_box(body, f"{SINK}_counter_{name}", half, (c[0], c[1] + dy, zc), **stone)
    for name, sign in (("left", -1), ("right", 1)):
        half, x = (COUNTER_SIDE_M / 2, sy, hz), c[0] + sign * (sx + COUNTER_SIDE_M / 2)
        add_box(body, f"{SINK}_counter_{name}", half, (x, c[1], zc), **stone)
    steel = {"rgba": [*STEEL_RGB, 1.0]}
    add_box(body, f"{SINK}_floor", (sx, sy, SINK_FLOOR_M / 2), (c[0], c[1], h + SINK_FLOOR_M / 2),
         **steel)  # fmt: skip
    wall_y = c[1] + sy + COUNTER_RIM_M
    add_box(body, f"{SINK}_splash", (outer_x, 0.01, SPLASH_HEIGHT_M / 2),
         (c[0], wall_y + 0.01, h + SINK_DEPTH_M + SPLASH_HEIGHT_M / 2),
         rgba=[*SPLASH_RGB, 1.0])  # fmt: skip


def _add_faucet(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """The wall plate and valve housing (fixed), the spout on its swivel, the spray head on
    its hose in the spout's socket, and the valve lever on its hinge."""
    f, seed = faucet(layout), layout.texture_seed
    steel = {"rgba": [*STEEL_RGB, 1.0]}
    hub, pivot = np.asarray(f.hub), np.asarray(f.pivot)
    base = spec.worldbody.add_body(name=FAUCET)
    add_box(
        base, f"{FAUCET}_plate", (0.03, 0.01, 0.045), (hub[0], f.wall_y - 0.01, hub[2]), **steel
    )
    _cylinder(base, f"{FAUCET}_valve", 0.016, 0.012, (pivot[0], f.wall_y - 0.012, pivot[2]),
              quat=[np.sqrt(0.5), np.sqrt(0.5), 0, 0], **steel)  # fmt: skip

    # The spout, built at the layout's swivel angle: hub, arm, socket.
    swivel = layout.joint(SWIVEL)
    T_spout = make_T(Rotation.from_rotvec([0, 0, swivel.q0]).as_matrix(), hub)
    spout = spec.worldbody.add_body(name=SPOUT, pos=hub, quat=quat_wxyz(T_spout), gravcomp=1.0)
    add_joint(spout, swivel, T_spout)
    length = hub[1] - sink_centre(layout)[1]
    _cylinder(spout, f"{SPOUT}_hub", 0.018, 0.03, (0, 0, 0), mass=0.2, **steel)
    add_box(
        spout, f"{SPOUT}_arm", (0.012, length / 2, 0.012), (0, -length / 2, 0), mass=0.2, **steel
    )
    socket_half = (hub[2] - (layout.table_height_m + SOCKET_BOTTOM_M)) / 2
    _cylinder(spout, f"{SPOUT}_socket", SOCKET_RADIUS_M, socket_half,
              (0, -length, -socket_half), mass=0.1, **steel)  # fmt: skip
    spec.add_exclude(bodyname1=FAUCET, bodyname2=SPOUT)

    # The spray head, a child of the spout (their contacts are filtered: it sits in the socket).
    obj = layout.object(HEAD)
    T_rel = np.linalg.inv(T_spout) @ obj.T
    head = spout.add_body(name=HEAD, pos=T_rel[:3, 3], quat=quat_wxyz(T_rel), gravcomp=1.0)
    for name in HEAD_JOINTS:  # in declaration order: the pull nearest the spout
        add_joint(head, layout.joint(name), obj.T)
    teal = add_texture(spec, HEAD, mottled_texture(HEAD_RGB, seed + 1), 64, 2.0)
    grip = {"friction": [1.0, 0.01, 0.001], "condim": 4}
    _cylinder(head, f"{HEAD}_body", HEAD_RADIUS_M, HEAD_HALF_LENGTH_M, (0, 0, 0),
              material=teal, mass=0.12, **grip)  # fmt: skip
    _cylinder(head, f"{HEAD}_nozzle", NOZZLE_RADIUS_M, 0.008,
              (0, 0, NOZZLE_LOCAL[2] + 0.008), material=teal, mass=0.03)  # fmt: skip

    # The valve lever: from its pivot on the wall towards the operator.
    obj = layout.object(HANDLE)
    lever = spec.worldbody.add_body(name=HANDLE, pos=obj.T[:3, 3], quat=quat_wxyz(obj.T),
                                    gravcomp=1.0)  # fmt: skip
    add_joint(lever, layout.joint(VALVE), obj.T)
    red = add_texture(spec, HANDLE, mottled_texture(HANDLE_RGB, seed + 2), 64, 2.0)
    half = (LEVER_HALF_M[0], LEVER_LENGTH_M / 2 - 0.006, LEVER_HALF_M[1])
    add_box(lever, f"{HANDLE}_lever", half, (0, -0.006, 0), mass=0.03, material=red, **grip)
    spec.add_exclude(bodyname1=FAUCET, bodyname2=HANDLE)


def _add_pot(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """The terracotta pot on its free joint, soil and flowers (the flowers are drawn only:
    the nozzle hovers over them)."""
    obj = layout.object(POT)
    body = spec.worldbody.add_body(name=POT, pos=obj.T[:3, 3], quat=quat_wxyz(obj.T))
    body.add_freejoint(name=f"{POT}_joint")
    clay = add_texture(spec, POT, mottled_texture(POT_RGB, layout.texture_seed + 3), 64, 2.0)
    _cylinder(body, f"{POT}_body", POT_RADIUS_M, POT_HEIGHT_M / 2, (0, 0, 0), material=clay,
              mass=0.6)  # fmt: skip
    drawn = {"contype": 0, "conaffinity": 0, "mass": 0.0}
    top = POT_HEIGHT_M / 2
    _cylinder(body, f"{POT}_soil", POT_RADIUS_M - 0.005, 0.002, (0, 0, top + 0.001),
              rgba=[*SOIL_RGB, 1.0], **drawn)  # fmt: skip
    rng = np.random.default_rng(layout.texture_seed + 4)
    for k in range(5):
        r, a = rng.uniform(0.0, 0.028), rng.uniform(0, 2 * np.pi)
        x, y, z = r * np.cos(a), r * np.sin(a), top + rng.uniform(0.008, 0.018)
        body.add_geom(name=f"{POT}_leaf_{k}", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                      size=[0.012, 0.006, 0.003], pos=[x, y, top + 0.004],
                      quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], rgba=[*LEAF_RGB, 1.0],
                      **drawn)  # fmt: skip
        body.add_geom(name=f"{POT}_flower_{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                      size=[0.008, 0, 0], pos=[x, y, z],
                      rgba=[*FLOWER_RGBS[k % len(FLOWER_RGBS)], 1.0], **drawn)  # fmt: skip


def add_objects(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """The sink and counter, the faucet with its spray head and valve lever, the pot."""
    _add_sink(spec, layout)
    _add_faucet(spec, layout)
    _add_pot(spec, layout)


def add_grasp_proxies(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    """None: the head's cylinder and the lever's box hold in a parallel grasp as they are."""


# --- The synthetic human ----------------------------------------------------------------------


class WaterHandParams(BaseModel):
    """The two hands' grasps and timing (the rest of their variability is `HandParams`')."""

    head_grasp_below_m: tuple[float, float] = (0.03, 0.045)  # the pinch under the socket
    head_pitch_deg: tuple[float, float] = (15.0, 35.0)  # the fingers' lean below level
    approach_back_m: tuple[float, float] = (0.06, 0.10)  # the pre-grasp before each part
    nozzle_height_m: tuple[float, float] = (0.035, 0.045)  # D.2: 3-5 cm above the pot
    nozzle_off_axis_m: float = 0.008  # how far from the pot's axis the nozzle is held
    pull_speed_mps: tuple[float, float] = (0.07, 0.10)
    lever_grasp_m: tuple[float, float] = (0.065, 0.078)  # the pinch's distance from the pivot
    lever_pitch_deg: tuple[float, float] = (45.0, 65.0)
    flick_rad: tuple[float, float] = (0.42, 0.56)  # D.2: the tip 3-5 cm to the right
    flick_s: tuple[float, float] = (0.35, 0.6)
    ready_delay_s: tuple[float, float] = (0.3, 0.7)  # the right waits this long after the left
    water_s: tuple[float, float] = (2.4, 3.2)  # both hold while the water runs (2 s check)


def _nozzle_target(layout: SceneLayout, height_m: float) -> np.ndarray:
    """(3,) the point `height_m` above the pot's rim centre (D.2: the nozzle's place)."""
    pot = layout.object(POT).T
    return pot[:3, 3] + np.array([0.0, 0.0, POT_HEIGHT_M / 2 + height_m])


def _lever_point(layout: SceneLayout, angle: np.ndarray | float, radius_m: float) -> np.ndarray:
    """(..., 3) the point on the lever's axis `radius_m` from its pivot, the valve at `angle`."""
    a = np.asarray(angle, dtype=np.float64)
    pivot = np.asarray(layout.joint(VALVE).anchor_world)
    return pivot + radius_m * np.stack([np.sin(a), -np.cos(a), np.zeros_like(a)], axis=-1)


def _rotz(a: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, 0.0, a]).as_matrix()


def script(
    layout: SceneLayout, rng: np.random.Generator, params: DemoParams | None = None
) -> Demonstration:
    """One Water Flowers demonstration with D.2's strict ordering: the left hand grasps the
    spray head, pulls it down and holds the nozzle above the pot, pointing down; the right
    hand, which has come to a pre-grasp above the valve lever and waited there, grasps the
    lever once the left is in place and flicks it open. Both hold while the water runs; then
    the right lets go, and the left guides the head back into its socket and lets go."""
    p, wp = params or DemoParams(), WaterHandParams()
    tl, hp = p.timeline, p.hand
    counter = counter_height(layout)
    head_T = layout.object(HEAD).T
    focus = sink_centre(layout) + np.array([0.05, 0.0, SINK_DEPTH_M])
    head = walk_in_and_sweep(focus, counter, rng, tl)
    speed = uniform(rng, hp.speed_scale)
    left = HandScript(head, counter, rng, hp, speed, side="left")
    right = HandScript(head, counter, rng, hp, speed)

    # The left's grasp: fingers towards the wall and a little down, thumb right of the index.
    below = uniform(rng, wp.head_grasp_below_m)
    grasp = head_T[:3, 3].copy()
    grasp[2] = layout.table_height_m + SOCKET_BOTTOM_M - below
    lean = np.deg2rad(uniform(rng, wp.head_pitch_deg))
    fingers = _rotz(rng.normal(0.0, 0.15)) @ np.array([0.0, np.cos(lean), -np.sin(lean)])
    R_head = pinch_rotation(np.array([-1.0, 0.0, 0.0]), fingers)
    head_opening = opening_for_tip_distance(2 * HEAD_RADIUS_M * uniform(rng, hp.squeeze))
    pre = grasp - uniform(rng, wp.approach_back_m) * fingers

    left.rest(head.t_manip_s)
    right.rest(head.t_manip_s)
    left.pause(rng.uniform(0.0, 0.3))
    left.move(left.via_in_front_of_table(pre, 0.2), turn_between(left.R_rest, R_head, 0.6),
              0.9, 0.35, 0.7)  # fmt: skip
    left.move(pre, R_head, 1.0, 0.3, 0.5)
    left.move(grasp, R_head, head_opening + 0.3, 0.1, 0.5)
    t_attach_left = left.pause(rng.uniform(0.35, 0.6) / speed, head_opening)
    # Pull straight down to the nozzle's height, then over the pot.
    nozzle = _nozzle_target(layout, uniform(rng, wp.nozzle_height_m))
    nozzle[:2] += rng.uniform(-wp.nozzle_off_axis_m, wp.nozzle_off_axis_m, 2)
    pinch_to_nozzle = grasp - (head_T[:3, 3] + head_T[:3, :3] @ NOZZLE_LOCAL)
    pull_speed = uniform(rng, wp.pull_speed_mps)
    left.move(np.array([*grasp[:2], nozzle[2] + pinch_to_nozzle[2]]), R_head, head_opening,
              pull_speed, 1.0)  # fmt: skip
    left.move(nozzle + pinch_to_nozzle, R_head, head_opening, 0.8 * pull_speed, 0.8)
    t_left_ready = left.pause(rng.uniform(0.2, 0.4))

    # The right: to a pre-grasp above the lever early, wait there in view, then grasp and flick.
    radius = uniform(rng, wp.lever_grasp_m)
    tilt = np.deg2rad(uniform(rng, wp.lever_pitch_deg))
    lever_fingers = np.array([0.0, np.cos(tilt), -np.sin(tilt)])
    R_lever = pinch_rotation(np.array([1.0, 0.0, 0.0]), lever_fingers)
    lever = _lever_point(layout, 0.0, radius)
    lever_pre = lever - uniform(rng, wp.approach_back_m) * lever_fingers
    lever_opening = opening_for_tip_distance(2 * LEVER_HALF_M[0] * uniform(rng, hp.squeeze))
    right.pause(rng.uniform(0.6, 1.2))
    right.move(right.via_in_front_of_table(lever_pre, 0.2),
               turn_between(right.R_rest, R_lever, 0.6), 0.9, 0.35, 0.7)  # fmt: skip
    right.move(lever_pre, R_lever, 1.0, 0.3, 0.5)
    right.pause(max(0.3, t_left_ready + uniform(rng, wp.ready_delay_s) - right.t))  # waits
    right.move(lever, R_lever, lever_opening + 0.3, 0.1, 0.5)
    t_attach_right = right.pause(rng.uniform(0.3, 0.5) / speed, lever_opening)
    flick, flick_s = uniform(rng, wp.flick_rad), uniform(rng, wp.flick_s)
    steps = np.linspace(0.0, flick, 7)[1:]
    for a in steps:
        right.key(flick_s / len(steps), _lever_point(layout, a, radius), _rotz(a) @ R_lever,
                  lever_opening, linear=True)  # fmt: skip
    t_detach_right = right.pause(uniform(rng, wp.water_s))
    right.pause(rng.uniform(0.3, 0.5) / speed, 1.0)
    end = right.keys[-1].T_world_pinch
    right.move(end[:3, 3] - 0.08 * end[:3, 1], end[:3, :3], 1.0, 0.15, 0.5)
    right.move(right.rest_pos, right.R_rest, hp.rest_opening, 0.35, 0.8)

    # The left holds until the right has let go, then returns the head and lets go.
    left.pause(max(0.2, t_detach_right + 0.3 - left.t))
    left.move(np.array([*grasp[:2], nozzle[2] + pinch_to_nozzle[2]]), R_head, head_opening,
              0.8 * pull_speed, 0.8)  # fmt: skip
    home = grasp - np.array([0.0, 0.0, 0.004])  # just short of the socket's stop
    left.move(home, R_head, head_opening, pull_speed, 1.0)
    t_detach_left = left.pause(0.2)
    left.pause(rng.uniform(0.3, 0.5) / speed, 1.0)
    back = left.keys[-1].T_world_pinch[:3, 3] - 0.08 * fingers
    left.move(back, R_head, 1.0, 0.15, 0.5)
    left.move(left.rest_pos, left.R_rest, hp.rest_opening, 0.35, 0.8)

    # The hand moves the head on its hose's slides; it holds it pointing down (no tilt).
    head_drives = tuple(JointDrive(j, t_attach_left, t_detach_left) for j in (PULL, HOSE_X, HOSE_Y))
    second = SecondHand(left, HEAD, t_attach_left, t_detach_left, head_drives)
    drives = (JointDrive(VALVE, t_attach_right, t_detach_right),)
    return finish_demonstration(
        layout, head, right, HANDLE, t_attach_right, t_detach_right, tl, drives=drives,
        left=second,
    )  # fmt: skip


# --- The scripted oracle ----------------------------------------------------------------------


class OracleParams(BaseModel):
    """Both arms' scripted motions; the perturbations a test sets are marked."""

    motion: OracleMotion = Field(default_factory=lambda: OracleMotion(turn_radps=0.6))
    # The pull and the carry: slow enough that the head's springs do not jerk it in the grasp.
    pull_motion: OracleMotion = Field(
        default_factory=lambda: OracleMotion(speed_mps=0.1, turn_radps=0.6)
    )
    head_grasp_below_m: float = 0.035  # the fingertips under the socket's mouth
    head_pitches_deg: tuple[float, ...] = (30.0, 45.0, 15.0, 60.0)  # tried until reachable
    approach_back_m: float = 0.07  # the pre-grasps, back along the fingers
    nozzle_height_m: float = 0.04  # D.2: 3-5 cm above the pot
    pot_offset_m: tuple[float, float] = (0.0, 0.0)  # a test's miss: the nozzle off the pot
    head_tilt_deg: float = 0.0  # a test's miss: the head held tilted, rolled about the fingers
    lever_grasp_m: float = 0.072  # the fingertips from the lever's pivot
    lever_pitches_deg: tuple[float, ...] = (55.0, 45.0, 65.0, 35.0)
    flick_rad: float = 0.52  # past the open detent (0.5 rad), short of the stop
    wait_for_left: bool = True  # False: a test's right arm that opens the valve at once
    dwell_s: float = 0.8
    phase_timeout_s: float = 6.0


def _ee_rotation(fingers_xy: np.ndarray, pitch_rad: float, jaw_sign: float) -> np.ndarray:
    """R_world_ee with the fingers along the horizontal `fingers_xy` pitched down by
    `pitch_rad`, the jaws level across them (x = jaw, y = fingers, z = x × y)."""
    h = np.array([fingers_xy[0], fingers_xy[1], 0.0]) / np.linalg.norm(fingers_xy)
    fingers = np.cos(pitch_rad) * h - np.sin(pitch_rad) * np.array([0.0, 0.0, 1.0])
    jaw = jaw_sign * np.cross(h, [0.0, 0.0, 1.0])
    return np.stack([jaw, fingers, np.cross(jaw, fingers)], axis=-1)


class _ArmOracle(StepOracle):
    """A `StepOracle` that drives the arm `arm` of a bimanual task, not the spec's first."""

    arm: str

    def reset(self, env: RobotEnv) -> None:
        super().reset(env)
        self.side, self.ik = HANDS.index(self.arm), env.ik[self.arm]

    def _pick_rotation(self, pitches_deg, fingers_xy, poses, R_now: np.ndarray) -> np.ndarray:
        """The first of the pitches at which every pose `poses(R)` is reachable; of the two
        symmetric jaw directions, the one nearer the arm's rotation `R_now` first (the other
        can take the wrist past its joint limit on the way)."""
        signs = sorted(
            (-1.0, 1.0),
            key=lambda s: rotation_angle(R_now, _ee_rotation(fingers_xy, 0.0, s)),
        )
        for pitch in pitches_deg:
            for sign in signs:
                R = _ee_rotation(fingers_xy, np.deg2rad(pitch), sign)
                if self._reachable(poses(R)):
                    return R
        return _ee_rotation(fingers_xy, np.deg2rad(pitches_deg[0]), signs[0])


class SprayHeadOracle(_ArmOracle):
    """Left arm: in front of the head -> fingers around it below the socket -> close -> pull
    straight down to the nozzle's height -> over the pot -> hold (`done`), reading the true
    head and pot poses every plan."""

    arm = "left"
    steps = ("front", "approach", "close", "pull", "carry", "done")
    closed_steps = frozenset({"close", "pull", "carry", "done"})
    hold_after = frozenset({"approach"})

    def reset(self, env: RobotEnv) -> None:
        super().reset(env)
        self._R: np.ndarray | None = None
        self._T_head_grasped: np.ndarray | None = None  # the head's pose when the grasp closed

    def _head(self) -> np.ndarray:
        return self.env.object_poses_world()[HEAD]

    def _grasp_point(self, T_head: np.ndarray) -> np.ndarray:
        below = HEAD_HALF_LENGTH_M - HEAD_IN_SOCKET_M - self.params.head_grasp_below_m
        return T_head[:3, :3] @ np.array([0.0, 0.0, below]) + T_head[:3, 3]

    def _front(self, R: np.ndarray, grasp: np.ndarray) -> np.ndarray:
        """The pre-grasp: back from the grasp along the fingers."""
        return make_T(R, grasp - self.params.approach_back_m * R[:, 1])

    def _head_goal(self, name: str) -> np.ndarray:
        """Where the head should be at the end of the pull or the carry."""
        p, T0 = self.params, self._T_head_grasped
        T_pot = self.env.object_poses_world()[POT]
        nozzle = T_pot[:3, :3] @ [0.0, 0.0, POT_HEIGHT_M / 2 + p.nozzle_height_m] + T_pot[:3, 3]
        xy = T0[:2, 3] if name == "pull" else nozzle[:2] + np.asarray(p.pot_offset_m)
        R = T0[:3, :3]
        if name != "pull":  # rolled about the fingers, the pads hold the head as it turns
            axis = np.array([*self._R[:2, 1], 0.0]) / np.linalg.norm(self._R[:2, 1])
            R = Rotation.from_rotvec(np.deg2rad(p.head_tilt_deg) * axis).as_matrix() @ R
        return make_T(R, np.array([*xy, nozzle[2] - NOZZLE_LOCAL[2]]))

    def _goal(self, name: str, T_world_ee: np.ndarray) -> np.ndarray:
        p = self.params
        T_head = self._head()
        grasp = self._grasp_point(T_head)
        if self._R is None:
            fingers = grasp[:2] - self.env.robot.arms[self.arm].T_world_base[:2, 3]
            self._R = self._pick_rotation(
                p.head_pitches_deg,
                fingers,
                lambda R: [make_T(R, grasp), self._front(R, grasp)],
                T_world_ee[:3, :3],
            )
        if name == "front":
            return self._front(self._R, grasp)
        if name == "approach":
            return make_T(self._R, grasp)
        if name == "close":
            return self._hold
        # The EE's goal from the head's place in the grasp now: a head that creeps in the
        # fingers (its spring pulls it back up) still arrives where it should.
        return self._head_goal(name) @ np.linalg.inv(T_head) @ T_world_ee

    def _on_done(self, name: str, T_world_ee: np.ndarray) -> None:
        if name == "close":
            self._T_head_grasped = self._head()

    def _motion(self, name: str) -> OracleMotion:
        return self.params.pull_motion if name in ("pull", "carry", "done") else self.params.motion

    @property
    def ready(self) -> bool:
        """The left holds the nozzle over the pot (the check's test): the right arm may open
        the valve (D.2's ordering); a left arm that timed out of its steps is not ready."""
        return self.phase == "done" and WaterFlowersCheck().over_pot(water_snapshot(self.env))


class ValveOracle(_ArmOracle):
    """Right arm: to a pre-grasp above the lever -> wait there until the left arm is in place
    -> fingers around the lever -> close -> flick it to the right along its circle -> hold."""

    arm = "right"
    steps = ("pre", "wait", "descend", "close", "flick", "done")
    closed_steps = frozenset({"close", "flick", "done"})
    hold_after = frozenset({"descend"})

    def __init__(self, params: OracleParams, partner_ready) -> None:
        super().__init__(params)
        self.partner_ready = partner_ready

    def reset(self, env: RobotEnv) -> None:
        super().reset(env)
        self._R0: np.ndarray | None = None  # the grasp's rotation with the valve closed

    def _pose(self, angle: float, R_now: np.ndarray) -> np.ndarray:
        """The grasp pose on the lever at a valve angle: it turns with the lever."""
        p, layout = self.params, self.env.robot.layout
        if self._R0 is None:
            points = [_lever_point(layout, a, p.lever_grasp_m) for a in (0.0, p.flick_rad)]
            self._R0 = self._pick_rotation(
                p.lever_pitches_deg, np.array([0.0, 1.0]),
                lambda R: [make_T(R, points[0] - p.approach_back_m * R[:, 1]), make_T(R, points[0]),
                           make_T(_rotz(p.flick_rad) @ R, points[1])],
                R_now,
            )  # fmt: skip
        return make_T(_rotz(angle) @ self._R0, _lever_point(layout, angle, p.lever_grasp_m))

    def _goal(self, name: str, T_world_ee: np.ndarray) -> np.ndarray:
        p = self.params
        angle = self.env.joint_positions()[VALVE]
        R_now = T_world_ee[:3, :3]
        if name in ("pre", "wait"):
            T = self._pose(angle, R_now)
            return make_T(T[:3, :3], T[:3, 3] - p.approach_back_m * T[:3, 1])
        if name == "descend":
            return self._pose(angle, R_now)
        if name == "close":
            return self._hold
        return self._pose(p.flick_rad, R_now)

    def _finished(self, name: str, T_world_ee, goal, elapsed: float) -> bool:
        if name == "wait":
            return not self.params.wait_for_left or self.partner_ready()
        if name == "flick":
            valve = self.env.joint_positions()[VALVE]
            return valve >= self.params.flick_rad - 0.04 or elapsed > self.params.phase_timeout_s
        return super()._finished(name, T_world_ee, goal, elapsed)


class WaterFlowersOracle:
    """Both arms through one bimanual chunk: each arm's step machine plans its own half, the
    right's waiting for the left's (D.2's strict ordering)."""

    def __init__(self, params: OracleParams | None = None) -> None:
        p = params or OracleParams()
        self.left = SprayHeadOracle(p)
        self.right = ValveOracle(p, lambda: self.left.ready)

    @property
    def phase(self) -> str:
        return f"{self.left.phase}/{self.right.phase}"

    @property
    def closing(self) -> bool:
        return self.left.closing or self.right.closing

    def reset(self, env: RobotEnv) -> None:
        self.left.reset(env)
        self.right.reset(env)

    def plan(self, obs: RobotObservation) -> ScriptedChunk:
        left, right = self.left.plan(obs), self.right.plan(obs)
        positions, rotations, grasp = (
            left.positions.copy(),
            left.rotations.copy(),
            left.grasp.copy(),
        )
        positions[:, 1], rotations[:, 1], grasp[:, 1] = (
            right.positions[:, 1], right.rotations[:, 1], right.grasp[:, 1]
        )  # fmt: skip
        return ScriptedChunk(positions, rotations, grasp, np.ones(2, dtype=bool))


# --- Success ----------------------------------------------------------------------------------

FAILURE_MODES = (
    "left_head_not_pulled",  # left (a): the spray head not grasped, or not pulled down
    "left_head_slipped",  # left (b): it slipped out during the pull or the transport
    "left_not_above_pot",  # left (c): the nozzle never held 3-5 cm over the pot, pointing down
    "right_handle_not_grasped",  # right (a)
    "right_valve_not_opened",  # right (b): not flicked far enough, or slipped before it opened
    "valve_opened_early",  # ordering: the valve opened before the nozzle was over the pot
)


@dataclass(frozen=True)
class WaterSnapshot:
    """Both grasps, the spray head's nozzle against the pot, and the valve at one cycle."""

    time_s: float
    left_holding: bool  # commanded closed and both fingers on the spray head
    right_holding: bool  # ... on the valve handle
    pull_m: float  # the head's pull-out from its socket
    nozzle_off_axis_m: float  # the nozzle's horizontal distance from the pot's axis
    nozzle_height_m: float  # the nozzle above the pot's rim
    nozzle_tilt_rad: float  # the nozzle's direction from straight down
    valve_rad: float  # the handle's angle (positive: its tip to the right)


def water_snapshot(env: RobotEnv) -> WaterSnapshot:
    """The check's measurements in the current state (true poses and joints: privileged)."""
    poses, q = env.object_poses_world(), env.joint_positions()
    T_head, T_pot = poses[HEAD], poses[POT]
    nozzle = T_head[:3, :3] @ NOZZLE_LOCAL + T_head[:3, 3]
    rim = T_pot[:3, :3] @ np.array([0.0, 0.0, POT_HEIGHT_M / 2]) + T_pot[:3, 3]
    return WaterSnapshot(
        time_s=float(env.data.time),
        left_holding=gripper_holds(env, "left", HEAD),
        right_holding=gripper_holds(env, "right", HANDLE),
        pull_m=q[PULL],
        nozzle_off_axis_m=float(np.linalg.norm(nozzle[:2] - rim[:2])),
        nozzle_height_m=float(nozzle[2] - rim[2]),
        nozzle_tilt_rad=float(np.arccos(np.clip(T_head[2, 2], -1.0, 1.0))),
        valve_rad=q[VALVE],
    )


class WaterFlowersParams(BaseModel):
    """Appendix D.2's success, in numbers."""

    nozzle_height_m: tuple[float, float] = (0.03, 0.05)  # 3-5 cm above the pot
    off_axis_m: float = Field(0.03, gt=0)  # "directly above": within 2/3 of the pot's radius
    tilt_deg: float = Field(20.0, gt=0)  # pointing down within 20 degrees
    hold_s: float = Field(2.0, gt=0)  # held, with the valve open, this long
    pulled_m: float = Field(0.08, gt=0)  # the head counts as pulled down past this
    valve_open_rad: float = VALVE_OPEN_RAD  # the tip 3 cm to the right
    slip_cycles: int = Field(3, ge=1)  # cycles without a held part before a slip counts


class WaterFlowersCheck:
    """Succeeds when the left arm holds the nozzle 3-5 cm above the pot's centre, pointing
    down within 20 degrees, while the valve is open, for 2 s (D.2).

    Decided at once: `left_head_slipped` (the head held, then lost before success),
    `right_valve_not_opened` when the right loses the handle before the valve opened, and
    `valve_opened_early` (the valve opened while the nozzle was not over the pot). At the time
    limit, the first failure in the task's order: the head not grasped or not pulled down, the
    nozzle not over the pot at the end (the right waits for it), the handle not grasped, the
    valve not open (or closed again) long enough. Every verdict records the pull, the valve's
    largest angle and the nozzle's last offsets."""

    def __init__(self, params: WaterFlowersParams | None = None) -> None:
        self.params = params or WaterFlowersParams()
        self.left_grasped = self.right_grasped = self.valve_opened = False
        self.max_pull_m = self.max_valve_rad = 0.0
        self._lost = {"left": 0, "right": 0}
        self._since: float | None = None  # when the current over-the-pot, valve-open hold began
        self.last: WaterSnapshot | None = None

    def step(self, env: RobotEnv) -> Outcome | None:
        return self.update(water_snapshot(env))

    def over_pot(self, s: WaterSnapshot) -> bool:
        p = self.params
        low, high = p.nozzle_height_m
        return (
            s.left_holding
            and s.nozzle_off_axis_m <= p.off_axis_m
            and low <= s.nozzle_height_m <= high
            and s.nozzle_tilt_rad <= np.deg2rad(p.tilt_deg)
        )

    def update(self, s: WaterSnapshot) -> Outcome | None:
        """An outcome once the episode is decided, else None (tests call it with snapshots)."""
        p = self.params
        self.last = s
        self.max_valve_rad = max(self.max_valve_rad, s.valve_rad)
        over, opened = self.over_pot(s), s.valve_rad >= p.valve_open_rad
        if s.left_holding:
            self.left_grasped, self._lost["left"] = True, 0
            self.max_pull_m = max(self.max_pull_m, s.pull_m)
        elif self.left_grasped:
            self._lost["left"] += 1
            if self._lost["left"] >= p.slip_cycles:
                return self._verdict("left_head_slipped")
        if s.right_holding:
            self.right_grasped, self._lost["right"] = True, 0
        elif self.right_grasped and not self.valve_opened:
            self._lost["right"] += 1
            if self._lost["right"] >= p.slip_cycles:
                return self._verdict("right_valve_not_opened", right_slipped=1.0)
        if opened and not self.valve_opened:
            self.valve_opened = True
            if not over:
                return self._verdict("valve_opened_early")
        if not (over and opened):
            self._since = None
            return None
        if self._since is None:
            self._since = s.time_s
        return self._verdict(None) if s.time_s - self._since >= p.hold_s - 1e-9 else None

    def _verdict(self, mode: str | None, right_slipped: float = 0.0) -> Outcome:
        s = self.last
        details = {
            "pull_m": self.max_pull_m,
            "valve_deg": float(np.rad2deg(self.max_valve_rad)),
            "nozzle_off_axis_m": s.nozzle_off_axis_m if s else float("nan"),
            "nozzle_height_m": s.nozzle_height_m if s else float("nan"),
            "nozzle_tilt_deg": float(np.rad2deg(s.nozzle_tilt_rad)) if s else float("nan"),
            "right_slipped": right_slipped,
        }
        return Outcome(mode is None, mode, s.time_s if s else 0.0, details)

    def finish(self) -> Outcome:
        p = self.params
        if not self.left_grasped or self.max_pull_m < p.pulled_m:
            return self._verdict("left_head_not_pulled")
        if not self.over_pot(self.last):  # the right may well be waiting for it
            return self._verdict("left_not_above_pot")
        if not self.right_grasped:
            return self._verdict("right_handle_not_grasped")
        return self._verdict("right_valve_not_opened")


TASK = SimTask(
    spec=WATER_FLOWERS,
    sample_layout=sample_layout,
    add_objects=add_objects,
    add_grasp_proxies=add_grasp_proxies,
    script=script,
    make_oracle=WaterFlowersOracle,
    make_check=WaterFlowersCheck,
    failure_modes=FAILURE_MODES,
    # The pot is the only free object; a rescaled spray head or lever (section 4.3's novel
    # instance) would not fit its socket or hinge, which the scene does not model.
    conditions=tuple(c for c in CONDITIONS if c != "novel_object"),
    # Each arm starts above its own part, moved down and towards the operator, clear of the
    # spout and its socket above the head (an arm that starts in them turns the faucet).
    start_offset_m=(0.0, -0.14, -0.08),
    start_above={"left": HEAD, "right": HANDLE},
)
