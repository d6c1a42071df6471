"""The simulated tasks, by name (DESIGN.md 2): every module in this package is one task and
defines `TASK`, a `sim_eval.task.SimTask`; adding a task is adding a module.

`get_task` is how the evaluation, the synthetic uploads and the probes find one.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Annotated

from pydantic import Field

from schemas.errors import UnknownTaskError
from schemas.task_specs import get_task_spec, register_task_spec
from sim_eval.task import SimTask
from storage.settings import get_settings

_TASKS: dict[str, SimTask] = {}


def register_task(task: SimTask) -> SimTask:
    """Make `task` known by its spec's name, here and to `schemas.task_specs.get_task_spec`."""
    register_task_spec(task.spec)
    _TASKS[task.name] = task
    return task


def task_names() -> list[str]:
    return sorted(_TASKS)


def get_task(name: str) -> SimTask:
    """The simulated task of that name; one error line for a name no task has, and another
    for a task with a spec but no simulation (a lab's own task)."""
    if name not in _TASKS:
        get_settings()  # names the data dir's task files: a declared task is known, not simulated
        get_task_spec(name)
        known = ", ".join(task_names())
        raise UnknownTaskError(f"task {name!r} has no simulation: simulated tasks are {known}")
    return _TASKS[name]


for _module in pkgutil.iter_modules(__path__):
    register_task(importlib.import_module(f"{__name__}.{_module.name}").TASK)

# A parameter naming a simulated task: a deployment's form offers the registered ones.
SimTaskName = Annotated[str, Field(json_schema_extra={"enum": task_names()})]
