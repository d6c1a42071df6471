"""The virtual gripper and keypoint renderer (paper 3.2): pose, opening and colour as drawn."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.geometry import make_T
from tasks.render import (
    RenderParams,
    jaw_centres_px,
    project_points,
    render_gripper,
    render_observation,
)
from tests.fixtures.visual import HEIGHT, K_POLICY, WIDTH

PARAMS = RenderParams()
BACKGROUND = (0, 0, 0)


def _jaw_pixels(image: np.ndarray, rgb: tuple[int, int, int]) -> np.ndarray:
    """Pixels whose colour is a shade of `rgb` (faces are drawn at 45–100 % brightness)."""
    pixels = image.reshape(-1, 3).astype(float)
    target = np.array(rgb, float)
    scale = pixels @ target / (target @ target)
    close = np.linalg.norm(pixels - scale[:, None] * target, axis=1) < 12
    return (close & (scale > 0.3)).reshape(image.shape[:2])


def _blank() -> np.ndarray:
    return np.zeros((HEIGHT, WIDTH, 3), np.uint8)


def _pose_in_view(rotvec, u: float, v: float, depth: float) -> np.ndarray:
    """T_cam_ee with the EE at pixel (u, v) and `depth` metres."""
    xy = (np.array([u, v]) - K_POLICY[:2, 2]) / K_POLICY[0, 0] * depth
    return make_T(Rotation.from_rotvec(rotvec).as_matrix(), np.array([xy[0], xy[1], depth]))


# EE in view, 0.4 m to 1 m away (hands at arm's length, the robot's workspace). Closer, the
# perspective of the 3D jaws moves the midpoint of the two projected jaw centres off the
# projected EE: 3.2 px at 0.36 m and 4.1 px at 0.31 m, found in an image corner with the jaw
# axis along the viewing ray and the gripper fully open.
poses = st.tuples(
    st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3),
    st.floats(40, WIDTH - 40),
    st.floats(40, HEIGHT - 40),
    st.floats(0.4, 1.0),
    st.floats(0.0, 1.0),
)


@settings(max_examples=200, deadline=None)
@given(poses)
def test_jaw_midpoint_lands_on_projected_ee(pose):
    rotvec, u, v, depth, grasp = pose
    T_cam_ee = _pose_in_view(rotvec, u, v, depth)
    jaws = jaw_centres_px(T_cam_ee, grasp, K_POLICY, PARAMS)
    assert np.linalg.norm(jaws.mean(axis=0) - [u, v]) <= 3.0


@settings(max_examples=60, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-0.5, 0.5), st.floats(0.0, 1.0))
def test_drawn_jaw_pixels_centre_on_projected_ee(roll, tilt, grasp):
    """The jaws as drawn (pixels, not geometry) balance on the EE, for a gripper facing the
    camera at any roll and some tilt."""
    T_cam_ee = _pose_in_view([tilt, 0.0, 0.0], 160, 120, 0.45)
    T_cam_ee[:3, :3] = Rotation.from_rotvec([0, 0, roll]).as_matrix() @ T_cam_ee[:3, :3]
    image = _blank()
    render_gripper(image, T_cam_ee, grasp, False, K_POLICY, PARAMS)
    rows, cols = np.nonzero(_jaw_pixels(image, PARAMS.open_rgb))
    assert len(rows) > 40
    assert np.hypot(cols.mean() - 160, rows.mean() - 120) <= 3.0


def test_drawn_opening_grows_with_grasp():
    # Jaw opening axis (EE x) along the image rows, forward axis up, z toward the camera.
    R = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    gaps = []
    for grasp in np.linspace(0.0, 1.0, 6):
        image = _blank()
        render_gripper(image, make_T(R, [0, 0, 0.4]), grasp, False, K_POLICY, PARAMS)
        cols = np.nonzero(_jaw_pixels(image, PARAMS.open_rgb))[1]
        left, right = cols[cols < K_POLICY[0, 2]], cols[cols > K_POLICY[0, 2]]
        gaps.append(right.min() - left.max() - 1)
    assert np.all(np.diff(gaps) > 0)
    # Fully open, the gap is the maximum opening at the jaws' depth (the inner faces, seen at
    # a slant, take a pixel or two of it).
    expected_px = K_POLICY[0, 0] * PARAMS.max_opening_m / 0.4
    assert abs(gaps[-1] - expected_px) <= 3


def test_closed_gripper_changes_jaw_colour_only():
    T_cam_ee = _pose_in_view([0.3, 0.2, 0.1], 160, 120, 0.4)
    open_image, closed_image = _blank(), _blank()
    render_gripper(open_image, T_cam_ee, 0.2, False, K_POLICY, PARAMS)
    render_gripper(closed_image, T_cam_ee, 0.2, True, K_POLICY, PARAMS)
    assert _jaw_pixels(open_image, PARAMS.open_rgb).sum() > 50
    assert _jaw_pixels(closed_image, PARAMS.open_rgb).sum() == 0
    assert _jaw_pixels(closed_image, PARAMS.closed_rgb).sum() > 50
    drawn_open, drawn_closed = open_image.any(axis=2), closed_image.any(axis=2)
    np.testing.assert_array_equal(drawn_open, drawn_closed)


def test_observation_draws_valid_arms_and_keypoints_in_object_colours():
    T_cam_ee = np.stack([_pose_in_view([0.4, 0, 0], 80, 120, 0.5)] * 2)
    T_cam_ee[1] = _pose_in_view([0.4, 0, 0], 240, 120, 0.5)
    first = np.array([[0.0, 0.1, 0.6]])  # object 0: one point below the centre
    second = np.array([[0.1, -0.1, 0.6], [0.0, 0.0, -0.2]])  # object 1: one behind the camera
    image = render_observation(
        _blank(),
        T_cam_ee,
        np.array([True, False]),
        np.array([0.5, 0.5]),
        np.array([False, False]),
        [first, second],
        K_POLICY,
        PARAMS,
    )
    assert image[:, :160].any() and not image[60:180, 200:280].any()  # right arm not drawn
    for points, colour in (
        (first, PARAMS.keypoint_palette[0]),
        (second, PARAMS.keypoint_palette[1]),
    ):
        uv, in_front = project_points(points, K_POLICY)
        u, v = np.round(uv[in_front][0]).astype(int)
        np.testing.assert_array_equal(image[v, u], colour)
    dots = _jaw_pixels(image, PARAMS.keypoint_palette[1])
    assert 10 <= dots.sum() <= 40  # one dot: the point behind the camera is dropped


def test_gripper_behind_camera_is_not_drawn():
    image = _blank()
    render_gripper(image, make_T(np.eye(3), [0, 0, -0.3]), 0.5, False, K_POLICY, PARAMS)
    assert not image.any()


def test_projection_drops_points_behind_the_camera():
    uv, in_front = project_points(
        np.array([[0.1, 0.0, 1.0], [0.1, 0.0, -1.0], [np.nan, 0.0, 1.0]]), K_POLICY
    )
    np.testing.assert_allclose(uv[0], [159.5 + 17.0, 119.5])
    assert in_front.tolist() == [True, False, False]
    assert np.isnan(uv[1:]).all()
