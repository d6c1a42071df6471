"""Property tests of the shared rigid-body helpers (schemas/geometry.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from schemas.geometry import (
    T_from_pose9,
    gram_schmidt,
    interpolate_poses,
    invert_T,
    make_T,
    matrix_from_rot6d,
    matrix_to_quat_xyzw,
    pose9_from_T,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_matrix,
    rot6d_from_matrix,
    rotation_angle,
    transform_points,
)

unit_quats = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
vectors = arrays(np.float64, 3, elements=st.floats(-10, 10))


def _T(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    return make_T(quat_xyzw_to_matrix(q / np.linalg.norm(q)), t)


@settings(max_examples=50)
@given(q=unit_quats)
def test_rot6d_round_trip_recovers_the_rotation(q):
    R = quat_xyzw_to_matrix(q / np.linalg.norm(q))
    np.testing.assert_allclose(matrix_from_rot6d(rot6d_from_matrix(R)), R, atol=1e-9)


@settings(max_examples=50)
@given(q=unit_quats, scale=st.floats(0.2, 5), skew=st.floats(-0.5, 0.5))
def test_rot6d_decoding_of_perturbed_columns_is_a_rotation(q, scale, skew):
    R = quat_xyzw_to_matrix(q / np.linalg.norm(q))
    r6 = rot6d_from_matrix(R)
    r6 = np.concatenate([scale * r6[:3], r6[3:] + skew * r6[:3]])  # not orthonormal any more
    D = matrix_from_rot6d(r6)
    np.testing.assert_allclose(D.T @ D, np.eye(3), atol=1e-9)
    assert np.linalg.det(D) > 0
    np.testing.assert_allclose(D, R, atol=1e-9)  # first column direction and plane preserved


@settings(max_examples=50)
@given(q=unit_quats, t=vectors, p=vectors)
def test_se3_inverse_undoes_the_transform(q, t, p):
    T = _T(q, t)
    np.testing.assert_allclose(invert_T(T) @ T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(transform_points(invert_T(T), transform_points(T, p)), p, atol=1e-9)


@settings(max_examples=50)
@given(q=unit_quats, t=vectors)
def test_pose9_round_trip(q, t):
    T = _T(q, t)
    np.testing.assert_allclose(T_from_pose9(pose9_from_T(T)), T, atol=1e-9)


@settings(max_examples=50)
@given(q=unit_quats)
def test_quaternion_round_trip_up_to_sign(q):
    q = q / np.linalg.norm(q)
    back = matrix_to_quat_xyzw(quat_xyzw_to_matrix(q))
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9


def test_w_first_quaternions_are_reordered():
    q_wxyz = np.array([np.cos(0.25), np.sin(0.25), 0.0, 0.0])  # 0.5 rad about x
    R = quat_xyzw_to_matrix(quat_wxyz_to_xyzw(q_wxyz))
    np.testing.assert_allclose(R, Rotation.from_rotvec([0.5, 0, 0]).as_matrix(), atol=1e-12)


@settings(max_examples=30)
@given(q0=unit_quats, q1=unit_quats, t0=vectors, t1=vectors)
def test_interpolation_hits_its_endpoints_and_the_midpoint(q0, q1, t0, t1):
    T = np.stack([_T(q0, t0), _T(q1, t1)])
    times = np.array([1_000_000_000, 1_100_000_000], dtype=np.int64)
    out = interpolate_poses(times, T, np.array([times[0], times[1], 1_050_000_000]))
    np.testing.assert_allclose(out[:2], T, atol=1e-9)
    np.testing.assert_allclose(out[2, :3, 3], 0.5 * (t0 + t1), atol=1e-9)
    half = rotation_angle(out[2, :3, :3], T[0, :3, :3])
    assert abs(half - 0.5 * rotation_angle(T[1, :3, :3], T[0, :3, :3])) < 1e-6


@settings(max_examples=50)
@given(x=vectors.filter(lambda v: np.linalg.norm(v) > 0.1), y=vectors)
def test_gram_schmidt_gives_a_right_handed_frame_keeping_x(x, y):
    assume(np.linalg.norm(np.cross(x / np.linalg.norm(x), y)) > 1e-2)  # not parallel
    R = gram_schmidt(x, y)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0
    np.testing.assert_allclose(R[:, 0], x / np.linalg.norm(x), atol=1e-9)


def test_rotation_angle_of_a_known_rotation():
    R = Rotation.from_rotvec([0, 0, 0.7]).as_matrix()
    assert abs(rotation_angle(np.eye(3), R) - 0.7) < 1e-12
