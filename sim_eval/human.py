"""A kinematic human hand with the 21 Aria landmarks, and its capsule geometry for rendering.

The hand is driven by a pinch frame (the thumb-index tip midpoint and an orientation) and a
tip distance; everything else follows by forward kinematics, so the landmarks are the ground
truth the renderer draws. Landmark order is Aria's (DESIGN.md 4.2, schemas/constants.py):
0-4 fingertips (thumb..pinky), 5 wrist, 6-7 thumb MCP-equivalent and distal joint, 8-19
proximal/intermediate/distal joints of index..pinky, 20 palm centre.
"""

from __future__ import annotations

from functools import cache
from typing import Literal

import mujoco
import numpy as np
from pydantic import BaseModel

from schemas.constants import INDEX_TIP, NUM_HAND_LANDMARKS, PALM_CENTER, THUMB_TIP, WRIST
from schemas.geometry import gram_schmidt, make_T, transform_points

# Hand frame (right hand): origin at the wrist, +y towards the middle-finger knuckle, +x towards
# the thumb, +z out of the palm. The left hand is the mirror image (x negated).
_MCP = {  # knuckle (proximal landmark) positions, metres
    "index": (0.024, 0.086, 0.0),
    "middle": (0.003, 0.090, 0.0),
    "ring": (-0.017, 0.084, 0.0),
    "pinky": (-0.034, 0.074, 0.0),
}
_BONES = {  # proximal, intermediate, distal phalanx lengths
    "index": (0.040, 0.024, 0.021),
    "middle": (0.045, 0.028, 0.022),
    "ring": (0.042, 0.026, 0.021),
    "pinky": (0.033, 0.020, 0.019),
}
_SPLAY_DEG = {"index": 6.0, "middle": 0.0, "ring": -6.0, "pinky": -12.0}
# (proximal, intermediate, distal) landmark indices and the tip index, Aria order.
_FINGER_LANDMARKS = {
    "index": ((8, 9, 10), 1),
    "middle": ((11, 12, 13), 2),
    "ring": ((14, 15, 16), 3),
    "pinky": ((17, 18, 19), 4),
}
# Flexion (deg) at the three finger joints, open hand vs pinch; the index follows the pinch,
# the other fingers curl a little more than the index so they stay out of the way.
_FLEX_OPEN = np.array([8.0, 10.0, 6.0])
_FLEX_PINCH = {"index": (38.0, 42.0, 20.0), "other": (50.0, 65.0, 35.0)}
_THUMB_MCP = np.array([0.046, 0.050, 0.022])  # landmark 6
_THUMB_BONES = (0.033, 0.028)  # MCP -> distal joint (7) -> tip (0)
_THUMB_OPEN_TIP = np.array([0.085, 0.090, 0.045])
_PALM_CENTER = np.array([0.0, 0.045, 0.006])

# Capsule skeleton: pairs of landmarks (plus the palm) drawn as bones, with radii in metres.
SKELETON_BONES: tuple[tuple[int, int, float], ...] = (
    (6, 7, 0.0105),
    (7, 0, 0.0095),
    (8, 9, 0.0095),
    (9, 10, 0.0085),
    (10, 1, 0.0078),
    (11, 12, 0.0098),
    (12, 13, 0.0088),
    (13, 2, 0.0078),
    (14, 15, 0.0092),
    (15, 16, 0.0082),
    (16, 3, 0.0074),
    (17, 18, 0.0082),
    (18, 19, 0.0074),
    (19, 4, 0.0068),
    (5, 6, 0.014),
    (5, 8, 0.015),
    (5, 11, 0.016),
    (5, 14, 0.016),
    (5, 17, 0.015),
    (8, 11, 0.012),
    (11, 14, 0.012),
    (14, 17, 0.012),
    (6, 8, 0.012),
)
FOREARM_RADIUS = (0.026, 0.036)  # the forearm tapers: wrist half, elbow half
UPPER_ARM_RADIUS = 0.045
ARM_SEGMENTS = 3  # forearm (two tapering capsules) and upper arm
SKIN_RGBA = (0.87, 0.66, 0.55, 1.0)
RGB = tuple[float, float, float]


class Sleeve(BaseModel):
    """A sleeve over the arm from the shoulder: short (the upper arm), three-quarter (to the
    forearm's middle) or long (to the wrist)."""

    rgb: RGB
    length: Literal["short", "three_quarter", "long"]

    @property
    def segments(self) -> int:
        """How many of the arm's capsules (upper arm, forearm halves) it covers."""
        return {"short": 1, "three_quarter": 2, "long": 3}[self.length]


class Body(BaseModel):
    """The demonstrator's arm and colours. The defaults are the generator's fixed body, the
    one the arm prior of the visual stage (tasks/visual.py ArmPrior) was written for; the
    appearance presets (sim_eval/appearance.py) draw others."""

    upper_arm_m: float = 0.29
    forearm_m: float = 0.26
    # The right shoulder from the eye, in the torso frame (right, forward, up).
    shoulder_in_body_m: tuple[float, float, float] = (0.19, -0.06, -0.22)
    skin_rgb: RGB = SKIN_RGBA[:3]
    sleeve: Sleeve | None = None  # bare arms


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _two_link_ik(
    base: np.ndarray, target: np.ndarray, lengths: tuple[float, float], hint: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Middle joint and end point of a two-bone chain reaching for `target`, bending to `hint`."""
    l1, l2 = lengths
    d_vec = target - base
    dist = float(np.linalg.norm(d_vec))
    e = d_vec / max(dist, 1e-9)
    dist = float(np.clip(dist, abs(l1 - l2) + 1e-4, l1 + l2 - 1e-4))
    cos_a = (l1**2 + dist**2 - l2**2) / (2 * l1 * dist)
    perp = hint - np.dot(hint, e) * e
    perp /= max(float(np.linalg.norm(perp)), 1e-9)
    joint = base + l1 * (cos_a * e + np.sqrt(max(1 - cos_a**2, 0.0)) * perp)
    end = base + dist * e
    return joint, end


def _tips(landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return landmarks[THUMB_TIP], landmarks[INDEX_TIP]


OPENING_STEPS = 1000  # openings are quantised to 1/1000 (< 0.1 mm at the tips): cacheable


def hand_landmarks_local(opening: float, mirror: bool = False) -> np.ndarray:
    """(21, 3) landmarks in the hand frame for an opening in [0 pinched, 1 open]."""
    step = round(float(np.clip(opening, 0.0, 1.0)) * OPENING_STEPS)
    return _hand_landmarks_local(step, mirror).copy()


@cache
def _hand_landmarks_local(step: int, mirror: bool) -> np.ndarray:
    s = 1.0 - step / OPENING_STEPS  # 0 open .. 1 pinched
    lm = np.zeros((NUM_HAND_LANDMARKS, 3))
    lm[WRIST] = 0.0
    lm[PALM_CENTER] = _PALM_CENTER
    for finger, ((p, i, d), tip) in _FINGER_LANDMARKS.items():
        pinch = np.array(_FLEX_PINCH["index" if finger == "index" else "other"])
        flex = np.deg2rad(_FLEX_OPEN + s * (pinch - _FLEX_OPEN))
        splay = _rot_z(np.deg2rad(-_SPLAY_DEG[finger]))  # +splay leans towards the thumb (+x)
        points = [np.array(_MCP[finger])]
        angle = 0.0
        for bone, a in zip(_BONES[finger], flex, strict=True):
            angle += a
            # Flexion turns the finger from +y towards +z (into the palm).
            direction = splay @ _rot_x(angle) @ np.array([0.0, 1.0, 0.0])
            points.append(points[-1] + bone * direction)
        lm[[p, i, d, tip]] = points
    # The thumb reaches for a target that slides from its open position to the index tip.
    index_tip = lm[INDEX_TIP]
    toward_thumb = _THUMB_OPEN_TIP - index_tip
    closed_gap = 0.012  # tips stop short of touching: the object is between them
    target = index_tip + toward_thumb / np.linalg.norm(toward_thumb) * (
        closed_gap + (1 - s) * (np.linalg.norm(toward_thumb) - closed_gap)
    )
    joint, tip = _two_link_ik(_THUMB_MCP, target, _THUMB_BONES, hint=np.array([0.6, 0.0, -0.8]))
    lm[6], lm[7], lm[THUMB_TIP] = _THUMB_MCP, joint, tip
    if mirror:
        lm[:, 0] *= -1.0
    return lm


def opening_for_tip_distance(distance_m: float) -> float:
    """The opening whose thumb-index tip distance is closest to `distance_m`."""
    grid = np.linspace(0.0, 1.0, 101)
    dists = np.array([np.linalg.norm(np.subtract(*_tips(hand_landmarks_local(g)))) for g in grid])
    return float(grid[np.argmin(np.abs(dists - distance_m))])


def pinch_frame_local(opening: float, mirror: bool = False) -> np.ndarray:
    """(4, 4) T_hand_pinch: origin at the tip midpoint, x thumb tip -> index tip, y ~ fingers."""
    step = round(float(np.clip(opening, 0.0, 1.0)) * OPENING_STEPS)
    return _pinch_frame_local(step, mirror).copy()


@cache
def _pinch_frame_local(step: int, mirror: bool) -> np.ndarray:
    lm = _hand_landmarks_local(step, mirror)
    thumb, index = _tips(lm)
    R = gram_schmidt(index - thumb, lm[11] - lm[WRIST])
    return make_T(R, (thumb + index) / 2)


def landmarks_world(T_world_pinch: np.ndarray, opening: float, mirror: bool = False) -> np.ndarray:
    """(21, 3) world landmarks of a hand whose pinch frame sits at `T_world_pinch`."""
    T_world_hand = T_world_pinch @ np.linalg.inv(pinch_frame_local(opening, mirror))
    return transform_points(T_world_hand, hand_landmarks_local(opening, mirror))


# --- Rendering ---------------------------------------------------------------------------------


def add_hand_bodies(spec: mujoco.MjSpec, side: str, group: int = 2, body: Body = Body()) -> None:
    """Mocap capsules for one hand's bones, palm, forearm and upper arm (posed per frame), in
    the body's skin and sleeve colours.

    Geoms are named `hand_<side>_*` (the sleeve too: it is part of the arm's mask), live in
    geom group `group` (so renders can hide them) and have no collisions: the human is
    kinematic.
    """
    skin = [*body.skin_rgb, 1.0]
    count = len(SKELETON_BONES) + ARM_SEGMENTS
    sleeved = range(count - (body.sleeve.segments if body.sleeve else 0), count)
    for k in range(count):
        mocap = spec.worldbody.add_body(name=f"hand_{side}_bone_{k}", mocap=True)
        mocap.add_geom(
            name=f"hand_{side}_geom_{k}",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[0.01, 0.01, 0],
            rgba=[*body.sleeve.rgb, 1.0] if body.sleeve and k in sleeved else skin,
            group=group,
            contype=0,
            conaffinity=0,
        )
    palm = spec.worldbody.add_body(name=f"hand_{side}_palm", mocap=True)
    palm.add_geom(
        name=f"hand_{side}_geom_palm",
        type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        size=[0.04, 0.045, 0.014],
        rgba=skin,
        group=group,
        contype=0,
        conaffinity=0,
    )


def _capsule_pose(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre, wxyz quaternion (z along a->b) and half-length of a capsule from a to b."""
    d = b - a
    length = float(np.linalg.norm(d))
    z = d / max(length, 1e-9)
    quat = np.zeros(4)
    mujoco.mju_quatZ2Vec(quat, z)
    return (a + b) / 2, quat, length / 2


def pose_hand_bodies(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    side: str,
    landmarks_world_: np.ndarray,
    elbow_world: np.ndarray,
    shoulder_world: np.ndarray,
) -> None:
    """Place one hand's capsules on its landmarks and its arm's elbow and shoulder."""
    segments = [(landmarks_world_[i], landmarks_world_[j], r) for i, j, r in SKELETON_BONES]
    wrist = landmarks_world_[WRIST]
    mid = 0.5 * (wrist + elbow_world)
    segments.append((wrist, mid, FOREARM_RADIUS[0]))
    segments.append((mid, elbow_world, FOREARM_RADIUS[1]))
    segments.append((elbow_world, shoulder_world, UPPER_ARM_RADIUS))
    for k, (a, b, radius) in enumerate(segments):
        mocap = model.body(f"hand_{side}_bone_{k}").mocapid[0]
        geom = model.geom(f"hand_{side}_geom_{k}").id
        centre, quat, half = _capsule_pose(a, b)
        data.mocap_pos[mocap] = centre
        data.mocap_quat[mocap] = quat
        model.geom_size[geom, :2] = (radius, half)
    palm_mocap = model.body(f"hand_{side}_palm").mocapid[0]
    lm = landmarks_world_
    across = lm[8] - lm[17] if side == "right" else lm[17] - lm[8]
    R = gram_schmidt(across, lm[11] - lm[WRIST])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.ravel())
    data.mocap_pos[palm_mocap] = 0.5 * (lm[PALM_CENTER] + 0.5 * (lm[WRIST] + lm[11]))
    data.mocap_quat[palm_mocap] = quat
