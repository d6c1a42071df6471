"""The Aria Gen1 RGB camera for synthetic renders: a wide pinhole view warped into Fisheye624.

The warp table is built once per calibration (DESIGN.md 8): every stored fisheye pixel is
unprojected with projectaria_tools' own calibration model into a ray, and the ray is projected
into the upright pinhole render. `cv2.remap` then applies it per frame. The stored image keeps
Aria's raw sensor orientation (upright rotated 90 degrees counter-clockwise), because the rays
come from the calibration of the stored image.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cv2
import numpy as np
from projectaria_tools.core import calibration

ASSETS = Path(__file__).parent / "assets"
DEFAULT_CALIBRATION_JSON = ASSETS / "aria_gen1_device_calibration.json"
RGB_LABEL = "camera-rgb"

# The MuJoCo camera (x right, y up, looking along -z in the upright image) in the stored RGB
# camera frame (x = upright down, y = upright left, z forward): columns are the MuJoCo axes.
R_RGB_MJCAM = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def load_device_calibration(json_text: str) -> calibration.DeviceCalibration:
    return calibration.device_calibration_from_json_string(json_text)


def rgb_calibration(json_text: str, width: int) -> calibration.CameraCalibration:
    """The RGB camera calibration at a square stream width (stored orientation)."""
    camera = load_device_calibration(json_text).get_camera_calib(RGB_LABEL)
    if int(camera.get_image_size()[0]) == width:
        return camera
    return calibration.rescale_camera_calibration(
        camera, np.array([width, width]), calibration.DeviceVersion.Gen1
    )


def T_device_rgb(json_text: str) -> np.ndarray:
    """(4, 4) RGB camera extrinsic in the device frame."""
    device = load_device_calibration(json_text)
    return device.get_transform_device_sensor(RGB_LABEL).to_matrix()


@dataclass(frozen=True)
class FisheyeWarp:
    """Remap tables from an upright pinhole render (size x size) to the stored fisheye image."""

    map_x: np.ndarray  # (H, W) float32 pinhole column per fisheye pixel
    map_y: np.ndarray
    render_size: int
    fovy_deg: float
    # The same maps in OpenCV's fixed-point form: several times faster to apply.
    fixed_xy: np.ndarray
    fixed_frac: np.ndarray

    def __call__(self, pinhole: np.ndarray, nearest: bool = False) -> np.ndarray:
        if nearest:
            return cv2.remap(pinhole, self.map_x, self.map_y, cv2.INTER_NEAREST,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip
        return cv2.remap(pinhole, self.fixed_xy, self.fixed_frac, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip


@cache
def fisheye_warp(
    json_text: str, width: int, render_size: int, fovy_deg: float, grid_step: int = 4
) -> FisheyeWarp:
    """Build the warp for one calibration: rays from projectaria's unprojection on a coarse grid
    (every `grid_step` pixels, bilinearly refined: the model is smooth) into pinhole pixels."""
    camera = rgb_calibration(json_text, width)
    coarse = np.arange(0, width + grid_step, grid_step, dtype=np.float64)
    rays = np.array(
        [[camera.unproject_no_checks(np.array([u, v])) for u in coarse] for v in coarse]
    )  # (Gv, Gu, 3), stored camera frame
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    scale = np.arange(width, dtype=np.float32) / grid_step
    ui, vi = np.meshgrid(scale, scale)
    fine = np.stack(
        [cv2.remap(rays[..., k].astype(np.float32), ui, vi, cv2.INTER_LINEAR) for k in range(3)],
        axis=-1,
    )
    f = (render_size / 2) / np.tan(np.deg2rad(fovy_deg) / 2)
    c = (render_size - 1) / 2
    z = np.maximum(fine[..., 2], 1e-6)
    # MuJoCo x = -y_rgb, y = -x_rgb, forward = z_rgb; image rows grow downwards.
    map_x = (c - f * fine[..., 1] / z).astype(np.float32)
    map_y = (c + f * fine[..., 0] / z).astype(np.float32)
    behind = fine[..., 2] <= 1e-3
    map_x[behind] = -1e4
    map_y[behind] = -1e4
    fixed_xy, fixed_frac = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
    return FisheyeWarp(map_x, map_y, render_size, fovy_deg, fixed_xy, fixed_frac)


def project_points(
    camera: calibration.CameraCalibration, points_rgb: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) stored-image pixels and (N,) visibility of (N, 3) points in the RGB camera frame."""
    pixels = np.full((len(points_rgb), 2), np.nan)
    visible = np.zeros(len(points_rgb), dtype=bool)
    for i, p in enumerate(points_rgb):
        if not np.isfinite(p).all() or p[2] <= 1e-3:
            continue
        uv = camera.project(p)
        if uv is not None:
            pixels[i] = uv
            visible[i] = True
    return pixels, visible
