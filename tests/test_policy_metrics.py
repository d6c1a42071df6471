"""Offline chunk metrics on constructed chunks with known errors."""

from __future__ import annotations

import numpy as np

from schemas.constants import CHUNK_SIZE
from schemas.geometry import rot6d_from_matrix
from tasks.policy.metrics import chunk_metrics


def _chunks(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n right-hand chunks at rest with identity rotations, closed from step 25; the left
    hand absent (masked)."""
    true = np.zeros((n, CHUNK_SIZE, 20))
    true[..., 13:19] = rot6d_from_matrix(np.eye(3))
    true[:, 25:, 19] = 1.0
    mask = np.zeros((n, CHUNK_SIZE, 20), bool)
    mask[..., 10:20] = True
    return true, mask


def test_position_error_is_kept_apart_at_the_first_and_the_last_chunk_step():
    true, mask = _chunks(3)
    pred = true.copy()
    pred[..., 10] += np.linspace(0.005, 0.050, CHUNK_SIZE)  # 5 mm at step 0 .. 50 mm at step 49
    pred[..., 19] = np.where(true[..., 19] > 0.5, 0.7, 0.2)
    pred[..., 0] += 1.0  # the absent left hand's values are never read
    mask[2, 10:] = False  # a chunk cut by its episode's end has no last step
    metrics = chunk_metrics(pred, true, mask)
    steps = np.linspace(5.0, 50.0, CHUNK_SIZE)
    expected_mean = (2 * steps.sum() + steps[:10].sum()) / (2 * CHUNK_SIZE + 10)
    assert np.isclose(metrics["position_error_mm"], expected_mean)
    assert np.isclose(metrics["position_error_step0_mm"], 5.0)
    assert np.isclose(metrics["position_error_last_step_mm"], 50.0)
    assert np.isclose(metrics["rotation_error_deg"], 0.0, atol=1e-6)
    assert metrics["grasp_f1"] == 1.0


def test_grasp_f1_counts_the_threshold_on_the_predicted_value():
    true, mask = _chunks(2)
    pred = true.copy()
    pred[..., 19] = np.where(true[..., 19] > 0.5, 0.55, 0.0)  # closed, but under 0.6
    assert chunk_metrics(pred, true, mask)["grasp_f1"] == 0.0
    assert chunk_metrics(pred, true, mask, grasp_threshold=0.5)["grasp_f1"] == 1.0
