"""The MPS noise model of synthetic recordings: what real SLAM and hand tracking get wrong.

Landmark jitter of a few millimetres, dropped hand frames and short gaps (confidence -1),
repeated rows (a lower effective hand rate), and a slow trajectory drift. Gaps stay short of
the retargeting's 10-frame interpolation limit and confidences above its 0.8 mask (paper E.3),
so noise degrades the data the way real MPS output does without deleting whole grasps.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.geometry import make_T


class NoiseParams(BaseModel):
    landmark_sigma_m: float = Field(0.003, ge=0.0, description="per landmark, per row")
    hand_offset_sigma_m: float = Field(0.002, ge=0.0, description="whole hand, per row")
    drop_probability: float = Field(0.03, ge=0.0, le=1.0, description="single untracked rows")
    gaps_per_s: float = Field(0.15, ge=0.0, description="short tracking gaps")
    gap_frames: tuple[int, int] = (2, 8)
    repeat_probability: float = Field(0.08, ge=0.0, le=1.0, description="row repeats the last")
    confidence: tuple[float, float] = (0.86, 0.99)
    drift_m: float = Field(0.004, ge=0.0, description="trajectory drift reached at the end")
    drift_deg: float = Field(0.15, ge=0.0)
    quality_score: float = 1.0

    @classmethod
    def clean(cls) -> NoiseParams:
        """No noise at all: MPS output equals the ground truth (confidence 1)."""
        return cls(
            landmark_sigma_m=0.0,
            hand_offset_sigma_m=0.0,
            drop_probability=0.0,
            gaps_per_s=0.0,
            repeat_probability=0.0,
            confidence=(1.0, 1.0),
            drift_m=0.0,
            drift_deg=0.0,
        )


def drift_transforms(
    t_s: np.ndarray, duration_s: float, p: NoiseParams, rng: np.random.Generator
) -> np.ndarray:
    """(N, 4, 4) T_mpsworld_world: a smooth drift from identity at t=0 to full size at the end."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    s = np.clip(np.asarray(t_s) / max(duration_s, 1e-9), 0.0, 1.0)
    s = s * s * (3 - 2 * s)  # smoothstep: no velocity jump
    R = Rotation.from_rotvec(np.outer(s, axis) * np.deg2rad(p.drift_deg)).as_matrix()
    return make_T(R, np.outer(s, direction) * p.drift_m)


def hand_tracking_noise(
    landmarks_device: np.ndarray,
    tracked: np.ndarray,
    fps: float,
    p: NoiseParams,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy (N, 2, 21, 3) landmarks (NaN untracked) and (N, 2) confidence (-1 untracked)."""
    n = len(landmarks_device)
    lm = landmarks_device.copy()
    lm += rng.normal(0.0, p.landmark_sigma_m, lm.shape)
    lm += rng.normal(0.0, p.hand_offset_sigma_m, (n, 2, 1, 3))
    ok = tracked.copy()
    ok &= rng.random((n, 2)) >= p.drop_probability
    num_gaps = rng.poisson(p.gaps_per_s * n / fps)
    for _ in range(num_gaps):
        start, hand = int(rng.integers(0, max(n, 1))), int(rng.integers(0, 2))
        ok[start : start + int(rng.integers(p.gap_frames[0], p.gap_frames[1] + 1)), hand] = False
    for i in np.flatnonzero(rng.random(n) < p.repeat_probability):
        if i > 0:
            lm[i] = lm[i - 1]
            ok[i] = ok[i - 1] & ok[i]
    confidence = np.where(ok, rng.uniform(*p.confidence, (n, 2)), -1.0)
    lm[~ok] = np.nan
    return lm, confidence
