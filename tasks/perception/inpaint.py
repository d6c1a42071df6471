"""Inpainting backends (DESIGN.md 6): fill the masked arm pixels of a frame (paper 3.2).

The paper uses LaMa; the defaults here run on CPU with OpenCV and NumPy:
- `OpenCVInpainter`: Telea inpainting, computed at a reduced scale inside large holes so that
  a whole-arm mask stays within the per-frame budget (DESIGN.md 8).
- `PlateInpainter`: the camera saw the table without the hand, during the scene sweep and in
  earlier frames, so hand-free reference frames ("background plates") are warped into the
  current view with the homography of the table plane; pixels none can fill fall back to
  OpenCV. A background memory of earlier frames comes first, so an object moved since the
  sweep leaves no ghost. Points off the plane (objects) are misplaced by parallax as far as
  the camera has moved, which is little while manipulating (the head stands still).
A LaMa backend (ONNX, weights from a configured local path) fits the same `Inpainter`
protocol and ignores the camera view.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import cv2
import numpy as np
from pydantic import BaseModel, Field

from schemas.errors import StageError
from schemas.geometry import invert_T, rotation_angle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraView:
    """Where a pinhole image was taken: intrinsics K (3, 3) and pose T_world_cam (4, 4)."""

    K: np.ndarray
    T_world_cam: np.ndarray


class Inpainter(Protocol):
    def inpaint(self, image: np.ndarray, mask: np.ndarray, view: CameraView) -> np.ndarray:
        """A copy of `image` (H, W, 3) uint8 with the pixels where `mask` (H, W) bool is True
        replaced by background; pixels outside the mask are unchanged. Backends that do not
        use geometry ignore `view`."""
        ...


class InpaintParams(BaseModel):
    """Which backend fills the arm, and its settings; part of the visual stage's key."""

    backend: Literal["opencv", "plate"] = "plate"
    method: Literal["telea", "ns"] = "telea"
    radius_px: int = Field(2, ge=1)  # OpenCV's neighbourhood radius
    # Holes wider than this (pixels, half-width) are inpainted at half resolution: Telea's
    # cost grows with the hole area and its fill is smooth there anyway.
    coarse_above_px: int = Field(3, ge=1)
    max_plates: int = Field(3, ge=1)  # plates tried per frame, nearest viewpoint first
    plate_near_m: float = Field(0.05, gt=0)
    # The memory restarts past this camera motion (metres + radians): the head stands still
    # while manipulating (paper E.2), and the plane homography is exact only on the table.
    memory_reset: float = Field(0.15, gt=0)
    # An object carried off its place leaves stale background this far around its old
    # keypoints (a croissant or a cup is about 10 cm across); they are forgotten then.
    moved_object_radius_m: float = Field(0.06, gt=0)
    moved_object_after_m: float = Field(0.02, gt=0)  # keypoints this far from their start


class OpenCVInpainter:
    """cv2.inpaint at the image's resolution near the hole border, half resolution inside."""

    def __init__(self, params: InpaintParams) -> None:
        self.flags = cv2.INPAINT_TELEA if params.method == "telea" else cv2.INPAINT_NS
        self.radius = params.radius_px
        self.coarse_above_px = params.coarse_above_px

    def inpaint(self, image: np.ndarray, mask: np.ndarray, view: CameraView) -> np.ndarray:
        mask_u8 = mask.astype(np.uint8)
        if not mask_u8.any():
            return image.copy()
        # Distance to the hole border: deep pixels come from a coarse pass, the rim is refined.
        depth = cv2.distanceTransform(mask_u8, cv2.DIST_L2, 3)
        if depth.max() <= self.coarse_above_px:
            return cv2.inpaint(image, mask_u8, self.radius, self.flags)
        height, width = mask.shape
        small_size = (width // 2, height // 2)
        # Area averaging keeps every partly masked coarse pixel in the coarse hole.
        small_mask = (
            cv2.resize(mask_u8 * 255, small_size, interpolation=cv2.INTER_AREA) > 0
        ).astype(np.uint8)
        small = cv2.inpaint(
            cv2.resize(image, small_size, interpolation=cv2.INTER_AREA),
            small_mask,
            self.radius,
            self.flags,
        )
        coarse = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
        out = image.copy()
        deep = depth > self.coarse_above_px
        out[deep] = coarse[deep]
        return cv2.inpaint(out, (mask_u8 & ~deep).astype(np.uint8), self.radius, self.flags)


@dataclass(frozen=True)
class Plane:
    """A plane in the world frame: points X with normal_world · X = offset_m."""

    normal_world: np.ndarray
    offset_m: float


@dataclass(frozen=True)
class BackgroundPlate:
    """A reference frame: image (H, W, 3) uint8, `valid` (H, W) bool where it shows background
    (not the hand or arm, not a movable object), and the view it was taken from."""

    image: np.ndarray
    valid: np.ndarray
    view: CameraView


def horizontal_plane(points_world: np.ndarray, percentile: float = 5.0) -> Plane:
    """The table as the horizontal plane (MPS world is z-up) under points resting on it.

    `points_world`: (P, 3) triangulated object keypoints; objects sit on the table, so a low
    percentile of their heights is the table height, robust to a few outliers below it.
    """
    z = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)[:, 2]
    z = z[np.isfinite(z)]
    if z.size == 0:
        raise StageError("table plane: no finite object keypoints to place the table under")
    return Plane(np.array([0.0, 0.0, 1.0]), float(np.percentile(z, percentile)))


def plane_homography(source: CameraView, target: CameraView, plane: Plane) -> np.ndarray:
    """(3, 3) H mapping source pixels to target pixels for points on `plane` (x_t ~ H x_s)."""
    T_target_source = invert_T(target.T_world_cam) @ source.T_world_cam
    n_source = source.T_world_cam[:3, :3].T @ plane.normal_world
    d_source = plane.offset_m - plane.normal_world @ source.T_world_cam[:3, 3]
    R, t = T_target_source[:3, :3], T_target_source[:3, 3]
    return target.K @ (R + np.outer(t, n_source) / d_source) @ np.linalg.inv(source.K)


def _view_distance(T_world_cams: np.ndarray, view: CameraView) -> np.ndarray:
    """Metres between camera centres plus radians between orientations, from each of the
    (..., 4, 4) camera poses to `view`'s."""
    T = view.T_world_cam
    centres = np.linalg.norm(T_world_cams[..., :3, 3] - T[:3, 3], axis=-1)
    return centres + rotation_angle(T_world_cams[..., :3, :3], T[:3, :3])


def _shrink(valid: np.ndarray) -> np.ndarray:
    """Drop the rim of a valid region: bilinear samples there would blend in masked colours."""
    return cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


_REMAP_COLS = 4096  # OpenCV's remap needs every map side below SHRT_MAX (32767)


def _remap_points(image: np.ndarray, src_uv: np.ndarray, interpolation: int) -> np.ndarray:
    """Sample `image` at M source pixels `src_uv` (M, 2): (M, ...) values, 0 outside the image.

    The points are laid out as rows of `_REMAP_COLS`, since a mask can hold more pixels than
    one remap row may (a robot arm close to the camera covers half of a 240x320 frame).
    """
    m = len(src_uv)
    rows = max(1, -(-m // _REMAP_COLS))
    grid = np.full((rows * _REMAP_COLS, 2), -1e4, np.float32)
    grid[:m] = src_uv
    grid = grid.reshape(rows, _REMAP_COLS, 2)
    out = cv2.remap(
        image, grid[..., 0], grid[..., 1], interpolation, borderMode=cv2.BORDER_CONSTANT
    )
    return out.reshape(rows * _REMAP_COLS, *image.shape[2:])[:m]


class PlateInpainter:
    """Fill the mask from what the camera saw of the table without the hand.

    Sources, in order: a background memory (every earlier frame's unmasked pixels, newest
    first, so an object that has since moved leaves no ghost), then the nearest sweep plates,
    both warped by the table-plane homography; OpenCV fills what none of them saw. Frames must
    come in time order; the memory restarts when the camera moves more than `memory_reset`.
    """

    def __init__(
        self,
        plates: Sequence[BackgroundPlate],
        plane: Plane,
        params: InpaintParams,
        fallback: Inpainter | None = None,
    ) -> None:
        self.plates = [BackgroundPlate(p.image, _shrink(p.valid), p.view) for p in plates]
        self._plate_poses = np.array([p.view.T_world_cam for p in self.plates]).reshape(-1, 4, 4)
        self.plane = plane
        self.max_plates = params.max_plates
        self.near_m = params.plate_near_m
        self.memory_reset = params.memory_reset
        self.fallback = fallback or OpenCVInpainter(params)
        self.memory: BackgroundPlate | None = None
        if not self.plates:
            log.warning("no background plates: pixels the memory lacks fall back to OpenCV")

    def _sources(self, view: CameraView) -> list[BackgroundPlate]:
        """The memory, then the `max_plates` plates nearest the view (all plates in one call:
        one call per plate per frame was a fifth of the visual stage)."""
        distance = _view_distance(self._plate_poses, view)
        nearest = np.argsort(distance, kind="stable")[: self.max_plates]
        return ([self.memory] if self.memory else []) + [self.plates[i] for i in nearest]

    def _sample(self, plate: BackgroundPlate, view: CameraView, uv: np.ndarray):
        """Colours (M, 3) and a validity flag (M,) of the plate at the plane points seen by
        the current view's pixels `uv` (M, 2)."""
        T_cam_world = invert_T(view.T_world_cam)
        n_cam = T_cam_world[:3, :3] @ self.plane.normal_world
        d_cam = self.plane.offset_m - self.plane.normal_world @ view.T_world_cam[:3, 3]
        K_inv = np.linalg.inv(view.K)
        rays = uv @ K_inv[:, :2].T + K_inv[:, 2]  # (M, 3), z = 1 for a pinhole
        denom = rays @ n_cam
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = d_cam / denom
        ok = np.isfinite(depth) & (depth > self.near_m)
        points_cam = rays * np.where(ok, depth, 1.0)[:, None]
        T_plate_cam = invert_T(plate.view.T_world_cam) @ view.T_world_cam
        points_plate = points_cam @ T_plate_cam[:3, :3].T + T_plate_cam[:3, 3]
        ok &= points_plate[:, 2] > self.near_m
        proj = points_plate @ plate.view.K.T
        src = (proj[:, :2] / np.where(ok, proj[:, 2], 1.0)[:, None]).astype(np.float32)
        src[~ok] = -1e4
        colours = _remap_points(plate.image, src, cv2.INTER_LINEAR)
        valid = _remap_points(plate.valid.astype(np.uint8), src, cv2.INTER_NEAREST)
        return colours, ok & (valid > 0)

    def _remember(self, image: np.ndarray, mask: np.ndarray, view: CameraView) -> None:
        """Write this frame's unmasked pixels into the memory, kept in one fixed view so that
        no pixel is resampled more than twice however long it stays hidden."""
        seen = _shrink(~mask)
        memory = self.memory
        if memory is None or _view_distance(memory.view.T_world_cam, view) > self.memory_reset:
            self.memory = BackgroundPlate(image.copy(), seen, view)
            return
        H = plane_homography(view, memory.view, self.plane)
        size = (image.shape[1], image.shape[0])
        warped = cv2.warpPerspective(image, H, size, flags=cv2.INTER_LINEAR)
        fresh = cv2.warpPerspective(seen.astype(np.uint8), H, size, flags=cv2.INTER_NEAREST)
        cv2.copyTo(warped, fresh, memory.image)  # in place, where fresh is non-zero
        np.logical_or(memory.valid, fresh.view(bool), out=memory.valid)

    def forget(self, points_world: np.ndarray, radius_m: float) -> None:
        """Background seen within `radius_m` of these (P, 3) points is stale (an object stood
        there and has been carried off): drop it from the memory and the plates."""
        points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        points = points[np.isfinite(points).all(axis=1)]
        for source in ([self.memory] if self.memory else []) + self.plates:
            T_cam_world = invert_T(source.view.T_world_cam)
            points_cam = points @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
            points_cam = points_cam[points_cam[:, 2] > self.near_m]
            stale = np.zeros(source.valid.shape, dtype=np.uint8)
            uv = points_cam @ source.view.K.T
            for (u, v, w), z in zip(uv, points_cam[:, 2], strict=True):
                radius_px = source.view.K[0, 0] * radius_m / z
                centre = (
                    round(float(np.clip(u / w, -1e4, 1e4))),
                    round(float(np.clip(v / w, -1e4, 1e4))),
                )
                cv2.circle(stale, centre, max(round(radius_px), 1), 1, -1)
            source.valid[stale > 0] = False

    def inpaint(self, image: np.ndarray, mask: np.ndarray, view: CameraView) -> np.ndarray:
        out = image.copy()
        rows, cols = np.nonzero(mask)
        todo = np.ones(len(rows), dtype=bool)
        for plate in self._sources(view):
            if not todo.any():
                break
            uv = np.column_stack([cols[todo], rows[todo]]).astype(np.float64)
            colours, ok = self._sample(plate, view, uv)
            index = np.nonzero(todo)[0][ok]
            out[rows[index], cols[index]] = colours[ok]
            todo[index] = False
        if todo.any():
            holes = np.zeros(mask.shape, dtype=bool)
            holes[rows[todo], cols[todo]] = True
            out = self.fallback.inpaint(out, holes, view)
        self._remember(image, mask, view)
        return out


def make_inpainter(
    params: InpaintParams,
    plates: Sequence[BackgroundPlate] = (),
    plane: Plane | None = None,
) -> Inpainter:
    """The backend that `params.backend` names. "plate" needs the table plane."""
    if params.backend == "opencv":
        return OpenCVInpainter(params)
    if plane is None:
        raise StageError("inpaint backend 'plate' needs the table plane (none was estimated)")
    return PlateInpainter(plates, plane, params)
