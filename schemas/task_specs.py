"""Task specs: what each inbox task folder means (DESIGN.md 4.1), looked up by name.

The specs are data contracts that ingest and preprocessing read without the simulator, so the
built-in ones live here; a simulated task (`sim_eval/tasks/<task>.py`) refers to its spec, and
`register_task_spec` adds one at run time (a test's task). A lab's own task, which has no
simulation, is declared without code in a TOML file (`load_task_file`, issue 30 item 5):
`<data_dir>/tasks/<name>.toml` or `task.toml` in its inbox folder, found by `get_task_spec` in
the folders `declare_task_folders` names (storage/settings.py names the data dir's).

    description = "Put the cup on the saucer."
    arms = ["right"]
    anchor = "cup"            # optional: the first object
    max_episode_s = 30.0      # optional
    [[objects]]
    name = "cup"
    prompt = "red cup"
    appearance = { hsv_low = [0, 120, 80], hsv_high = [8, 255, 255] }
    joint = "hinge"           # optional: "hinge" or "slide", how it moves (tasks/latching.py)
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    model_serializer,
    model_validator,
)

from schemas.constants import DEFAULT_TASK
from schemas.errors import HumanEgoError, UnknownTaskError, first_validation_error

TASK_FILE = "task.toml"  # a task's declaration inside its inbox folder


class AppearanceHint(BaseModel):
    """What the default (non-neural) detector looks for: an HSV range (OpenCV units) and a size."""

    hsv_low: tuple[int, int, int]
    hsv_high: tuple[int, int, int]
    # Plausible footprint of the object's mask as a fraction of the image area at the sweep
    # distance: rejects table patches and specks of the same colour.
    min_area_frac: float = 0.001
    max_area_frac: float = 0.25

    model_config = ConfigDict(extra="forbid")  # a misspelt key in a task file is an error


class ObjectSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    prompt: str  # text prompt for a neural detector (Grounding DINO)
    appearance: AppearanceHint
    elongated: bool = False  # its long axis is a meaningful orientation (checked in accuracy tests)
    # An articulated part's kind of joint (DESIGN.md 4.3): once latched it follows the hand
    # within the joint's constraint (tasks/latching.py). Only the kind: its axis, radius and
    # range are the scene's, which the policy does not know; latching estimates the axis.
    joint: Literal["hinge", "slide"] | None = None

    @model_serializer(mode="wrap")
    def _unjointed_as_before(self, handler: SerializerFunctionWrapHandler) -> dict:
        """A part without a joint serialises as before the field existed (artefact keys)."""
        data = handler(self)
        if self.joint is None:
            data.pop("joint", None)
        return data


class TaskSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    description: str
    objects: list[ObjectSpec]
    anchor: str  # the name of the anchor object (the manipulated object; ICT order, 2D trace)
    # A multi-step task's later anchors, in sub-task order: the active anchor moves from
    # `anchor` along these as each sub-task ends (tasks/anchor.py; issue 30 item 2).
    later_anchors: list[str] = Field(default_factory=list)
    # Objects the task moves by contact, not a grasp: latching slides them with the gripper
    # (tasks/latching.py's push rule).
    pushed_objects: list[str] = Field(default_factory=list)
    arms: list[Literal["left", "right"]]
    # Was the sim_eval scene's name; the simulator now finds a task by `name` (sim_eval.tasks).
    # Kept because the spec is part of the objects and rows artefact keys (tasks/pipeline.py):
    # dropping it would invalidate every cached artefact. Remove with the next stage version.
    scene: str
    max_episode_s: float = Field(30.0, gt=0, description="simulated evaluation timeout")

    @model_validator(mode="after")
    def _anchor_is_an_object(self) -> TaskSpec:
        names = [o.name for o in self.objects]
        for kind, name in [
            *(("anchor", a) for a in self.anchor_sequence),
            *(("pushed object", p) for p in self.pushed_objects),
        ]:
            if name not in names:
                raise ValueError(f"{kind} {name!r} is none of the objects {names}")
        if len(set(self.anchor_sequence)) < len(self.anchor_sequence):
            raise ValueError(f"later_anchors: {self.anchor_sequence} names an object twice")
        if not self.arms:
            raise ValueError("arms: at least one of left, right")
        return self

    def object_index(self, name: str) -> int:
        return [o.name for o in self.objects].index(name)

    @property
    def pushed_indices(self) -> list[int]:
        """`pushed_objects` as indices into `objects` (what latching takes)."""
        return [self.object_index(name) for name in self.pushed_objects]

    @property
    def hinged_indices(self) -> list[int]:
        """Indices into `objects` of the parts on a hinge (what latching takes)."""
        return [i for i, o in enumerate(self.objects) if o.joint == "hinge"]

    @property
    def slid_indices(self) -> list[int]:
        """Indices into `objects` of the parts on a slide (what latching takes)."""
        return [i for i, o in enumerate(self.objects) if o.joint == "slide"]

    @model_serializer(mode="wrap")
    def _single_step_as_before(self, handler: SerializerFunctionWrapHandler) -> dict:
        """A single-step spec serialises without the multi-step fields: the spec is part of
        cached artefacts' keys (tasks/pipeline.py), which these fields must not change."""
        data = handler(self)
        for key in ("later_anchors", "pushed_objects"):
            if not getattr(self, key):
                data.pop(key, None)
        return data

    @property
    def anchor_sequence(self) -> list[str]:
        """The anchors of the task's sub-tasks in order; one for a single-step task."""
        return [self.anchor, *self.later_anchors]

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

# Appendix D.2, Downstack Cups: three cups of one shape told apart by colour (issue 30 item 4).
# The light-blue cup is pushed off the white one onto the dark-blue one, then the white cup is
# grasped and put on top: the active anchor moves from the light-blue cup to the white one.
DOWNSTACK_CUPS = TaskSpec(
    name="downstack_cups",
    description=(
        "Push the light-blue cup off the white cup onto the dark-blue cup, then grasp the white"
        " cup from above and put it on top, forming a three-cup tower on the left."
    ),
    objects=[
        ObjectSpec(
            name="light_blue_cup",
            prompt="light blue cup",
            appearance=AppearanceHint(
                hsv_low=(92, 70, 175), hsv_high=(112, 210, 255), min_area_frac=0.0003
            ),
        ),
        ObjectSpec(
            name="white_cup",
            prompt="white cup",
            appearance=AppearanceHint(
                hsv_low=(0, 0, 150), hsv_high=(180, 40, 255), min_area_frac=0.0003
            ),
        ),
        ObjectSpec(
            name="dark_blue_cup",
            prompt="dark blue cup",
            appearance=AppearanceHint(
                hsv_low=(108, 150, 35), hsv_high=(130, 255, 165), min_area_frac=0.0003
            ),
        ),
    ],
    anchor="light_blue_cup",
    later_anchors=["white_cup"],
    pushed_objects=["light_blue_cup"],
    arms=["right"],
    scene="downstack_cups",
    max_episode_s=45.0,
)

# Appendix D.2, Adjust Table: one red crank handle on a lift table (issue 32); the handle is a
# part on a hinge (latching turns it with the hand about the axis it estimates), the crank's
# angle is the success check's, not an entity's.
ADJUST_TABLE = TaskSpec(
    name="adjust_table",
    description=(
        "Grasp the handle of the lift table's crank and turn it counter-clockwise three full"
        " revolutions without letting go."
    ),
    objects=[
        ObjectSpec(
            name="crank_handle",
            prompt="red crank handle",
            appearance=AppearanceHint(
                hsv_low=(0, 150, 80), hsv_high=(7, 255, 255), min_area_frac=0.0003
            ),
            joint="hinge",
        )
    ],
    anchor="crank_handle",
    arms=["right"],
    scene="adjust_table",
    max_episode_s=45.0,
)

# Appendix D.2, Water Flowers (issue 31): both arms. The left pulls the spray head out of the
# faucet and holds it over the flower pot, then the right flicks the valve handle open: the
# active anchor moves from the spray head to the handle. The handle is a part on a hinge; the
# spray head hangs on its hose (slides): latching translates it with the hand, unturned.
WATER_FLOWERS = TaskSpec(
    name="water_flowers",
    description=(
        "With the left hand pull the spray head down out of the faucet and hold it pointing"
        " down just above the flower pot; then with the right hand flick the valve handle to the"
        " right to open the valve."
    ),
    objects=[
        ObjectSpec(
            name="spray_head",
            prompt="teal faucet spray head",
            appearance=AppearanceHint(
                hsv_low=(84, 150, 90), hsv_high=(100, 255, 255), min_area_frac=0.0003
            ),
            elongated=True,
            joint="slide",  # pulled down out of the socket, carried on the hose's slack
        ),
        ObjectSpec(
            name="valve_handle",
            prompt="red faucet lever handle",
            appearance=AppearanceHint(
                hsv_low=(0, 150, 80), hsv_high=(7, 255, 255), min_area_frac=0.0002
            ),
            joint="hinge",
        ),
        ObjectSpec(
            name="flower_pot",
            prompt="terracotta flower pot",
            appearance=AppearanceHint(
                hsv_low=(8, 140, 90), hsv_high=(18, 255, 255), min_area_frac=0.0005
            ),
        ),
    ],
    anchor="spray_head",
    later_anchors=["valve_handle"],
    arms=["left", "right"],
    scene="water_flowers",
    max_episode_s=40.0,
)

_TASK_SPECS: dict[str, TaskSpec] = {
    spec.name: spec for spec in (SERVE_BREAD, DOWNSTACK_CUPS, ADJUST_TABLE, WATER_FLOWERS)
}
assert DEFAULT_TASK in _TASK_SPECS

# A flow parameter naming a task (or none): a deployment's form lists the built-in tasks
# (issue 30 item 6) as examples, not as an enum, which Prefect would enforce on every run: a
# lab's declared task (a TOML file) must still be accepted.
_BUILT_IN = sorted(_TASK_SPECS)
OptionalTaskName = Annotated[
    str | None,
    Field(
        description=f"task, e.g. {', '.join(_BUILT_IN)}", json_schema_extra={"examples": _BUILT_IN}
    ),
]


def register_task_spec(spec: TaskSpec) -> None:
    """Make a task known by name; the same spec again is a no-op, another under its name an
    error (two tasks must not share a folder name)."""
    known = _TASK_SPECS.setdefault(spec.name, spec)
    if known != spec:
        raise HumanEgoError(f"task {spec.name!r} is declared twice, differently")


def task_spec_names() -> list[str]:
    return sorted(_TASK_SPECS)


def get_task_spec(name: str) -> TaskSpec:
    """The built-in, registered or declared (`declare_task_folders`) spec of that name."""
    if name not in _TASK_SPECS and (spec := _declared(name)) is not None:
        register_task_spec(spec)
    try:
        return _TASK_SPECS[name]
    except KeyError:
        known = ", ".join(task_spec_names())
        raise UnknownTaskError(f"unknown task {name!r}: expected one of {known}") from None


# Where `get_task_spec` looks for a declared task it does not know yet: a folder of
# <name>.toml files and an inbox root whose <name>/task.toml declares one.
_DECLARATIONS: dict[str, Path] = {}


def declare_task_folders(tasks_dir: Path, inbox_dir: Path) -> None:
    """The data dir's declaration folders (the settings last read name them)."""
    _DECLARATIONS.update(tasks=Path(tasks_dir), inbox=Path(inbox_dir))


def load_task_file(path: Path, name: str) -> TaskSpec:
    """The spec a TOML file declares for task `name` (the file's stem or its inbox folder's
    name); one error line naming the file and the key on a malformed file."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as error:
        raise HumanEgoError(f"{path}: not TOML: {error}") from None
    for key in ("name", "scene"):
        if key in data:
            raise HumanEgoError(f"{path}: {key}: not a key of a task file (the name is {name!r})")
    objects = data.get("objects")
    if "anchor" not in data and isinstance(objects, list) and objects:
        data["anchor"] = objects[0].get("name") if isinstance(objects[0], dict) else None
    try:
        return TaskSpec.model_validate({"description": "", **data, "name": name, "scene": name})
    except ValidationError as error:
        # A misspelt key also leaves a required one missing: name the misspelt one.
        extra = [e for e in error.errors() if e["type"] == "extra_forbidden"]
        if extra:
            field = ".".join(str(part) for part in extra[0]["loc"])
            raise HumanEgoError(f"{path}: {field}: not a key of a task file") from None
        field, message, value = first_validation_error(error)
        got = "" if isinstance(value, dict) else f", got {value!r}"
        raise HumanEgoError(f"{path}: {field or 'file'}: {message}{got}") from None


def _declared(name: str) -> TaskSpec | None:
    if not _DECLARATIONS:
        return None
    files = (_DECLARATIONS["tasks"] / f"{name}.toml", _DECLARATIONS["inbox"] / name / TASK_FILE)
    path = next((f for f in files if f.is_file()), None)
    return None if path is None else load_task_file(path, name)
