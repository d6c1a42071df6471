"""Phase detection (paper appendix E.2): head trajectory + hand positions -> a mode per frame.

Each RGB frame gets one of the five kinematic modes; the contiguous runs of kept modes
(MANIP and FINISHED) are the episodes of a recording.

Order of operations (the paper lists the rules, not their order; this is ours):
1. Head linear and angular speed per frame from the trajectory at frame times: per-interval
   finite differences in seconds, averaged as vectors over `speed_smoothing_frames` centred
   frames, then the norm (averaging vectors, not norms, keeps noise from biasing speeds up).
2. Head class per frame: STOP if v < v_stop and w < w_stop; ROTATE if w > w_rot and
   v < v_rot_max; FORWARD otherwise ("the remaining high-linear-speed frames").
3. MANIP is entered once a STOP run has lasted `min_stop_hold_frames`: the run's first
   `min_stop_hold_frames - 1` frames are TRANSITION, the rest MANIP (a shorter run is all
   TRANSITION). Waiting out the hold keeps the head's settling after a sweep out of MANIP.
4. TRANSITION buffer: `transition_buffer_frames` frames centred on every change of this head
   mode sequence (half before, half after the change).
5. Hand demotion, with "fast" meaning that for some tracked hand the mean velocity over a
   centred `hand_window_frames` window (net displacement over the window's duration) exceeds
   `v_hand` (frames without a tracked hand are never fast). By default ("edges") a MANIP
   frame is demoted to TRANSITION when it lies in a fast stretch that touches the start or the
   end of its head-stop run (the hand still reaching as the head comes to rest, or already
   retracting as it starts to move): E.2's purpose, "trimming reaching/retracting motion away
   from the manipulation core", without cutting a reach or a fast transport out of the middle
   of a demonstration. "frames" demotes every fast MANIP frame, as E.2 states the rule.
   Demoted frames get no further buffer. MANIP runs left shorter than
   `min_stop_hold_frames` become TRANSITION (no sliver episodes).
6. FINISHED: in the last MANIP run of the recording, the trailing frames in which the head is
   stopped and no tracked hand moves faster than v_stop form the final hold; if they last at
   least `finished_stop_frames` they become FINISHED. Hand stillness is the mean velocity over
   a centred `finished_stop_frames` window: over one second tracker noise averages out, while
   slow manipulation (a few cm/s) does not.
7. Episodes: contiguous runs of MANIP or FINISHED frames, as inclusive frame ranges.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial.transform import Rotation

from schemas.errors import StageError

PHASES_VERSION = "1"


class Mode(IntEnum):
    """The five kinematic modes of appendix E.2."""

    MANIP = 0
    FORWARD = 1
    ROTATE = 2
    TRANSITION = 3
    FINISHED = 4


KEPT_MODES = (Mode.MANIP, Mode.FINISHED)


class PhaseParams(BaseModel, frozen=True):
    """Thresholds of appendix E.2 / table I (phase detection)."""

    v_stop_mps: float = Field(0.03, gt=0)  # head linear stop threshold (E.2)
    w_stop_radps: float = Field(0.15, gt=0)  # head angular stop threshold (E.2)
    min_stop_hold_frames: int = Field(15, ge=1)  # minimum stop-hold duration (E.2)
    w_rot_radps: float = Field(0.10, gt=0)  # rotate trigger (E.2)
    v_rot_max_mps: float = Field(0.08, gt=0)  # rotate max linear speed (E.2)
    transition_buffer_frames: int = Field(10, ge=0)  # buffer at every mode change (E.2)
    v_hand_mps: float = Field(0.15, gt=0)  # hand-velocity demotion threshold (E.2)
    hand_window_frames: int = Field(5, ge=1)  # hand-velocity averaging window (E.2)
    finished_stop_frames: int = Field(30, ge=1)  # finished-stop length (E.2)
    # Not in the paper: light smoothing of the head speeds against SLAM jitter.
    speed_smoothing_frames: int = Field(5, ge=1)
    # Which fast-hand frames are demoted: "edges" trims reaching/retracting at the start and end
    # of each head-stop run (E.2's stated purpose); "frames" every fast frame (E.2 literally).
    hand_demotion: Literal["edges", "frames"] = "edges"


@dataclass(frozen=True)
class PhaseResult:
    """Modes (N,) int8 with `Mode` codes; episodes as inclusive (first, last) frame ranges."""

    modes: np.ndarray
    episodes: list[tuple[int, int]]


def runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (first, last) index ranges of the True runs of a (N,) bool array."""
    padded = np.concatenate([[False], np.asarray(flags, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _window_velocity_norm(per_interval: np.ndarray, window: int) -> np.ndarray:
    """(N, ...) norm of the NaN-aware mean of (N-1, ..., 3) interval velocities per frame window.

    Interval k joins frames k and k + 1; a centred window of `window` frames holds
    `window - 1` intervals (a window of 1 frame uses the two intervals next to the frame).
    Near the ends the window slides inwards rather than shrinking, so that edge frames are not
    noisier than the rest.
    """
    n_int = len(per_interval)
    width = min(max(window - 1, 2), n_int)
    lo = -((window - 1) // 2) if window > 1 else -1
    start = np.clip(np.arange(n_int + 1) + lo, 0, n_int - width)
    finite = np.isfinite(per_interval)
    zeros = np.zeros((1, *per_interval.shape[1:]))
    csum = np.concatenate([zeros, np.cumsum(np.where(finite, per_interval, 0.0), axis=0)])
    ccount = np.concatenate([zeros, np.cumsum(finite, axis=0)])
    count = ccount[start + width] - ccount[start]
    total = csum[start + width] - csum[start]
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return np.linalg.norm(mean, axis=-1)


def head_speeds(
    timestamps_ns: np.ndarray, T_world_device: np.ndarray, smoothing_frames: int
) -> tuple[np.ndarray, np.ndarray]:
    """Head linear (m/s) and angular (rad/s) speed per frame, (N,) each."""
    dt_s = np.diff(timestamps_ns).astype(np.float64) * 1e-9
    lin = np.diff(T_world_device[:, :3, 3], axis=0) / dt_s[:, None]
    R = T_world_device[:, :3, :3]
    dR = np.einsum("nij,nkj->nik", R[1:], R[:-1])  # R_{i+1} R_i^T: world-frame increment
    ang = Rotation.from_matrix(dR).as_rotvec() / dt_s[:, None]
    return (
        _window_velocity_norm(lin, smoothing_frames),
        _window_velocity_norm(ang, smoothing_frames),
    )


def hand_window_speed(
    timestamps_ns: np.ndarray, hand_positions_world: np.ndarray, window: int
) -> np.ndarray:
    """(N, H) speed of each hand's mean velocity over a centred window; NaN where untracked."""
    dt_s = np.diff(timestamps_ns).astype(np.float64) * 1e-9
    vel = np.diff(hand_positions_world, axis=0) / dt_s[:, None, None]  # (N-1, H, 3), NaN gaps
    return _window_velocity_norm(vel, window)


def _buffer_changes(modes: np.ndarray, buffer: int) -> np.ndarray:
    """Mark `buffer` frames centred on every mode change as TRANSITION."""
    out = modes.copy()
    changes = np.flatnonzero(modes[1:] != modes[:-1]) + 1  # first frame of the new mode
    before, after = buffer // 2, buffer - buffer // 2
    for c in changes:
        out[max(c - before, 0) : min(c + after, len(modes))] = Mode.TRANSITION
    return out


def _validate(timestamps_ns: np.ndarray, T_world_device: np.ndarray, hands: np.ndarray) -> None:
    n = len(timestamps_ns)
    if n < 2:
        raise StageError(f"phases: need at least 2 frames, got {n}")
    if T_world_device.shape != (n, 4, 4) or hands.ndim != 3 or hands.shape[::2] != (n, 3):
        raise StageError(
            f"phases: shapes disagree: timestamps ({n},), T_world_device {T_world_device.shape},"
            f" hand_positions_world {hands.shape}; expected (N,), (N,4,4), (N,H,3)"
        )
    if np.any(np.diff(timestamps_ns) <= 0):
        raise StageError("phases: frame timestamps must be strictly increasing")
    if not np.all(np.isfinite(T_world_device)):
        raise StageError("phases: T_world_device holds non-finite values")


def detect_phases(
    timestamps_ns: np.ndarray,
    T_world_device: np.ndarray,
    hand_positions_world: np.ndarray,
    params: PhaseParams | None = None,
) -> PhaseResult:
    """Modes per frame and the kept episodes; hand positions (N, H, 3) with NaN where untracked.

    A robust point per hand (the palm centre, say) is the natural hand position.
    """
    params = params or PhaseParams()
    timestamps_ns = np.asarray(timestamps_ns, dtype=np.int64)
    T_world_device = np.asarray(T_world_device, dtype=np.float64)
    hands = np.asarray(hand_positions_world, dtype=np.float64)
    _validate(timestamps_ns, T_world_device, hands)

    v, w = head_speeds(timestamps_ns, T_world_device, params.speed_smoothing_frames)
    stop = (v < params.v_stop_mps) & (w < params.w_stop_radps)
    rotate = ~stop & (w > params.w_rot_radps) & (v < params.v_rot_max_mps)
    modes = np.where(stop, Mode.MANIP, np.where(rotate, Mode.ROTATE, Mode.FORWARD)).astype(np.int8)
    for a, b in runs(stop):  # MANIP is entered once the stop has lasted the minimum hold
        modes[a : min(a + params.min_stop_hold_frames - 1, b + 1)] = Mode.TRANSITION
    modes = _buffer_changes(modes, params.transition_buffer_frames)

    hand_speed = hand_window_speed(timestamps_ns, hands, params.hand_window_frames)
    fast = np.max(np.nan_to_num(hand_speed, nan=-np.inf), axis=1) > params.v_hand_mps
    if params.hand_demotion == "edges":  # only fast stretches touching a stop run's ends
        edge = np.zeros_like(fast)
        for a, b in runs(stop):
            slow = np.flatnonzero(~fast[a : b + 1])
            first, last = (a + slow[0], a + slow[-1]) if len(slow) else (b + 1, b)
            edge[a:first] = edge[last + 1 : b + 1] = True
        fast = edge
    modes[(modes == Mode.MANIP) & fast] = Mode.TRANSITION
    manip_runs = runs(modes == Mode.MANIP)
    for a, b in manip_runs:
        if b - a + 1 < params.min_stop_hold_frames:
            modes[a : b + 1] = Mode.TRANSITION
    manip_runs = runs(modes == Mode.MANIP)

    if manip_runs:
        a, b = manip_runs[-1]
        hold_speed = hand_window_speed(  # windows clipped to the run
            timestamps_ns[a : b + 1], hands[a : b + 1], params.finished_stop_frames
        )
        hold_fastest = np.max(np.nan_to_num(hold_speed, nan=-np.inf), axis=1)
        still = stop[a : b + 1] & ~(hold_fastest > params.v_stop_mps)
        moving = np.flatnonzero(~still)
        hold_start = a + (moving[-1] + 1 if len(moving) else 0)
        if b - hold_start + 1 >= params.finished_stop_frames:
            modes[hold_start : b + 1] = Mode.FINISHED

    episodes = runs(np.isin(modes, KEPT_MODES))
    return PhaseResult(modes=modes, episodes=episodes)
