"""Prefect cache policies from artefact keys (DESIGN.md 3, 11): a cache hit spans flow runs.

Never Prefect's `DEFAULT` policy, which contains `RUN_ID` and so never caches across runs. Kept
apart from storage/artefacts.py and storage/datasets.py so that those import without Prefect
(the command line lists datasets in well under a second).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from prefect.cache_policies import CachePolicy
from prefect.context import TaskRunContext

from storage.artefacts import PREFECT_RECORD, StageSpec
from storage.datasets import dataset_id


class _RecordKeyPolicy(CachePolicy):
    """A policy whose key is a path of the Prefect record file, computed from the task's inputs."""

    def record(self, inputs: dict[str, Any]) -> str:
        raise NotImplementedError

    def compute_key(
        self,
        task_ctx: TaskRunContext,
        inputs: dict[str, Any],
        flow_parameters: dict[str, Any],
        **kwargs: Any,
    ) -> str:
        return self.record(inputs)


@dataclass
class ArtefactCachePolicy(_RecordKeyPolicy):
    """Prefect cache key = the artefact key (never RUN_ID or the flow run), so hits span runs.

    The task must take `params` (the stage's pydantic parameters) and one `str` argument per
    name in `stage.inputs`. The key names the record file inside the artefact folder.
    """

    stage: StageSpec = field(default_factory=lambda: StageSpec("", "", ()))

    def record(self, inputs: dict[str, Any]) -> str:
        key = self.stage.key(inputs["params"], **{name: inputs[name] for name in self.stage.inputs})
        return f"{self.stage.name}/{key}/{PREFECT_RECORD}"


@dataclass
class DatasetCachePolicy(_RecordKeyPolicy):
    """Prefect cache key of the dataset build: its content-addressed id.

    The task takes `task_name`, `recording_keys` (recording id -> last stage key) and `params`;
    its result storage is the datasets folder, so the record lives inside the dataset it names.
    """

    def record(self, inputs: dict[str, Any]) -> str:
        ds_id = dataset_id(inputs["task_name"], inputs["recording_keys"], inputs["params"])
        return f"{ds_id}/{PREFECT_RECORD}"
