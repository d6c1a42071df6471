"""Task specs: what each inbox task folder means (DESIGN.md 4.1), looked up by name.

The specs are data contracts that ingest and preprocessing read without the simulator, so the
built-in ones live here; a simulated task (`sim_eval/tasks/<task>.py`) refers to its spec, and
`register_task_spec` adds one at run time (a test's task, a lab's declared task).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from schemas.constants import DEFAULT_TASK
from schemas.errors import HumanEgoError, UnknownTaskError


class AppearanceHint(BaseModel):
    """What the default (non-neural) detector looks for: an HSV range (OpenCV units) and a size."""

    hsv_low: tuple[int, int, int]
    hsv_high: tuple[int, int, int]
    # Plausible footprint of the object's mask as a fraction of the image area at the sweep
    # distance: rejects table patches and specks of the same colour.
    min_area_frac: float = 0.001
    max_area_frac: float = 0.25


class ObjectSpec(BaseModel):
    name: str
    prompt: str  # text prompt for a neural detector (Grounding DINO)
    appearance: AppearanceHint
    elongated: bool = False  # its long axis is a meaningful orientation (checked in accuracy tests)


class TaskSpec(BaseModel):
    name: str
    description: str
    objects: list[ObjectSpec]
    anchor: str  # the name of the anchor object (the manipulated object; ICT order, 2D trace)
    arms: list[Literal["left", "right"]]
    # Was the sim_eval scene's name; the simulator now finds a task by `name` (sim_eval.tasks).
    # Kept because the spec is part of the objects and rows artefact keys (tasks/pipeline.py):
    # dropping it would invalidate every cached artefact. Remove with the next stage version.
    scene: str
    max_episode_s: float = Field(30.0, description="simulated evaluation timeout")

    def object(self, name: str) -> ObjectSpec:
        return next(o for o in self.objects if o.name == name)

    @property
    def ordered_objects(self) -> list[ObjectSpec]:
        """Anchor first, then the other objects in spec order (the ICT entity order)."""
        return [self.object(self.anchor)] + [o for o in self.objects if o.name != self.anchor]


# Appendix D.2, Serve Bread: a croissant and a dinner plate, plate on the left, bread on the right.
SERVE_BREAD = TaskSpec(
    name="serve_bread",
    description="Grasp the croissant from above, carry it over the plate and release it there.",
    objects=[
        ObjectSpec(
            name="croissant",
            prompt="croissant",
            appearance=AppearanceHint(hsv_low=(8, 120, 90), hsv_high=(25, 255, 255)),
            elongated=True,
        ),
        ObjectSpec(
            name="plate",
            prompt="white dinner plate",
            appearance=AppearanceHint(
                hsv_low=(0, 0, 170), hsv_high=(180, 40, 255), max_area_frac=0.4
            ),
        ),
    ],
    anchor="croissant",
    arms=["right"],
    scene="serve_bread",
)

_TASK_SPECS: dict[str, TaskSpec] = {spec.name: spec for spec in (SERVE_BREAD,)}
assert DEFAULT_TASK in _TASK_SPECS


def register_task_spec(spec: TaskSpec) -> None:
    """Make a task known by name; the same spec again is a no-op, another under its name an
    error (two tasks must not share a folder name)."""
    known = _TASK_SPECS.setdefault(spec.name, spec)
    if known != spec:
        raise HumanEgoError(f"task {spec.name!r} is declared twice, differently")


def task_spec_names() -> list[str]:
    return sorted(_TASK_SPECS)


def get_task_spec(name: str) -> TaskSpec:
    try:
        return _TASK_SPECS[name]
    except KeyError:
        known = ", ".join(task_spec_names())
        raise UnknownTaskError(f"unknown task {name!r}: expected one of {known}") from None
