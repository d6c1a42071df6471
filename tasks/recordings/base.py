"""What Aria and frames recordings share: RGB timestamps, the RGB calibration and MPS poses/hands.

A reader fills the four fields in its constructor and adds `iter_frames`; everything else of the
`Recording` protocol (schemas/recording.py) is answered here, in one place.
"""

from __future__ import annotations

import numpy as np
from projectaria_tools.core import calibration

from schemas.recording import HandObservations, RecordingMetadata
from tasks.recordings.mps_data import MpsData


class MpsBackedRecording:
    _timestamps_ns: np.ndarray
    _camera: calibration.CameraCalibration
    _mps: MpsData
    _metadata: RecordingMetadata

    @property
    def metadata(self) -> RecordingMetadata:
        return self._metadata

    @property
    def frame_timestamps_ns(self) -> np.ndarray:
        return self._timestamps_ns

    @property
    def rgb_calibration(self) -> calibration.CameraCalibration:
        return self._camera

    @property
    def T_device_rgb(self) -> np.ndarray:
        return self._camera.get_transform_device_camera().to_matrix()

    @property
    def mps(self) -> MpsData:
        return self._mps

    def T_world_device(self, timestamps_ns: np.ndarray) -> np.ndarray:
        return self._mps.T_world_device(timestamps_ns)

    def T_world_rgb(self, timestamps_ns: np.ndarray) -> np.ndarray:
        return self._mps.T_world_device(timestamps_ns) @ self.T_device_rgb

    def hands(self, timestamps_ns: np.ndarray) -> HandObservations:
        return self._mps.hands(timestamps_ns)
