"""The active manipulation anchor (paper appendix F.1, "the currently active manipulation
anchor"; issue 30 item 2): ONE rule that dataset building and the robot frontend share.

A task's anchors are its spec's `anchor_sequence`: the objects its sub-tasks manipulate, in
order (Serve Bread: the croissant; Downstack Cups: the light-blue cup, then the white one). The
active anchor starts at the first and moves to the next once its sub-task is over:
- a grasped anchor's sub-task ends when the hand that held it lets go;
- a pushed anchor's (one no hand has held) ends when it has moved `moved_m` from where its
  sub-task found it and has stopped moving (the push is over);
- any sub-task ends when a hand takes a later anchor (issue 31 item 4): the active anchor
  moves on to it. In a bimanual task one hand may still hold the earlier one (Water Flowers'
  left holds the spray head over the pot while the right flicks the valve handle open).
The last anchor stays active to the end. The inputs are what latching (tasks/latching.py)
produces in either setting, frame by frame or cycle by cycle: the object poses and who holds
each, so the rule never looks ahead and reads the same on human data and on the robot. The
active anchor orders the ICT (it is the first entity), and sets the 2D-trace target, the
object-motion head's target and the centre of region attention.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, Field

from schemas.task_specs import TaskSpec
from tasks.latching import NO_HOLDER

ANCHOR_VERSION = "2"  # 2: a later anchor taken by a hand ends the sub-tasks before it


class AnchorParams(BaseModel, frozen=True):
    moved_m: float = Field(0.03, gt=0)  # a pushed anchor this far from its start has moved
    still_m: float = Field(0.0005, gt=0)  # less motion than this in one step: it has stopped


class ActiveAnchor:
    """Stateful: `update` once per frame or cycle with the latched poses and holders."""

    def __init__(self, task_spec: TaskSpec, params: AnchorParams | None = None) -> None:
        self.params = params or AnchorParams()
        self.sequence = [task_spec.object_index(name) for name in task_spec.anchor_sequence]
        self._step = 0
        self._held = False
        self._start: np.ndarray | None = None  # the anchor's position when its sub-task began
        self._last: np.ndarray | None = None

    @property
    def index(self) -> int:
        """The active anchor's index among the task's objects (spec order)."""
        return self.sequence[self._step]

    def update(self, T_objects: np.ndarray, holder: np.ndarray) -> int:
        """(M, 4, 4) object poses and (M,) holders (tasks/latching.py) -> the active index."""
        anchor = self.index
        position = np.asarray(T_objects[anchor, :3, 3], dtype=np.float64)
        if self._start is None:
            self._start = self._last = position
        held = holder[anchor] != NO_HOLDER
        step_m = float(np.linalg.norm(position - self._last))
        moved_m = float(np.linalg.norm(position - self._start))
        self._last = position
        self._held |= held
        released = self._held and not held
        pushed = not self._held and moved_m >= self.params.moved_m and step_m < self.params.still_m
        taken = [k for k in range(self._step + 1, len(self.sequence))
                 if holder[self.sequence[k]] != NO_HOLDER]  # fmt: skip
        step = self._step
        if taken:
            self._step = taken[-1]
        elif (released or pushed) and self._step + 1 < len(self.sequence):
            self._step += 1
        if self._step != step:
            self._held = bool(taken)  # a taken anchor is held from the start of its sub-task
            self._start = self._last = np.asarray(T_objects[self.index, :3, 3], dtype=np.float64)
        return self.index


def active_anchors(
    task_spec: TaskSpec,
    T_objects: np.ndarray,
    holder: np.ndarray,
    params: AnchorParams | None = None,
) -> np.ndarray:
    """(N,) int8 active anchor per frame from (N, M, 4, 4) poses and (N, M) holders."""
    rule = ActiveAnchor(task_spec, params)
    return np.array([rule.update(T, h) for T, h in zip(T_objects, holder, strict=True)], np.int8)
