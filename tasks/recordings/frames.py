"""Frames recordings (layout in schemas/recording.py): an RGB video with MPS-format CSVs.

Synthetic data, other headsets and re-encoded video arrive this way (DESIGN.md 4.1). The reader
decodes `rgb.mp4` as a stream with PyAV; the writers here are what generators and test fixtures
use to produce the layout, so that reader and writer agree by construction.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from fractions import Fraction
from pathlib import Path
from typing import Literal

import av
import numpy as np
from projectaria_tools.core import calibration
from pydantic import BaseModel, PositiveFloat, PositiveInt, ValidationError

from schemas.errors import InvalidRecordingError, first_validation_error
from schemas.recording import Frame, RecordingMetadata
from tasks.recordings.aria import rgb_camera_calibration
from tasks.recordings.base import MpsBackedRecording
from tasks.recordings.mps_data import MpsData, native_output_captured

RECORDING_JSON = "recording.json"
RGB_VIDEO = "rgb.mp4"
RGB_TIMESTAMPS_CSV = "rgb_timestamps.csv"
DEVICE_CALIBRATION_JSON = "device_calibration.json"
MPS_DIR = "mps"
RGB_TIMESTAMPS_HEADER = "frame_index,timestamp_ns"


class FramesRecordingInfo(BaseModel):
    """recording.json."""

    format: Literal["humanego-frames"] = "humanego-frames"
    version: Literal[1] = 1
    device: str
    profile: str
    fps: PositiveFloat
    synthetic: bool
    width: PositiveInt
    height: PositiveInt


def _read_info(path: Path) -> FramesRecordingInfo:
    try:
        return FramesRecordingInfo.model_validate_json(path.read_bytes())
    except FileNotFoundError:
        raise InvalidRecordingError(
            path, "file", "present (the upload does not contain it)"
        ) from None
    except ValidationError as error:
        field, message, _ = first_validation_error(error)
        raise InvalidRecordingError(path, field or "contents", message) from None


def _read_timestamps(path: Path) -> np.ndarray:
    """(N,) int64 device-time ns, one row per frame, frame_index 0..N-1, strictly increasing."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InvalidRecordingError(
            path, "file", "present (the upload does not contain it)"
        ) from None
    if not lines or lines[0].strip() != RGB_TIMESTAMPS_HEADER:
        raise InvalidRecordingError(path, "header", f"the header {RGB_TIMESTAMPS_HEADER!r}")
    timestamps = []
    for line_no, line in enumerate(lines[1:], start=2):
        fields = line.split(",")
        try:
            index, timestamp_ns = int(fields[0]), int(fields[1])
        except (ValueError, IndexError):
            raise InvalidRecordingError(
                path, f"line {line_no}", f"two integers, got {line!r}"
            ) from None
        if index != line_no - 2:
            raise InvalidRecordingError(
                path, f"line {line_no}, column frame_index", f"{line_no - 2}, got {index}"
            )
        if timestamps and timestamp_ns <= timestamps[-1]:
            raise InvalidRecordingError(
                path,
                f"line {line_no}, column timestamp_ns",
                f"strictly increasing timestamps ({timestamp_ns} follows {timestamps[-1]})",
            )
        timestamps.append(timestamp_ns)
    if not timestamps:
        raise InvalidRecordingError(path, "rows", "one row per frame (the file has none)")
    return np.asarray(timestamps, np.int64)


def _read_calibration(path: Path, width: int, height: int) -> calibration.CameraCalibration:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InvalidRecordingError(
            path, "file", "present (the upload does not contain it)"
        ) from None
    with native_output_captured():
        try:
            device_calibration = calibration.device_calibration_from_json_string(text)
        except RuntimeError as e:
            raise InvalidRecordingError(
                path, "contents", f"an Aria device calibration ({e})"
            ) from None
    if device_calibration is None:
        raise InvalidRecordingError(path, "contents", "an Aria device calibration JSON")
    return rgb_camera_calibration(device_calibration, width, height, path)


class FramesRecording(MpsBackedRecording):
    """A frames-recording folder behind the `Recording` protocol."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        info = _read_info(folder / RECORDING_JSON)
        self._timestamps_ns = _read_timestamps(folder / RGB_TIMESTAMPS_CSV)
        self._video = folder / RGB_VIDEO
        self._check_video(info, len(self._timestamps_ns))
        self._camera = _read_calibration(folder / DEVICE_CALIBRATION_JSON, info.width, info.height)
        self._mps = MpsData.load(folder / MPS_DIR)
        self._metadata = RecordingMetadata(
            kind="frames",
            device=info.device,
            profile=info.profile,
            fps=info.fps,
            num_frames=len(self._timestamps_ns),
            duration_s=float(self._timestamps_ns[-1] - self._timestamps_ns[0]) * 1e-9,
            width=info.width,
            height=info.height,
            synthetic=info.synthetic,
        )

    def _check_video(self, info: FramesRecordingInfo, num_frames: int) -> None:
        """Opens the container only (no decode): size and frame count must match the metadata."""
        if not self._video.is_file():
            raise InvalidRecordingError(
                self._video, "file", "present (the upload does not contain it)"
            )
        try:
            with av.open(str(self._video)) as container:
                if not container.streams.video:
                    raise InvalidRecordingError(self._video, "streams", "a video stream")
                stream = container.streams.video[0]
                size = (stream.codec_context.width, stream.codec_context.height)
                stored_frames = stream.frames
        except av.error.FFmpegError as e:
            raise InvalidRecordingError(
                self._video, "contents", f"a readable video ({e})"
            ) from None
        if size != (info.width, info.height):
            raise InvalidRecordingError(
                self._video,
                "size",
                f"{info.width}x{info.height} as {RECORDING_JSON} says, got {size[0]}x{size[1]}",
            )
        if stored_frames and stored_frames != num_frames:
            raise InvalidRecordingError(
                self._video,
                "frames",
                f"{num_frames} frames ({RGB_TIMESTAMPS_CSV} rows), the video holds {stored_frames}",
            )

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        """Decodes from the first frame and skips to `start`: streaming, never random access."""
        num_frames = len(self._timestamps_ns)
        stop = num_frames if stop is None else min(stop, num_frames)
        if start >= stop:
            return
        index = -1
        try:
            with av.open(str(self._video)) as container:
                for index, video_frame in enumerate(container.decode(video=0)):
                    if index >= stop:
                        break
                    if index >= start:
                        yield Frame(
                            index=index,
                            timestamp_ns=int(self._timestamps_ns[index]),
                            image=video_frame.to_ndarray(format="rgb24"),
                        )
        except av.error.FFmpegError as e:
            raise InvalidRecordingError(
                self._video, f"frame {index + 1}", f"decodable video ({e})"
            ) from None
        if index + 1 < stop:
            raise InvalidRecordingError(
                self._video, "frames", f"{num_frames} decodable frames, decoded only {index + 1}"
            )


# --- writers -----------------------------------------------------------------------------------
def write_recording_info(folder: Path, info: FramesRecordingInfo) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / RECORDING_JSON).write_text(info.model_dump_json(indent=2) + "\n")


def write_rgb_timestamps(folder: Path, timestamps_ns: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rows = (f"{i},{int(t)}" for i, t in enumerate(np.asarray(timestamps_ns, np.int64)))
    (folder / RGB_TIMESTAMPS_CSV).write_text("\n".join([RGB_TIMESTAMPS_HEADER, *rows]) + "\n")


def write_rgb_video(
    folder: Path,
    images: Iterable[np.ndarray],
    fps: float,
    crf: int = 18,
    preset: str = "veryfast",
) -> int:
    """Encode (H, W, 3) uint8 RGB images as H.264 `rgb.mp4`, streaming; returns the frame count.

    `preset` is libx264's speed/size trade-off (the synthetic generator uses "ultrafast")."""
    folder.mkdir(parents=True, exist_ok=True)
    count = 0
    with av.open(str(folder / RGB_VIDEO), "w") as container:
        stream = None
        for image in images:
            if stream is None:
                stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
                stream.height, stream.width = image.shape[:2]
                stream.pix_fmt = "yuv420p"
                stream.options = {"crf": str(crf), "preset": preset}
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
            count += 1
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    return count


def write_device_calibration(folder: Path, device_calibration_json: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    json.loads(device_calibration_json)  # refuse to write something no reader can parse
    (folder / DEVICE_CALIBRATION_JSON).write_text(device_calibration_json)
