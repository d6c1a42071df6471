"""The perception protocols (DESIGN.md 6): what a detector, segmenter, point tracker and
orientation estimator take and return, so that the CPU defaults, the paper's neural models
(Grounding DINO, SAM2, CoTracker3, Orient-Anything) and the robot frontend's oracle are
interchangeable.

Image conventions: `(H, W, 3) uint8 RGB`; pixel coordinates `(u, v)` = (column, row), with
the centre of the top-left pixel at (0, 0) as OpenCV uses them.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from schemas.task_specs import AppearanceHint


@dataclass(frozen=True)
class Detection:
    """One detected instance: a pixel box (x0, y0, x1, y1), x1/y1 exclusive; a score in [0, 1]."""

    box_xyxy: tuple[float, float, float, float]
    score: float


class Detector(Protocol):
    def detect(self, image: np.ndarray, prompt: str, hint: AppearanceHint) -> list[Detection]:
        """Instances of the object in `image`, best first; empty when there is none.

        A text-prompted model reads `prompt`; the colour detector reads `hint`.
        """
        ...


class Segmenter(Protocol):
    def segment(self, image: np.ndarray, box_xyxy: tuple[float, float, float, float]) -> np.ndarray:
        """(H, W) bool mask of the object inside `box_xyxy`; all False when nothing is found."""
        ...


class PointTracker(Protocol):
    def track(
        self, frames: Iterable[np.ndarray], points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Track `points: (P, 2)` pixels of the first frame through `frames` (F images, streamed).

        Returns `tracks: (F, P, 2)` pixels (NaN where unknown) and `visible: (F, P)` bool;
        row 0 is the query points, all visible.
        """
        ...


class OrientationEstimator(Protocol):
    def estimate(
        self,
        points_world: np.ndarray,
        *,
        image: np.ndarray,
        mask: np.ndarray,
        K: np.ndarray,
        T_world_cam: np.ndarray,
    ) -> np.ndarray:
        """R_world_obj: (3, 3) from the object's triangulated points `(P, 3)` in world, and its
        first-frame view (image, mask, intrinsics K (3, 3), camera pose (4, 4)) for image-based
        estimators such as Orient-Anything."""
        ...
