"""Offline metrics on action chunks (issue acceptance): position error in mm (mean distance
over the chunk's valid steps and hands), rotation error in degrees (geodesic), grasp F1.

The position error at chunk step 0 and at the last step are kept apart: step 0 restates the
hand pose the tokens already hold, so its error is what the network fails to copy from its
input, and the last step's is what it fails to foresee 50 frames ahead."""

from __future__ import annotations

import numpy as np

from schemas.constants import ACTION_POS, ACTION_ROT, HANDS
from schemas.geometry import matrix_from_rot6d, rotation_angle
from tasks.policy.features import GRASP_DIMS


def chunk_metrics(
    pred: np.ndarray, true: np.ndarray, mask: np.ndarray, grasp_threshold: float = 0.6
) -> dict[str, float]:
    """pred, true: (N, K, 20) denormalised REF actions; mask: (N, K, 20) bool."""
    pos_err, rot_err, first_err, last_err = [], [], [], []
    for hand in range(len(HANDS)):
        p, r = ACTION_POS[hand], ACTION_ROT[hand]
        valid = mask[..., p].all(-1)
        d = np.linalg.norm(pred[..., p] - true[..., p], axis=-1)
        pos_err.append(d[valid])
        first_err.append(d[:, 0][valid[:, 0]])
        last_err.append(d[:, -1][valid[:, -1]])
        angle = rotation_angle(matrix_from_rot6d(pred[..., r]), matrix_from_rot6d(true[..., r]))
        rot_err.append(angle[mask[..., r].all(-1)])
    valid_grasp = mask[..., GRASP_DIMS]
    closed_pred = pred[..., GRASP_DIMS][valid_grasp] > grasp_threshold
    closed_true = true[..., GRASP_DIMS][valid_grasp] > 0.5
    tp = int(np.sum(closed_pred & closed_true))
    fp = int(np.sum(closed_pred & ~closed_true))
    fn = int(np.sum(~closed_pred & closed_true))
    pos, rot = np.concatenate(pos_err), np.concatenate(rot_err)
    first, last = np.concatenate(first_err), np.concatenate(last_err)
    return {
        "position_error_mm": _mean_mm(pos),
        "position_error_step0_mm": _mean_mm(first),
        "position_error_last_step_mm": _mean_mm(last),
        "rotation_error_deg": float(np.degrees(rot.mean())) if len(rot) else float("nan"),
        "grasp_f1": 1.0 if tp + fp + fn == 0 else 2 * tp / (2 * tp + fp + fn),
    }


def _mean_mm(distances_m: np.ndarray) -> float:
    return float(distances_m.mean() * 1000) if len(distances_m) else float("nan")
