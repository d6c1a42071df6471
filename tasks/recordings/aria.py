"""Aria Gen1 uploads (DESIGN.md 4.1): `<name>.vrs` beside `mps_<name>_vrs/`, as one `Recording`.

RGB frames, their device-time capture timestamps and the factory calibration come from the VRS
file through projectaria_tools' data provider; poses and hands come from the MPS folder.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from projectaria_tools.core import calibration, data_provider
from projectaria_tools.core.sensor_data import TimeDomain
from projectaria_tools.core.stream_id import StreamId

from schemas.errors import InvalidRecordingError
from schemas.recording import Frame, RecordingMetadata
from tasks.recordings.base import MpsBackedRecording
from tasks.recordings.mps_data import MpsData, native_output_captured

RGB_STREAM_ID = "214-1"
RGB_LABEL = "camera-rgb"
# What the VRS reader logs when a file ends early; it drops the missing records silently.
_TRUNCATION_MARKS = ("beyond the end of the file", "Index incomplete", "Rebuilding index")


def mps_folder_for(vrs_path: Path) -> Path:
    """The MPS download folder that belongs beside a VRS file: `mps_<name>_vrs/`."""
    return vrs_path.parent / f"mps_{vrs_path.stem}_vrs"


def rgb_camera_calibration(
    device_calibration: calibration.DeviceCalibration, width: int, height: int, file: Path
) -> calibration.CameraCalibration:
    """The RGB camera of a device calibration, rescaled to the stream's resolution if needed."""
    camera = device_calibration.get_camera_calib(RGB_LABEL)
    if camera is None:
        raise InvalidRecordingError(file, RGB_LABEL, "an RGB camera in the device calibration")
    calib_w, calib_h = (int(v) for v in camera.get_image_size())
    if (calib_w, calib_h) == (width, height):
        return camera
    if calib_w * height != calib_h * width:
        raise InvalidRecordingError(
            file,
            f"{RGB_LABEL} image size",
            f"the aspect ratio of the {width}x{height} stream, got {calib_w}x{calib_h}",
        )
    try:
        return calibration.rescale_camera_calibration(
            camera, np.array([width, height], np.int32), device_calibration.get_device_version()
        )
    except RuntimeError as e:
        raise InvalidRecordingError(
            file, f"{RGB_LABEL} image size", f"a resolution the camera supports ({e})"
        ) from None


def _open_provider(vrs_path: Path) -> data_provider.VrsDataProvider:
    if not vrs_path.is_file():
        raise InvalidRecordingError(vrs_path, "file", "present (the upload does not contain it)")
    with native_output_captured() as log:
        try:
            provider = data_provider.create_vrs_data_provider(str(vrs_path))
        except RuntimeError as e:
            raise InvalidRecordingError(
                vrs_path, "contents", f"a readable VRS file ({e})"
            ) from None
    if provider is None:
        raise InvalidRecordingError(vrs_path, "contents", "a readable VRS file")
    if any(mark in line for line in log for mark in _TRUNCATION_MARKS):
        raise InvalidRecordingError(
            vrs_path, "contents", "a complete VRS file (it is truncated: records are missing)"
        )
    return provider


class AriaRecording(MpsBackedRecording):
    """A VRS file and its MPS folder behind the `Recording` protocol."""

    def __init__(self, vrs_path: Path, mps_dir: Path | None = None) -> None:
        self.vrs_path = vrs_path
        self._provider = _open_provider(vrs_path)
        self._stream = StreamId(RGB_STREAM_ID)
        if self._stream not in self._provider.get_all_streams():
            raise InvalidRecordingError(vrs_path, f"stream {RGB_STREAM_ID}", "an RGB stream")
        self._timestamps_ns = np.asarray(
            self._provider.get_timestamps_ns(self._stream, TimeDomain.DEVICE_TIME), np.int64
        )
        if len(self._timestamps_ns) == 0:
            raise InvalidRecordingError(vrs_path, f"stream {RGB_STREAM_ID}", "RGB frames")
        back = np.flatnonzero(np.diff(self._timestamps_ns) <= 0)
        if len(back):
            raise InvalidRecordingError(
                vrs_path, f"RGB frame {back[0] + 1} timestamp", "strictly increasing timestamps"
            )
        config = self._provider.get_image_configuration(self._stream)
        device_calibration = self._provider.get_device_calibration()
        if device_calibration is None:
            raise InvalidRecordingError(vrs_path, "calib_json tag", "a device calibration")
        self._camera = rgb_camera_calibration(
            device_calibration, config.image_width, config.image_height, vrs_path
        )
        self._mps = MpsData.load(mps_dir or mps_folder_for(vrs_path))
        meta = self._provider.get_metadata()
        span_s = float(self._timestamps_ns[-1] - self._timestamps_ns[0]) * 1e-9
        self._metadata = RecordingMetadata(
            kind="aria",
            device=meta.device_serial,
            profile=meta.recording_profile,
            fps=float(self._provider.get_nominal_rate_hz(self._stream)),
            num_frames=len(self._timestamps_ns),
            duration_s=span_s,
            width=int(config.image_width),
            height=int(config.image_height),
            synthetic=False,
        )

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        stop = len(self._timestamps_ns) if stop is None else min(stop, len(self._timestamps_ns))
        for index in range(start, stop):
            image, record = self._provider.get_image_data_by_index(self._stream, index)
            if not image.is_valid():
                raise InvalidRecordingError(
                    self.vrs_path, f"RGB frame {index}", "a decodable image"
                )
            yield Frame(
                index=index,
                timestamp_ns=int(record.capture_timestamp_ns),
                image=image.to_numpy_array(),
            )
