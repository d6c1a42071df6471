"""Hand-to-gripper retargeting (paper section 3.3, appendix E.3): hand landmarks -> virtual gripper.

Per hand and frame: an SE(3) end-effector pose `T_world_ee` (MCP-based frame, fingertip
midpoint) and a grasp scalar from the thumb–index fingertip distance.

Grasp semantics. `grasp` is the paper's g (eq. grasp): the normalised OPENING, 1 = fully open,
0 = closed, after the median filter. `grasp_closed` is True where the gripper is closed:
g below `closed_below` after the flicker-suppression pass. The dataset's action grasp float and
the hand tokens' grasp float store the gripper COMMAND, `float(grasp_closed)`: 1.0 = closed,
0.0 = open (the robot side sends the same command).

Order of operations per hand (appendix E.3, with our reading where it is silent):
1. Confidence masking: a frame counts if `valid`, confidence >= 0.8 and the five retarget
   keypoints are finite.
2. Gap bridging and segment dropping: gaps of at most `max_gap_frames` between counted frames
   are bridged, then bridged detection segments shorter than `min_segment_frames` are dropped
   as ghosts (so that a single dropped frame does not cut a real detection in two).
3. The bridged gaps are filled by linear interpolation of the keypoints.
4. Savitzky–Golay (21, 2) on the five keypoints, per segment.
5. Gripper frame per eq. ee_orientation from the smoothed keypoints; inside bridged gaps the
   rotation is replaced by SLERP between the frames on either side of the gap.
6. EMA (alpha 0.15) on the x and y axes, re-orthonormalised by Gram–Schmidt after each update;
   an incoming axis pointing against the running axis is flipped first (sign consistency).
   By default forward then backward (zero phase, no lag); `ema_zero_phase=False` is the
   paper's causal EMA.
7. From the smoothed tips: position = fingertip midpoint (eq. ee_position), g (eq. grasp);
   then the median filter on g,
   binarisation at `closed_below`, flicker suppression of closed/open runs shorter than
   `min_grasp_run_frames`.
Frames outside kept segments have `valid` False, NaN poses and grasp, and `grasp_closed` False.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field, model_validator
from scipy.ndimage import median_filter
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation, Slerp

from schemas.constants import (
    INDEX_MCP,
    INDEX_TIP,
    NUM_HAND_LANDMARKS,
    RETARGET_KEYPOINTS,
    THUMB_MCP,
    THUMB_TIP,
    WRIST,
)
from schemas.errors import StageError
from schemas.geometry import gram_schmidt, make_T
from tasks.phases import runs

RETARGET_VERSION = "1"


class RetargetParams(BaseModel, frozen=True):
    """Parameters of appendix E.3 / table I (hand-to-gripper retargeting)."""

    confidence_min: float = Field(0.8, ge=0, le=1)  # MPS confidence threshold (E.3)
    min_segment_frames: int = Field(30, ge=1)  # minimum detection segment (E.3)
    max_gap_frames: int = Field(10, ge=0)  # max gap for interpolation (E.3)
    savgol_window: int = Field(21, ge=3)  # Savitzky–Golay window (E.3), odd
    savgol_order: int = Field(2, ge=0)  # Savitzky–Golay polynomial order (E.3)
    ema_alpha: float = Field(0.15, gt=0, le=1)  # EMA on the x and y axes (E.3), weight of new
    # Ours: run the EMA forward then backward. Offline preprocessing need not be causal, and a
    # causal EMA at 0.15 lags the hand by (1 - a) / a = 5.7 frames (7 deg at 40 deg/s).
    ema_zero_phase: bool = True
    # Closed and fully-open fingertip distances, "calibrated per user" (eq. grasp); ours:
    # fingertip keypoints sit in the finger pads, so touching tips are about 2.5 cm apart.
    d_min_m: float = Field(0.025, ge=0)
    d_max_m: float = Field(0.095, gt=0)
    # The paper names the median filter and a "short" flicker pass without sizes; ours.
    median_filter_frames: int = Field(5, ge=1)
    min_grasp_run_frames: int = Field(5, ge=1)
    # g below this = closed (binarisation); ours: 0.65 is a 7 cm tip distance, so a pinch
    # across a 6.5 cm-wide object (a croissant) still counts as closed.
    closed_below: float = Field(0.65, gt=0, lt=1)

    @model_validator(mode="after")
    def _check(self) -> RetargetParams:
        if self.savgol_window % 2 == 0 or self.savgol_order >= self.savgol_window:
            raise ValueError("savgol_window must be odd and larger than savgol_order")
        if self.d_max_m <= self.d_min_m:
            raise ValueError("d_max_m must exceed d_min_m")
        return self


@dataclass(frozen=True)
class RetargetResult:
    """Per frame and hand (left, right): gripper pose, opening g, closed command, validity."""

    T_world_ee: np.ndarray  # (N, 2, 4, 4), NaN where not valid
    grasp: np.ndarray  # (N, 2) g in [0, 1] (1 = open), median-filtered, NaN where not valid
    grasp_closed: np.ndarray  # (N, 2) bool, True = closed
    valid: np.ndarray  # (N, 2) bool


def gripper_rotation(wrist: np.ndarray, thumb_mcp: np.ndarray, index_mcp: np.ndarray) -> np.ndarray:
    """(..., 3, 3) MCP-based gripper frame of eq. ee_orientation from (..., 3) joint positions."""
    x = index_mcp - thumb_mcp  # jaw opening axis
    y = 0.5 * (thumb_mcp + index_mcp) - wrist  # forward axis, before Gram–Schmidt
    return gram_schmidt(x, y)


def gripper_pose_from_keypoints(landmarks: np.ndarray) -> np.ndarray:
    """(..., 21, 3) landmarks -> (..., 4, 4) raw gripper pose (eqs. ee_position, ee_orientation)."""
    lm = np.asarray(landmarks, dtype=np.float64)
    R = gripper_rotation(lm[..., WRIST, :], lm[..., THUMB_MCP, :], lm[..., INDEX_MCP, :])
    return make_T(R, 0.5 * (lm[..., THUMB_TIP, :] + lm[..., INDEX_TIP, :]))


def grasp_from_landmarks(landmarks: np.ndarray, d_min_m: float, d_max_m: float) -> np.ndarray:
    """(..., 21, 3) landmarks -> (...,) raw opening g in [0, 1] (eq. grasp; 1 = open)."""
    lm = np.asarray(landmarks, dtype=np.float64)
    d = np.linalg.norm(lm[..., THUMB_TIP, :] - lm[..., INDEX_TIP, :], axis=-1)
    return np.clip((d - d_min_m) / (d_max_m - d_min_m), 0.0, 1.0)


def _bridge_and_drop(ok: np.ndarray, max_gap: int, min_segment: int) -> np.ndarray:
    """(N,) bool: bridge interior gaps <= max_gap, then drop segments shorter than min_segment."""
    kept = ok.copy()
    segments = runs(ok)
    for (_, b), (a2, _) in itertools.pairwise(segments):
        if a2 - b - 1 <= max_gap:
            kept[b + 1 : a2] = True
    for a, b in runs(kept):
        if b - a + 1 < min_segment:
            kept[a : b + 1] = False
    return kept


def _fill_linear(values: np.ndarray, known: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Linearly interpolate (N, K) values at `fill` frames from the `known` frames."""
    out = values.copy()
    idx = np.flatnonzero(known)
    for k in range(values.shape[1]):
        out[fill, k] = np.interp(np.flatnonzero(fill), idx, values[idx, k])
    return out


def _ema_axes(R: np.ndarray, alpha: float) -> np.ndarray:
    """EMA on the x and y columns of (N, 3, 3) rotations with Gram–Schmidt and sign consistency.

    A plain-float loop: the recursion is sequential and numpy calls on 3-vectors cost more
    than the arithmetic.
    """
    xs, ys = R[:, :, 0].tolist(), R[:, :, 1].tolist()
    x, y = xs[0], ys[0]
    out_x, out_y = [x], [y]
    beta = 1.0 - alpha
    for xn, yn in zip(xs[1:], ys[1:], strict=True):
        sx = alpha if xn[0] * x[0] + xn[1] * x[1] + xn[2] * x[2] >= 0 else -alpha
        sy = alpha if yn[0] * y[0] + yn[1] * y[1] + yn[2] * y[2] >= 0 else -alpha
        x = [beta * x[k] + sx * xn[k] for k in range(3)]
        norm = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
        x = [c / norm for c in x]
        y = [beta * y[k] + sy * yn[k] for k in range(3)]
        d = y[0] * x[0] + y[1] * x[1] + y[2] * x[2]
        y = [y[k] - d * x[k] for k in range(3)]
        norm = math.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
        y = [c / norm for c in y]
        out_x.append(x)
        out_y.append(y)
    return gram_schmidt(np.array(out_x), np.array(out_y))


def _suppress_flicker(closed: np.ndarray, min_run: int) -> np.ndarray:
    """Flip interior closed/open runs shorter than min_run, shortest first."""
    out = closed.copy()
    while True:
        change = np.flatnonzero(out[1:] != out[:-1]) + 1
        bounds = np.concatenate([[0], change, [len(out)]])
        lengths = np.diff(bounds)
        interior = np.arange(1, len(lengths) - 1)
        short = interior[lengths[interior] < min_run]
        if len(short) == 0:
            return out
        r = short[np.argmin(lengths[short])]
        out[bounds[r] : bounds[r + 1]] = ~out[bounds[r]]


def _retarget_one_hand(
    keypoints: np.ndarray, ok: np.ndarray, params: RetargetParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(N, 5, 3) retarget keypoints in RETARGET order + (N,) mask -> T (N,4,4), g, closed, valid."""
    n = len(keypoints)
    T = np.full((n, 4, 4), np.nan)
    g = np.full(n, np.nan)
    closed = np.zeros(n, dtype=bool)
    valid = _bridge_and_drop(ok, params.max_gap_frames, params.min_segment_frames)
    for a, b in runs(valid):
        seg_ok = ok[a : b + 1]
        seg_fill = ~seg_ok
        kp = keypoints[a : b + 1].reshape(-1, 15)
        kp = _fill_linear(kp, seg_ok, seg_fill) if seg_fill.any() else kp.copy()
        window = min(params.savgol_window, (len(kp) - 1) // 2 * 2 + 1)
        if window > params.savgol_order:
            kp = savgol_filter(kp, window, params.savgol_order, axis=0, mode="interp")
        kp = kp.reshape(-1, 5, 3)
        wrist, thumb_mcp, thumb_tip, index_mcp, index_tip = (kp[:, i] for i in range(5))
        R = gripper_rotation(wrist, thumb_mcp, index_mcp)
        # Bridged gaps: SLERP between the rotations on either side (appendix E.3, step 2).
        for ga, gb in runs(seg_fill):
            key = np.array([ga - 1, gb + 1])
            R[ga : gb + 1] = Slerp(key, Rotation.from_matrix(R[key]))(
                np.arange(ga, gb + 1)
            ).as_matrix()
        R = _ema_axes(R, params.ema_alpha)
        if params.ema_zero_phase:
            R = _ema_axes(R[::-1], params.ema_alpha)[::-1]
        T[a : b + 1] = make_T(R, 0.5 * (thumb_tip + index_tip))
        d = np.linalg.norm(thumb_tip - index_tip, axis=-1)
        g_raw = np.clip((d - params.d_min_m) / (params.d_max_m - params.d_min_m), 0.0, 1.0)
        g[a : b + 1] = median_filter(g_raw, size=params.median_filter_frames, mode="nearest")
        closed[a : b + 1] = _suppress_flicker(
            g[a : b + 1] < params.closed_below, params.min_grasp_run_frames
        )
    return T, g, closed, valid


def retarget_hands(
    landmarks_world: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray,
    params: RetargetParams | None = None,
) -> RetargetResult:
    """Both hands' virtual gripper from (N, 2, 21, 3) world landmarks and (N, 2) confidence."""
    params = params or RetargetParams()
    lm = np.asarray(landmarks_world, dtype=np.float64)
    n = len(lm)
    if lm.shape != (n, 2, NUM_HAND_LANDMARKS, 3):
        raise StageError(f"retarget: landmarks_world {lm.shape}, expected (N, 2, 21, 3)")
    if np.shape(confidence) != (n, 2) or np.shape(valid) != (n, 2):
        raise StageError(
            f"retarget: confidence {np.shape(confidence)} and valid {np.shape(valid)},"
            f" expected ({n}, 2) each"
        )
    keypoints = lm[:, :, list(RETARGET_KEYPOINTS)]  # (N, 2, 5, 3)
    finite = np.all(np.isfinite(keypoints), axis=(2, 3))
    ok = np.asarray(valid, dtype=bool) & (np.asarray(confidence) >= params.confidence_min) & finite
    T = np.full((n, 2, 4, 4), np.nan)
    g = np.full((n, 2), np.nan)
    closed = np.zeros((n, 2), dtype=bool)
    out_valid = np.zeros((n, 2), dtype=bool)
    for h in range(2):
        T[:, h], g[:, h], closed[:, h], out_valid[:, h] = _retarget_one_hand(
            keypoints[:, h], ok[:, h], params
        )
    return RetargetResult(T_world_ee=T, grasp=g, grasp_closed=closed, valid=out_valid)
