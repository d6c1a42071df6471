"""MPS file formats (DESIGN.md 4.1): the CSV columns exactly as MPS writes them, and writers.

The writers produce files that projectaria_tools' own readers (`mps.read_closed_loop_trajectory`,
`mps.hand_tracking.read_hand_tracking_results`) read back unchanged: the synthetic generator and
the test fixtures use them, so synthetic recordings go through the same readers as real ones.
Number formatting follows the real files: trajectory poses with fixed decimals, hand values
with six significant digits, zeros and -1 confidence where a hand is not tracked.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.constants import INDEX_MCP, NUM_HAND_LANDMARKS, PALM_CENTER, WRIST
from schemas.geometry import gram_schmidt, matrix_to_quat_xyzw

# --- Folder layout -------------------------------------------------------------------------------
SLAM_DIR = "slam"
HAND_DIR = "hand_tracking"
TRAJECTORY_CSV = f"{SLAM_DIR}/closed_loop_trajectory.csv"
ONLINE_CALIBRATION_JSONL = f"{SLAM_DIR}/online_calibration.jsonl"
SLAM_SUMMARY_JSON = f"{SLAM_DIR}/summary.json"
HAND_TRACKING_CSV = f"{HAND_DIR}/hand_tracking_results.csv"
HAND_SUMMARY_JSON = f"{HAND_DIR}/summary.json"
# Files every MPS folder must hold (online calibration is optional).
REQUIRED_MPS_FILES = (TRAJECTORY_CSV, SLAM_SUMMARY_JSON, HAND_TRACKING_CSV, HAND_SUMMARY_JSON)

# --- closed_loop_trajectory.csv ------------------------------------------------------------------
TRAJECTORY_COLUMNS: tuple[str, ...] = (
    "graph_uid",
    "tracking_timestamp_us",
    "utc_timestamp_ns",
    "tx_world_device",
    "ty_world_device",
    "tz_world_device",
    "qx_world_device",
    "qy_world_device",
    "qz_world_device",
    "qw_world_device",
    "device_linear_velocity_x_device",
    "device_linear_velocity_y_device",
    "device_linear_velocity_z_device",
    "angular_velocity_x_device",
    "angular_velocity_y_device",
    "angular_velocity_z_device",
    "gravity_x_world",
    "gravity_y_world",
    "gravity_z_world",
    "quality_score",
)
# Newer MPS versions append these; readers accept them, writers never produce them.
TRAJECTORY_GEO_COLUMNS: tuple[str, ...] = (
    "geo_available",
    "tx_ecef_device",
    "ty_ecef_device",
    "tz_ecef_device",
    "qx_ecef_device",
    "qy_ecef_device",
    "qz_ecef_device",
    "qw_ecef_device",
)


# --- hand_tracking_results.csv -------------------------------------------------------------------
def _landmark_columns(side: str) -> list[str]:
    return [
        f"{axis}_{side}_landmark_{i}_device"
        for i in range(NUM_HAND_LANDMARKS)
        for axis in ("tx", "ty", "tz")
    ]


def _wrist_pose_columns(side: str) -> list[str]:
    return [f"{c}_{side}_device_wrist" for c in ("tx", "ty", "tz", "qx", "qy", "qz", "qw")]


def _normal_columns(side: str) -> list[str]:
    return [f"{c}_{side}_{kind}_device" for kind in ("palm", "wrist") for c in ("nx", "ny", "nz")]


HAND_TRACKING_V1_COLUMNS: tuple[str, ...] = (
    "tracking_timestamp_us",
    "left_tracking_confidence",
    *_landmark_columns("left"),
    "right_tracking_confidence",
    *_landmark_columns("right"),
    *_wrist_pose_columns("left"),
    *_wrist_pose_columns("right"),
)
# v2 adds palm and wrist normals; it is the version the writers produce.
HAND_TRACKING_V2_COLUMNS: tuple[str, ...] = (
    *HAND_TRACKING_V1_COLUMNS,
    *_normal_columns("left"),
    *_normal_columns("right"),
)
HAND_SIDES = ("left", "right")  # hand index 0 = left, 1 = right

DEFAULT_GRAPH_UID = "00000000-0000-4000-8000-000000000000"
GRAVITY_WORLD = (0.0, 0.0, -9.81)
MPS_VERSION = "1.2.3"  # the version string the real sample summaries carry


def _write_csv(path: Path, header: Iterable[str], row_format: str, rows: Iterable[tuple]) -> None:
    """Write rows with one %-format per row: fast enough for hours of 1 kHz trajectory."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        f.write(",".join(header) + "\n")
        f.writelines(row_format % row + "\n" for row in rows)


def _derivatives_device(
    t_s: np.ndarray, T_world_device: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular velocity (N, 3) in the device frame, by finite differences."""
    if len(t_s) < 2:
        return np.zeros((len(t_s), 3)), np.zeros((len(t_s), 3))
    R = T_world_device[:, :3, :3]
    v_world = np.stack([np.gradient(T_world_device[:, i, 3], t_s) for i in range(3)], axis=-1)
    v_device = np.einsum("nji,nj->ni", R, v_world)
    # Body-frame angular velocity from consecutive relative rotations, last one repeated.
    R_rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
    w = Rotation.from_matrix(R_rel).as_rotvec() / np.diff(t_s)[:, None]
    return v_device, np.concatenate([w, w[-1:]], axis=0)


def write_closed_loop_trajectory(
    path: Path,
    tracking_timestamps_us: np.ndarray,
    T_world_device: np.ndarray,
    *,
    utc_offset_ns: int = 1_700_000_000_000_000_000,
    quality_score: float = 1.0,
    graph_uid: str = DEFAULT_GRAPH_UID,
) -> None:
    """Write (N,) int64 µs device times and (N, 4, 4) poses as MPS closed_loop_trajectory.csv.

    Velocities come from finite differences of the poses; gravity is the MPS world's -z.
    """
    t_us = np.asarray(tracking_timestamps_us, dtype=np.int64)
    T = np.asarray(T_world_device, dtype=np.float64)
    q_xyzw = matrix_to_quat_xyzw(T[:, :3, :3])
    v_device, w_device = _derivatives_device(t_us * 1e-6, T)
    numbers = np.concatenate(
        [T[:, :3, 3], q_xyzw, v_device, w_device, np.tile(GRAVITY_WORLD, (len(t_us), 1))], axis=1
    )
    row_format = ",".join(
        [
            graph_uid.replace("%", "%%"),
            "%d",
            "%d",
            *["%.6f"] * 3,
            *["%.9f"] * 4,
            *["%.6f"] * 9,
            f"{quality_score:g}",
        ]
    )
    utc_ns = [utc_offset_ns + t * 1000 for t in t_us.tolist()]
    rows = zip(t_us.tolist(), utc_ns, *(numbers.T + 0.0).tolist(), strict=True)
    _write_csv(path, TRAJECTORY_COLUMNS, row_format, rows)


def hand_wrist_frames(
    landmarks_device: np.ndarray, side: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Palm and wrist normals (..., 3), T_device_wrist (..., 4, 4) from (..., 21, 3) landmarks.

    Matches the real MPS sample's conventions to within ~15 degrees: the wrist pose sits at
    landmark 5, its x axis along the wrist-to-palm-centre line (towards the palm for the left
    hand, away from it for the right), its y axis opposite the wrist normal.
    """
    wrist = landmarks_device[..., WRIST, :]
    to_index = landmarks_device[..., INDEX_MCP, :] - wrist
    to_pinky = landmarks_device[..., 17, :] - wrist  # pinky MCP-equivalent joint
    to_palm = landmarks_device[..., PALM_CENTER, :] - wrist
    sign = -1.0 if side == "left" else 1.0
    palm_normal = sign * np.cross(to_index, to_pinky)
    palm_normal /= np.maximum(np.linalg.norm(palm_normal, axis=-1, keepdims=True), 1e-12)
    frame = gram_schmidt(-sign * to_palm, -palm_normal)  # y = -wrist normal
    wrist_normal = -frame[..., :, 1]
    T_device_wrist = np.zeros((*wrist.shape[:-1], 4, 4))
    T_device_wrist[..., :3, :3] = frame
    T_device_wrist[..., :3, 3] = wrist
    T_device_wrist[..., 3, 3] = 1.0
    return palm_normal, wrist_normal, T_device_wrist


def write_hand_tracking_results(
    path: Path,
    tracking_timestamps_us: np.ndarray,
    landmarks_device: np.ndarray,
    confidence: np.ndarray,
) -> None:
    """Write MPS v2 hand_tracking_results.csv.

    landmarks_device: (N, 2, 21, 3) metres, NaN where a hand is untracked; confidence: (N, 2),
    -1 where untracked. Untracked hands are written as MPS does: confidence -1, zero landmarks
    and normals, identity wrist pose.
    """
    t_us = np.asarray(tracking_timestamps_us, dtype=np.int64)
    lm = np.asarray(landmarks_device, dtype=np.float64)
    conf = np.asarray(confidence, dtype=np.float64)
    tracked = (conf >= 0) & np.isfinite(lm).all(axis=(-1, -2))
    lm_filled = np.where(tracked[..., None, None], lm, 0.0)
    confidence_out = np.where(tracked, conf, -1.0)
    wrist_poses, normals = [], []
    for h, side in enumerate(HAND_SIDES):
        palm_n, wrist_n, T = hand_wrist_frames(lm_filled[:, h], side)
        T[~tracked[:, h]] = np.eye(4)  # keeps the quaternion conversion defined
        pose7 = np.concatenate([T[:, :3, 3], matrix_to_quat_xyzw(T[:, :3, :3])], axis=-1)
        pose7[~tracked[:, h]] = (0, 0, 0, 0, 0, 0, 1)
        side_normals = np.concatenate([palm_n, wrist_n], axis=-1)
        side_normals[~tracked[:, h]] = 0.0
        wrist_poses.append(pose7)
        normals.append(side_normals)
    flat = lm_filled.reshape(len(t_us), 2, -1)
    numbers = np.concatenate(
        [
            confidence_out[:, :1],
            flat[:, 0],
            confidence_out[:, 1:],
            flat[:, 1],
            *wrist_poses,
            *normals,
        ],
        axis=1,
    )
    # Six significant digits, as MPS's C++ streams write them ('0', '-1', '0.999299').
    row_format = ",".join(["%d", *["%.6g"] * numbers.shape[1]])
    rows = zip(t_us.tolist(), *(numbers.T + 0.0).tolist(), strict=True)
    _write_csv(path, HAND_TRACKING_V2_COLUMNS, row_format, rows)


def _write_json(path: Path, content: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content, indent=2) + "\n")


def write_slam_summary(
    path: Path, tracking_timestamps_us: np.ndarray, T_world_device: np.ndarray
) -> None:
    """An MPS SLAM summary.json (the real file's sections, all SUCCESS) for a written trajectory."""
    t_us = np.asarray(tracking_timestamps_us, dtype=np.int64)
    steps = np.diff(np.asarray(T_world_device)[:, :3, 3], axis=0)
    length_m = float(np.linalg.norm(steps, axis=-1).sum())
    total_s = float(t_us[-1] - t_us[0]) * 1e-6 if len(t_us) else 0.0
    hours, rest = divmod(total_s, 3600.0)
    minutes, seconds = divmod(rest, 60.0)

    def ok(info: list[str]) -> dict:
        return {"status": "SUCCESS", "info": info, "warnings": [], "errors": []}

    _write_json(
        path,
        {
            "VRS Health Check": ok([]),
            "SLAM": ok(
                [
                    f"Recording total time: {int(hours)}:{int(minutes):02d}:{seconds:09.6f}; "
                    f"Trajectory total length: {length_m:.2f}m"
                ]
            ),
            "version": MPS_VERSION,
        },
    )


def write_hand_summary(path: Path, confidence: np.ndarray) -> None:
    """An MPS hand-tracking summary.json from the (N, 2) confidences that were written."""
    conf = np.asarray(confidence, dtype=np.float64)
    tracked = conf >= 0
    _write_json(
        path,
        {
            "mean_confidence": float(conf[tracked].mean()) if tracked.any() else 0.0,
            "total_frames": len(conf),
            "valid_frame_fraction": float(tracked.any(axis=1).mean()) if len(conf) else 0.0,
            "version": MPS_VERSION,
        },
    )


# The cameras MPS calibrates online (SLAM pair and RGB; not the eye-tracking cameras).
ONLINE_CALIBRATION_CAMERAS = ("camera-slam-left", "camera-slam-right", "camera-rgb")


def write_online_calibration(
    path: Path,
    tracking_timestamps_us: np.ndarray,
    device_calibration_json: str,
    *,
    utc_offset_ns: int = 1_700_000_000_000_000_000,
) -> None:
    """MPS online_calibration.jsonl: the factory calibration repeated at each given time.

    A synthetic recording's cameras do not drift, so its online calibration is the factory one
    (device_calibration.json), in the JSON-lines layout `mps.read_online_calibration` reads.
    """
    factory = json.loads(device_calibration_json)
    cameras = [c for c in factory["CameraCalibrations"] if c["Label"] in ONLINE_CALIBRATION_CAMERAS]
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        for t_us in np.asarray(tracking_timestamps_us, dtype=np.int64).tolist():
            record = {
                "utc_timestamp_ns": utc_offset_ns + t_us * 1000,
                "tracking_timestamp_us": t_us,
                "ImuCalibrations": factory["ImuCalibrations"],
                "CameraCalibrations": cameras,
            }
            f.write(json.dumps(record) + "\n")


def write_mps_folder(
    mps_dir: Path,
    trajectory_timestamps_us: np.ndarray,
    T_world_device: np.ndarray,
    hand_timestamps_us: np.ndarray,
    landmarks_device: np.ndarray,
    confidence: np.ndarray,
) -> None:
    """All four required MPS files under `mps_dir` in the MPS download layout."""
    write_closed_loop_trajectory(mps_dir / TRAJECTORY_CSV, trajectory_timestamps_us, T_world_device)
    write_slam_summary(mps_dir / SLAM_SUMMARY_JSON, trajectory_timestamps_us, T_world_device)
    write_hand_tracking_results(
        mps_dir / HAND_TRACKING_CSV, hand_timestamps_us, landmarks_device, confidence
    )
    write_hand_summary(mps_dir / HAND_SUMMARY_JSON, confidence)
