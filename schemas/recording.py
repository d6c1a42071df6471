"""The one `Recording` interface (DESIGN.md 4.1) that Aria and frames recordings both load into.

Everything after decode is blind to which kind a recording was. Readers live in
`tasks/recordings/`; this module only fixes the contract.

Frames-recording layout (a folder):
    recording.json            {"format": "humanego-frames", "version": 1, "device": str,
                               "profile": str, "fps": float, "synthetic": bool,
                               "width": int, "height": int}
    rgb.mp4                   frames as the Aria RGB sensor stores them (not yet rotated)
    rgb_timestamps.csv        header `frame_index,timestamp_ns`, device time, one row per frame
    device_calibration.json   an Aria device calibration JSON (full 2880 resolution is allowed:
                              readers rescale the RGB camera to the stream's width)
    mps/slam/closed_loop_trajectory.csv        the 20-column MPS layout
    mps/slam/online_calibration.jsonl          optional
    mps/slam/summary.json
    mps/hand_tracking/hand_tracking_results.csv  the MPS v2 layout (155 columns)
    mps/hand_tracking/summary.json
    ground_truth/             synthetic only; evaluation code alone may read it
Aria upload layout: `<name>.vrs` beside `mps_<name>_vrs/` with the same `slam/` and
`hand_tracking/` subfolders.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

RecordingKind = Literal["aria", "frames"]


@dataclass(frozen=True)
class RecordingMetadata:
    kind: RecordingKind
    device: str  # serial number or generator name
    profile: str  # Aria recording profile, or "synthetic"
    fps: float
    num_frames: int
    duration_s: float
    width: int  # stored (unrotated) RGB width
    height: int
    synthetic: bool


@dataclass(frozen=True)
class HandObservations:
    """Both hands at a set of query times (N = number of queries), in the world frame.

    landmarks_world: (N, 2, 21, 3) metres, NaN where `valid` is False.
    confidence: (N, 2) MPS confidence, -1 where not tracked.
    valid: (N, 2) False where a hand is not tracked at that time or the nearest tracked
        samples on either side are more than 100 ms apart.
    Hand index 0 = left, 1 = right.
    """

    timestamps_ns: np.ndarray
    landmarks_world: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class Frame:
    index: int
    timestamp_ns: int
    image: np.ndarray  # (H, W, 3) uint8 RGB, as stored (rotated as Aria stores it)


class Recording(Protocol):
    """What every stage reads. `rgb_calibration` is a projectaria_tools CameraCalibration."""

    @property
    def metadata(self) -> RecordingMetadata: ...

    @property
    def frame_timestamps_ns(self) -> np.ndarray:
        """(N,) int64 device-time ns of every RGB frame, strictly increasing."""
        ...

    @property
    def rgb_calibration(self):  # projectaria_tools.core.calibration.CameraCalibration
        """The RGB camera calibration at the stream's resolution (stored orientation)."""
        ...

    @property
    def T_device_rgb(self) -> np.ndarray:
        """(4, 4) RGB camera extrinsic in the device frame."""
        ...

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        """Stream frames [start, stop) in order; never loads the whole recording."""
        ...

    def T_world_device(self, timestamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) device poses interpolated from the closed-loop trajectory."""
        ...

    def T_world_rgb(self, timestamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) = T_world_device(t) @ T_device_rgb."""
        ...

    def hands(self, timestamps_ns: np.ndarray) -> HandObservations:
        """Both hands interpolated to the query times (by timestamp, never by row index)."""
        ...
