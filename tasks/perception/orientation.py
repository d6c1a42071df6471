"""CPU orientation estimation (DESIGN.md 6): principal axes of an object's triangulated points.

Stands in for Orient-Anything (paper section 3.3). Conventions of R_world_obj = [x | y | z]:
- gravity-aligned (the default, for objects resting on a table): z is world up exactly and x is
  the long axis of the points' horizontal footprint (2D principal axes of their x, y). The
  triangulated keypoints lie on the silhouette, a ring roughly perpendicular to the viewing
  direction, so the cloud's own axis of least spread is the view direction, not the object's
  normal; the footprint's long axis is the object's long axis all the same;
- otherwise (full 3D): x is the axis of largest spread, z the axis of least spread signed to
  point up in world;
- x is only defined modulo 180°: its sign gives it a non-negative world-x component (world-y
  when x is along world y); y = z × x (right-handed).
For a round object (a plate) x is arbitrary within the horizontal plane: only z is meaningful.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from schemas.errors import StageError


class PrincipalAxesParams(BaseModel):
    up_world: tuple[float, float, float] = (0.0, 0.0, 1.0)  # MPS world is z up (DESIGN.md 4.2)
    gravity_aligned: bool = True


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def principal_axes_rotation(points_world: np.ndarray, params: PrincipalAxesParams) -> np.ndarray:
    """R_world_obj (3, 3) from points (P, 3), P >= 3, following the module's conventions."""
    pts = np.asarray(points_world, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise StageError(f"principal axes need at least 3 points of shape (P, 3), got {pts.shape}")
    centred = pts - pts.mean(axis=0)
    up = _unit(np.asarray(params.up_world, np.float64))
    if params.gravity_aligned:
        z = up
        horizontal = centred - np.outer(centred @ up, up)
        _, eigvecs = np.linalg.eigh(horizontal.T @ horizontal)
        x = eigvecs[:, 2]
    else:
        _, eigvecs = np.linalg.eigh(centred.T @ centred)  # ascending eigenvalues
        z = eigvecs[:, 0] if eigvecs[:, 0] @ up >= 0 else -eigvecs[:, 0]
        x = eigvecs[:, 2]
    x = _unit(x - (x @ z) * z)
    reference = np.array([1.0, 0.0, 0.0]) if abs(x[0]) > 1e-9 else np.array([0.0, 1.0, 0.0])
    if x @ reference < 0:
        x = -x
    return np.stack([x, np.cross(z, x), z], axis=-1)


class PrincipalAxesOrientation:
    def __init__(self, params: PrincipalAxesParams | None = None) -> None:
        self.params = params or PrincipalAxesParams()

    def estimate(
        self,
        points_world: np.ndarray,
        *,
        image: np.ndarray,
        mask: np.ndarray,
        K: np.ndarray,
        T_world_cam: np.ndarray,
    ) -> np.ndarray:
        """The view is not needed: the shape of the point cloud alone gives the axes."""
        return principal_axes_rotation(points_world, self.params)
