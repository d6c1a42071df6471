"""ICT tokens, actions and 2D trace targets (DESIGN 4.3–4.4), with the world-motion invariance."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.constants import (
    ACTION_GRASP,
    ACTION_POS,
    ACTION_ROT,
    MAX_ENTITIES,
    OBJECT_GRASP_SENTINEL,
    TOKEN_E_T_LH,
    TOKEN_E_T_RH,
    TOKEN_GRASP,
    TOKEN_REF_T_E,
    TOKEN_TRANSLATION_SCALE_M,
    EntityType,
)
from schemas.errors import StageError
from schemas.geometry import T_from_pose9, invert_T, make_T, rot6d_from_matrix, transform_points
from tasks.latching import latch_objects
from tasks.retarget import (
    RetargetParams,
    grasp_from_landmarks,
    gripper_pose_from_keypoints,
    retarget_hands,
)
from tasks.tokens import (
    build_actions,
    build_tokens,
    project_keypoints_2d,
    reference_frame,
    to_ref,
)
from tests.fixtures.hands import clean_hands, corrupt

rigid = st.tuples(
    st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    st.lists(st.floats(-20, 20), min_size=3, max_size=3),
).map(lambda a: make_T(Rotation.from_rotvec(a[0]).as_matrix(), np.array(a[1])))


def _random_T(rng: np.random.Generator, shape: tuple[int, ...], spread: float = 0.5) -> np.ndarray:
    R = Rotation.random(int(np.prod(shape)), random_state=rng).as_matrix().reshape(*shape, 3, 3)
    return make_T(R, rng.normal(scale=spread, size=(*shape, 3)))


def _decode(block: np.ndarray) -> np.ndarray:
    p9 = block.astype(np.float64).copy()
    p9[..., :3] *= TOKEN_TRANSLATION_SCALE_M
    return T_from_pose9(p9)


def _preprocess(
    landmarks_world, confidence, valid, T_world_rgb, T_world_objects0, first_frame: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The token path of the preprocessing flow, world-frame inputs to tokens, mask, holder."""
    hands = retarget_hands(landmarks_world, confidence, valid)
    T_world_ref = reference_frame(T_world_rgb, first_frame)
    T_ref_ee = to_ref(T_world_ref, hands.T_world_ee)
    latched = latch_objects(
        T_ref_ee, hands.grasp_closed, hands.valid, to_ref(T_world_ref, T_world_objects0)
    )
    n, m = latched.T_ref_objects.shape[:2]
    tokens, mask = build_tokens(
        T_ref_ee, hands.valid, hands.grasp_closed, latched.T_ref_objects, np.ones((n, m), bool)
    )
    return tokens, mask, latched.holder


@pytest.fixture(scope="module")
def recording():
    """A short recording in world coordinates: noisy hands, a moving head camera, two objects."""
    rng = np.random.default_rng(11)
    seq = corrupt(clean_hands(150, 12), 13)  # noise, drops, ghosts
    t = np.linspace(0, 1, 150)[:, None]
    T_world_rgb = make_T(
        Rotation.from_rotvec(t * [0.1, 0.3, -0.2]).as_matrix(), [0.0, 0.0, 1.6] + 0.05 * t
    )
    # One object where the left hand first closes, one far away.
    clean = clean_hands(150, 12)
    p = RetargetParams()
    g = grasp_from_landmarks(clean.landmarks_world[:, 0], p.d_min_m, p.d_max_m)
    onset = int(np.argmax(g < p.closed_below))
    p_grip = gripper_pose_from_keypoints(clean.landmarks_world[onset, 0])[:3, 3]
    objects = np.stack([make_T(np.eye(3), p_grip + 0.01), _random_T(rng, ())])
    return seq, T_world_rgb, objects


@settings(max_examples=15, deadline=None)
@given(G=rigid)
def test_moving_the_whole_recording_leaves_every_hand_entity_block_unchanged(recording, G):
    seq, T_world_rgb, objects = recording
    tokens, mask, holder = _preprocess(
        seq.landmarks_world, seq.confidence, seq.valid, T_world_rgb, objects, 10
    )
    moved_landmarks = transform_points(G, seq.landmarks_world)
    tokens_g, mask_g, holder_g = _preprocess(
        moved_landmarks, seq.confidence, seq.valid, G @ T_world_rgb, G @ objects, 10
    )
    assert (holder[:, 0] == 0).any()  # the left hand carries the first object for a while
    np.testing.assert_array_equal(holder, holder_g)
    np.testing.assert_array_equal(mask, mask_g)
    for block in (TOKEN_E_T_LH, TOKEN_E_T_RH):
        np.testing.assert_allclose(tokens[..., block], tokens_g[..., block], atol=1e-6)
    # REF moves with the world, so the whole token is unchanged too.
    np.testing.assert_allclose(tokens, tokens_g, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(G=rigid, seed=st.integers(0, 2**16))
def test_hand_entity_blocks_do_not_depend_on_the_reference_frame(G, seed):
    rng = np.random.default_rng(seed)
    hands, objects = _random_T(rng, (4, 2)), _random_T(rng, (4, 3))
    closed, valid = rng.random((4, 2)) < 0.5, np.ones((4, 3), bool)
    a, _ = build_tokens(hands, np.ones((4, 2), bool), closed, objects, valid, anchor_index=1)
    b, _ = build_tokens(
        G @ hands, np.ones((4, 2), bool), closed, G @ objects, valid, anchor_index=1
    )
    for block in (TOKEN_E_T_LH, TOKEN_E_T_RH, TOKEN_GRASP, slice(0, 1)):
        np.testing.assert_allclose(a[..., block], b[..., block], atol=1e-6)


def test_token_layout_order_types_and_blocks():
    rng = np.random.default_rng(0)
    hands, objects = _random_T(rng, (2, 2)), _random_T(rng, (2, 3))
    closed = np.array([[True, False], [False, True]])
    tokens, mask = build_tokens(
        hands, np.ones((2, 2), bool), closed, objects, np.ones((2, 3), bool), 2
    )
    assert tokens.shape == (2, MAX_ENTITIES, 29) and tokens.dtype == np.float32
    assert mask[:, :5].all() and not mask[:, 5:].any() and not tokens[:, 5:].any()
    types = [EntityType.LEFT_HAND, EntityType.RIGHT_HAND, EntityType.ANCHOR_OBJECT]
    assert tokens[0, :5, 0].tolist() == [*types, EntityType.OTHER_OBJECT, EntityType.OTHER_OBJECT]
    entities = np.concatenate([hands, objects[:, [2, 0, 1]]], axis=1)  # anchor (index 2) first
    np.testing.assert_allclose(_decode(tokens[:, :5, TOKEN_REF_T_E]), entities, atol=1e-5)
    for h, block in ((0, TOKEN_E_T_LH), (1, TOKEN_E_T_RH)):
        expected = invert_T(entities) @ hands[:, h, None]
        np.testing.assert_allclose(_decode(tokens[:, :5, block]), expected, atol=1e-5)
    np.testing.assert_allclose(
        _decode(tokens[:, 0, TOKEN_E_T_LH]), np.tile(np.eye(4), (2, 1, 1)), atol=1e-6
    )
    assert tokens[:, :2, 28].tolist() == [[1.0, 0.0], [0.0, 1.0]]
    assert (tokens[:, 2:5, 28] == OBJECT_GRASP_SENTINEL).all()


def test_an_absent_hand_is_masked_and_zero_in_every_other_token():
    rng = np.random.default_rng(1)
    hands, objects = _random_T(rng, (3, 2)), _random_T(rng, (3, 2))
    hands[:, 0] = np.nan  # the left hand is not tracked: its pose is NaN
    hand_valid = np.array([[False, True]] * 3)
    tokens, mask = build_tokens(
        hands, hand_valid, np.ones((3, 2), bool), objects, np.ones((3, 2), bool)
    )
    assert np.isfinite(tokens).all()
    assert not mask[:, 0].any() and not tokens[:, 0].any()
    assert not tokens[:, 1:4, TOKEN_E_T_LH].any()
    assert tokens[:, 1:4, TOKEN_E_T_RH].any(axis=-1).all()


def test_an_invalid_object_token_is_masked():
    rng = np.random.default_rng(2)
    valid = np.array([[True, False]])
    tokens, mask = build_tokens(
        _random_T(rng, (1, 2)),
        np.ones((1, 2), bool),
        np.zeros((1, 2), bool),
        _random_T(rng, (1, 2)),
        valid,
    )
    assert mask[0].tolist()[:4] == [True, True, True, False] and not tokens[0, 3].any()


def test_too_many_objects_is_one_clear_error():
    rng = np.random.default_rng(3)
    with pytest.raises(StageError, match="expected at most 6 objects"):
        build_tokens(
            _random_T(rng, (1, 2)),
            np.ones((1, 2), bool),
            np.zeros((1, 2), bool),
            _random_T(rng, (1, 7)),
            np.ones((1, 7), bool),
        )


def test_actions_hold_metric_positions_6d_rotations_and_the_closed_command():
    rng = np.random.default_rng(4)
    T = _random_T(rng, (5, 2))
    closed = rng.random((5, 2)) < 0.5
    valid = np.array([[True, True]] * 4 + [[True, False]])
    action, mask = build_actions(T, closed, valid)
    for h in range(2):
        rows = valid[:, h]
        np.testing.assert_allclose(action[rows, ACTION_POS[h]], T[rows, h, :3, 3], atol=1e-6)
        np.testing.assert_allclose(
            action[rows, ACTION_ROT[h]], rot6d_from_matrix(T[rows, h, :3, :3]), atol=1e-6
        )
        np.testing.assert_array_equal(
            action[rows, ACTION_GRASP[h]], closed[rows, h].astype(np.float32)
        )
    assert not mask[4, 10:].any() and mask[4, :10].all() and not action[4, 10:].any()


def test_keypoints_project_into_the_current_frame_camera():
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    points = np.array([[[0, 0, 1.0], [0.1, -0.05, 1.0], [0, 0, -1.0]]] * 2)  # anchor behind
    T_cam_ref = np.stack([np.eye(4), make_T(np.eye(3), np.array([-0.1, 0, 0]))])  # camera moved
    uv, mask = project_keypoints_2d(points, np.ones((2, 3), bool), K, 320, 240, T_cam_ref)
    assert mask.tolist() == [[True, True, False], [True, True, False]]
    np.testing.assert_allclose(uv[0, :4], [0.5, 0.5, (160 + 20) / 320, (120 - 10) / 240], atol=1e-6)
    np.testing.assert_allclose(uv[1, :2], [(160 - 20) / 320, 0.5], atol=1e-6)  # moved camera
    assert not uv[:, 4:].any()
    outside = np.array([[[2.0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]]])  # u = 560 px > 320
    _, mask = project_keypoints_2d(outside, np.ones((1, 3), bool), K, 320, 240, np.eye(4)[None])
    assert mask.tolist() == [[False, True, True]]


def test_reference_frame_is_the_camera_at_the_episode_start():
    rng = np.random.default_rng(5)
    T_world_rgb = _random_T(rng, (10,))
    T_world_ref = reference_frame(T_world_rgb, 4)
    np.testing.assert_array_equal(T_world_ref, T_world_rgb[4])
    np.testing.assert_allclose(to_ref(T_world_ref, T_world_rgb[4]), np.eye(4), atol=1e-12)
