"""Policy data loading: chunk slicing, episode-end masks, normalisation, augmentations."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from schemas.constants import CHUNK_SIZE
from schemas.geometry import matrix_from_rot6d
from tasks.policy.config import AugmentConfig
from tasks.policy.data import (
    EpochBatches,
    crop_image,
    crop_points,
    make_batch,
    make_loader,
    random_crop_box,
)
from tasks.policy.features import POS_DIMS
from tasks.policy.processor import Normalizer, hand_positions

# The augmentations that blur a batch's geometry; a test of one other augmentation turns them off.
NO_TARGET_OR_STATE_NOISE = {
    "substep_p": 0.0, "target_pos_noise_m": 0.0, "target_rot_noise_deg": 0.0,
    "state_noise_pos": 0.0, "state_noise_rot": 0.0, "state_noise_grasp": 0.0,
}  # fmt: skip


@pytest.fixture(scope="module")
def data(policy_data):
    return policy_data


@pytest.fixture(scope="module")
def norm(data):
    return Normalizer.for_data(data, relative=True)


def test_chunks_are_the_next_k_frames_and_masked_past_the_episode_end(data, norm):
    end = int(data.episode_end[0])  # first episode: rows [0, end)
    frames = np.array([0, end - 10, end - 1])
    batch = make_batch(data, norm, frames, None, AugmentConfig())
    expected = norm.normalise_actions(data.action[0:CHUNK_SIZE], hand_positions(data.ict[0]))
    np.testing.assert_allclose(batch["action"][0], expected, atol=1e-6)
    valid_steps = batch["action_mask"].any(-1)  # (B, K)
    assert valid_steps[0].all()
    assert valid_steps[1, :10].all() and not valid_steps[1, 10:].any()
    assert valid_steps[2, :1].all() and not valid_steps[2, 1:].any()
    # Past the end, targets never leak frames of the next episode.
    decoded = norm.denormalise_actions(batch["action"][1], batch["observation.hand_pos"][1])
    np.testing.assert_allclose(decoded[9], data.action[end - 1], atol=1e-5)
    assert not batch["object_motion_mask"][1, 10:].any()
    assert not batch["trace_2d_mask"][1, 10:].any()
    # Latent consistency looks K frames ahead: only the first frame's target exists.
    assert batch["future_hands_mask"][0, 1] and not batch["future_hands_mask"][1:].any()
    np.testing.assert_allclose(batch["future_hands"][0], data.ict[CHUNK_SIZE, :2])


def test_absent_left_hand_is_masked_and_only_positions_are_normalised(data, norm):
    batch = make_batch(data, norm, np.array([5]), None, AugmentConfig())
    assert not batch["action_mask"][0, :, :10].any() and batch["action_mask"][0, :, 10:].all()
    raw = data.action[5:55]
    np.testing.assert_allclose(batch["action"][0, :, 13:20], raw[:, 13:20])  # 6D rot + grasp
    offset = (
        batch["action"][0][:, POS_DIMS[3:]] * norm.hand_pos_std[:, 1] + norm.hand_pos_mean[:, 1]
    )
    np.testing.assert_allclose(
        offset + batch["observation.hand_pos"][0, 1], raw[:, 10:13], atol=1e-5
    )
    np.testing.assert_allclose(offset[0], 0.0, atol=1e-5)  # the chunk starts at the hand


def test_relative_and_absolute_normalisers_decode_to_the_same_ref_positions(data):
    frames = np.array([3, 40, 200])
    for relative in (True, False):
        norm = Normalizer.for_data(data, relative)
        batch = make_batch(data, norm, frames, None, AugmentConfig())
        decoded = norm.denormalise_actions(batch["action"], batch["observation.hand_pos"])
        np.testing.assert_allclose(decoded[:, 0], data.action[frames], atol=1e-5)
    # Relative offsets are standardised per chunk step over the training frames: about unit
    # spread at the last step, where the hand has moved centimetres; exactly zero at step 0.
    rel = make_batch(
        data,
        Normalizer.for_data(data, relative=True),
        data.frames("train")[::7],
        None,
        AugmentConfig(),
    )
    whole = rel["action_mask"][..., POS_DIMS[3:]].all((-1, -2))  # chunks inside the episode
    right = rel["action"][whole][..., POS_DIMS[3:]]  # (B, K, 3)
    assert 0.6 < right[:, -1].std() < 1.5
    np.testing.assert_allclose(right[:, 0], 0.0, atol=1e-5)


def test_random_crop_moves_the_2d_targets_with_the_image():
    rng = np.random.default_rng(3)
    cfg = AugmentConfig(crop_p=1.0)
    for _ in range(5):
        uv = rng.uniform(0.3, 0.7, 2)
        image = np.zeros((240, 320, 3), np.uint8)
        cv2.circle(image, (int(uv[0] * 320), int(uv[1] * 240)), 3, (255, 255, 255), -1)
        box = random_crop_box(rng, cfg)
        assert box != (0, 0, 320, 240)
        cropped = crop_image(image, box)
        ys, xs = np.nonzero(cropped[..., 0] > 128)
        seen = np.array([xs.mean() / 320, ys.mean() / 240])
        drawn = np.array([int(uv[0] * 320) + 0.5, int(uv[1] * 240) + 0.5]) / [320, 240]
        np.testing.assert_allclose(crop_points(drawn, box), seen, atol=2.5 / 240)


def test_augmented_batch_moves_anchor_and_trace_together(data, norm):
    cfg = AugmentConfig(crop_p=1.0, substep_p=0.0)
    frames = np.arange(0, 64, 8)
    plain = make_batch(data, norm, frames, None, cfg)
    aug = make_batch(data, norm, frames, np.random.default_rng(0), cfg)
    assert not np.allclose(plain["observation.anchor_uv"], aug["observation.anchor_uv"])
    np.testing.assert_allclose(aug["observation.anchor_uv"], aug["trace_2d"][:, 0, 2], atol=1e-6)
    assert aug["observation.image"].dtype == np.uint8 and aug["observation.image"].shape == (
        8,
        240,
        320,
        3,
    )


def test_ref_shift_moves_every_ref_pose_together_and_keeps_the_hand_object_blocks(data, norm):
    quiet = {**NO_TARGET_OR_STATE_NOISE, "recovery_p": 0.0}
    frames = data.frames("train")[::9][:16]
    plain = make_batch(data, norm, frames, None, AugmentConfig())
    moved = make_batch(data, norm, frames, np.random.default_rng(3), AugmentConfig(**quiet))
    still = make_batch(
        data, norm, frames, np.random.default_rng(3),
        AugmentConfig(**quiet, ref_shift_m=0.0, ref_rotation_deg=0.0),
    )  # fmt: skip
    np.testing.assert_allclose(still["observation.ict"], plain["observation.ict"], atol=1e-6)
    np.testing.assert_allclose(
        moved["observation.ict"][..., 10:], plain["observation.ict"][..., 10:], atol=1e-6
    )
    mask = plain["observation.ict_mask"]
    shift = np.linalg.norm(moved["observation.hand_pos"] - plain["observation.hand_pos"], axis=-1)[
        mask[:, :2]
    ]
    assert 0.01 < shift.mean() < 0.2  # up to 10 cm along each axis

    # Entity-to-entity geometry is unchanged: REF distances between the tokens' positions.
    def distances(ict):
        p = ict[..., 1:4] * 0.5
        return np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)

    both = mask[:, :, None] & mask[:, None]
    np.testing.assert_allclose(
        distances(moved["observation.ict"])[both],
        distances(plain["observation.ict"])[both],
        atol=1e-5,
    )

    # The chunk moves with the hand: each step's offset from the hand keeps its length.
    def offset_lengths(batch):
        ref = norm.denormalise_actions(batch["action"], batch["observation.hand_pos"])[
            ..., POS_DIMS
        ]
        offsets = ref.reshape(*ref.shape[:-1], 2, 3) - batch["observation.hand_pos"][:, None]
        return np.linalg.norm(offsets, axis=-1)

    present = plain["action_mask"][..., POS_DIMS].reshape(*plain["action_mask"].shape[:-1], 2, 3)
    np.testing.assert_allclose(
        offset_lengths(moved)[present[..., 0]], offset_lengths(plain)[present[..., 0]], atol=1e-5
    )


def test_recovery_moves_an_open_hand_consistently_and_returns_it_to_the_demonstration(data, norm):
    quiet = {**NO_TARGET_OR_STATE_NOISE, "ref_shift_m": 0.0, "ref_rotation_deg": 0.0}
    cfg = AugmentConfig(**quiet, recovery_p=1.0)
    frames = data.frames("train")[::7][:64]
    plain = make_batch(data, norm, frames, None, cfg)
    rec = make_batch(data, norm, frames, np.random.default_rng(5), cfg)
    delta = (
        rec["observation.hand_pos"][:, 1] - plain["observation.hand_pos"][:, 1]
    )  # serve_bread: the right hand
    moved = np.linalg.norm(delta, axis=-1) > 1e-9
    open_hand = plain["observation.ict"][:, 1, 28] < 0.5
    np.testing.assert_array_equal(moved, open_hand & plain["observation.ict_mask"][:, 1])
    assert 10 < moved.sum() < len(frames)  # the closed hands stay where they are
    np.testing.assert_allclose(
        rec["observation.ict"][~moved], plain["observation.ict"][~moved], atol=1e-6
    )

    # Every object's block for the right hand still reads T_e^-1 T_hand.
    p_hand = rec["observation.ict"][:, 1, 1:4] * 0.5
    for e in range(2, rec["observation.ict"].shape[1]):
        present = rec["observation.ict_mask"][:, e]
        R_e = matrix_from_rot6d(rec["observation.ict"][present, e, 4:10])
        expected = np.einsum(
            "bji,bj->bi", R_e, p_hand[present] - rec["observation.ict"][present, e, 1:4] * 0.5
        )
        np.testing.assert_allclose(
            rec["observation.ict"][present, e, 19:22] * 0.5, expected, atol=1e-5
        )

    # The chunk starts at the moved hand, then replays the demonstration from where it was,
    # delayed by the return at 0.1 m/s; its grasp is not supervised.
    ref = lambda b: norm.denormalise_actions(b["action"], b["observation.hand_pos"])[..., 10:13]  # noqa: E731
    rec_pos, plain_pos = ref(rec), ref(plain)
    for b in np.flatnonzero(moved):
        k_r = int(np.ceil(np.linalg.norm(delta[b]) / (0.1 / 30)))
        np.testing.assert_allclose(rec_pos[b, 0], plain_pos[b, 0] + delta[b], atol=1e-5)
        valid = rec["action_mask"][b, k_r:, 10]
        assert valid.any()
        np.testing.assert_allclose(
            rec_pos[b, k_r:][valid], plain_pos[b, : CHUNK_SIZE - k_r][valid], atol=1e-5
        )
        assert not rec["action_mask"][b, :, 19].any()
    np.testing.assert_array_equal(rec["action_mask"][~moved], plain["action_mask"][~moved])


def test_state_noise_leaves_the_blocks_of_an_absent_hand_zero(data):
    norm = Normalizer.for_data(data, relative=True)
    noisy = AugmentConfig(state_noise_pos=0.01, state_noise_rot=0.05, state_noise_grasp=0.1)
    batch = make_batch(data, norm, data.frames("train")[:64], np.random.default_rng(0), noisy)
    assert not batch["observation.ict_mask"][:, 0].any()  # serve_bread: the left hand is absent
    assert not batch["observation.ict"][..., 10:19].any()  # every block that refers to it
    plain = make_batch(data, norm, data.frames("train")[:64], None, AugmentConfig())
    assert not np.allclose(
        batch["observation.ict"][:, 1, 19:28], plain["observation.ict"][:, 1, 19:28]
    )


def test_augmentations_are_fresh_each_epoch_and_repeat_for_the_same_seed(data, norm):
    frames = data.frames("train")

    def first(seed, epoch):
        return EpochBatches(data, norm, frames, 8, AugmentConfig(), seed, epoch, True)[0]

    a, again, other_epoch = first(0, 0), first(0, 0), first(0, 1)
    assert all(torch.equal(a[k], again[k]) for k in a)
    assert not torch.equal(a["observation.image"], other_epoch["observation.image"])
    batches = EpochBatches(data, norm, frames, 8, AugmentConfig(), 0, 0, True)
    batches.batches[1] = batches.batches[0]  # same frames at another batch index
    assert not torch.equal(batches[0]["observation.image"], batches[1]["observation.image"])


def test_worker_processes_deliver_the_same_batches_from_any_start(data, norm):
    batches = EpochBatches(data, norm, data.frames("train"), 16, AugmentConfig(), 7, 2, True)
    loaded = list(make_loader(batches, num_workers=2, start=3))
    assert len(loaded) == len(batches) - 3
    direct = batches[3]
    assert all(torch.equal(loaded[0][k], direct[k]) for k in direct)
