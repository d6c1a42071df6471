"""Task success checks with named failure modes (appendix D.2; DESIGN.md 10, as robosuite and
gym-aloha score them): what every task's check (`SimTask.make_check`) implements.

The environment calls `step` once per control cycle and `finish` at the task's time limit;
a check reads what it needs (contacts, poses, joint positions of articulated parts) from the
environment, never the policy's inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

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
