"""CPU orientation estimation (DESIGN.md 6): principal axes of an object's triangulated points.

Stands in for Orient-Anything (paper section 3.3). Conventions of R_world_obj = [x | y | z]:
- x is the long axis (largest spread), its sign chosen so that x has a non-negative world-x
  component (world-y when x is vertical): the long axis is only defined modulo 180°;
- z is the axis of least spread (a resting object's normal), signed to point up in world; when it
  is within `snap_to_up_deg` of world up it is set to up exactly and x is projected onto the
  horizontal plane (objects rest upright on a table, and triangulation noise should not tilt them);
- y = z × x (right-handed).
For a round object (a plate) x is arbitrary within the horizontal plane: only z is meaningful.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, Field

from schemas.errors import StageError


class PrincipalAxesParams(BaseModel):
    up_world: tuple[float, float, float] = (0.0, 0.0, 1.0)  # MPS world is z up (DESIGN.md 4.2)
    snap_to_up_deg: float = Field(30.0, ge=0.0, le=90.0)


def principal_axes_rotation(points_world: np.ndarray, params: PrincipalAxesParams) -> np.ndarray:
    """R_world_obj (3, 3) from points (P, 3), P >= 3, following the module's conventions."""
    pts = np.asarray(points_world, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise StageError(f"principal axes need at least 3 points of shape (P, 3), got {pts.shape}")
    centred = pts - pts.mean(axis=0)
    _, eigvecs = np.linalg.eigh(centred.T @ centred)  # ascending eigenvalues
    up = np.asarray(params.up_world, np.float64)
    up = up / np.linalg.norm(up)
    z, x = eigvecs[:, 0], eigvecs[:, 2]
    if z @ up < 0:
        z = -z
    if np.degrees(np.arccos(np.clip(z @ up, -1.0, 1.0))) <= params.snap_to_up_deg:
        z = up
    x = x - (x @ z) * z
    x = x / np.linalg.norm(x)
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
