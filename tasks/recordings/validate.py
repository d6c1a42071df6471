"""Ingest validation (issue 2, DESIGN.md 7): an upload in, a summary out, or one error line.

Opening a recording already checks each file on its own (layout, CSV columns, finite values,
increasing timestamps, readable VRS or video). This adds the checks across files and the ones
about plausibility: time ranges that overlap, enough tracked hand frames for the task's arms,
hand sizes in metres, and that the last RGB frame decodes. It only reads: no file is changed.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import HANDS, INDEX_MCP, WRIST
from schemas.errors import InvalidRecordingError
from schemas.recording import RecordingKind
from schemas.task_specs import get_task_spec
from tasks.recordings import AnyRecording, open_recording
from tasks.recordings.mps_format import HAND_TRACKING_CSV, TRAJECTORY_CSV

logger = logging.getLogger(__name__)


class ValidationParams(BaseModel):
    """Thresholds of the plausibility checks (service choices: the paper names none)."""

    # Fraction of RGB frames in which each of the task's arms must have a valid hand.
    min_tracked_fraction: float = Field(0.5, ge=0.0, le=1.0)
    # Adult wrist-to-index-MCP distance is about 5-15 cm; only values far outside fail, which
    # catches unit mistakes (millimetres written as metres) and not small or large hands.
    hand_size_range_m: tuple[float, float] = (0.025, 0.30)


class RecordingSummary(BaseModel):
    """What ingest registers about an accepted recording."""

    task: str
    kind: RecordingKind
    device: str
    profile: str
    synthetic: bool
    fps: float
    num_frames: int
    duration_s: float
    width: int
    height: int
    frames_with_pose: int  # RGB frames inside the trajectory's time range
    tracked_hand_fraction: dict[str, float]  # per hand ("left", "right"), over RGB frames
    median_hand_size_m: float | None  # wrist-to-index-MCP, over all tracked hand rows


def _seconds(t_ns: np.ndarray | int) -> str:
    return f"{float(t_ns) * 1e-9:.3f} s"


def _check_overlap(recording: AnyRecording) -> int:
    """Returns the number of RGB frames that have a pose."""
    frames = recording.frame_timestamps_ns
    mps = recording.mps
    traj = mps.trajectory.timestamps_ns
    hands = mps.hand_track.timestamps_ns
    start, stop = max(frames[0], traj[0]), min(frames[-1], traj[-1])
    if start > stop:
        raise InvalidRecordingError(
            mps.folder / TRAJECTORY_CSV,
            "time range",
            f"overlapping the RGB frames ({_seconds(frames[0])} to {_seconds(frames[-1])} device "
            f"time), got {_seconds(traj[0])} to {_seconds(traj[-1])}",
        )
    if max(start, hands[0]) > min(stop, hands[-1]):
        raise InvalidRecordingError(
            mps.folder / HAND_TRACKING_CSV,
            "time range",
            f"overlapping the RGB frames and the trajectory ({_seconds(start)} to "
            f"{_seconds(stop)} device time), got {_seconds(hands[0])} to {_seconds(hands[-1])}",
        )
    return int(((frames >= traj[0]) & (frames <= traj[-1])).sum())


def _median_hand_size_m(recording: AnyRecording, params: ValidationParams) -> float | None:
    track = recording.mps.hand_track
    landmarks = track.landmarks_device[track.tracked]  # (K, 21, 3)
    if len(landmarks) == 0:
        return None
    distances_m = np.linalg.norm(landmarks[:, WRIST] - landmarks[:, INDEX_MCP], axis=-1)
    size_m = float(np.median(distances_m))
    low, high = params.hand_size_range_m
    if not low <= size_m <= high:
        raise InvalidRecordingError(
            recording.mps.folder / HAND_TRACKING_CSV,
            "wrist-to-index-MCP distance",
            f"about 5-15 cm in metres (accepted {low:g}-{high:g} m), got a median of "
            f"{size_m:.4g} m: are the landmarks in another unit?",
        )
    return size_m


def validate_recording(
    path: Path, task: str, params: ValidationParams | None = None
) -> RecordingSummary:
    """Check an upload (a .vrs, its MPS folder, their folder, or a frames folder) for `task`.

    Raises UnknownTaskError or InvalidRecordingError with one line naming file, field, expectation.
    """
    params = params or ValidationParams()
    spec = get_task_spec(task)
    recording = open_recording(path)
    frames_with_pose = _check_overlap(recording)
    num_frames = recording.metadata.num_frames
    if frames_with_pose < num_frames:
        missing = num_frames - frames_with_pose
        logger.warning("%s: %d of %d RGB frames have no pose", path, missing, num_frames)
    meta = recording.metadata
    # Random access for VRS; a full streaming decode for video, which is what proves it whole.
    last = list(recording.iter_frames(num_frames - 1, num_frames))
    if len(last) != 1 or last[0].image.shape[:2] != (meta.height, meta.width):
        raise InvalidRecordingError(
            path, f"RGB frame {num_frames - 1}", f"a decodable {meta.width}x{meta.height} image"
        )
    hand_size_m = _median_hand_size_m(recording, params)
    hands = recording.hands(recording.frame_timestamps_ns)
    fractions = {side: float(hands.valid[:, h].mean()) for h, side in enumerate(HANDS)}
    for arm in spec.arms:
        fraction = fractions[arm]
        if fraction < params.min_tracked_fraction:
            raise InvalidRecordingError(
                recording.mps.folder / HAND_TRACKING_CSV,
                f"{arm} hand",
                f"tracked in at least {params.min_tracked_fraction:.0%} of RGB frames for task "
                f"{task!r}, got {fraction:.0%} ({int(hands.valid[:, HANDS.index(arm)].sum())} of "
                f"{num_frames})",
            )
    return RecordingSummary(
        task=task,
        kind=meta.kind,
        device=meta.device,
        profile=meta.profile,
        synthetic=meta.synthetic,
        fps=meta.fps,
        num_frames=meta.num_frames,
        duration_s=meta.duration_s,
        width=meta.width,
        height=meta.height,
        frames_with_pose=frames_with_pose,
        tracked_hand_fraction=fractions,
        median_hand_size_m=hand_size_m,
    )
