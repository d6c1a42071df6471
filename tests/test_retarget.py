"""Hand-to-gripper retargeting (appendix E.3) against generated hands with known truth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.constants import INDEX_MCP, INDEX_TIP, THUMB_MCP, THUMB_TIP, WRIST
from schemas.errors import StageError
from schemas.geometry import make_T, rotation_angle, transform_points
from tasks.phases import runs
from tasks.retarget import (
    RetargetParams,
    grasp_from_landmarks,
    gripper_pose_from_keypoints,
    retarget_hands,
)
from tests.fixtures.hands import clean_hands, corrupt


def _errors(seed: int, params: RetargetParams) -> dict[str, float]:
    clean = clean_hands(1800, seed)  # one minute at 30 fps
    noisy = corrupt(clean, seed + 1000)
    result = retarget_hands(noisy.landmarks_world, noisy.confidence, noisy.valid, params)
    T_true = gripper_pose_from_keypoints(clean.landmarks_world)
    closed_true = (
        grasp_from_landmarks(clean.landmarks_world, params.d_min_m, params.d_max_m)
        < params.closed_below
    )
    v = result.valid
    pos = np.linalg.norm(result.T_world_ee[..., :3, 3] - T_true[..., :3, 3], axis=-1)[v]
    rot = np.degrees(rotation_angle(result.T_world_ee[..., :3, :3][v], T_true[..., :3, :3][v]))
    return {
        "pos_median_m": float(np.median(pos)),
        "pos_p95_m": float(np.percentile(pos, 95)),
        "rot_median_deg": float(np.median(rot)),
        "grasp_agreement": float(np.mean((result.grasp_closed == closed_true)[v])),
        "coverage_of_present": float(np.mean(v[noisy.present])),
        "ghost_frames_kept": int(np.sum(v & noisy.ghost)),
    }


@pytest.mark.parametrize("seed", [0, 1])
def test_retarget_meets_accuracy_bounds_on_noisy_tracking(seed):
    e = _errors(seed, RetargetParams())
    assert e["pos_median_m"] <= 0.005
    assert e["pos_p95_m"] <= 0.015
    assert e["rot_median_deg"] <= 5.0
    assert e["grasp_agreement"] >= 0.97
    assert e["ghost_frames_kept"] == 0
    assert e["coverage_of_present"] >= 0.95


def test_causal_ema_lags_a_rotating_hand_more_than_zero_phase():
    causal = _errors(0, RetargetParams(ema_zero_phase=False))
    zero_phase = _errors(0, RetargetParams())
    assert zero_phase["rot_median_deg"] < causal["rot_median_deg"]


def test_short_confident_ghost_and_low_confidence_frames_are_dropped():
    clean = clean_hands(300, 3)
    conf = np.ones((300, 2))
    valid = np.zeros((300, 2), dtype=bool)
    valid[0:100] = True  # a real detection
    valid[150:170] = True  # a confident ghost: 20 frames, isolated by long gaps
    valid[200:300] = True
    conf[240:260, 1] = 0.5  # low confidence on the right hand: a 20-frame hole
    r = retarget_hands(clean.landmarks_world, conf, valid)
    assert r.valid[0:100].all() and not r.valid[100:200].any()
    assert r.valid[200:240].all() and r.valid[260:300].all()
    assert not r.valid[240:260, 1].any() and r.valid[240:260, 0].all()
    assert np.isnan(r.T_world_ee[150, 0]).all() and not r.grasp_closed[150].any()


def test_gaps_up_to_ten_frames_are_filled_with_slerp_rotations():
    clean = clean_hands(200, 4)
    valid = np.ones((200, 2), dtype=bool)
    valid[100:110] = False  # 10 missing frames: filled
    valid[150:161] = False  # 11 missing frames: a real gap
    r = retarget_hands(clean.landmarks_world, np.ones((200, 2)), valid)
    assert r.valid[100:110].all() and not r.valid[150:161].any()
    R = r.T_world_ee[98:113, 0, :3, :3]
    steps = np.degrees(rotation_angle(R[1:], R[:-1]))
    assert steps.max() < 3.0  # no jump into or out of the filled gap
    T_true = gripper_pose_from_keypoints(clean.landmarks_world[100:110, 0])
    assert np.linalg.norm(r.T_world_ee[100:110, 0, :3, 3] - T_true[:, :3, 3], axis=-1).max() < 0.01


def test_mcp_frame_stays_defined_when_fingertips_touch():
    clean = clean_hands(1, 5)
    lm = clean.landmarks_world[0, 0].copy()
    open_T = gripper_pose_from_keypoints(lm)
    midpoint = 0.5 * (lm[THUMB_TIP] + lm[INDEX_TIP])
    lm[THUMB_TIP] = lm[INDEX_TIP] = midpoint  # a full pinch
    pinch_T = gripper_pose_from_keypoints(lm)
    R = pinch_T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R, open_T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(pinch_T[:3, 3], midpoint)
    assert grasp_from_landmarks(lm, 0.015, 0.08) == 0.0


def test_retargeted_frame_is_smooth_through_a_pinch_cycle():
    clean = clean_hands(240, 6)  # the schedule closes the fingers to touching distance and opens
    lm = clean.landmarks_world.copy()
    d = np.linalg.norm(lm[:, :, THUMB_TIP] - lm[:, :, INDEX_TIP], axis=-1)
    touch = d < 0.025
    mid = 0.5 * (lm[:, :, THUMB_TIP] + lm[:, :, INDEX_TIP])
    lm[touch, THUMB_TIP] = lm[touch, INDEX_TIP] = mid[touch]
    r = retarget_hands(lm, np.ones((240, 2)), np.ones((240, 2), dtype=bool))
    assert touch.any() and r.valid.all() and np.isfinite(r.T_world_ee).all()
    R = r.T_world_ee[:, 0, :3, :3]
    assert np.degrees(rotation_angle(R[1:], R[:-1])).max() < 2.0
    assert r.grasp_closed[touch].all()


def test_gripper_axes_follow_the_paper_construction():
    lm = np.zeros((21, 3))
    lm[WRIST] = [0, 0, 0]
    lm[THUMB_MCP] = [-0.02, 0.05, 0]
    lm[INDEX_MCP] = [0.02, 0.05, 0]
    lm[THUMB_TIP] = [-0.01, 0.12, 0]
    lm[INDEX_TIP] = [0.03, 0.12, 0]
    T = gripper_pose_from_keypoints(lm)
    np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-12)  # jaw: thumb MCP -> index MCP
    np.testing.assert_allclose(T[:3, 1], [0, 1, 0], atol=1e-12)  # forward: wrist -> MCP midpoint
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.01, 0.12, 0])
    assert grasp_from_landmarks(lm, 0.015, 0.08) == pytest.approx((0.04 - 0.015) / 0.065)


@settings(max_examples=20, deadline=None)
@given(
    rotvec=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    shift=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
)
def test_retargeting_moves_with_the_world(rotvec, shift):
    seq = corrupt(clean_hands(120, 7), 8)
    G = make_T(Rotation.from_rotvec(rotvec).as_matrix(), np.array(shift))
    a = retarget_hands(seq.landmarks_world, seq.confidence, seq.valid)
    b = retarget_hands(transform_points(G, seq.landmarks_world), seq.confidence, seq.valid)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.grasp_closed, b.grasp_closed)
    np.testing.assert_allclose(G @ a.T_world_ee[a.valid], b.T_world_ee[b.valid], atol=1e-9)


def test_wrong_landmark_shape_is_one_clear_error():
    with pytest.raises(StageError, match=r"landmarks_world \(10, 2, 20, 3\), expected"):
        retarget_hands(np.zeros((10, 2, 20, 3)), np.ones((10, 2)), np.ones((10, 2), bool))


def test_inconsistent_grasp_distances_are_rejected():
    with pytest.raises(ValueError, match="d_max_m must exceed d_min_m"):
        RetargetParams(d_min_m=0.05, d_max_m=0.04)


def test_retarget_meets_accuracy_bounds_on_the_synthetic_upload(synthetic_frames):
    arrays, truth = synthetic_frames.arrays, synthetic_frames.truth
    params = RetargetParams()
    result = retarget_hands(arrays.landmarks_world, arrays.confidence, arrays.valid, params)
    true_lm = truth.array("right_landmarks_world")
    v = result.valid[:, 1] & np.isfinite(true_lm).all(axis=(1, 2))
    T_true = gripper_pose_from_keypoints(true_lm[v])
    T = result.T_world_ee[v, 1]
    pos = np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=-1)
    rot = np.degrees(rotation_angle(T[:, :3, :3], T_true[:, :3, :3]))
    closed_true = grasp_from_landmarks(true_lm[v], params.d_min_m, params.d_max_m)
    assert v.mean() > 0.5
    assert np.median(pos) <= 0.005 and np.percentile(pos, 95) <= 0.015
    assert np.median(rot) <= 5.0
    assert np.mean(result.grasp_closed[v, 1] == (closed_true < params.closed_below)) >= 0.97
    assert result.grasp_closed[v & truth.array("right_grasp"), 1].all()  # closed while pinching


def test_grasp_at_the_threshold_does_not_flicker():
    rng = np.random.default_rng(10)
    lm = clean_hands(300, 10).landmarks_world.copy()
    p = RetargetParams()
    d = p.d_min_m + p.closed_below * (p.d_max_m - p.d_min_m) + rng.normal(scale=0.004, size=300)
    mid = 0.5 * (lm[:, 0, THUMB_TIP] + lm[:, 0, INDEX_TIP])
    jaw = lm[:, 0, INDEX_MCP] - lm[:, 0, THUMB_MCP]
    jaw /= np.linalg.norm(jaw, axis=-1, keepdims=True)
    lm[:, 0, THUMB_TIP] = mid - 0.5 * d[:, None] * jaw
    lm[:, 0, INDEX_TIP] = mid + 0.5 * d[:, None] * jaw
    r = retarget_hands(lm, np.ones((300, 2)), np.ones((300, 2), dtype=bool), p)
    interior = runs(r.grasp_closed[:, 0])[1:-1] + runs(~r.grasp_closed[:, 0])[1:-1]
    assert all(b - a + 1 >= p.min_grasp_run_frames for a, b in interior)
    raw = grasp_from_landmarks(lm[:, 0], p.d_min_m, p.d_max_m) < p.closed_below
    assert len(runs(raw)) > 3 * len(runs(r.grasp_closed[:, 0]))  # the raw signal does flicker


@settings(max_examples=40, deadline=None)
@given(
    offsets=st.lists(st.floats(-0.03, 0.03), min_size=15, max_size=15),
    rotvec=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
)
def test_gripper_pose_is_a_rigid_transform_that_moves_with_the_hand(offsets, rotvec):
    lm = clean_hands(1, 11).landmarks_world[0, 1].copy()
    lm[[WRIST, THUMB_MCP, THUMB_TIP, INDEX_MCP, INDEX_TIP]] += np.reshape(offsets, (5, 3)) * 0.3
    G = make_T(Rotation.from_rotvec(rotvec).as_matrix(), np.array([0.3, -1.0, 2.0]))
    T = gripper_pose_from_keypoints(lm)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(
        gripper_pose_from_keypoints(transform_points(G, lm)), G @ T, atol=1e-9
    )
