"""Task success checks with named failure modes (appendix D.2; DESIGN.md 10, as robosuite and
gym-aloha score them): what every task's check (`SimTask.make_check`) implements.

The environment calls `step` once per control cycle and `finish` at the task's time limit;
a check reads what it needs (contacts, poses, joint positions of articulated parts) from the
environment, never the policy's inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from schemas.constants import HANDS

if TYPE_CHECKING:
    from sim_eval.env import RobotEnv


@dataclass(frozen=True)
class Outcome:
    success: bool
    failure_mode: str | None  # one of the task's `SimTask.failure_modes`; None on success
    time_s: float
    # What the check measured of the verdict, for the trial's record (e.g. Adjust Table's
    # revolutions when the grasp slipped); empty for most tasks.
    details: dict[str, float] = field(default_factory=dict)


class SuccessCheck(Protocol):
    """Stateful scoring of one episode."""

    def step(self, env: RobotEnv) -> Outcome | None:
        """An outcome once the episode is decided, else None."""
        ...

    def finish(self) -> Outcome:
        """The outcome at the time limit, when `step` has not decided one."""
        ...


def gripper_holds(env: RobotEnv, side: str, obj: str) -> bool:
    """Arm `side` is commanded closed and both of its fingers touch object `obj`: a grasp
    that holds, as opposed to one finger resting on the part."""
    model, d = env.model, env.data
    geoms = set(env.robot.object_geoms[obj].tolist())
    fingers = {
        f: set(np.nonzero(model.geom_bodyid == model.body(f"{side}_carriage_{f}").id)[0].tolist())
        for f in ("left", "right")
    }
    touching = set()
    for c in d.contact[: d.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        other = g2 if g1 in geoms else g1 if g2 in geoms else None
        if other is not None:
            touching |= {f for f, ids in fingers.items() if other in ids}
    return bool(env.gripper_closed[HANDS.index(side)]) and len(touching) == 2
