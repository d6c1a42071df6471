"""The project's exception family: errors a user can act on, printed as one line by the CLI."""

from __future__ import annotations

from pathlib import Path

from pydantic import ValidationError


class HumanEgoError(Exception):
    """Base class: bad input or a failed precondition, never a bug."""


class InvalidRecordingError(HumanEgoError):
    """A recording (or one of its files) is not what the contract in DESIGN.md 4.1 expects."""

    def __init__(self, file: str | Path, field: str, expected: str) -> None:
        self.file = str(file)
        self.field = field
        self.expected = expected
        super().__init__(f"{self.file}: {field}: {expected}")


class UnknownTaskError(HumanEgoError):
    """An inbox folder or command names a task that has no task spec."""


class NotFoundError(HumanEgoError):
    """A recording, dataset, run or evaluation id that the registry does not know."""


class StageError(HumanEgoError):
    """A stage cannot produce its artefact for this input; the flow reports it and goes on."""


class StorageError(HumanEgoError):
    """The registry database or a folder of the data dir cannot take the work: the server is
    down, the disk is full, the mount is read-only. Not bad input: the run stops, nothing kept."""


def first_validation_error(error: ValidationError) -> tuple[str, str, object]:
    """The first of pydantic's errors as (dotted field, message, input): what a one-line
    HumanEgoError names, instead of pydantic's multi-line dump. The field is "" for the whole
    value."""
    first = error.errors()[0]
    return ".".join(str(part) for part in first["loc"]), first["msg"], first.get("input")
