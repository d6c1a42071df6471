"""CPU point tracking (DESIGN.md 6): pyramidal Lucas–Kanade with a forward–backward check.

Stands in for CoTracker3 (paper section 3.3). Frames are consumed one at a time, so a sweep is
never held in memory. Each step is predicted from the previous frame and then re-aligned
against the first frame, so that errors do not accumulate along the sequence (chained steps
drift: a point on a silhouette slides along the edge a little each frame). A point whose
forward-then-backward track does not return to its query (occlusion, leaving the image,
a textureless patch) is dropped and stays invisible: LK, unlike CoTracker3, cannot re-acquire it.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np
from pydantic import BaseModel, Field


class LucasKanadeParams(BaseModel):
    win_size_px: int = Field(21, ge=5)
    max_level: int = Field(3, ge=0)  # pyramid levels above the full image
    max_iterations: int = Field(30, ge=1)
    epsilon: float = Field(0.01, gt=0.0)
    # A point is lost when its forward-backward round trip misses by more than this.
    fb_max_error_px: float = Field(1.0, gt=0.0)
    # Re-align every step against the first frame (no drift; needs the view to change little
    # over the sequence) instead of only chaining frame to frame (follows large changes).
    realign_to_first: bool = False


class LucasKanadeTracker:
    def __init__(self, params: LucasKanadeParams | None = None) -> None:
        self.params = params or LucasKanadeParams()

    def _flow(
        self, src: np.ndarray, dst: np.ndarray, pts: np.ndarray, guess: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Positions in `dst` of `pts` in `src` (starting from `guess` if given), and success."""
        p = self.params
        initial = None if guess is None else guess.reshape(-1, 1, 2).astype(np.float32)
        moved, status, _ = cv2.calcOpticalFlowPyrLK(
            src,
            dst,
            pts.reshape(-1, 1, 2).astype(np.float32),
            initial,
            winSize=(p.win_size_px, p.win_size_px),
            maxLevel=p.max_level,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, p.max_iterations, p.epsilon),
            flags=0 if guess is None else cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        return moved.reshape(-1, 2), status.reshape(-1).astype(bool)

    def track(
        self, frames: Iterable[np.ndarray], points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        frame_iter = iter(frames)
        first = cv2.cvtColor(next(frame_iter), cv2.COLOR_RGB2GRAY)
        height, width = first.shape
        query = np.asarray(points, np.float32).reshape(-1, 2)
        current = query.copy()
        alive = np.ones(len(query), bool)
        tracks, visible = [current.copy()], [alive.copy()]
        prev = first
        for frame in frame_iter:
            gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
            idx = np.flatnonzero(alive)
            if len(idx):
                step, ok_step = self._flow(prev, gray, current[idx])
                if self.params.realign_to_first:
                    forward, ok_f = self._flow(first, gray, query[idx], guess=step)
                    back, ok_b = self._flow(gray, first, forward, guess=query[idx])
                    round_trip = np.linalg.norm(back - query[idx], axis=1)
                else:
                    forward, ok_f = step, ok_step
                    back, ok_b = self._flow(gray, prev, forward, guess=current[idx])
                    round_trip = np.linalg.norm(back - current[idx], axis=1)
                inside = (
                    (forward[:, 0] >= 0)
                    & (forward[:, 0] <= width - 1)
                    & (forward[:, 1] >= 0)
                    & (forward[:, 1] <= height - 1)
                )
                ok = ok_step & ok_f & ok_b & inside & (round_trip <= self.params.fb_max_error_px)
                current[idx[ok]] = forward[ok]
                alive[idx[~ok]] = False
            current[~alive] = np.nan
            tracks.append(current.copy())
            visible.append(alive.copy())
            prev = gray
        return np.stack(tracks).astype(np.float64), np.stack(visible)
