"""Per-frame dataset rows of an episode, and the train/validation split by recording.

Stage outputs (decoded frame arrays, phases, gripper poses, object poses) -> what a row of
DESIGN.md 4.5 holds for every kept frame: REF (the upright camera at the episode's first
manipulation frame, DESIGN.md 4.2), latched object poses (paper 3.3), the ICT tokens and mask,
the bimanual action and mask, object poses and the 2D trace targets (DESIGN.md 4.3, 4.4).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import HANDS, LEFT, MAX_OBJECTS, NUM_TRACE_KEYPOINTS, POSE9, RIGHT
from schemas.errors import StageError
from schemas.geometry import invert_T, pose9_from_T
from schemas.task_specs import TaskSpec
from tasks.anchor import ANCHOR_VERSION, active_anchors
from tasks.decode import FrameArrays, PinholeCamera
from tasks.latching import LATCHING_VERSION, LatchParams, latch_objects
from tasks.retarget import RetargetResult
from tasks.tokens import (
    TOKENS_VERSION,
    build_actions,
    build_tokens,
    project_keypoints_2d,
    reference_frame,
    to_ref,
)

ROWS_VERSION = f"2.tokens{TOKENS_VERSION}.latching{LATCHING_VERSION}.anchor{ANCHOR_VERSION}"


class RowParams(BaseModel, frozen=True):
    """Parameters of the latching/tokens stage (part of its artefact key)."""

    latch: LatchParams = Field(default_factory=LatchParams)


class SplitParams(BaseModel, frozen=True):
    """Train/validation split by recording, so no validation frame has a sibling in training."""

    val_fraction: float = Field(0.2, ge=0.0, lt=1.0)
    seed: str = "humanego-split-v1"


@dataclass(frozen=True)
class EpisodeRows:
    """One episode's kept frames [first_frame, last_frame] (n rows), in REF unless named."""

    first_frame: int
    last_frame: int
    T_world_ref: np.ndarray  # (4, 4)
    timestamps_ns: np.ndarray  # (n,)
    ict: np.ndarray  # (n, MAX_ENTITIES, 29) float32
    ict_mask: np.ndarray  # (n, MAX_ENTITIES)
    action: np.ndarray  # (n, 20) float32
    action_mask: np.ndarray  # (n, 20)
    object_poses: np.ndarray  # (n, MAX_OBJECTS, 9) float32, metres; anchor first
    object_mask: np.ndarray  # (n, MAX_OBJECTS)
    keypoints_2d: np.ndarray  # (n, 3, 2) float32 normalised image coordinates
    keypoints_2d_mask: np.ndarray  # (n, 3)
    # What the visual stage draws: grippers and objects in REF, grasp opening and command.
    T_ref_ee: np.ndarray  # (n, 2, 4, 4), NaN where not valid
    hand_valid: np.ndarray  # (n, 2)
    grasp: np.ndarray  # (n, 2) opening in [0, 1]
    grasp_closed: np.ndarray  # (n, 2)
    T_ref_objects: np.ndarray  # (n, M, 4, 4) task-spec order, latched
    anchor_index: np.ndarray  # (n,) int8 the active anchor (tasks/anchor.py), task-spec order

    @property
    def length(self) -> int:
        return len(self.timestamps_ns)

    def save(self, path: Path) -> None:
        np.savez(path, **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: Path) -> EpisodeRows:
        with np.load(path) as data:
            values = {f.name: data[f.name] for f in fields(cls)}
        values["first_frame"] = int(values["first_frame"])
        values["last_frame"] = int(values["last_frame"])
        return cls(**values)


def used_hands(valid: np.ndarray, task_spec: TaskSpec) -> np.ndarray:
    """(N, 2) hand validity with the arms the task does not use masked (DESIGN.md 4.3)."""
    return np.asarray(valid, bool) & np.array([hand in task_spec.arms for hand in HANDS])


def latch_recording(
    first_frame: int,
    gripper: RetargetResult,
    T_world_objects: np.ndarray,
    task_spec: TaskSpec,
    params: RowParams,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, M, 4, 4) world object poses per frame (the sweep poses, latched from `first_frame`
    on) and (N,) the active anchor per frame (tasks/anchor.py).

    One latch runs through the rest of the recording, kept or not, so that an object carried
    across a dropped transition frame or into a later episode is where the hand left it.
    """
    n = len(gripper.valid)
    hand_valid = used_hands(gripper.valid, task_spec)
    closed = gripper.grasp_closed & hand_valid
    # Pushes slide perpendicular to the default up, z: the MPS world frame is gravity-aligned.
    latched = latch_objects(
        gripper.T_world_ee[first_frame:],
        closed[first_frame:],
        hand_valid[first_frame:],
        T_world_objects,
        params.latch,
        task_spec.pushed_indices,
        hinged=task_spec.hinged_indices,
        slid=task_spec.slid_indices,
    )
    poses = np.broadcast_to(T_world_objects, (n, *T_world_objects.shape)).copy()
    poses[first_frame:] = latched.T_ref_objects
    anchors = np.full(n, task_spec.object_index(task_spec.anchor), np.int8)
    anchors[first_frame:] = active_anchors(task_spec, latched.T_ref_objects, latched.holder)
    return poses, anchors


def episode_rows(
    first_frame: int,
    last_frame: int,
    arrays: FrameArrays,
    camera: PinholeCamera,
    gripper: RetargetResult,
    T_world_objects: np.ndarray,
    anchors: np.ndarray,
    task_spec: TaskSpec,
) -> EpisodeRows:
    """Rows of frames [first_frame, last_frame] (inclusive) of a decoded recording.

    T_world_objects: (N, M, 4, 4) latched object poses of every recording frame and anchors
    (N,) the active anchor of each (`latch_recording`), in `task_spec.objects` order. The
    active anchor is the ICT's and the object poses' first entity and the 2D trace's target.
    """
    sl = slice(first_frame, last_frame + 1)
    n = last_frame - first_frame + 1
    m = len(task_spec.objects)
    if T_world_objects.shape[1:] != (m, 4, 4):
        raise StageError(f"rows: object poses {T_world_objects.shape}, expected (N, {m}, 4, 4)")
    T_world_ref = reference_frame(arrays.T_world_camera, first_frame)
    hand_valid = used_hands(gripper.valid[sl], task_spec)
    T_ref_ee = to_ref(T_world_ref, gripper.T_world_ee[sl])
    closed = gripper.grasp_closed[sl] & hand_valid
    T_ref_objects = to_ref(T_world_ref, T_world_objects[sl])  # (n, M, 4, 4)
    anchor = np.asarray(anchors[sl], np.int8)
    ict, ict_mask = _tokens_by_anchor(T_ref_ee, hand_valid, closed, T_ref_objects, anchor)
    action, action_mask = build_actions(T_ref_ee, closed, hand_valid)

    object_poses = np.zeros((n, MAX_OBJECTS, POSE9), np.float32)
    for a in np.unique(anchor):  # the active anchor first (DESIGN.md 4.5)
        rows = anchor == a
        order = [a, *(i for i in range(m) if i != a)]
        object_poses[rows, :m] = pose9_from_T(T_ref_objects[rows][:, order])
    object_mask = np.zeros((n, MAX_OBJECTS), bool)
    object_mask[:, :m] = True

    points_ref = np.zeros((n, NUM_TRACE_KEYPOINTS, 3))
    points_ref[:, 0] = np.nan_to_num(T_ref_ee[:, LEFT, :3, 3])
    points_ref[:, 1] = np.nan_to_num(T_ref_ee[:, RIGHT, :3, 3])
    points_ref[:, 2] = T_ref_objects[np.arange(n), anchor, :3, 3]
    trace_valid = np.stack([hand_valid[:, LEFT], hand_valid[:, RIGHT], np.ones(n, bool)], -1)
    T_cam_ref = invert_T(arrays.T_world_camera[sl]) @ T_world_ref
    uv, uv_mask = project_keypoints_2d(
        points_ref, trace_valid, camera.K, camera.width, camera.height, T_cam_ref
    )
    return EpisodeRows(
        first_frame=first_frame,
        last_frame=last_frame,
        T_world_ref=T_world_ref,
        timestamps_ns=arrays.timestamps_ns[sl],
        ict=ict,
        ict_mask=ict_mask,
        action=action,
        action_mask=action_mask,
        object_poses=object_poses,
        object_mask=object_mask,
        keypoints_2d=uv.reshape(n, NUM_TRACE_KEYPOINTS, 2),
        keypoints_2d_mask=uv_mask,
        T_ref_ee=T_ref_ee,
        hand_valid=hand_valid,
        grasp=gripper.grasp[sl],
        grasp_closed=closed,
        T_ref_objects=T_ref_objects,
        anchor_index=anchor,
    )


def _tokens_by_anchor(
    T_ref_ee: np.ndarray,
    hand_valid: np.ndarray,
    closed: np.ndarray,
    T_ref_objects: np.ndarray,
    anchor: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """ICT tokens with each frame's active anchor first: one `build_tokens` per anchor."""
    object_valid = np.ones(T_ref_objects.shape[:2], bool)
    ict = mask = None
    for a in np.unique(anchor):
        rows = anchor == a
        t, k = build_tokens(
            T_ref_ee[rows], hand_valid[rows], closed[rows], T_ref_objects[rows],
            object_valid[rows], int(a),
        )  # fmt: skip
        if ict is None:
            ict = np.zeros((len(anchor), *t.shape[1:]), t.dtype)
            mask = np.zeros((len(anchor), *k.shape[1:]), k.dtype)
        ict[rows], mask[rows] = t, k
    return ict, mask


def _split_hash(recording_id: str, seed: str) -> float:
    digest = hashlib.sha256(f"{seed}:{recording_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def split_recordings(recording_ids: Sequence[str], params: SplitParams) -> dict[str, str]:
    """The split ("train" | "val") of each recording, from a hash of its id: stable as
    recordings are added.

    With two or more recordings at least one is validation (the lowest hash) and one training,
    so a small dataset still reports a validation loss; a single recording is training.
    """
    ids = sorted(set(recording_ids))
    if len(ids) <= 1:  # a one-recording dataset is for training
        return dict.fromkeys(ids, "train")
    u = {rid: _split_hash(rid, params.seed) for rid in ids}
    split = {rid: "val" if u[rid] < params.val_fraction else "train" for rid in ids}
    if params.val_fraction > 0 and "val" not in split.values():
        split[min(ids, key=u.__getitem__)] = "val"
    if "train" not in split.values():
        split[max(ids, key=u.__getitem__)] = "train"
    return split


def frame_columns(rows: EpisodeRows, images_jpeg: Sequence[bytes]) -> dict[str, object]:
    """The per-episode frame columns `storage.datasets.DatasetWriter.add_episode` takes."""
    if len(images_jpeg) != rows.length:
        raise StageError(f"rows: {len(images_jpeg)} images for {rows.length} frames")
    return {
        "timestamp_ns": rows.timestamps_ns,
        "observation.ict": rows.ict,
        "observation.ict_mask": rows.ict_mask,
        "action": rows.action,
        "action_mask": rows.action_mask,
        "observation.object_poses": rows.object_poses,
        "observation.object_mask": rows.object_mask,
        "observation.keypoints_2d": rows.keypoints_2d,
        "observation.keypoints_2d_mask": rows.keypoints_2d_mask,
        "observation.image": list(images_jpeg),
    }
