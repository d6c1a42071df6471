"""Rigid-body helpers shared by every stage: SE(3), quaternions, 6D rotations, interpolation.

Conventions (DESIGN.md 4.2): `T_a_b` maps points in frame b to frame a, as 4x4 matrices.
Quaternions are converted here and nowhere else: MPS CSVs store x,y,z,w; projectaria's
`SE3.to_quat_and_translation()` returns w first.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def quat_xyzw_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) x,y,z,w quaternions to (..., 3, 3) rotation matrices."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to (..., 4) x,y,z,w quaternions."""
    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(*R.shape[:-2], 4)


def quat_wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """projectaria's w-first order to the x,y,z,w order used everywhere else."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations (..., 3, 3) and translations (..., 3) into (..., 4, 4) transforms."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of (..., 4, 4) rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    R_inv = np.swapaxes(R, -1, -2)
    return make_T(R_inv, -np.einsum("...ij,...j->...i", R_inv, t))


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply (4, 4) or (..., 4, 4) transforms to (..., 3) points."""
    return np.einsum("...ij,...j->...i", T_a_b[..., :3, :3], points_b) + T_a_b[..., :3, 3]


def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns of R, column-major [c0, c1] (Zhou et al.)."""
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by normalise-then-Gram–Schmidt (DESIGN.md 4.2)."""
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., :3], r6[..., 3:6]
    x = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def pose9_from_T(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 9): translation (3) + 6D rotation (6), the token and action layout."""
    return np.concatenate([T[..., :3, 3], rot6d_from_matrix(T[..., :3, :3])], axis=-1)


def T_from_pose9(p9: np.ndarray) -> np.ndarray:
    """(..., 9) -> (..., 4, 4), inverse of `pose9_from_T` up to 6D re-orthonormalisation."""
    return make_T(matrix_from_rot6d(p9[..., 3:9]), p9[..., :3])


def gram_schmidt(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Orthonormal frame [x | y | x × y] from two (..., 3) axes, keeping x's direction."""
    x = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    y = y - np.sum(y * x, axis=-1, keepdims=True) * x
    y = y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-12)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between (..., 3, 3) rotations."""
    R = np.einsum("...ji,...jk->...ik", R_a, R_b)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def interpolate_poses(
    times_ns: np.ndarray, T_world_x: np.ndarray, query_ns: np.ndarray
) -> np.ndarray:
    """Poses at `query_ns` from samples (N,) / (N, 4, 4): linear translation, SLERP rotation.

    Query times must lie inside [times_ns[0], times_ns[-1]]; callers validate ranges first.
    """
    times = np.asarray(times_ns, dtype=np.int64)
    query = np.asarray(query_ns, dtype=np.int64)
    # Work in seconds relative to the first sample: float64 keeps sub-microsecond precision.
    t = (times - times[0]).astype(np.float64) * 1e-9
    q = (query - times[0]).astype(np.float64) * 1e-9
    trans = np.stack([np.interp(q, t, T_world_x[:, i, 3]) for i in range(3)], axis=-1)
    rot = Slerp(t, Rotation.from_matrix(T_world_x[:, :3, :3]))(np.clip(q, t[0], t[-1]))
    return make_T(rot.as_matrix(), trans)
