"""Task success checks with named failure modes (appendix D.2; DESIGN.md 10, as robosuite and
gym-aloha score them).

Serve Bread succeeds when the bread rests on the plate, touching it, with no gripper contact
and no table contact (draped over the rim is a failure), for a short hold. Failures:
- `never_grasped`: the bread was never lifted in the gripper;
- `dropped_in_transport`: it left the gripper while the gripper was still closed (a slip);
- `off_plate`: released and at rest somewhere other than on the plate;
- `timeout`: none of the above by the task's time limit (for example still carried).
The check reads one `ContactSnapshot` per control cycle; the environment builds snapshots
from MuJoCo contacts, tests build them by hand.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, Field

FailureMode = Literal["never_grasped", "dropped_in_transport", "off_plate", "timeout"]
FAILURE_MODES: tuple[FailureMode, ...] = (
    "never_grasped",
    "dropped_in_transport",
    "off_plate",
    "timeout",
)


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


@dataclass(frozen=True)
class Outcome:
    success: bool
    failure_mode: FailureMode | None
    time_s: float


class ServeBreadParams(BaseModel):
    hold_s: float = Field(0.5, gt=0)  # "for a short hold"
    lift_m: float = Field(0.015, gt=0)  # bread this far above the table in the gripper = grasped
    rest_speed_mps: float = Field(0.03, gt=0)
    slip_cycles: int = Field(2, ge=1)  # cycles without contact while closed before a drop counts


class ServeBreadCheck:
    """Stateful Serve Bread scoring: `update` per cycle, `finish` at the time limit."""

    def __init__(self, params: ServeBreadParams | None = None) -> None:
        self.params = params or ServeBreadParams()
        self.ever_grasped = False
        self.carrying = False
        self.dropped = False
        self._lost_cycles = 0
        self._rest_since: float | None = None
        self._rest_kind: str | None = None
        self.last_time_s = 0.0

    def update(self, s: ContactSnapshot) -> Outcome | None:
        """An outcome once the episode is decided, else None."""
        p = self.params
        self.last_time_s = s.time_s
        if s.bread_in_gripper and s.bread_lift_m > p.lift_m:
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
        mode: FailureMode = "dropped_in_transport" if self.dropped else "off_plate"
        return Outcome(False, mode, s.time_s)

    def finish(self) -> Outcome:
        """The outcome at the time limit, when `update` has not decided one."""
        if not self.ever_grasped:
            mode: FailureMode = "never_grasped"
        elif self.dropped:
            mode = "dropped_in_transport"
        elif not self.carrying and self._rest_kind == "off":
            mode = "off_plate"
        else:
            mode = "timeout"
        return Outcome(False, mode, self.last_time_s)
