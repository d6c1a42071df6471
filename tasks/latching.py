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
All poses are in one frame of the caller's choice (world, REF or the robot base), with `up`
given in it for the push rule; the rule is equivariant under any rigid change of that frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field

from schemas.errors import StageError
from schemas.geometry import invert_T

LATCHING_VERSION = "2"
NO_HOLDER = -1


class LatchParams(BaseModel, frozen=True):
    """Latching parameters (section 3.3 names the rule, not the radius; ours)."""

    radius_m: float = Field(0.08, gt=0)  # grasp-onset search radius around the gripper
    # The push rule's disc: the gripper point's distance from a pushed cup's axis when the
    # closed fingers touch its wall (ours, for Downstack Cups' 7 cm cups).
    push_radius_m: float = Field(0.046, gt=0)
    push_height_m: float = Field(0.05, gt=0)


@dataclass(frozen=True)
class LatchResult:
    """Object poses with latching applied and who holds each object per frame."""

    T_ref_objects: np.ndarray  # (N, M, 4, 4)
    holder: np.ndarray  # (N, M) int8: -1 nobody, 0 left hand, 1 right hand


class Latch:
    """Stateful latching over a stream of gripper states; `update` once per frame or cycle."""

    def __init__(
        self,
        T_ref_objects_initial: np.ndarray,
        params: LatchParams | None = None,
        pushed: Sequence[int] = (),
        up: Sequence[float] = (0.0, 0.0, 1.0),
    ):
        """`pushed`: indices of the objects the push rule moves; `up`: the direction opposite
        gravity in the caller's frame (pushes slide perpendicular to it)."""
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
        d[~free] = np.inf
        if len(d) == 0 or d.min() > self.params.radius_m:
            return NO_HOLDER
        return int(np.argmin(d))

    def update(self, T_ref_ee: np.ndarray, closed: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """One step: gripper poses (2, 4, 4), closed (2,), valid (2,) -> object poses (M, 4, 4)."""
        closing = np.asarray(closed, dtype=bool) & np.asarray(valid, dtype=bool)
        for h in range(2):
            held = self._held[h]
            if held != NO_HOLDER and not closing[h]:  # release: the object stays put
                self.holder[held] = NO_HOLDER
                self._held[h] = NO_HOLDER
            elif held == NO_HOLDER and closing[h] and not self._was_closed[h]:  # grasp onset
                obj = self._nearest_free_object(T_ref_ee[h, :3, 3])
                if obj != NO_HOLDER:
                    self._held[h] = obj
                    self.holder[obj] = h
                    self._T_ee_obj[h] = invert_T(T_ref_ee[h]) @ self.T_ref_objects[obj]
            if self._held[h] != NO_HOLDER:
                self.T_ref_objects[self._held[h]] = T_ref_ee[h] @ self._T_ee_obj[h]
            if self.pushed and valid[h] and self._held[h] == NO_HOLDER:
                self._push(h, T_ref_ee[h, :3, 3])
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
) -> LatchResult:
    """Latching over an episode: (N, 2, 4, 4) grippers, (N, 2) closed / valid, (M, 4, 4) objects."""
    T_ref_ee = np.asarray(T_ref_ee, dtype=np.float64)
    n = len(T_ref_ee)
    if T_ref_ee.shape != (n, 2, 4, 4) or np.shape(closed) != (n, 2):
        raise StageError(
            f"latching: T_ref_ee {T_ref_ee.shape} and closed {np.shape(closed)},"
            f" expected (N, 2, 4, 4) and (N, 2)"
        )
    latch = Latch(T_ref_objects_initial, params, pushed, up)
    T_objects = np.empty((n, *latch.T_ref_objects.shape))
    holder = np.empty((n, len(latch.holder)), dtype=np.int8)
    for t in range(n):
        T_objects[t] = latch.update(T_ref_ee[t], closed[t], hand_valid[t])
        holder[t] = latch.holder
    return LatchResult(T_ref_objects=T_objects, holder=holder)
