"""MPS outputs (trajectory, hand tracking) read through projectaria_tools, checked, interpolated.

Shared by the Aria and frames readers (DESIGN.md 4.1): both hold an `MpsData`. The format checks
run before projectaria's readers because those readers are lenient in ways that lose data: the
hand reader fills missing columns silently, and both print to stderr and return an empty list
when a value fails to parse. Hand rows sit at SLAM-frame times, so hands are interpolated by
timestamp (DESIGN.md 4.2), never matched by row index.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import sys
import tempfile
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import numpy as np
import pandas as pd
from projectaria_tools.core import mps

from schemas.constants import NUM_HAND_LANDMARKS
from schemas.errors import InvalidRecordingError
from schemas.geometry import interpolate_poses, make_T, quat_xyzw_to_matrix, transform_points
from schemas.recording import HandObservations
from tasks.recordings.mps_format import (
    HAND_TRACKING_CSV,
    HAND_TRACKING_V1_COLUMNS,
    HAND_TRACKING_V2_COLUMNS,
    REQUIRED_MPS_FILES,
    TRAJECTORY_COLUMNS,
    TRAJECTORY_CSV,
    TRAJECTORY_GEO_COLUMNS,
)

logger = logging.getLogger(__name__)

# Hand samples further apart than this are not interpolated across (issue 2, DESIGN.md 4.1).
HAND_MAX_GAP_NS = 100_000_000
_capture_lock = threading.RLock()


@contextlib.contextmanager
def native_output_captured() -> Iterator[list[str]]:
    """Redirect the process's stdout/stderr file descriptors while native code runs.

    projectaria_tools' C++ side logs to fd 1 and 2 (it would corrupt `--json` output) and
    reports some faults only there, such as records dropped from a truncated VRS file. The
    captured text is yielded as lines once the block ends, and logged at debug level. The
    descriptors are process-wide, so captures are serialised across threads.
    """
    lines: list[str] = []
    with _capture_lock, tempfile.TemporaryFile(mode="w+b") as sink:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = (os.dup(1), os.dup(2))
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            sink.seek(0)
            lines.extend(sink.read().decode(errors="replace").splitlines())
            for line in lines:
                logger.debug("projectaria_tools: %s", line)


@dataclass(frozen=True)
class Trajectory:
    """Closed-loop trajectory: timestamps_ns (N,) int64 device time, T_world_device (N, 4, 4)."""

    timestamps_ns: np.ndarray
    T_world_device: np.ndarray


@dataclass(frozen=True)
class HandTrack:
    """MPS hand rows as stored, in the device frame.

    timestamps_ns: (M,) int64; landmarks_device: (M, 2, 21, 3) metres, NaN where untracked;
    confidence: (M, 2), -1 where untracked. Hand index 0 = left, 1 = right.
    """

    timestamps_ns: np.ndarray
    landmarks_device: np.ndarray
    confidence: np.ndarray

    @property
    def tracked(self) -> np.ndarray:
        """(M, 2) bool."""
        return self.confidence >= 0


def _check_header(
    path: Path, columns: Sequence[str], expected: Sequence[str], optional: Sequence[str] = ()
) -> None:
    missing = [c for c in expected if c not in columns]
    if missing:
        raise InvalidRecordingError(
            path, f"column {missing[0]}", f"present ({len(missing)} MPS column(s) missing)"
        )
    extra = [c for c in columns if c not in expected and c not in optional]
    if extra:
        raise InvalidRecordingError(
            path, f"column {extra[0]}", f"absent: not an MPS column ({len(extra)} extra)"
        )


def _raw_cell(path: Path, row: int, column: str) -> str:
    """The text of one cell (row 0 = first data row), for error messages."""
    with path.open(errors="replace") as f:
        header = f.readline().rstrip("\n").split(",")
        line = next(itertools.islice(f, row, None), "").rstrip("\n").split(",")
    index = header.index(column)
    return line[index] if index < len(line) else ""


def _read_checked_table(path: Path, text_columns: Sequence[str]) -> pd.DataFrame:
    """The CSV as numbers, after checking every value is finite and timestamps increase."""
    try:
        table = pd.read_csv(path, dtype={c: str for c in text_columns})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise InvalidRecordingError(path, "contents", f"a CSV file ({e})") from None
    if table.empty:
        raise InvalidRecordingError(path, "rows", "at least one data row (the file has none)")
    for column in table.columns:
        if column in text_columns:
            continue
        values = table[column]
        if not pd.api.types.is_numeric_dtype(values):
            values = table[column] = pd.to_numeric(values, errors="coerce")
        bad = np.flatnonzero(~np.isfinite(values.to_numpy(np.float64)))
        if len(bad):
            raise InvalidRecordingError(
                path,
                f"line {bad[0] + 2}, column {column}",
                f"a finite number, got {_raw_cell(path, int(bad[0]), column)!r}",
            )
    t = table["tracking_timestamp_us"].to_numpy()
    back = np.flatnonzero(np.diff(t) <= 0)
    if len(back):
        line = back[0] + 3
        raise InvalidRecordingError(
            path,
            f"line {line}, column tracking_timestamp_us",
            f"strictly increasing timestamps ({t[back[0] + 1]} follows {t[back[0]]})",
        )
    return table


def _us(ts: timedelta) -> int:
    return ts // timedelta(microseconds=1)


def _reader_rows(path: Path, rows: list, expected: int) -> list:
    if not rows:
        raise InvalidRecordingError(
            path, "rows", "rows readable by projectaria_tools (its reader returned none)"
        )
    if len(rows) != expected:
        raise InvalidRecordingError(
            path, "rows", f"{expected} rows read by projectaria_tools, got {len(rows)}"
        )
    return rows


def read_trajectory(path: Path) -> Trajectory:
    """Read and check an MPS closed_loop_trajectory.csv (the 20 columns, geo columns allowed).

    projectaria's reader must accept the file; the values come from the checked table, the
    same numbers it parses, because converting its per-row pose objects costs about 13 µs a row
    (8 s for ten minutes at 1 kHz).
    """
    header = _read_header(path)
    _check_header(path, header, TRAJECTORY_COLUMNS, TRAJECTORY_GEO_COLUMNS)
    table = _read_checked_table(path, text_columns=("graph_uid",))
    if len(table) < 2:
        raise InvalidRecordingError(path, "rows", "at least two poses to interpolate between")
    with native_output_captured():
        poses = mps.read_closed_loop_trajectory(str(path))
    _reader_rows(path, poses, len(table))
    columns = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")
    pose7 = table[[f"{c}_world_device" for c in columns]].to_numpy(np.float64)
    return Trajectory(
        timestamps_ns=table["tracking_timestamp_us"].to_numpy(np.int64) * 1000,
        T_world_device=make_T(quat_xyzw_to_matrix(pose7[:, 3:]), pose7[:, :3]),
    )


def read_hand_tracking(path: Path) -> HandTrack:
    """Read and check an MPS hand_tracking_results.csv (exactly the v1 or the v2 columns)."""
    header = _read_header(path)
    has_normals = any(c.startswith(("nx_", "ny_", "nz_")) for c in header)
    expected = HAND_TRACKING_V2_COLUMNS if has_normals else HAND_TRACKING_V1_COLUMNS
    _check_header(path, header, expected)
    table = _read_checked_table(path, text_columns=())
    with native_output_captured():
        results = mps.hand_tracking.read_hand_tracking_results(str(path))
    results = _reader_rows(path, results, len(table))
    landmarks = np.full((len(results), 2, NUM_HAND_LANDMARKS, 3), np.nan)
    confidence = np.full((len(results), 2), -1.0)
    for i, result in enumerate(results):
        for h, side in enumerate((result.left_hand, result.right_hand)):
            if side is not None:
                landmarks[i, h] = np.asarray(side.landmark_positions_device)
                confidence[i, h] = side.confidence
    return HandTrack(
        timestamps_ns=np.array([_us(r.tracking_timestamp) for r in results], np.int64) * 1000,
        landmarks_device=landmarks,
        confidence=confidence,
    )


def _read_header(path: Path) -> list[str]:
    if not path.is_file():
        raise InvalidRecordingError(path, "file", "present (the upload does not contain it)")
    with path.open(newline="", errors="replace") as f:
        first = f.readline().strip()
    if not first:
        raise InvalidRecordingError(path, "header", "an MPS CSV header line (the file is empty)")
    return first.split(",")


def interpolate_hands(
    track: HandTrack,
    trajectory: Trajectory,
    query_ns: np.ndarray,
    max_gap_ns: int = HAND_MAX_GAP_NS,
) -> HandObservations:
    """Both hands at the query times, in the world frame.

    Each tracked row is lifted to world with T_world_device at that row's own time, then the
    two tracked rows bracketing a query are interpolated linearly. A query is invalid (NaN,
    confidence -1) outside the tracked span, where those rows are more than `max_gap_ns` apart
    (unless it hits a row exactly), or where the row lies outside the trajectory.
    """
    query = np.asarray(query_ns, dtype=np.int64)
    landmarks = np.full((len(query), 2, NUM_HAND_LANDMARKS, 3), np.nan)
    confidence = np.full((len(query), 2), -1.0)
    valid = np.zeros((len(query), 2), dtype=bool)
    t_traj = trajectory.timestamps_ns
    in_traj = (track.timestamps_ns >= t_traj[0]) & (track.timestamps_ns <= t_traj[-1])
    T_rows = interpolate_poses(t_traj, trajectory.T_world_device, track.timestamps_ns)
    world = transform_points(T_rows[:, None, None], track.landmarks_device)  # (M, 2, 21, 3)
    for h in range(2):
        rows = np.flatnonzero(track.tracked[:, h] & in_traj)
        if len(rows) == 0:
            continue
        if len(rows) == 1:  # a single sample still answers queries at exactly its time
            rows = np.repeat(rows, 2)
        t = track.timestamps_ns[rows]
        i1 = np.clip(np.searchsorted(t, query, side="right"), 1, len(t) - 1)
        i0 = i1 - 1
        t0, t1 = t[i0], t[i1]
        gap = t1 - t0
        ok = (t0 <= query) & (query <= t1) & ((gap <= max_gap_ns) | (query == t0) | (query == t1))
        alpha = np.where(gap > 0, (query - t0) / np.maximum(gap, 1), 0.0)
        a = alpha[ok, None, None]
        r0, r1 = rows[i0[ok]], rows[i1[ok]]
        landmarks[ok, h] = (1 - a) * world[r0, h] + a * world[r1, h]
        c = track.confidence[:, h]
        confidence[ok, h] = (1 - alpha[ok]) * c[r0] + alpha[ok] * c[r1]
        valid[:, h] = ok
    return HandObservations(
        timestamps_ns=query, landmarks_world=landmarks, confidence=confidence, valid=valid
    )


@dataclass(frozen=True)
class MpsData:
    """The MPS outputs a recording needs, from an MPS folder (`slam/`, `hand_tracking/`)."""

    folder: Path
    trajectory: Trajectory
    hand_track: HandTrack

    @classmethod
    def load(cls, mps_dir: Path) -> MpsData:
        for name in REQUIRED_MPS_FILES:
            if not (mps_dir / name).is_file():
                raise InvalidRecordingError(
                    mps_dir / name, "file", "present (part of the MPS output layout)"
                )
        return cls(
            folder=mps_dir,
            trajectory=read_trajectory(mps_dir / TRAJECTORY_CSV),
            hand_track=read_hand_tracking(mps_dir / HAND_TRACKING_CSV),
        )

    def T_world_device(self, timestamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4), interpolated; times outside the trajectory clamp to its ends."""
        t = self.trajectory
        return interpolate_poses(t.timestamps_ns, t.T_world_device, timestamps_ns)

    def hands(self, timestamps_ns: np.ndarray) -> HandObservations:
        return interpolate_hands(self.hand_track, self.trajectory, timestamps_ns)
