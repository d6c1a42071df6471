"""CPU perception backends: colour detector, GrabCut, Lucas–Kanade tracker, principal axes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.errors import StageError
from schemas.task_specs import SERVE_BREAD
from tasks.perception import PerceptionParams, build_backends
from tasks.perception.color import ColorDetector, GrabCutSegmenter
from tasks.perception.lucas_kanade import LucasKanadeParams, LucasKanadeTracker
from tasks.perception.orientation import PrincipalAxesParams, principal_axes_rotation

CROISSANT = SERVE_BREAD.object("croissant").appearance
ORANGE_RGB = (205, 130, 40)  # OpenCV HSV about (17, 205, 205): inside the croissant hint


def textured_background(height: int = 240, width: int = 320, seed: int = 0) -> np.ndarray:
    """Grey-blue blotches at several scales: texture for LK, outside every detector hint."""
    rng = np.random.default_rng(seed)
    noise = sum(
        cv2.resize(rng.normal(size=(n, n * width // height)).astype(np.float32), (width, height))
        for n in (12, 48, 160)
    )
    base = np.array([90.0, 100.0, 115.0])
    return np.clip(base + 25.0 * noise[..., None], 20, 160).astype(np.uint8)


@pytest.fixture
def blob_scene() -> tuple[np.ndarray, np.ndarray]:
    """An orange ellipse on texture with orange specks scattered around; returns (image, mask)."""
    image = textured_background()
    mask = np.zeros(image.shape[:2], np.uint8)
    cv2.ellipse(mask, (200, 120), (30, 14), 25, 0, 360, 1, -1)
    image[mask > 0] = ORANGE_RGB
    rng = np.random.default_rng(1)
    for x, y in rng.integers([10, 10], [300, 230], size=(25, 2)):
        if not mask[max(0, y - 6) : y + 6, max(0, x - 6) : x + 6].any():
            image[y : y + 2, x : x + 2] = ORANGE_RGB  # specks far below the plausible size
    return image, mask > 0


def test_color_detector_finds_the_blob_and_ignores_specks(blob_scene) -> None:
    image, mask = blob_scene
    detections = ColorDetector().detect(image, "croissant", CROISSANT)
    assert len(detections) == 1
    ys, xs = np.nonzero(mask)
    expected = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    np.testing.assert_allclose(detections[0].box_xyxy, expected, atol=2.0)
    assert detections[0].score == 1.0


def test_color_detector_rejects_a_blob_larger_than_plausible() -> None:
    image = textured_background()
    image[20:220, 20:300] = ORANGE_RGB  # 73% of the image, above max_area_frac
    assert ColorDetector().detect(image, "croissant", CROISSANT) == []


def test_color_detector_finds_nothing_without_the_colour() -> None:
    assert ColorDetector().detect(textured_background(), "croissant", CROISSANT) == []


def test_grabcut_recovers_the_blob_from_its_box(blob_scene) -> None:
    image, mask = blob_scene
    box = ColorDetector().detect(image, "croissant", CROISSANT)[0].box_xyxy
    segmented = GrabCutSegmenter().segment(image, box)
    iou = (segmented & mask).sum() / (segmented | mask).sum()
    assert iou > 0.9


def shifted(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    M = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return cv2.warpAffine(image, M, image.shape[1::-1], borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("realign", [True, False])
def test_lucas_kanade_follows_a_translated_texture(realign: bool) -> None:
    base = textured_background(seed=3)
    steps = [(1.3 * i, -0.6 * i) for i in range(12)]
    frames = (shifted(base, dx, dy) for dx, dy in steps)  # a generator: tracking streams
    points = np.array([[80.0, 80.0], [160.0, 120.0], [240.0, 160.0], [120.0, 180.0]])
    tracker = LucasKanadeTracker(LucasKanadeParams(realign_to_first=realign))
    tracks, visible = tracker.track(frames, points)
    assert tracks.shape == (12, 4, 2) and visible.all()
    expected = points[None] + np.array(steps)[:, None]
    np.testing.assert_allclose(tracks, expected, atol=0.15)


def test_forward_backward_check_drops_an_occluded_point() -> None:
    base = textured_background(seed=4)
    points = np.array([[80.0, 80.0], [160.0, 120.0], [240.0, 160.0]])
    rng = np.random.default_rng(5)
    occluder = rng.integers(0, 255, size=(40, 40, 3), dtype=np.uint8)
    frames = []
    for i in range(10):
        frame = shifted(base, 1.0 * i, 0.5 * i)
        if i >= 4:  # a foreign patch covers the second point from frame 4 on
            x, y = (points[1] + [1.0 * i, 0.5 * i]).astype(int)
            frame[y - 20 : y + 20, x - 20 : x + 20] = occluder
        frames.append(frame)
    tracks, visible = LucasKanadeTracker().track(frames, points)
    assert visible[:, [0, 2]].all()
    assert visible[:4, 1].all() and not visible[4:, 1].any()
    assert np.isnan(tracks[4:, 1]).all()


def elongated_cloud(yaw: float, seed: int = 0) -> np.ndarray:
    """Points on the outline of a 12 x 5 cm footprint at 2 cm height, long axis at `yaw`."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, 200)
    local = np.stack(
        [0.06 * np.cos(angle), 0.025 * np.sin(angle), rng.normal(0.02, 0.003, 200)], axis=-1
    )
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return local @ R.T + np.array([0.3, -0.1, 0.8])


@settings(max_examples=40, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi))
def test_principal_axes_give_the_long_axis_and_z_up(yaw: float) -> None:
    R = principal_axes_rotation(elongated_cloud(yaw), PrincipalAxesParams())
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, 1.0], atol=1e-12)
    long_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    assert np.degrees(np.arccos(min(1.0, abs(R[:, 0] @ long_axis)))) < 3.0
    assert R[0, 0] >= 0.0  # the sign convention for the 180° ambiguity


def test_principal_axes_in_3d_keep_a_tilted_normal() -> None:
    tilt = np.radians(50.0)
    Rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    points = (elongated_cloud(0.0) - [0.3, -0.1, 0.8]) @ Rx.T
    R = principal_axes_rotation(points, PrincipalAxesParams(gravity_aligned=False))
    assert np.degrees(np.arccos(R[2, 2])) == pytest.approx(50.0, abs=3.0)
    assert R[0, 0] == pytest.approx(1.0, abs=1e-3)


def test_gravity_aligned_axes_ignore_a_tilted_silhouette_ring() -> None:
    """Silhouette points form a ring facing the camera; the footprint still gives the yaw."""
    tilt = np.radians(50.0)
    Rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    points = (elongated_cloud(0.0) - [0.3, -0.1, 0.8]) @ Rx.T
    R = principal_axes_rotation(points, PrincipalAxesParams())
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, 1.0])
    assert R[0, 0] == pytest.approx(1.0, abs=1e-3)


def test_principal_axes_need_three_points() -> None:
    with pytest.raises(StageError, match="at least 3 points"):
        principal_axes_rotation(np.zeros((2, 3)), PrincipalAxesParams())


def test_backends_follow_the_named_parameters() -> None:
    params = PerceptionParams.model_validate({"lucas_kanade": {"win_size_px": 15}})
    backends = build_backends(params)
    assert isinstance(backends.tracker, LucasKanadeTracker)
    assert backends.tracker.params.win_size_px == 15
    with pytest.raises(ValueError):
        PerceptionParams(tracker="cotracker3")  # not installed: a validation error, not a download
