"""Decode stage: a recording -> per-frame poses and hands at RGB times, and upright pinhole frames.

Per RGB frame: T_world_device and T_world_rgb from the trajectory, both hands interpolated to
the frame's time (never paired by row index, DESIGN.md 4.2), and the image undistorted to a
pinhole camera and rotated 90° clockwise with its calibration (`rotate_camera_calib_cw90deg`)
at the policy resolution (240x320, paper appendix I). The fisheye-to-pinhole map is built once
per recording from projectaria's projection and applied with `cv2.remap` (DESIGN.md 8:
`distort_by_calibration` per frame costs more than decoding the frame). Frames are streamed
and written as JPEG into a Parquet file in small row groups; nothing holds a recording's images.

REF and every 2D step use the upright policy camera ("camera"), not the stored RGB orientation.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from projectaria_tools.core import calibration
from pydantic import BaseModel, Field

from schemas.constants import POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH
from schemas.errors import StageError
from schemas.recording import Recording

DECODE_VERSION = "1"
ARRAYS_FILE = "arrays.npz"
CAMERA_FILE = "camera.json"
FRAMES_FILE = "frames.parquet"
FRAMES_PER_GROUP = 32
_FRAMES_SCHEMA = pa.schema(
    [
        pa.field("frame_index", pa.int64()),
        pa.field("timestamp_ns", pa.int64()),
        pa.field("jpeg", pa.binary()),
    ]
)


class DecodeParams(BaseModel, frozen=True):
    """Policy camera and encoding; its fields are part of the decode artefact key."""

    width: int = Field(POLICY_IMAGE_WIDTH, gt=0)  # upright policy image, appendix I (240x320)
    height: int = Field(POLICY_IMAGE_HEIGHT, gt=0)
    # 90° across the width keeps the table in view (Aria RGB sees ~110°), close to the D405's
    # 87° on the robot; at 320 px it is a 160 px focal length.
    horizontal_fov_deg: float = Field(90.0, gt=10, lt=150)
    jpeg_quality: int = Field(92, ge=50, le=100)
    # Source pixels per output pixel that the bilinear remap is left with: the frame is first
    # shrunk by the integer factor (INTER_AREA, its fast path) closest to ratio / this, so
    # that the remap does not alias (1408 px Aria frames: by 2).
    target_oversampling: float = Field(2.0, ge=1.0)


@dataclass(frozen=True)
class PinholeCamera:
    """The upright undistorted policy camera: intrinsics and its pose in the device frame."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    T_device_camera: np.ndarray  # (4, 4)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)

    def to_json(self) -> str:
        return json.dumps(
            {
                "width": self.width,
                "height": self.height,
                "fx": self.fx,
                "fy": self.fy,
                "cx": self.cx,
                "cy": self.cy,
                "T_device_camera": self.T_device_camera.tolist(),
            }
        )

    @classmethod
    def from_json(cls, text: str) -> PinholeCamera:
        data = json.loads(text)
        data["T_device_camera"] = np.asarray(data["T_device_camera"], np.float64)
        return cls(**data)


def policy_calibration(
    rgb_calibration: calibration.CameraCalibration, params: DecodeParams
) -> calibration.CameraCalibration:
    """The upright pinhole calibration: linear in the stored orientation, then rotated cw 90°.

    Stored Aria frames are rotated 90° counter-clockwise, so the stored-orientation pinhole is
    `height` wide and `width` tall (DESIGN.md 4.2).
    """
    focal = (params.width / 2) / math.tan(math.radians(params.horizontal_fov_deg) / 2)
    stored = calibration.get_linear_camera_calibration(
        params.height,
        params.width,
        focal,
        rgb_calibration.get_label(),
        rgb_calibration.get_transform_device_camera(),
    )
    return calibration.rotate_camera_calib_cw90deg(stored)


def pinhole_camera(calib: calibration.CameraCalibration) -> PinholeCamera:
    width, height = (int(v) for v in calib.get_image_size())
    fx, fy = (float(v) for v in calib.get_focal_lengths())
    cx, cy = (float(v) for v in calib.get_principal_point())
    return PinholeCamera(
        width, height, fx, fy, cx, cy, calib.get_transform_device_camera().to_matrix()
    )


@dataclass(frozen=True)
class Undistorter:
    """A fisheye-to-pinhole remap built once per recording (DESIGN.md 8)."""

    map_x: np.ndarray  # (H, W) float32: source x of each output pixel (in the shrunk source)
    map_y: np.ndarray
    shrunk_size: tuple[int, int] | None  # (w, h) to resize the source to first, or None

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self.shrunk_size is not None:
            image = cv2.resize(image, self.shrunk_size, interpolation=cv2.INTER_AREA)
        return cv2.remap(
            image,
            self.map_x,
            self.map_y,
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
        )


def build_undistorter(
    source: calibration.CameraCalibration,
    target: calibration.CameraCalibration,
    target_oversampling: float = 2.0,
) -> Undistorter:
    """Map every target pixel's ray into the source image (projectaria's own projection).

    Pixels whose ray the source cannot see map outside the image and come out black.
    """
    width, height = (int(v) for v in target.get_image_size())
    T_source_target = (
        source.get_transform_device_camera().inverse() @ target.get_transform_device_camera()
    ).to_matrix()
    fx, fy = target.get_focal_lengths()
    cx, cy = target.get_principal_point()
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_target = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
    rays_source = rays_target.reshape(-1, 3) @ T_source_target[:3, :3].T
    map_xy = np.full((len(rays_source), 2), -1.0)
    for i, ray in enumerate(rays_source):
        pixel = source.project(ray)
        if pixel is not None:
            map_xy[i] = pixel
    map_xy = map_xy.reshape(height, width, 2)

    src_w, src_h = (int(x) for x in source.get_image_size())
    source_focal = float(source.get_focal_lengths()[0])
    ratio = source_focal / float(fx)  # source pixels per output pixel near the centre
    factor = max(1, round(ratio / target_oversampling))
    shrunk_size = None
    if factor > 1:
        shrunk_size = (src_w // factor, src_h // factor)
        sx, sy = shrunk_size[0] / src_w, shrunk_size[1] / src_h
        # Pixel centres sit at integer coordinates in projectaria and OpenCV alike.
        inside = map_xy[..., 0] >= 0
        map_xy[..., 0] = np.where(inside, (map_xy[..., 0] + 0.5) * sx - 0.5, -1.0)
        map_xy[..., 1] = np.where(inside, (map_xy[..., 1] + 0.5) * sy - 0.5, -1.0)
    return Undistorter(
        map_x=np.ascontiguousarray(map_xy[..., 0], np.float32),
        map_y=np.ascontiguousarray(map_xy[..., 1], np.float32),
        shrunk_size=shrunk_size,
    )


@dataclass(frozen=True)
class FrameArrays:
    """Per-RGB-frame geometry and hands (N frames), in the world frame."""

    frame_index: np.ndarray  # (N,) int64 recording frame index
    timestamps_ns: np.ndarray  # (N,) int64 device time
    T_world_device: np.ndarray  # (N, 4, 4)
    T_world_rgb: np.ndarray  # (N, 4, 4) the RGB camera as Aria stores it
    T_world_camera: np.ndarray  # (N, 4, 4) the upright policy camera (REF, 2D steps)
    landmarks_world: np.ndarray  # (N, 2, 21, 3) metres, NaN where not valid; 0 left, 1 right
    confidence: np.ndarray  # (N, 2), -1 where not tracked
    valid: np.ndarray  # (N, 2) bool

    def save(self, path: Path) -> None:
        np.savez(path, **{k: getattr(self, k) for k in self.__dataclass_fields__})

    @classmethod
    def load(cls, path: Path) -> FrameArrays:
        with np.load(path) as data:
            return cls(**{k: data[k] for k in cls.__dataclass_fields__})


def frame_arrays(recording: Recording, camera: PinholeCamera) -> FrameArrays:
    """Trajectory and both hands at every RGB frame time (interpolated by timestamp)."""
    timestamps_ns = np.asarray(recording.frame_timestamps_ns, np.int64)
    T_world_device = recording.T_world_device(timestamps_ns)
    hands = recording.hands(timestamps_ns)
    return FrameArrays(
        frame_index=np.arange(len(timestamps_ns), dtype=np.int64),
        timestamps_ns=timestamps_ns,
        T_world_device=T_world_device,
        T_world_rgb=T_world_device @ recording.T_device_rgb,
        T_world_camera=T_world_device @ camera.T_device_camera,
        landmarks_world=np.asarray(hands.landmarks_world, np.float64),
        confidence=np.asarray(hands.confidence, np.float64),
        valid=np.asarray(hands.valid, bool),
    )


def encode_jpeg(image_rgb: np.ndarray, quality: int) -> bytes:
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise StageError("decode: JPEG encoding failed")
    return data.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise StageError("decode: a stored frame is not a readable JPEG")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_decoded(recording: Recording, params: DecodeParams, folder: Path) -> DecodedRecording:
    """Decode a whole recording into `folder` (arrays, camera, JPEG frames), streaming frames."""
    target = policy_calibration(recording.rgb_calibration, params)
    camera = pinhole_camera(target)
    arrays = frame_arrays(recording, camera)
    arrays.save(folder / ARRAYS_FILE)
    (folder / CAMERA_FILE).write_text(camera.to_json())
    undistort = build_undistorter(recording.rgb_calibration, target, params.target_oversampling)

    n = len(arrays.timestamps_ns)
    with pq.ParquetWriter(folder / FRAMES_FILE, _FRAMES_SCHEMA) as writer:
        batch: dict[str, list] = {"frame_index": [], "timestamp_ns": [], "jpeg": []}
        for frame in recording.iter_frames():
            if frame.timestamp_ns != arrays.timestamps_ns[frame.index]:
                raise StageError(
                    f"decode: frame {frame.index} has timestamp {frame.timestamp_ns},"
                    f" expected {arrays.timestamps_ns[frame.index]} (frame_timestamps_ns)"
                )
            batch["frame_index"].append(frame.index)
            batch["timestamp_ns"].append(frame.timestamp_ns)
            batch["jpeg"].append(encode_jpeg(undistort(frame.image), params.jpeg_quality))
            if len(batch["jpeg"]) == FRAMES_PER_GROUP:
                writer.write_table(pa.table(batch, schema=_FRAMES_SCHEMA))
                batch = {k: [] for k in batch}
        if batch["jpeg"]:
            writer.write_table(pa.table(batch, schema=_FRAMES_SCHEMA))
    decoded = DecodedRecording(folder)
    if decoded.num_frames != n:
        raise StageError(f"decode: {decoded.num_frames} frames decoded, the recording lists {n}")
    return decoded


class DecodedRecording:
    """A decode artefact: frame arrays and camera in memory, frames read on demand."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.arrays = FrameArrays.load(self.folder / ARRAYS_FILE)
        self.camera = PinholeCamera.from_json((self.folder / CAMERA_FILE).read_text())
        self._frames = pq.ParquetFile(self.folder / FRAMES_FILE)

    @property
    def num_frames(self) -> int:
        return self._frames.metadata.num_rows

    def iter_jpeg(self, start: int = 0, stop: int | None = None) -> Iterator[bytes]:
        """JPEG bytes of frames [start, stop), reading only the row groups that hold them."""
        stop = self.num_frames if stop is None else min(stop, self.num_frames)
        first_group, row = start // FRAMES_PER_GROUP, (start // FRAMES_PER_GROUP) * FRAMES_PER_GROUP
        for group in range(first_group, self._frames.num_row_groups):
            if row >= stop:
                return
            jpegs = self._frames.read_row_group(group, columns=["jpeg"])["jpeg"].to_pylist()
            for data in jpegs:
                if start <= row < stop:
                    yield data
                row += 1

    def iter_images_at(self, indices: Sequence[int]) -> Iterator[np.ndarray]:
        """Frames at `indices`, in that order (a sweep may run backwards in time).

        One pass over the row groups that hold them; only the selected JPEGs are kept.
        """
        order = [int(i) for i in indices]
        if not order:
            return
        lo, hi = min(order), max(order)
        if lo < 0 or hi >= self.num_frames:
            raise StageError(f"decode: frame index out of range 0..{self.num_frames - 1}")
        wanted = set(order)
        jpegs = {
            index: data
            for index, data in enumerate(self.iter_jpeg(lo, hi + 1), lo)
            if index in wanted
        }
        for index in order:
            yield decode_jpeg(jpegs[index])

    def iter_images(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Undistorted upright RGB frames (H, W, 3) uint8 of frames [start, stop)."""
        for data in self.iter_jpeg(start, stop):
            yield decode_jpeg(data)
