"""The one renderer of the virtual parallel-jaw gripper and the object keypoints (paper 3.2).

Human frames (after inpainting the arm) and robot camera frames (after inpainting the robot
arm, paper G.1) both pass through `render_observation`, so the policy sees the same picture
from either embodiment. Inputs are camera-frame geometry only: `T_cam_ee` per arm, the grasp
opening, the closed flag, and object keypoints; nothing here knows about human hands.

EE frame (paper eq. ee_position and ee_orientation): the origin is the fingertip midpoint,
the point between the jaws; x is the jaw opening axis (thumb MCP -> index MCP), y the forward
axis (wrist -> MCP midpoint), z = x × y. The gripper is drawn as projected 3D boxes (two jaws,
a bridge behind them and a stem toward the wrist), shaded per face, so the picture carries
the 6D pose and not only a 2D position.

Camera convention: pinhole, x right, y down, z forward; pixel (u, v) = (column, row) with the
centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from pydantic import BaseModel, Field

from schemas.geometry import transform_points

RGB = tuple[int, int, int]

# Sub-pixel precision of cv2 drawing: coordinates are fixed point with this many fraction bits.
_SHIFT = 4
_SCALE = float(1 << _SHIFT)

# The 6 faces of a box as corner indices (corners ordered by the bits of (x, y, z) signs),
# listed counter-clockwise seen from outside, and their outward normals in the box frame.
_BOX_SIGNS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], float) * 2 - 1
_BOX_FACES = np.array(
    [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
)
_BOX_NORMALS = np.array(
    [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=float
)


class RenderParams(BaseModel):
    """Look of the virtual gripper and keypoints. Sizes roughly follow a WidowX AI gripper.

    The paper (3.2) fixes no dimensions; these are part of the artefact key, and the robot
    frontend must render with the same values as the training data.
    """

    min_opening_m: float = Field(0.006, gt=0)  # jaw gap at grasp 0, so the jaws stay apart
    max_opening_m: float = Field(0.085, gt=0)  # jaw gap at grasp 1 (eq. grasp: 1 = fully open)
    jaw_length_m: float = Field(0.04, gt=0)  # along y, centred on the EE point
    jaw_thickness_m: float = Field(0.01, gt=0)  # along x
    jaw_width_m: float = Field(0.02, gt=0)  # along z
    bridge_depth_m: float = Field(0.016, gt=0)  # along y, behind the jaws
    stem_length_m: float = Field(0.045, gt=0)  # along -y from the bridge toward the wrist
    stem_width_m: float = Field(0.026, gt=0)
    near_m: float = Field(0.03, gt=0)  # geometry closer than this to the camera is not drawn
    open_rgb: RGB = (0, 200, 255)
    closed_rgb: RGB = (255, 40, 150)
    body_rgb: RGB = (70, 80, 95)
    keypoint_radius_px: float = Field(2.5, gt=0)
    # One colour per object, in the task spec's object order (wraps around after the last).
    keypoint_palette: tuple[RGB, ...] = (
        (255, 230, 0),
        (0, 230, 80),
        (255, 120, 0),
        (170, 60, 255),
        (255, 255, 255),
        (0, 120, 255),
    )


def project_points(points_cam: np.ndarray, K: np.ndarray, near_m: float = 1e-3):
    """Pinhole projection of (..., 3) camera-frame points to (..., 2) pixels.

    Returns `(uv, in_front)`: points closer than `near_m` (or behind the camera, or NaN) get
    `in_front = False` and NaN pixels, so callers drop them instead of drawing mirrored points.
    """
    points = np.asarray(points_cam, dtype=np.float64)
    z = points[..., 2]
    in_front = np.isfinite(points).all(axis=-1) & (z > near_m)
    safe_z = np.where(in_front, z, 1.0)
    u = K[0, 0] * points[..., 0] / safe_z + K[0, 1] * points[..., 1] / safe_z + K[0, 2]
    v = K[1, 1] * points[..., 1] / safe_z + K[1, 2]
    uv = np.stack([u, v], axis=-1)
    uv[~in_front] = np.nan
    return uv, in_front


def gripper_opening_m(grasp: float, params: RenderParams) -> float:
    """Jaw gap for a grasp value in [0, 1] (paper eq. grasp: 0 closed, 1 fully open)."""
    g = float(np.clip(grasp, 0.0, 1.0))
    return params.min_opening_m + g * (params.max_opening_m - params.min_opening_m)


def gripper_boxes_ee(grasp: float, params: RenderParams) -> tuple[np.ndarray, np.ndarray]:
    """Box centres (4, 3) and half extents (4, 3) in the EE frame: jaw -x, jaw +x, bridge, stem.

    The two jaw centres are symmetric about the EE origin, so their midpoint is the EE point.
    """
    p = params
    half_gap = gripper_opening_m(grasp, p) / 2
    jaw_x = half_gap + p.jaw_thickness_m / 2
    bridge_y = -p.jaw_length_m / 2 - p.bridge_depth_m / 2
    stem_y = -p.jaw_length_m / 2 - p.bridge_depth_m - p.stem_length_m / 2
    centres = np.array(
        [[-jaw_x, 0.0, 0.0], [jaw_x, 0.0, 0.0], [0.0, bridge_y, 0.0], [0.0, stem_y, 0.0]]
    )
    half = np.array(
        [
            [p.jaw_thickness_m / 2, p.jaw_length_m / 2, p.jaw_width_m / 2],
            [p.jaw_thickness_m / 2, p.jaw_length_m / 2, p.jaw_width_m / 2],
            [jaw_x + p.jaw_thickness_m / 2, p.bridge_depth_m / 2, p.jaw_width_m / 2],
            [p.stem_width_m / 2, p.stem_length_m / 2, p.stem_width_m / 2],
        ]
    )
    return centres, half


def jaw_centres_px(T_cam_ee: np.ndarray, grasp: float, K: np.ndarray, params: RenderParams):
    """(2, 2) pixel positions of the two jaw centres as drawn (NaN when behind the camera)."""
    centres, _ = gripper_boxes_ee(grasp, params)
    uv, _ = project_points(transform_points(T_cam_ee, centres[:2]), K, params.near_m)
    return uv


def render_gripper(
    image: np.ndarray,
    T_cam_ee: np.ndarray,
    grasp: float,
    closed: bool,
    K: np.ndarray,
    params: RenderParams,
) -> None:
    """Draw one gripper into `image` (H, W, 3) uint8 RGB, in place.

    Visible box faces are filled far to near (painter's order), shaded by how squarely they
    face the camera. A box with a corner closer than `near_m` is dropped.
    """
    centres, half = gripper_boxes_ee(grasp, params)
    corners_ee = centres[:, None, :] + half[:, None, :] * _BOX_SIGNS[None]  # (4, 8, 3)
    corners_cam = transform_points(T_cam_ee, corners_ee)
    uv, in_front = project_points(corners_cam, K, params.near_m)
    face_centres = corners_cam[:, _BOX_FACES].mean(axis=2)  # (4 boxes, 6 faces, 3)
    normals_cam = _BOX_NORMALS @ T_cam_ee[:3, :3].T  # (6, 3), the same for every box
    distance = np.linalg.norm(face_centres, axis=-1)
    cos_facing = -np.einsum("fi,bfi->bf", normals_cam, face_centres) / distance
    visible = (cos_facing > 0) & in_front.all(axis=1)[:, None]
    jaw_rgb = params.closed_rgb if closed else params.open_rgb
    base = np.array([jaw_rgb, jaw_rgb, params.body_rgb, params.body_rgb], float)  # per box
    colours = base[:, None, :] * (0.45 + 0.55 * cos_facing[..., None])  # (4, 6, 3)
    polygons = np.round(np.clip(np.nan_to_num(uv), -1e4, 1e4)[:, _BOX_FACES] * _SCALE)
    polygons = polygons.astype(np.int32, order="C")  # (4, 6, 4, 2), C order for cv2
    boxes, faces = np.nonzero(visible)
    for i in np.argsort(-distance[boxes, faces], kind="stable"):
        b, f = boxes[i], faces[i]
        cv2.fillConvexPoly(image, polygons[b, f], colours[b, f].tolist(), cv2.LINE_8, _SHIFT)


def render_keypoints(
    image: np.ndarray, keypoints_cam: Sequence[np.ndarray], K: np.ndarray, params: RenderParams
) -> None:
    """Draw object keypoints (one (P, 3) camera-frame array per object) as dots, in place."""
    radius = round(params.keypoint_radius_px * _SCALE)
    for index, points in enumerate(keypoints_cam):
        colour = params.keypoint_palette[index % len(params.keypoint_palette)]
        uv, in_front = project_points(np.asarray(points).reshape(-1, 3), K, params.near_m)
        for u, v in np.round(np.clip(uv[in_front], -1e4, 1e4) * _SCALE).astype(np.int64).tolist():
            cv2.circle(image, (u, v), radius, colour, -1, cv2.LINE_8, _SHIFT)


def render_observation(
    image: np.ndarray,
    T_cam_ee: np.ndarray,
    ee_valid: np.ndarray,
    grasp: np.ndarray,
    closed: np.ndarray,
    keypoints_cam: Sequence[np.ndarray],
    K: np.ndarray,
    params: RenderParams,
) -> np.ndarray:
    """A copy of `image` with the object keypoints and both grippers drawn (paper 3.2).

    T_cam_ee: (2, 4, 4) per arm (left, right); ee_valid, grasp, closed: (2,). An arm that is
    not valid (not tracked, or unused in a single-arm task) is not drawn. Keypoints are drawn
    first so that a gripper holding an object stays on top.
    """
    out = np.ascontiguousarray(image).copy()
    render_keypoints(out, keypoints_cam, K, params)
    for arm in range(len(T_cam_ee)):
        if ee_valid[arm] and np.isfinite(T_cam_ee[arm]).all():
            render_gripper(out, T_cam_ee[arm], float(grasp[arm]), bool(closed[arm]), K, params)
    return out
