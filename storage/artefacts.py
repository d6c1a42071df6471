"""Content-addressed stage artefacts and the Prefect cache policy built on their keys (DESIGN.md 3).

An artefact key is the sha256 of the stage's name and version, its input artefact keys and its
parameters. Artefacts live under `<data_dir>/artefacts/<stage>/<key>/` and appear there only
once complete: a stage writes into a hidden temporary folder that is published whole (renamed
into place, or uploaded to an object store: storage/location.py). The Prefect result record of
a stage task lives inside its artefact folder, so a cache hit always has its artefact, and
deleting an artefact folder makes that stage (and nothing else) rerun.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from storage.location import LocalFolder, Location, disk_faults
from storage.settings import Settings, get_settings

PREFECT_RECORD = "prefect_result.json"


def artefact_key(stage: str, version: str, inputs: Mapping[str, str], params: BaseModel) -> str:
    """sha256 of the stage, its version, the named input keys and the parameters (sorted JSON)."""
    payload = {
        "stage": stage,
        "version": version,
        "inputs": dict(sorted(inputs.items())),
        "params": json.loads(params.model_dump_json()),
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class StageSpec:
    """A stage's identity: its name, version and which task arguments hold input artefact keys.

    Bump `version` whenever the stage's code changes what it writes.
    """

    name: str
    version: str
    inputs: tuple[str, ...]

    def key(self, params: BaseModel, **inputs: str) -> str:
        if set(inputs) != set(self.inputs):
            raise TypeError(
                f"stage {self.name}: expected inputs {self.inputs}, got {tuple(inputs)}"
            )
        return artefact_key(self.name, self.version, inputs, params)


class ArtefactStore:
    """`<root>/<stage>/<key>/` folders, written atomically and never modified afterwards."""

    def __init__(self, root: Path | Location) -> None:
        self.location = root if isinstance(root, Location) else LocalFolder(Path(root))

    @classmethod
    def from_settings(cls, settings: Settings | None = None) -> ArtefactStore:
        return cls((settings or get_settings()).store("artefacts"))

    def path(self, stage: str, key: str) -> Path:
        """The local folder of a finished artefact (a cached copy when the store is remote)."""
        return self.location.fetch(stage, key)

    def exists(self, stage: str, key: str) -> bool:
        return self.location.complete(stage, key)

    @contextmanager
    def write(self, stage: str, key: str) -> Iterator[Path]:
        """Yield an empty temporary folder; on success it becomes `path(stage, key)` at once.

        On an exception the temporary folder is removed (a full or read-only disk then says so
        in one line), so the next run starts the artefact afresh. When another writer finished
        the same key first, its (identical, content-addressed) artefact is kept and ours dropped.
        """
        tmp = self.location.new_folder(stage, key)
        what = f"artefact {self.location.url(stage, key)}"
        try:
            with disk_faults(what, then="the half-written folder was removed"):
                yield tmp
                published = self.location.publish(tmp, stage, key)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if not published:
            shutil.rmtree(tmp, ignore_errors=True)

    def bind(self, task: Any) -> Any:
        """The Prefect task with its result records stored in this store (beside the artefacts)."""
        return task.with_options(result_storage=self.location.result_storage(), persist_result=True)
