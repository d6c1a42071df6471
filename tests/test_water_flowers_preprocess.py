"""Preprocessing with two hands (issue 31 item 4): on Water Flowers both hands are retargeted
and unmasked, each latches its own part, the tokens relate each hand to each object, and the
policy image masks both arms and draws both grippers."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.constants import (
    HAND_ACTION_DIM,
    LEFT,
    PALM_CENTER,
    RIGHT,
    TOKEN_E_T_LH,
    TOKEN_E_T_RH,
)
from schemas.geometry import invert_T, make_T, rotation_angle, transform_points
from schemas.task_specs import WATER_FLOWERS
from sim_eval.tasks import get_task
from sim_eval.tasks import water_flowers as wf
from tasks.anchor import active_anchors
from tasks.dataset import used_hands
from tasks.latching import latch_objects
from tasks.retarget import gripper_pose_from_keypoints, retarget_hands
from tests.fixtures.synthetic import stage_keys

TASK = get_task("water_flowers")
NAMES = [o.name for o in WATER_FLOWERS.objects]


def _clean_latch(seed: int):
    """A scripted demonstration's true hands retargeted (no tracking noise) and latched from the
    true object poses: the latching rule alone, neither the tracker nor the sweep."""
    layout = TASK.sample_layout(np.random.default_rng(seed), None)
    demo = TASK.script(layout, np.random.default_rng(seed + 1), None)
    t = np.arange(0.0, demo.duration_s, 1 / 30)
    landmarks = np.stack([demo.left.hand(t)[0], demo.hand(t)[0]], axis=1)  # (N, 2, 21, 3)
    gripper = retarget_hands(landmarks, np.ones((len(t), 2)), np.ones((len(t), 2), bool))
    valid = used_hands(gripper.valid, WATER_FLOWERS)
    poses = demo.object_poses(t)
    latched = latch_objects(
        gripper.T_world_ee,
        gripper.grasp_closed & valid,
        valid,
        np.stack([poses[n][0] for n in NAMES]),
        hinged=WATER_FLOWERS.hinged_indices,
        slid=WATER_FLOWERS.slid_indices,
    )
    return demo, t, latched, poses


@pytest.mark.parametrize("seed", [0, 1])
def test_each_hand_latches_its_own_part(seed):
    demo, t, latched, _ = _clean_latch(seed)
    head, handle, pot = (NAMES.index(n) for n in (wf.HEAD, wf.HANDLE, wf.POT))
    left, right = demo.left.grasped(t), demo.grasped(t)
    assert (latched.holder[left, head] == LEFT).all()  # the left holds the head throughout
    assert (latched.holder[right, handle] == RIGHT).all()  # the right the valve handle
    assert (latched.holder[:, pot] == -1).all()
    assert not (latched.holder == RIGHT)[:, head].any()
    assert not (latched.holder == LEFT)[:, handle].any()


@pytest.mark.parametrize("seed", [0, 1])
def test_the_active_anchor_moves_to_the_handle_when_the_right_takes_it(seed):
    """The left still holds the head when the right takes the handle: the handle's sub-task
    begins there (tasks/anchor.py), not when the left lets go at the end."""
    latched = _clean_latch(seed)[2]
    head, handle = NAMES.index(wf.HEAD), NAMES.index(wf.HANDLE)
    anchors = active_anchors(WATER_FLOWERS, latched.T_ref_objects, latched.holder)
    taken = int(np.argmax(latched.holder[:, handle] == RIGHT))
    assert (latched.holder[taken, head] == LEFT) and taken > 0
    assert (anchors[:taken] == head).all() and (anchors[taken:] == handle).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_latched_head_stays_within_1_cm_of_its_true_pose_during_the_pull(seed):
    """The hand's pre-shaped approach reads as closed 0.7-1.1 s before the grasp: the rest rule
    attaches the head where the pinch comes to rest, the slide rule keeps it unturned."""
    demo, t, latched, poses = _clean_latch(seed)
    pull = demo.left.grasped(t)
    head = NAMES.index(wf.HEAD)
    err = np.linalg.norm(
        latched.T_ref_objects[pull, head, :3, 3] - poses[wf.HEAD][pull, :3, 3], axis=1
    )
    assert err.max() <= 0.01
    pulled = np.linalg.norm(poses[wf.HEAD][pull, :3, 3] - poses[wf.HEAD][0, :3, 3], axis=1)
    assert pulled.max() > 0.1  # it was pulled down and over the pot
    turned = rotation_angle(latched.T_ref_objects[pull, head, :3, :3], poses[wf.HEAD][0, :3, :3])
    assert turned.max() < 1e-9


def test_a_part_waits_for_the_pinch_to_rest_and_a_slid_part_does_not_turn():
    """A gripper that closes 5 cm short of a part while still moving towards it takes the part
    where it stops; on a slide the part then follows its translation only."""
    n = 40
    p = np.zeros((n, 3))
    p[:20, 0] = np.linspace(-0.05, 0.0, 20)  # closing while still reaching, then at rest
    p[25:, 2] = np.linspace(0.0, -0.1, 15)  # then pulling down
    turn = Rotation.from_rotvec(np.outer(np.linspace(0, 0.4, n), [0, 1, 0])).as_matrix()
    T_ee = np.stack([np.tile(np.eye(4), (n, 1, 1)), make_T(turn, p)], axis=1)
    T_ee[:, 0, :3, 3] = 5.0  # the left hand far away
    closed = np.stack([np.zeros(n, bool), np.arange(n) >= 1], axis=1)  # closes at frame 1
    part = make_T(np.eye(3), np.array([0.005, 0.0, 0.0]))[None]
    for slid, turned in (((), True), ((0,), False)):
        out = latch_objects(T_ee, closed, np.ones((n, 2), bool), part, slid=slid)
        assert (out.holder[1:, 0] == RIGHT).all()  # held from the onset
        np.testing.assert_allclose(out.T_ref_objects[:20, 0], part[0][None].repeat(20, 0))
        np.testing.assert_allclose(out.T_ref_objects[-1, 0, :3, 3], [0.005, 0.0, -0.1], atol=0.002)
        angle = rotation_angle(out.T_ref_objects[-1, 0, :3, :3], np.eye(3))
        assert (angle > 0.1) == turned


@pytest.mark.slow
def test_a_water_flowers_recording_relates_both_hands_to_every_object_and_draws_both(
    tmp_path, monkeypatch
):
    """A whole synthetic recording through the stages: both hands retargeted within issue 4's
    median, both action blocks unmasked, each object token's left- and right-hand blocks
    filled, and in a frame with both hands in view the mask covers both palms and both
    grippers are drawn."""
    from sim_eval.ground_truth import read_ground_truth
    from sim_eval.synth import SynthParams, generate_uploads
    from tasks import pipeline
    from tasks.visual import VisualParams, episode_visual_frames

    monkeypatch.setenv("HUMANEGO_DATA_DIR", str(tmp_path / "data"))
    # Seed 100's first episode: one the objects stage localises (not every one is, yet).
    (upload,) = generate_uploads("water_flowers", 1, 100, tmp_path / "in", workers=1,
                                 params=SynthParams())  # fmt: skip
    keys = stage_keys(upload, WATER_FLOWERS)
    gt = read_ground_truth(upload)
    decoded = pipeline.load_decoded(keys["decode"])
    gripper = pipeline.load_retarget(keys["retarget"])
    (rows,) = pipeline.load_rows(keys["rows"])
    frames = np.arange(rows.first_frame, rows.last_frame + 1)
    assert rows.hand_valid.mean(axis=0).min() > 0.95
    for h, side in ((LEFT, "left"), (RIGHT, "right")):
        valid = rows.hand_valid[:, h]
        true = gripper_pose_from_keypoints(gt.array(f"{side}_landmarks_world")[frames][valid])
        est = gripper.T_world_ee[frames[valid], h]
        assert np.median(np.linalg.norm(est[:, :3, 3] - true[:, :3, 3], axis=1)) <= 0.005
        block = slice(h * HAND_ACTION_DIM, (h + 1) * HAND_ACTION_DIM)
        assert (rows.action_mask[:, block] == valid[:, None]).all()
    both = rows.hand_valid.all(axis=1)
    assert rows.ict_mask[both, :5].all()  # two hands, three objects
    for block in (TOKEN_E_T_LH, TOKEN_E_T_RH):
        assert (np.abs(rows.ict[both, 2:5, block]).sum(axis=-1) > 0).all()

    # A frame in the left's grasp with both palms in view: masked, and both grippers drawn.
    arrays, K = decoded.arrays, decoded.camera.K
    g0 = gt.scene["grasp_ns"][0]  # the right's grasp: the left holds the head meanwhile
    tracked = arrays.valid[frames].all(axis=1)
    k = int(np.flatnonzero((arrays.timestamps_ns[frames] >= g0) & both & tracked)[0])
    n = frames[k]
    T_cam_world = invert_T(arrays.T_world_camera[n])
    palms = transform_points(T_cam_world, arrays.landmarks_world[n, :, PALM_CENTER])
    ee = transform_points(T_cam_world, (rows.T_world_ref @ rows.T_ref_ee[k])[:, :3, 3])
    sweep = pipeline.load_objects(keys["objects"]).sweep_frames
    frame = next(
        itertools.islice(episode_visual_frames(decoded, rows, sweep, VisualParams()), k, None)
    )
    height, width = frame.mask.shape
    for p_palm, p_ee in zip(palms, ee, strict=True):
        u, v = (K[:2, :2] @ (p_palm[:2] / p_palm[2]) + K[:2, 2]).round().astype(int)
        assert 0 <= u < width and 0 <= v < height and frame.mask[v, u]
        u, v = (K[:2, :2] @ (p_ee[:2] / p_ee[2]) + K[:2, 2]).round().astype(int)
        window = (slice(max(v - 6, 0), v + 7), slice(max(u - 6, 0), u + 7))
        drawn = np.abs(frame.rendered[window].astype(int) - frame.inpainted[window]).max()
        assert drawn > 40  # the virtual gripper at the retargeted pinch
