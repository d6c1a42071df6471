"""The latching rule (section 3.3): onset selection, transport, release, one rule for both uses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.errors import StageError
from schemas.geometry import invert_T, make_T
from tasks.latching import NO_HOLDER, Latch, LatchParams, latch_objects
from tasks.retarget import retarget_hands


def _object(x: float, y: float, z: float = 0.0) -> np.ndarray:
    return make_T(np.eye(3), np.array([x, y, z]))


def _moving_hand(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) a gripper that starts at the origin and moves and turns smoothly."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, n)[:, None]
    R = Rotation.from_rotvec(s * rng.uniform(-1, 1, 3)).as_matrix()
    return make_T(R, s * np.array([0.3, -0.2, 0.25]))


def _both(T_right: np.ndarray) -> np.ndarray:
    """Left hand parked far away, right hand given."""
    return np.stack([np.tile(_object(5, 5, 5), (len(T_right), 1, 1)), T_right], axis=1)


def test_onset_latches_the_nearest_object_within_the_radius():
    objects = np.stack([_object(0.06, 0, 0), _object(0.03, 0, 0), _object(0.2, 0, 0)])
    T_hand = _both(np.tile(np.eye(4), (3, 1, 1)))
    closed = np.array([[False, False], [False, True], [False, True]])
    result = latch_objects(T_hand, closed, np.ones((3, 2), bool), objects)
    assert result.holder[2].tolist() == [NO_HOLDER, 1, NO_HOLDER]
    assert result.holder[0].tolist() == [NO_HOLDER] * 3


def test_nothing_latches_beyond_the_radius_nor_when_sweeping_into_an_object_closed():
    objects = np.stack([_object(0.3, 0, 0)])
    n = 40
    T_hand = _both(make_T(np.tile(np.eye(3), (n, 1, 1)), np.linspace([0, 0, 0], [0.3, 0, 0], n)))
    closed = np.zeros((n, 2), bool)
    closed[1:, 1] = True  # closes at the start, 30 cm away, then reaches the object closed
    result = latch_objects(T_hand, closed, np.ones((n, 2), bool), objects)
    assert (result.holder == NO_HOLDER).all()
    np.testing.assert_allclose(result.T_ref_objects[-1, 0], objects[0])


def _resting_at(T: np.ndarray, t0: int) -> np.ndarray:
    """The hand's path with a one-frame rest at t0 (the rest rule attaches there)."""
    return np.concatenate([T[:t0], T[t0 - 1 : t0], T[t0:-1]])


def test_transport_follows_the_paper_formula_and_release_leaves_the_object_in_place():
    n, t0, t1 = 80, 10, 60
    T_r = _resting_at(_moving_hand(n), t0)
    objects = np.stack([make_T(np.eye(3), T_r[t0, :3, 3] + [0.02, 0.01, -0.01]), _object(1, 1)])
    closed = np.zeros((n, 2), bool)
    closed[t0:t1, 1] = True
    result = latch_objects(_both(T_r), closed, np.ones((n, 2), bool), objects)
    for t in range(t0, t1):
        expected = T_r[t] @ invert_T(T_r[t0]) @ objects[0]
        np.testing.assert_allclose(result.T_ref_objects[t, 0], expected, atol=1e-12)
    np.testing.assert_allclose(result.T_ref_objects[t1:, 0], result.T_ref_objects[[t1 - 1] * 20, 0])
    np.testing.assert_allclose(result.T_ref_objects[:, 1], np.tile(objects[1], (n, 1, 1)))
    assert (result.holder[t0:t1, 0] == 1).all() and (result.holder[t1:, 0] == NO_HOLDER).all()


def test_latched_object_error_stays_within_a_centimetre_of_its_onset_error():
    rng = np.random.default_rng(3)
    n, t0, t1 = 150, 20, 130
    T_true = _resting_at(_moving_hand(n, seed=3), t0)
    grip_offset = make_T(Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix(), np.array([0, 0, 0.02]))
    obj_true = T_true @ invert_T(T_true[t0]) @ (T_true[t0] @ grip_offset)  # rigid while pinched
    # Estimated gripper: 2 mm position and 1 degree rotation noise; object estimate off by 1.5 cm.
    noise_R = Rotation.from_rotvec(rng.normal(scale=np.radians(1) / np.sqrt(3), size=(n, 3)))
    T_est = make_T(
        np.einsum("nij,njk->nik", noise_R.as_matrix(), T_true[:, :3, :3]),
        T_true[:, :3, 3] + rng.normal(scale=0.002, size=(n, 3)),
    )
    obj0 = obj_true[t0].copy()
    obj0[:3, 3] += [0.015, 0.0, 0.0]
    closed = np.zeros((n, 2), bool)
    closed[t0:t1, 1] = True
    result = latch_objects(_both(T_est), closed, np.ones((n, 2), bool), obj0[None])
    err = np.linalg.norm(result.T_ref_objects[t0:t1, 0, :3, 3] - obj_true[t0:t1, :3, 3], axis=-1)
    assert np.abs(err - err[0]).max() <= 0.01


def test_an_object_held_by_one_hand_is_not_taken_by_the_other():
    objects = np.stack([_object(0, 0, 0), _object(0.05, 0, 0)])
    T = np.tile(np.eye(4), (3, 2, 1, 1))
    closed = np.array([[False, True], [True, True], [True, True]])  # right first, then left
    result = latch_objects(T, closed, np.ones((3, 2), bool), objects)
    assert result.holder[-1].tolist() == [1, 0]


def test_losing_the_hand_releases_the_object_where_it_was():
    n = 30
    T_r = _moving_hand(n)
    closed = np.zeros((n, 2), bool)
    closed[5:, 1] = True
    valid = np.ones((n, 2), bool)
    valid[20:, 1] = False
    T = _both(T_r)
    T[20:, 1] = np.nan  # an untracked hand has no pose
    result = latch_objects(T, closed, valid, T_r[5][None])
    assert np.isfinite(result.T_ref_objects).all()
    np.testing.assert_allclose(result.T_ref_objects[20:, 0], result.T_ref_objects[[19] * 10, 0])


def test_incremental_latch_matches_the_batch_rule():
    n = 60
    T_r = _moving_hand(n, seed=5)
    objects = np.stack([T_r[10] @ _object(0.01, 0, 0), _object(0.5, 0, 0)])
    closed = np.zeros((n, 2), bool)
    closed[10:40, 1] = True
    batch = latch_objects(_both(T_r), closed, np.ones((n, 2), bool), objects)
    latch = Latch(objects, LatchParams())
    for t in range(n):
        np.testing.assert_array_equal(
            latch.update(_both(T_r)[t], closed[t], np.ones(2, bool)), batch.T_ref_objects[t]
        )


@settings(max_examples=25, deadline=None)
@given(
    rotvec=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    shift=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
)
def test_latching_is_equivariant_under_a_change_of_frame(rotvec, shift):
    G = make_T(Rotation.from_rotvec(rotvec).as_matrix(), np.array(shift))
    n = 40
    T_r = _moving_hand(n, seed=7)
    objects = np.stack([T_r[8] @ _object(0.03, 0.02, 0), _object(0.4, 0, 0)])
    closed = np.zeros((n, 2), bool)
    closed[8:30, 1] = True
    a = latch_objects(_both(T_r), closed, np.ones((n, 2), bool), objects)
    b = latch_objects(G @ _both(T_r), closed, np.ones((n, 2), bool), G @ objects)
    np.testing.assert_array_equal(a.holder, b.holder)
    np.testing.assert_allclose(G @ a.T_ref_objects, b.T_ref_objects, atol=1e-9)


def test_malformed_object_poses_are_one_clear_error():
    with pytest.raises(StageError, match=r"initial object poses \(3, 4\), expected"):
        Latch(np.zeros((3, 4)))


def test_latched_croissant_follows_the_synthetic_transport(synthetic_frames):
    arrays, truth = synthetic_frames.arrays, synthetic_frames.truth
    hands = retarget_hands(arrays.landmarks_world, arrays.confidence, arrays.valid)
    names = [o.name for o in truth.layout.objects]
    T_true = np.stack([truth.array(f"{name}_T_world") for name in names], axis=1)  # (N, M, 4, 4)
    result = latch_objects(hands.T_world_ee, hands.grasp_closed, hands.valid, T_true[0])
    c = names.index("croissant")
    held = np.flatnonzero(truth.array("right_grasp"))
    carried = held[result.holder[held, c] == 1]
    assert len(carried) >= 0.9 * len(held)
    err = np.linalg.norm(
        result.T_ref_objects[carried, c, :3, 3] - T_true[carried, c, :3, 3], axis=-1
    )
    assert np.abs(err - err[0]).max() <= 0.01
    final = np.linalg.norm(result.T_ref_objects[-1, c, :3, 3] - T_true[-1, c, :3, 3])
    assert final <= err[0] + 0.01  # released where the hand put it
