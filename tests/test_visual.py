"""Visual stage (paper 3.2): hand-arm masks, inpainting backends, policy images, preview."""

from __future__ import annotations

import av
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.errors import StageError
from schemas.geometry import make_T
from tasks.perception.inpaint import (
    BackgroundPlate,
    CameraView,
    InpaintParams,
    OpenCVInpainter,
    PlateInpainter,
    horizontal_plane,
    make_inpainter,
)
from tasks.render import project_points
from tasks.visual import (
    VisualParams,
    decode_jpeg,
    encode_jpeg,
    hand_arm_mask,
    make_policy_image,
    write_episode_preview,
)
from tests.fixtures.visual import (
    HEIGHT,
    K_POLICY,
    TABLE,
    WIDTH,
    camera_looking_at,
    default_hand_pose,
    draw_arm,
    hand_landmarks_cam,
    render_table,
    table_texture,
)

PARAMS = VisualParams()
NO_HAND = np.full((21, 3), np.nan)


def _both(left: np.ndarray, right: np.ndarray = NO_HAND) -> np.ndarray:
    return np.stack([left, right])


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-0.12, 0.12),
    st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    st.floats(0.0, 1.0),
)
def test_mask_covers_every_landmark_and_reaches_the_border(offset_x, rotvec, pinch):
    T_cam_hand = default_hand_pose(offset_x)
    T_cam_hand[:3, :3] = T_cam_hand[:3, :3] @ Rotation.from_rotvec(rotvec).as_matrix()
    landmarks = hand_landmarks_cam(T_cam_hand, pinch)
    mask = hand_arm_mask(_both(landmarks), K_POLICY, HEIGHT, WIDTH, PARAMS)
    uv, _ = project_points(landmarks, K_POLICY)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
    cols, rows = np.round(uv[inside]).astype(int).T
    assert mask[rows, cols].all()
    border = np.concatenate([mask[0], mask[-1], mask[:, 0], mask[:, -1]])
    assert border.any(), "the forearm runs out of the image"


def test_forearm_points_away_from_the_fingers():
    mask = hand_arm_mask(
        _both(hand_landmarks_cam(default_hand_pose())), K_POLICY, HEIGHT, WIDTH, PARAMS
    )
    # The fingers reach up the image, the forearm down to the bottom row, not the top.
    assert mask[-1].any() and not mask[0].any()
    assert mask.mean() < 0.2


def test_mask_covers_the_drawn_arm_without_swallowing_the_scene(table_views):
    landmarks = hand_landmarks_cam(default_hand_pose(0.03), 0.4)
    _, truth = draw_arm(table_views["background"], landmarks, K_POLICY)
    mask = hand_arm_mask(_both(landmarks), K_POLICY, HEIGHT, WIDTH, PARAMS)
    assert (mask & truth).sum() / truth.sum() >= 0.99
    assert (mask & truth).sum() / mask.sum() >= 0.5


def test_absent_hand_masks_nothing_and_two_hands_mask_both():
    assert not hand_arm_mask(_both(NO_HAND), K_POLICY, HEIGHT, WIDTH, PARAMS).any()
    left = hand_landmarks_cam(default_hand_pose(-0.1))
    right = hand_landmarks_cam(default_hand_pose(0.1))
    both = hand_arm_mask(_both(left, right), K_POLICY, HEIGHT, WIDTH, PARAMS)
    one = hand_arm_mask(_both(left), K_POLICY, HEIGHT, WIDTH, PARAMS)
    assert both.sum() > 1.5 * one.sum()
    assert not (one & ~both).any()


def test_hand_reaching_behind_the_camera_is_clipped_not_mirrored():
    T_cam_hand = make_T(np.eye(3), [0.0, 0.05, 0.0])  # wrist in the camera plane
    T_cam_hand[:3, :3] = Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix()  # fingers +z
    landmarks = hand_landmarks_cam(T_cam_hand)
    assert (landmarks[:, 2] <= 0.03).any() and (landmarks[:, 2] > 0.1).any()
    mask = hand_arm_mask(_both(landmarks), K_POLICY, HEIGHT, WIDTH, PARAMS)
    assert mask.any() and mask[HEIGHT // 2 :].mean() > mask[: HEIGHT // 3].mean()


def test_mask_rejects_landmarks_of_the_wrong_shape():
    with pytest.raises(StageError, match=r"expected \(hands, 21, 3\)"):
        hand_arm_mask(np.zeros((2, 20, 3)), K_POLICY, HEIGHT, WIDTH, PARAMS)


def _masked_mae(image: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    return float(np.abs(image.astype(int) - truth.astype(int))[mask].mean())


def test_opencv_inpainting_restores_a_smooth_table_within_20_levels():
    texture = table_texture(seed=5, smooth_px=6.0)
    T_world_cam = camera_looking_at(np.array([0.0, -0.45, 0.45]), np.array([0.0, 0.05, 0.0]))
    background = render_table(texture, T_world_cam, K_POLICY)
    landmarks = hand_landmarks_cam(default_hand_pose(), 0.3)
    with_arm, _ = draw_arm(background, landmarks, K_POLICY)
    mask = hand_arm_mask(_both(landmarks), K_POLICY, HEIGHT, WIDTH, PARAMS)
    view = CameraView(K_POLICY, T_world_cam)
    out = OpenCVInpainter(InpaintParams(backend="opencv")).inpaint(with_arm, mask, view)
    assert _masked_mae(out, background, mask) <= 20
    np.testing.assert_array_equal(out[~mask], with_arm[~mask])


def test_plate_inpainting_restores_a_sharp_table_seen_from_another_viewpoint(table_views):
    landmarks = hand_landmarks_cam(default_hand_pose(0.02), 0.5)
    with_arm, _ = draw_arm(table_views["background"], landmarks, K_POLICY)
    mask = hand_arm_mask(_both(landmarks), K_POLICY, HEIGHT, WIDTH, PARAMS)
    # The plate itself shows the hand elsewhere; its own mask keeps those pixels out.
    plate_landmarks = hand_landmarks_cam(default_hand_pose(-0.1))
    plate_image, _ = draw_arm(table_views["plate_image"], plate_landmarks, K_POLICY)
    plate_valid = ~hand_arm_mask(_both(plate_landmarks), K_POLICY, HEIGHT, WIDTH, PARAMS)
    plate = BackgroundPlate(plate_image, plate_valid, table_views["plate_view"])
    params = InpaintParams()
    out = PlateInpainter([plate], TABLE, params).inpaint(with_arm, mask, table_views["view"])
    plate_mae = _masked_mae(out, table_views["background"], mask)
    opencv = OpenCVInpainter(params).inpaint(with_arm, mask, table_views["view"])
    assert plate_mae <= 20
    assert plate_mae < 0.5 * _masked_mae(opencv, table_views["background"], mask)
    np.testing.assert_array_equal(out[~mask], with_arm[~mask])


def test_plate_inpainting_without_plates_falls_back_to_opencv(table_views):
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[100:140, 150:190] = True
    image = table_views["background"]
    out = PlateInpainter([], TABLE, InpaintParams()).inpaint(image, mask, table_views["view"])
    expected = OpenCVInpainter(InpaintParams()).inpaint(image, mask, table_views["view"])
    np.testing.assert_array_equal(out, expected)


def test_table_plane_sits_under_the_object_points():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.random((200, 2)), 0.75 + 0.1 * rng.random(200)])
    points[0, 2] = 0.2  # one triangulation outlier far below the table
    plane = horizontal_plane(points)
    assert 0.75 <= plane.offset_m <= 0.76
    with pytest.raises(StageError, match="no finite object keypoints"):
        horizontal_plane(np.full((3, 3), np.nan))


def test_plate_backend_needs_a_table_plane():
    with pytest.raises(StageError, match="needs the table plane"):
        make_inpainter(InpaintParams(backend="plate"))


def test_policy_image_changes_only_masked_and_drawn_pixels(table_views):
    landmarks = hand_landmarks_cam(default_hand_pose(), 0.2)
    with_arm, _ = draw_arm(table_views["background"], landmarks, K_POLICY)
    mask = hand_arm_mask(_both(landmarks), K_POLICY, HEIGHT, WIDTH, PARAMS)
    T_cam_ee = np.stack([make_T(np.eye(3), [0.0, 0.0, 0.4]), np.full((4, 4), np.nan)])
    keypoints = [np.array([[0.05, 0.05, 0.5]])]
    inpainter = make_inpainter(InpaintParams(backend="opencv"))
    out = make_policy_image(
        with_arm,
        mask,
        T_cam_ee,
        np.array([True, False]),
        np.array([0.5, 0.0]),
        np.array([False, False]),
        keypoints,
        table_views["view"],
        PARAMS,
        inpainter,
    )
    changed = (out != with_arm).any(axis=2)
    near_centre = np.zeros_like(changed)
    near_centre[80:160, 110:210] = True  # the gripper at the image centre and the dot beside it
    assert not (changed & ~mask & ~near_centre).any()
    assert (changed & near_centre & ~mask).sum() > 100
    assert (out[mask].astype(int) - np.array([222, 168, 140])).__abs__().mean() > 30


def test_jpeg_round_trip_keeps_the_policy_image():
    image = render_table(
        table_texture(seed=1, smooth_px=4.0),
        camera_looking_at(np.array([0.0, -0.45, 0.45]), np.array([0.0, 0.05, 0.0])),
        K_POLICY,
    )
    decoded = decode_jpeg(encode_jpeg(image, PARAMS.jpeg_quality))
    assert decoded.shape == (HEIGHT, WIDTH, 3)
    assert np.abs(decoded.astype(int) - image.astype(int)).mean() < 4
    with pytest.raises(StageError, match="not a decodable JPEG"):
        decode_jpeg(b"not a jpeg")


def test_preview_writes_side_by_side_video_and_rerun_file(tmp_path, table_views):
    landmarks = hand_landmarks_cam(default_hand_pose(), 0.2)
    raw, _ = draw_arm(table_views["background"], landmarks, K_POLICY)
    mask = hand_arm_mask(_both(landmarks), K_POLICY, HEIGHT, WIDTH, PARAMS)
    frames = ((raw, mask, table_views["background"], table_views["background"]) for _ in range(5))
    mp4, rrd = tmp_path / "preview.mp4", tmp_path / "preview.rrd"
    assert write_episode_preview(frames, mp4, rrd, fps=30) == 5
    with av.open(str(mp4)) as container:
        decoded = [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
    assert len(decoded) == 5 and decoded[0].shape == (HEIGHT, 4 * WIDTH, 3)
    assert rrd.stat().st_size > 10_000
