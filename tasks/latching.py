"""Kinematic grasp latching (paper section 3.3, section 3.5 / appendix G.1): the ONE latching rule.

From grasp onset t0 the grasped object follows the gripper,
`T_obj(t) = T_hand(t) inv(T_hand(t0)) T_obj(t0)`; on release it stays where it was put.
The same `Latch` serves dataset building (`latch_objects` over a whole episode) and the robot
control loop (`Latch.update` once per cycle), so there is one rule.

Rule details (ours where the paper is silent):
- Onset is the first frame at which a hand is valid and closed after a frame at which it was not.
  At onset the hand takes the nearest object (gripper position to object position, the anchor
  included) within `radius_m` that the other hand does not hold; no object is near: nothing
  latched until the next onset. Closing far from objects and sweeping into one latches nothing.
- Rest (issue 31 item 4): the part taken at the onset is attached (its offset to the gripper
  fixed, a hinge grasp begun) at the first update, from the onset on, at which the pinch has
  moved at most `rest_step_m` since the update before, or has moved more than that away from
  the part (carrying it off without a pause); until then it stays where it is. A
  hand pre-shaped for a thin part (a 4 cm pinch around a 2.8 cm spray head) reads as closed
  3-6 cm before it reaches the part, still moving in; attached there, the part rode the rest
  of the approach. A hand that closes at rest on the part, as on a croissant, or a gripper the
  controller's close gate closes where it stopped, is attached at the onset as before. The
  threshold is per update: 3 cm/s at 30 frames a second, 1 cm/s in a 10 Hz control loop.
- Release: the hand opens or is lost (not valid); the object keeps its last pose.
- Both hands reaching onset in the same frame: the left hand (index 0) chooses first.
- Push (issue 30 item 4): an object the task declares pushed (`TaskSpec.pushed_objects`) that
  no hand holds is pushed by a valid gripper that holds nothing: once the gripper, moving
  towards the object, comes within `push_radius_m` of its vertical axis (and within
  `push_height_m` of its centre's height), the object slides with the gripper's horizontal
  motion, height and orientation kept, until the gripper moves off it (a step away from it).
  It takes the whole step, not only its part towards the object's centre, so that an object
  localised a few centimetres off still travels as far as the hand pushed it. Latching
  follows grasps only; a pushed object is tracked through its push, not re-localised after it,
  because the head is still while manipulating (no parallax to triangulate from) and the robot
  camera is static: the gripper's motion is the only view of the push both sides share.
- Hinge (issue 32 item 3): a part the task declares hinged (`ObjectSpec.joint == "hinge"`,
  a crank's handle) turns about an axis that nothing declares: once latched it follows the
  hand on the circle of that axis, estimated from the hand's path while latched. The pinch
  path (a point per `hinge_spacing_m` travelled since the onset) is fitted robustly by
  `fit_circle`: a plane by SVD, then a circle in it (an algebraic, Kasa, fit in the plane's
  coordinates), each refit on the points within 3 robust scales of both; the axis is the
  plane's normal through the circle's centre. Until the circle is trusted (an arc of
  `hinge_min_arc_deg` whose sagitta stands 4 scatters above the plane's, a radius of
  `hinge_min_radius_m`) the part translates with the pinch, keeping its orientation; then it
  sits where the pinch projects on the circle, turned about the axis by the pinch's unwrapped
  angle since the onset, so a full turn has no wrap. The sweep's triangulated pose is where
  the part starts (the onset picks the part by it, within `hinge_radius_m`) and its
  orientation; it does not constrain the axis: a thin handle's sweep position is off by
  centimetres along the viewing ray (docs/results.md, Adjust Table), while the pinch lies on
  the handle. No step jumps: the part's offset from that model (the sweep's error at the
  onset, the turn made so far at the switch to the circle, each refit's change) is absorbed
  as it arises and fades by 1/e per `hinge_settle_m` of the pinch's travel. Each grasp fits
  afresh.
- Slide (issue 31 item 4): a part the task declares slid (`ObjectSpec.joint == "slide"`, the
  spray head pulled down on its slide and carried on its hose's slack) translates with the
  pinch and keeps its orientation, `p_obj(t) = p_obj(ta) + p_ee(t) - p_ee(ta)` from the
  attach ta: the joint does not turn it, and the gripper frame, which turns 13-25 degrees as
  the fingers close (the frame is the wrist and the two finger bases), would turn its offset
  from the pinch with it.
All poses are in one frame of the caller's choice (world, REF or the robot base), with `up`
given in it for the push rule; the rule is equivariant under any rigid change of that frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.errors import StageError
from schemas.geometry import invert_T

LATCHING_VERSION = "4"
NO_HOLDER = -1


class LatchParams(BaseModel, frozen=True):
    """Latching parameters (section 3.3 names the rule, not the radius; ours)."""

    radius_m: float = Field(0.08, gt=0)  # grasp-onset search radius around the gripper
    # The push rule's disc: the gripper point's distance from a pushed cup's axis when the
    # closed fingers touch its wall (ours, for Downstack Cups' 7 cm cups).
    push_radius_m: float = Field(0.046, gt=0)
    push_height_m: float = Field(0.05, gt=0)
    # The hinge rule (issue 32 item 3, ours). The onset reaches further for a hinged part:
    # a thin crank handle's sweep position lies centimetres off along the viewing ray.
    hinge_radius_m: float = Field(0.12, gt=0)
    # The pinch's arc before its circle is trusted (its sagitta 4 scatters above the plane's
    # too): on a shorter arc the circle's curvature drowns in the hand's scatter.
    hinge_min_arc_deg: float = Field(60.0, gt=0, lt=360)
    hinge_min_radius_m: float = Field(0.02, gt=0)  # a smaller circle is jitter, not a turn
    # The pinch path keeps a point per this much travel: a hand dwelling before it turns
    # does not outweigh the turn.
    hinge_spacing_m: float = Field(0.003, gt=0)
    hinge_settle_m: float = Field(0.05, gt=0)  # offsets fade by 1/e per this much travel
    # The rest rule (issue 31 item 4, ours): a held part is attached at the first update at
    # which the pinch has moved at most this since the last (a hand still reaching moves more),
    # or this much further away from the part.
    rest_step_m: float = Field(0.001, ge=0)


@dataclass(frozen=True)
class LatchResult:
    """Object poses with latching applied and who holds each object per frame."""

    T_ref_objects: np.ndarray  # (N, M, 4, 4)
    holder: np.ndarray  # (N, M) int8: -1 nobody, 0 left hand, 1 right hand


@dataclass(frozen=True)
class Circle:
    """A robust circle fit (`fit_circle`): the axis through `centre` along `normal`."""

    centre: np.ndarray  # (3,)
    basis: np.ndarray  # (3, 3) rows: two in-plane axes, then the normal (right-handed)
    radius_m: float
    inliers: np.ndarray  # (P,) bool
    angles_rad: np.ndarray  # (P,) each point's angle about the axis, unwrapped in order
    scatter_m: float  # the inliers' robust scale off the plane

    @property
    def normal(self) -> np.ndarray:
        return self.basis[2]

    @property
    def arc_rad(self) -> float:
        """The inliers' angular span about the axis."""
        a = self.angles_rad[self.inliers]
        return float(a.max() - a.min())

    def angle(self, point: np.ndarray) -> float:
        """The angle of a point about the axis, unwrapped next to the last fitted point's."""
        u, v = self.basis[:2] @ (point - self.centre)
        last = self.angles_rad[-1]
        return float(last + (np.arctan2(v, u) - last + np.pi) % (2 * np.pi) - np.pi)


def fit_circle(points: np.ndarray, iterations: int = 3, floor_m: float = 0.002) -> Circle | None:
    """Robust circle through (P, 3) points in path order, None if degenerate (fewer than 5).

    A plane by SVD of the centred inliers (its normal is the axis), an algebraic (Kasa) circle
    in its coordinates by least squares, then the inliers are the points within 3 robust scales
    (1.4826 MAD, at least `floor_m`) of both the plane and the circle; refit `iterations` times.
    """
    points = np.asarray(points, dtype=np.float64)
    inliers = np.ones(len(points), bool)
    for _ in range(iterations):
        if inliers.sum() < 5:
            return None
        mean = points[inliers].mean(axis=0)
        _, _, Vt = np.linalg.svd(points[inliers] - mean, full_matrices=False)
        uv = (points - mean) @ Vt[:2].T  # (P, 2) in-plane coordinates
        A = np.column_stack([2 * uv[inliers], np.ones(inliers.sum())])
        (a, b, c), *_ = np.linalg.lstsq(A, (uv[inliers] ** 2).sum(axis=1), rcond=None)
        radius = float(np.sqrt(max(c + a * a + b * b, 0.0)))
        off_plane = np.abs((points - mean) @ Vt[2])
        off_circle = np.abs(np.linalg.norm(uv - [a, b], axis=1) - radius)
        scale = [max(1.4826 * np.median(r[inliers]), floor_m) for r in (off_plane, off_circle)]
        inliers = (off_plane < 3 * scale[0]) & (off_circle < 3 * scale[1])
    if inliers.sum() < 5:
        return None
    # The normal that makes the angles counter-clockwise about it (SVD's signs are arbitrary).
    basis = np.stack([Vt[0], Vt[1], np.cross(Vt[0], Vt[1])])
    angles = np.unwrap(np.arctan2(uv[:, 1] - b, uv[:, 0] - a))
    return Circle(mean + a * Vt[0] + b * Vt[1], basis, radius, inliers, angles, scale[0])


def _scaled(C: np.ndarray, s: float) -> np.ndarray:
    """The rigid offset C (4, 4) scaled by s in [0, 1]: its rotation vector and translation."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(s * Rotation.from_matrix(C[:3, :3]).as_rotvec()).as_matrix()
    out[:3, 3] = s * C[:3, 3]
    return out


class _HingeGrasp:
    """One grasp of a hinged part (the module docstring's hinge rule): `update` per frame."""

    def __init__(self, T_obj: np.ndarray, p_ee: np.ndarray, params: LatchParams) -> None:
        self.params = params
        self.R0 = T_obj[:3, :3].copy()
        self.points = [p_ee.copy()]  # the pinch path, a point per `hinge_spacing_m` travelled
        self.circle: Circle | None = None
        self._last = p_ee.copy()
        self._offset = invert_T(self._model(p_ee)) @ T_obj

    def _model(self, p: np.ndarray) -> np.ndarray:
        """The part's pose (4, 4) from the pinch at p alone: on the circle once it is trusted."""
        T = np.eye(4)
        if self.circle is None:
            T[:3, :3], T[:3, 3] = self.R0, p
            return T
        c, n = self.circle.centre, self.circle.normal
        theta = self.circle.angle(p) - self.circle.angles_rad[0]
        radial = p - c - ((p - c) @ n) * n
        T[:3, :3] = Rotation.from_rotvec(theta * n).as_matrix() @ self.R0
        T[:3, 3] = c + self.circle.radius_m * radial / np.linalg.norm(radial)
        return T

    def _trusted(self, circle: Circle | None) -> bool:
        """A circle that stands out of the scatter: its arc's sagitta well above it."""
        p = self.params
        if circle is None or circle.radius_m < p.hinge_min_radius_m:
            return False
        arc = circle.arc_rad
        sagitta = circle.radius_m * (1 - np.cos(min(arc, np.pi) / 2))
        return arc >= np.deg2rad(p.hinge_min_arc_deg) and sagitta >= 4 * circle.scatter_m

    def update(self, p_ee: np.ndarray) -> np.ndarray:
        """The part's pose (4, 4) with the pinch now at `p_ee` (3,)."""
        p = self.params
        step = float(np.linalg.norm(p_ee - self._last))
        self._last = p_ee.copy()
        before = self._model(p_ee) @ self._offset
        if np.linalg.norm(p_ee - self.points[-1]) >= p.hinge_spacing_m:
            self.points.append(p_ee.copy())
            circle = fit_circle(np.asarray(self.points))
            if self.circle is not None or self._trusted(circle):
                self.circle = circle or self.circle
        # The model's change is absorbed (no jump), then every offset fades with travel.
        T_model = self._model(p_ee)
        self._offset = _scaled(invert_T(T_model) @ before, np.exp(-step / p.hinge_settle_m))
        return T_model @ self._offset


class Latch:
    """Stateful latching over a stream of gripper states; `update` once per frame or cycle."""

    def __init__(
        self,
        T_ref_objects_initial: np.ndarray,
        params: LatchParams | None = None,
        pushed: Sequence[int] = (),
        up: Sequence[float] = (0.0, 0.0, 1.0),
        hinged: Sequence[int] = (),
        slid: Sequence[int] = (),
    ):
        """`pushed`: indices of the objects the push rule moves; `up`: the direction opposite
        gravity in the caller's frame (pushes slide perpendicular to it); `hinged`: indices of
        the parts the hinge rule turns; `slid`: of the parts the slide rule translates."""
        T0 = np.asarray(T_ref_objects_initial, dtype=np.float64)
        if T0.ndim != 3 or T0.shape[1:] != (4, 4) or not np.all(np.isfinite(T0)):
            raise StageError(f"latching: initial object poses {T0.shape}, expected finite (M,4,4)")
        self.params = params or LatchParams()
        self.T_ref_objects = T0.copy()  # (M, 4, 4) current object poses
        self.holder = np.full(len(T0), NO_HOLDER, dtype=np.int8)  # (M,)
        self._held = [NO_HOLDER, NO_HOLDER]  # object index held by each hand
        self._T_ee_obj = [np.eye(4), np.eye(4)]  # inv(T_hand(t0)) T_obj(t0) per hand
        self._was_closed = np.zeros(2, dtype=bool)
        self.pushed = tuple(pushed)
        self.up = np.asarray(up, dtype=np.float64)
        self._pushing: list[set[int]] = [set(), set()]  # pushed objects each hand is moving
        self._last_ee: list[np.ndarray | None] = [None, None]
        self.hinged = tuple(hinged)
        self._hinge: list[_HingeGrasp | None] = [None, None]
        self.slid = tuple(slid)
        self._attached = [False, False]  # the held part follows the hand (the rest rule)
        self._prev_ee: list[np.ndarray | None] = [None, None]  # each pinch at the last update
        self._radius = np.full(len(T0), self.params.radius_m)  # (M,) onset search radii
        self._radius[list(self.hinged)] = self.params.hinge_radius_m

    def _push(self, h: int, p_ee: np.ndarray) -> None:
        """The push rule for hand `h` at gripper position `p_ee` (see the module docstring)."""
        last, self._last_ee[h] = self._last_ee[h], p_ee.copy()
        if last is None:
            return
        up = self.up
        step = p_ee - last
        step -= (step @ up) * up  # horizontal
        for obj in self.pushed:
            if self.holder[obj] != NO_HOLDER:
                self._pushing[h].discard(obj)
                continue
            offset = self.T_ref_objects[obj, :3, 3] - p_ee
            rise = float(offset @ up)
            flat = offset - rise * up
            near = (
                abs(rise) < self.params.push_height_m
                and np.linalg.norm(flat) < self.params.push_radius_m
            )
            toward = float(step @ flat) > 0.0
            if obj in self._pushing[h] and not toward:
                self._pushing[h].discard(obj)  # the gripper moves off it: the push is over
            elif near and toward:
                self._pushing[h].add(obj)
            if obj in self._pushing[h]:
                self.T_ref_objects[obj, :3, 3] += step

    def _nearest_free_object(self, p_ee: np.ndarray) -> int:
        free = self.holder == NO_HOLDER
        d = np.linalg.norm(self.T_ref_objects[:, :3, 3] - p_ee, axis=-1)
        d[~free | (d > self._radius)] = np.inf
        if len(d) == 0 or np.isinf(d.min()):
            return NO_HOLDER
        return int(np.argmin(d))

    def update(self, T_ref_ee: np.ndarray, closed: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """One step: gripper poses (2, 4, 4), closed (2,), valid (2,) -> object poses (M, 4, 4)."""
        closing = np.asarray(closed, dtype=bool) & np.asarray(valid, dtype=bool)
        for h in range(2):
            held = self._held[h]
            p_ee = T_ref_ee[h, :3, 3]
            if held != NO_HOLDER and not closing[h]:  # release: the object stays put
                self.holder[held] = NO_HOLDER
                self._held[h] = NO_HOLDER
                self._hinge[h] = None
            elif held == NO_HOLDER and closing[h] and not self._was_closed[h]:  # grasp onset
                obj = self._nearest_free_object(p_ee)
                if obj != NO_HOLDER:
                    self._held[h] = obj
                    self.holder[obj] = h
                    self._attached[h] = False
            held = self._held[h]
            if held != NO_HOLDER and not self._attached[h]:
                # Attached once the pinch is at rest (the module docstring's rest rule).
                prev, p_obj = self._prev_ee[h], self.T_ref_objects[held, :3, 3]
                step = self.params.rest_step_m
                if (
                    prev is None
                    or np.linalg.norm(p_ee - prev) <= step  # at rest
                    or np.linalg.norm(p_ee - p_obj) - np.linalg.norm(prev - p_obj) > step  # away
                ):
                    self._attached[h] = True
                    self._T_ee_obj[h] = invert_T(T_ref_ee[h]) @ self.T_ref_objects[held]
                    if held in self.slid:  # the part's pose less the pinch, unturned
                        self._T_ee_obj[h] = self.T_ref_objects[held].copy()
                        self._T_ee_obj[h][:3, 3] -= p_ee
                    if held in self.hinged:
                        self._hinge[h] = _HingeGrasp(self.T_ref_objects[held], p_ee, self.params)
            if self._hinge[h] is not None:
                self.T_ref_objects[held] = self._hinge[h].update(p_ee)
            elif held != NO_HOLDER and self._attached[h] and held in self.slid:
                self.T_ref_objects[held, :3, 3] = p_ee + self._T_ee_obj[h][:3, 3]
            elif held != NO_HOLDER and self._attached[h]:
                self.T_ref_objects[held] = T_ref_ee[h] @ self._T_ee_obj[h]
            self._prev_ee[h] = p_ee.copy() if valid[h] else None
            if self.pushed and valid[h] and self._held[h] == NO_HOLDER:
                self._push(h, p_ee)
            elif self.pushed:
                self._last_ee[h], self._pushing[h] = None, set()
        self._was_closed = closing
        return self.T_ref_objects.copy()


def latch_objects(
    T_ref_ee: np.ndarray,
    closed: np.ndarray,
    hand_valid: np.ndarray,
    T_ref_objects_initial: np.ndarray,
    params: LatchParams | None = None,
    pushed: Sequence[int] = (),
    up: Sequence[float] = (0.0, 0.0, 1.0),
    hinged: Sequence[int] = (),
    slid: Sequence[int] = (),
) -> LatchResult:
    """Latching over an episode: (N, 2, 4, 4) grippers, (N, 2) closed / valid, (M, 4, 4) objects."""
    T_ref_ee = np.asarray(T_ref_ee, dtype=np.float64)
    n = len(T_ref_ee)
    if T_ref_ee.shape != (n, 2, 4, 4) or np.shape(closed) != (n, 2):
        raise StageError(
            f"latching: T_ref_ee {T_ref_ee.shape} and closed {np.shape(closed)},"
            f" expected (N, 2, 4, 4) and (N, 2)"
        )
    latch = Latch(T_ref_objects_initial, params, pushed, up, hinged, slid)
    T_objects = np.empty((n, *latch.T_ref_objects.shape))
    holder = np.empty((n, len(latch.holder)), dtype=np.int8)
    for t in range(n):
        T_objects[t] = latch.update(T_ref_ee[t], closed[t], hand_valid[t])
        holder[t] = latch.holder
    return LatchResult(T_ref_objects=T_objects, holder=holder)
