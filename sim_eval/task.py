"""What a simulated task is: one object the generic simulator reads (DESIGN.md 2, 10).

A task module (`sim_eval/tasks/<task>.py`) builds one `SimTask` from its spec, layout sampler
(appendix D.2 randomisation), scene objects, human script, scripted oracle and success check;
the scenes, the human renderer, the environment, the controller and the evaluation take it as
an argument and never name a task. `sim_eval.tasks.get_task` finds one by name.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from schemas.errors import HumanEgoError
from schemas.task_specs import TaskSpec
from sim_eval.scenes import CONDITIONS

if TYPE_CHECKING:
    import mujoco
    import numpy as np

    from sim_eval.demonstration import Demonstration, DemoParams
    from sim_eval.oracle import Oracle
    from sim_eval.scenes import SceneCondition, SceneLayout
    from sim_eval.success import SuccessCheck


@dataclass(frozen=True)
class SimTask:
    """One task in simulation; every callable is a pure function of its arguments."""

    spec: TaskSpec  # objects, anchor, arms, detector prompts and hints, the time limit
    # One trial's randomised layout (appendix D.2) under a scene condition.
    sample_layout: Callable[[np.random.Generator, SceneCondition | None], SceneLayout]
    # The task objects' bodies and materials, added to the shared scene (free joints, geoms
    # named `<object>_*`); both the human renderer and the robot build them.
    add_objects: Callable[[mujoco.MjSpec, SceneLayout], None]
    # Robot-only contact geometry (e.g. a box proxy that a parallel gripper can hold).
    add_grasp_proxies: Callable[[mujoco.MjSpec, SceneLayout], None]
    # The synthetic human's demonstration of the task in a layout.
    script: Callable[[SceneLayout, np.random.Generator, DemoParams | None], Demonstration]
    make_oracle: Callable[[], Oracle]  # the scripted oracle (true poses in, chunks out)
    make_check: Callable[[], SuccessCheck]  # a fresh success check per episode
    failure_modes: tuple[str, ...]  # the check's named failures, in report order
    conditions: tuple[str, ...] = tuple(CONDITIONS)  # the section 4.3 conditions it supports
    # Where the arm's random start region sits (sim_eval/env.py EnvParams: above the anchor),
    # moved by this world offset: a handle under a table top is approached from in front.
    start_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # A bimanual task's arms start above their own parts (arm -> object); unnamed: the anchor.
    start_above: Mapping[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.spec.name

    def check_condition(self, condition: str) -> None:
        """Refuse a condition this task's scene does not vary (one line naming the known ones)."""
        if condition not in self.conditions:
            known = ", ".join(self.conditions)
            raise HumanEgoError(
                f"task {self.name!r} does not support condition {condition!r}: expected one of "
                f"{known}"
            )
