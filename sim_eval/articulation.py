"""Articulated parts of a task scene (DESIGN.md 10; issues 31 and 32): bodies on hinge or slide
joints with limits, springs, damping and friction, declared in the layout so that every generic
module finds them without naming a task.

A task declares its joints in `SceneLayout.joints` and builds the bodies in its `add_objects`,
giving each moving body its joint with `add_joint` (and `couple` for a joint that follows
another, e.g. a table top that a crank raises). The rest reads the declaration: the human
demonstration drives a joint with the hand (`sim_eval.demonstration.JointDrive`) and poses the
part with `chain_motion`; the head camera sets the joints' positions; the synthetic ground truth
records them per frame (`<joint>_q`); the robot environment exposes them to the success check
and the oracle (`RobotEnv.joint_positions`, never the policy's inputs); the MCAP log carries
them on `/ground_truth/joints`. A scene without joints writes nothing new anywhere.

Positions are the MuJoCo joint's: radians for a hinge (positive = right-handed about the
axis), metres for a slide; `q0` is the layout's, so a hinge's value is an absolute angle.
A body may carry several joints (a hose's slides); `chain_motion` composes them in declaration
order. A part on a moving part (Water Flowers' spray head on its swivelling spout) is simulated
as such on the robot; the human side keeps the parent part at its layout position.
A joint may have detents (`detents`): positions it clicks into, by a torque the robot
environment applies every physics step (`detent_force`); MuJoCo has no detent of its own.
"""

from __future__ import annotations

from typing import Literal

import mujoco
import numpy as np
from pydantic import BaseModel, Field, SerializerFunctionWrapHandler, model_serializer
from scipy.spatial.transform import Rotation

from schemas.geometry import invert_T, make_T

Vec3 = tuple[float, float, float]


class ArticulatedJoint(BaseModel):
    """One joint of an articulated part, at the layout's configuration, in world terms."""

    name: str  # the MuJoCo joint's name
    kind: Literal["hinge", "slide"]
    body: str  # the MuJoCo body it moves
    object: str | None = None  # the layout object that body is (None: a part that is no entity)
    axis_world: Vec3  # unit axis; a hinge turns right-handed about it, a slide moves along it
    anchor_world: Vec3 = (0.0, 0.0, 0.0)  # a point on a hinge's axis
    q0: float = 0.0  # the joint's position in the layout
    range: tuple[float, float] | None = None  # limits; None: unlimited
    stiffness: float = Field(0.0, ge=0)  # a spring towards `springref` (N m/rad or N/m)
    springref: float | None = None  # None: q0
    damping: float = Field(0.0, ge=0)
    frictionloss: float = Field(0.0, ge=0)  # dry friction: the part stays where it is let go
    armature: float = Field(0.0, ge=0)
    # A coupled joint: q - q0 = ratio * (q_leader - q0_leader), an equality constraint on the
    # robot and the same relation on the human side (a crank's gear raising a table top).
    follows: str | None = None
    ratio: float = 0.0
    # Detents: positions the part clicks into. Within `detent_width` of one, a force of up to
    # `detent_force` (N m or N) pulls it there; further away, none.
    detents: tuple[float, ...] = ()
    detent_force: float = Field(0.0, ge=0)
    detent_width: float = Field(0.05, gt=0)

    @model_serializer(mode="wrap")
    def _without_detents_as_before(self, handler: SerializerFunctionWrapHandler) -> dict:
        """A joint without detents serialises as before they existed (scene.json, records)."""
        data = handler(self)
        if not self.detents:
            for key in ("detents", "detent_force", "detent_width"):
                data.pop(key, None)
        return data


def detent_force(joint: ArticulatedJoint, q: float) -> float:
    """The generalised force the detents put on the joint at position `q`: the derivative of a
    Gaussian well at each detent, peaking at `detent_force` one width either side of it."""
    x = (q - np.asarray(joint.detents)) / joint.detent_width
    return float(-joint.detent_force * np.sum(x * np.exp(0.5 * (1.0 - x**2))))


def add_joint(body: mujoco.MjsBody, joint: ArticulatedJoint, T_world_body: np.ndarray) -> None:
    """Give `body` (built at `T_world_body`, the layout's configuration) its joint: the axis
    and anchor go into the body frame, `q0` becomes the joint's reference so that the body
    stands where it was built."""
    T_body_world = invert_T(T_world_body)
    hinge = joint.kind == "hinge"
    j = body.add_joint(
        name=joint.name,
        type=mujoco.mjtJoint.mjJNT_HINGE if hinge else mujoco.mjtJoint.mjJNT_SLIDE,
        axis=(T_body_world[:3, :3] @ np.asarray(joint.axis_world)).tolist(),
        pos=(T_body_world[:3, :3] @ np.asarray(joint.anchor_world) + T_body_world[:3, 3]).tolist(),
        stiffness=joint.stiffness,
        damping=joint.damping,
        frictionloss=joint.frictionloss,
        armature=joint.armature,
    )
    # A hinge's angles go in the compiler's unit: an MjSpec reads degrees by default.
    unit = np.rad2deg(1.0) if hinge and j.compiler.degree else 1.0
    j.ref = joint.q0 * unit
    j.springref = (joint.q0 if joint.springref is None else joint.springref) * unit
    if joint.range is not None:
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.range = [joint.range[0] * unit, joint.range[1] * unit]


def couple(spec: mujoco.MjSpec, joint: ArticulatedJoint) -> None:
    """The equality constraint of a joint that follows another (`ArticulatedJoint.follows`);
    MuJoCo's joint polynomial is about both joints' reference positions, as `ratio` is."""
    data = np.zeros(mujoco.mjNEQDATA)
    data[1] = joint.ratio
    spec.add_equality(
        type=mujoco.mjtEq.mjEQ_JOINT, name1=joint.name, name2=joint.follows, data=data.tolist()
    )


def coupled_positions(
    joints: list[ArticulatedJoint], driven: dict[str, np.ndarray], n: int
) -> dict[str, np.ndarray]:
    """(n,) positions of every joint: `driven` ones as given, followers from their leaders,
    the rest at q0."""
    q = {j.name: np.asarray(driven[j.name]) for j in joints if j.name in driven}
    by_name = {j.name: j for j in joints}
    for j in joints:
        if j.name in q:
            continue
        if j.follows is None:
            q[j.name] = np.full(n, j.q0)
        else:
            leader = by_name[j.follows]
            lead = q.get(leader.name, np.full(n, leader.q0))
            q[j.name] = j.q0 + j.ratio * (lead - leader.q0)
    return q


def joint_motion(joint: ArticulatedJoint, q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) world transforms that move the body from the layout's configuration to the
    joint positions `q` (N,): a rotation about the hinge's axis line, or a shift along the
    slide's axis."""
    q = np.asarray(q, dtype=np.float64)
    axis = np.asarray(joint.axis_world)
    if joint.kind == "slide":
        return make_T(np.broadcast_to(np.eye(3), (len(q), 3, 3)), (q - joint.q0)[:, None] * axis)
    R = Rotation.from_rotvec((q - joint.q0)[:, None] * axis).as_matrix()
    c = np.asarray(joint.anchor_world)
    return make_T(R, c - R @ c)


def chain_motion(joints: list[ArticulatedJoint], q: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 4, 4) the world motion of a body carrying several joints, in declaration order
    (the product of exponentials in world terms: the first joint is nearest the world)."""
    motion = joint_motion(joints[0], q[joints[0].name])
    for joint in joints[1:]:
        motion = motion @ joint_motion(joint, q[joint.name])
    return motion


def hinge_angle(joint: ArticulatedJoint, points_world: np.ndarray) -> np.ndarray:
    """(N,) the unwrapped angle of points (N, 3) about a hinge's axis, right-handed, measured
    from the first point: how far a hand on the part has turned it."""
    axis = np.asarray(joint.axis_world)
    r = np.asarray(points_world) - np.asarray(joint.anchor_world)
    r = r - (r @ axis)[:, None] * axis
    ref = r[0] / np.linalg.norm(r[0])
    ortho = np.cross(axis, ref)
    return np.unwrap(np.arctan2(r @ ortho, r @ ref))
