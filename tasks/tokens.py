"""Interaction-Centric Tokens, actions and 2D trace targets (paper 3.3 eq. ICT, DESIGN 4.3–4.4).

One builder for human data and for the robot: poses in REF in, tokens out.
- Token (29): [type | REF_T_E | E_T_LH | E_T_RH | g], entities ordered left hand, right hand,
  anchor, the other objects in their given order, then padding up to MAX_ENTITIES.
  A 9-vector is translation / TOKEN_TRANSLATION_SCALE_M followed by the 6D rotation.
  A hand token holds its own pose in its own frame too (identity rotation, zero translation).
  Hand grasp = the closed command (1.0 closed, 0.0 open, see tasks/retarget.py); objects carry
  OBJECT_GRASP_SENTINEL. An absent hand or object: its token is all zeros and masked, and the
  block of every other token that refers to an absent hand is zero.
- Action (20): per hand position in metres in REF (3), 6D rotation (6), grasp command (1),
  left first; an absent hand's 10 dimensions are zero and masked.
- 2D trace: the left gripper, right gripper and anchor positions projected into a camera,
  normalised by the image size.
REF (DESIGN 4.2) is the RGB camera at an episode's first frame on human video and the static
camera on the robot, so the hand–entity blocks do not change when the whole world moves.
"""

from __future__ import annotations

import numpy as np

from schemas.constants import (
    ACTION_DIM,
    HAND_ACTION_DIM,
    MAX_ENTITIES,
    MAX_OBJECTS,
    NUM_TRACE_KEYPOINTS,
    OBJECT_GRASP_SENTINEL,
    TOKEN_DIM,
    TOKEN_E_T_LH,
    TOKEN_E_T_RH,
    TOKEN_GRASP,
    TOKEN_REF_T_E,
    TOKEN_TRANSLATION_SCALE_M,
    EntityType,
)
from schemas.errors import StageError
from schemas.geometry import invert_T, pose9_from_T, rot6d_from_matrix, transform_points

TOKENS_VERSION = "1"
# Points closer to the camera plane than this are not projected (behind or at the camera).
MIN_DEPTH_M = 1e-3


def reference_frame(T_world_rgb: np.ndarray, episode_first_frame: int) -> np.ndarray:
    """T_world_ref (4, 4): the RGB camera pose at the episode's first frame (DESIGN 4.2)."""
    return np.asarray(T_world_rgb[episode_first_frame], dtype=np.float64).copy()


def to_ref(T_world_ref: np.ndarray, T_world_x: np.ndarray) -> np.ndarray:
    """Express (..., 4, 4) world poses in REF: inv(T_world_ref) @ T_world_x."""
    return np.einsum("ij,...jk->...ik", invert_T(T_world_ref), T_world_x)


def _pose9_normalised(T: np.ndarray) -> np.ndarray:
    p9 = pose9_from_T(T)
    p9[..., :3] /= TOKEN_TRANSLATION_SCALE_M
    return p9


def build_tokens(
    T_ref_hands: np.ndarray,
    hand_valid: np.ndarray,
    hand_closed: np.ndarray,
    T_ref_objects: np.ndarray,
    object_valid: np.ndarray,
    anchor_index: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """ICT tokens (N, MAX_ENTITIES, 29) float32 and mask (N, MAX_ENTITIES) bool.

    Inputs: hands (N, 2, 4, 4) left/right with (N, 2) validity and closed flags, objects
    (N, M, 4, 4) with (N, M) validity, all in REF; `anchor_index` picks the anchor among them.
    Invalid poses may hold NaN: they are never read.
    """
    T_ref_hands = np.asarray(T_ref_hands, dtype=np.float64)
    T_ref_objects = np.asarray(T_ref_objects, dtype=np.float64)
    n, m = len(T_ref_hands), T_ref_objects.shape[1]
    if T_ref_hands.shape != (n, 2, 4, 4) or T_ref_objects.shape != (n, m, 4, 4):
        raise StageError(
            f"tokens: hands {T_ref_hands.shape}, objects {T_ref_objects.shape},"
            " expected (N, 2, 4, 4) and (N, M, 4, 4)"
        )
    if m > MAX_OBJECTS or (m > 0 and not 0 <= anchor_index < m):
        raise StageError(
            f"tokens: {m} objects with anchor index {anchor_index}, expected at most"
            f" {MAX_OBJECTS} objects and an anchor among them"
        )
    hand_valid = np.asarray(hand_valid, dtype=bool)
    object_valid = np.asarray(object_valid, dtype=bool)
    order = [anchor_index, *(i for i in range(m) if i != anchor_index)] if m else []

    eye = np.broadcast_to(np.eye(4), (n, 1, 4, 4))
    T_ref_e = np.concatenate([T_ref_hands, T_ref_objects[:, order]], axis=1)  # (N, 2 + M, 4, 4)
    valid = np.concatenate([hand_valid, object_valid[:, order]], axis=1)
    T_ref_e = np.where(valid[..., None, None], T_ref_e, eye)  # keep NaN out of the algebra
    T_ref_h = np.where(hand_valid[..., None, None], T_ref_hands, eye)
    types = [EntityType.LEFT_HAND, EntityType.RIGHT_HAND, EntityType.ANCHOR_OBJECT]
    types += [EntityType.OTHER_OBJECT] * (m - 1)

    T_e_ref = invert_T(T_ref_e)
    tokens = np.zeros((n, MAX_ENTITIES, TOKEN_DIM))
    k = 2 + m
    tokens[:, :k, 0] = np.array(types[:k], dtype=np.float64)
    tokens[:, :k, TOKEN_REF_T_E] = _pose9_normalised(T_ref_e)
    for h, block in ((0, TOKEN_E_T_LH), (1, TOKEN_E_T_RH)):
        T_e_h = np.einsum("neij,njk->neik", T_e_ref, T_ref_h[:, h])
        tokens[:, :k, block] = _pose9_normalised(T_e_h) * hand_valid[:, h, None, None]
    tokens[:, :2, TOKEN_GRASP] = np.asarray(hand_closed, dtype=np.float64)[..., None]
    tokens[:, 2:k, TOKEN_GRASP] = OBJECT_GRASP_SENTINEL
    mask = np.zeros((n, MAX_ENTITIES), dtype=bool)
    mask[:, :k] = valid
    tokens[~mask] = 0.0
    return tokens.astype(np.float32), mask


def build_actions(
    T_ref_ee: np.ndarray, closed: np.ndarray, hand_valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame bimanual action (N, 20) float32 and its mask (N, 20) bool (DESIGN 4.4)."""
    T_ref_ee = np.asarray(T_ref_ee, dtype=np.float64)
    n = len(T_ref_ee)
    if T_ref_ee.shape != (n, 2, 4, 4):
        raise StageError(f"actions: T_ref_ee {T_ref_ee.shape}, expected (N, 2, 4, 4)")
    hand_valid = np.asarray(hand_valid, dtype=bool)
    per_hand = np.concatenate(
        [
            T_ref_ee[..., :3, 3],
            rot6d_from_matrix(T_ref_ee[..., :3, :3]),
            np.asarray(closed, dtype=np.float64)[..., None],
        ],
        axis=-1,
    )  # (N, 2, 10)
    per_hand = np.where(hand_valid[..., None], per_hand, 0.0)
    mask = np.repeat(hand_valid[..., None], HAND_ACTION_DIM, axis=-1)
    return per_hand.reshape(n, ACTION_DIM).astype(np.float32), mask.reshape(n, ACTION_DIM)


def project_keypoints_2d(
    points_ref: np.ndarray,
    valid: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    T_cam_ref: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """2D trace targets: (N, 3, 3) REF points [left ee, right ee, anchor] -> uv (N, 6), mask (N, 3).

    Each frame's points go through that frame's camera `T_cam_ref` (N, 4, 4) (on human video
    REF is not the current camera) and the pinhole K of the (width x height) image; u / width
    and v / height. Masked (and zero): invalid, behind the camera, or outside the image.
    """
    points_ref = np.asarray(points_ref, dtype=np.float64)
    n = len(points_ref)
    if points_ref.shape != (n, NUM_TRACE_KEYPOINTS, 3) or np.shape(T_cam_ref) != (n, 4, 4):
        raise StageError(
            f"2D trace: points {points_ref.shape}, T_cam_ref {np.shape(T_cam_ref)},"
            f" expected (N, {NUM_TRACE_KEYPOINTS}, 3) and (N, 4, 4)"
        )
    valid = np.asarray(valid, dtype=bool)
    p_cam = transform_points(
        np.asarray(T_cam_ref)[:, None], np.where(valid[..., None], points_ref, 0)
    )
    z = p_cam[..., 2]
    in_front = valid & (z > MIN_DEPTH_M)
    z_safe = np.where(in_front, z, 1.0)
    u = (K[0, 0] * p_cam[..., 0] + K[0, 1] * p_cam[..., 1]) / z_safe + K[0, 2]
    v = K[1, 1] * p_cam[..., 1] / z_safe + K[1, 2]
    uv = np.stack([u / width, v / height], axis=-1)  # (N, 3, 2)
    mask = in_front & np.all((uv >= 0.0) & (uv <= 1.0), axis=-1)
    uv = np.where(mask[..., None], uv, 0.0)
    return uv.reshape(n, 2 * NUM_TRACE_KEYPOINTS).astype(np.float32), mask
