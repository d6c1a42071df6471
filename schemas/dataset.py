"""Parquet dataset contract (DESIGN.md 4.5): pyarrow schemas of frames and episodes, dataset.json.

Per-frame columns only: the loader slices action chunks and look-ahead targets at load time.
Names follow LeRobot (`observation.*`, `action`, `episode_index`, `frame_index`, `timestamp`,
`index`, `task_index`).
"""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Literal

import pyarrow as pa
from pydantic import BaseModel

from schemas.constants import (
    ACTION_DIM,
    MAX_ENTITIES,
    MAX_OBJECTS,
    NUM_TRACE_KEYPOINTS,
    POLICY_IMAGE_HEIGHT,
    POLICY_IMAGE_WIDTH,
    POSE9,
    TOKEN_DIM,
)
from schemas.errors import HumanEgoError

SCHEMA_VERSION = 1


def _vec(n: int, dtype: pa.DataType = pa.float32()) -> pa.DataType:
    return pa.list_(dtype, n)


FRAME_SCHEMA = pa.schema(
    [
        pa.field("index", pa.int64()),  # global row index in the dataset
        pa.field("episode_index", pa.int64()),
        pa.field("frame_index", pa.int64()),  # index within the episode
        pa.field("timestamp", pa.float32()),  # seconds since the episode's first frame
        pa.field("timestamp_ns", pa.int64()),  # device time of the source RGB frame
        pa.field("task_index", pa.int64()),
        # ICT tokens (MAX_ENTITIES x 29, row-major) and their validity mask.
        pa.field("observation.ict", _vec(MAX_ENTITIES * TOKEN_DIM)),
        pa.field("observation.ict_mask", _vec(MAX_ENTITIES, pa.bool_())),
        # Per-frame bimanual action in REF: per hand pos (3) + 6D rot (6) + grasp (1), left first.
        pa.field("action", _vec(ACTION_DIM)),
        pa.field("action_mask", _vec(ACTION_DIM, pa.bool_())),  # False on an absent hand's dims
        # Object poses in REF (anchor first, spec order), 9D each, and which are present.
        pa.field("observation.object_poses", _vec(MAX_OBJECTS * POSE9)),
        pa.field("observation.object_mask", _vec(MAX_OBJECTS, pa.bool_())),
        # Normalised image coordinates (u/W, v/H) of left gripper, right gripper, anchor object.
        pa.field("observation.keypoints_2d", _vec(NUM_TRACE_KEYPOINTS * 2)),
        pa.field("observation.keypoints_2d_mask", _vec(NUM_TRACE_KEYPOINTS, pa.bool_())),
        pa.field("observation.image", pa.binary()),  # JPEG, POLICY_IMAGE_HEIGHT x WIDTH RGB
    ]
)

EPISODE_SCHEMA = pa.schema(
    [
        pa.field("episode_index", pa.int64()),
        pa.field("recording_id", pa.string()),
        pa.field("first_frame", pa.int64()),  # recording frame index of the first kept frame
        pa.field("last_frame", pa.int64()),  # inclusive
        pa.field("length", pa.int64()),
        pa.field("duration_s", pa.float64()),
        pa.field("split", pa.string()),  # "train" | "val"
        pa.field("dataset_from_index", pa.int64()),  # first `index` of its frames
        pa.field("T_world_ref", _vec(16, pa.float64())),  # row-major 4x4
        pa.field("intrinsics", _vec(4, pa.float64())),  # fx, fy, cx, cy of the policy image
    ]
)


class FeatureInfo(BaseModel):
    dtype: str
    shape: list[int]
    names: list[str] | None = None


class DatasetInfo(BaseModel):
    """The content of dataset.json."""

    id: str
    task: str
    source_recordings: list[str]
    stage_keys: dict[str, str]
    stage_params: dict[str, dict]
    schema_version: int = SCHEMA_VERSION
    fps: float
    num_episodes: int
    num_frames: int
    image_height: int = POLICY_IMAGE_HEIGHT
    image_width: int = POLICY_IMAGE_WIDTH
    created_at: datetime
    features: dict[str, FeatureInfo]
    # Which object comes first in observation.ict and observation.object_poses and is the 2D
    # trace's `anchor`: each frame's active anchor (tasks/anchor.py; issue 30 item 2), which
    # for a single-step task is its one anchor.
    anchor_order: Literal["active"] = "active"


def check_schema(actual: pa.Schema, expected: pa.Schema, file: Path | str) -> None:
    """Fail loudly when a Parquet file does not carry the contract's columns and types."""
    for field in expected:
        if field.name not in actual.names:
            raise HumanEgoError(
                f"{file}: column {field.name!r}: missing (schema v{SCHEMA_VERSION})"
            )
        got = actual.field(field.name).type
        if got != field.type:
            raise HumanEgoError(f"{file}: column {field.name!r}: expected {field.type}, got {got}")
