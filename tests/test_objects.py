"""Objects stage (tasks/objects.py): sweep selection, DLT triangulation, robust refinement, and
object poses from a rendered multi-view sweep."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.errors import StageError
from schemas.task_specs import SERVE_BREAD, AppearanceHint, ObjectSpec, TaskSpec
from sim_eval.synth import SynthParams
from tasks.objects import (
    ObjectParams,
    SweepParams,
    assess_tracks,
    contour_keypoints,
    contour_tangents,
    localize_objects,
    project,
    refine_points,
    select_sweep_frames,
    triangulate_dlt,
)
from tasks.perception import PerceptionBackends, PerceptionParams, build_backends
from tests.fixtures.objects import SweepScene, localize_synthetic, long_axis_error_deg, look_at

K = np.array([[300.0, 0.0, 319.5], [0.0, 300.0, 239.5], [0.0, 0.0, 1.0]])
IMAGE_HW = (480, 640)


def pan_poses(num: int, pan_m: float = 0.3, seed: int = 0) -> np.ndarray:
    """Cameras along a sideways pan 0.6 m from the origin, all looking at it."""
    rng = np.random.default_rng(seed)
    eyes = np.stack(
        [np.linspace(-pan_m / 2, pan_m / 2, num), np.full(num, -0.5), np.full(num, 0.4)], axis=-1
    )
    return np.stack([look_at(e + rng.normal(scale=0.01, size=3), np.zeros(3)) for e in eyes])


def observe(points_world: np.ndarray, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uv, _ = project(K, T_world_cam, points_world)
    return uv, np.ones(uv.shape[:2], bool)


def point_params(**kwargs) -> ObjectParams:
    """Tracks that are exact point correspondences: no down-weighting along contours."""
    return ObjectParams(tangent_weight=1.0, **kwargs)


def no_tangents(tracks: np.ndarray) -> np.ndarray:
    return np.broadcast_to(np.array([1.0, 0.0]), tracks.shape).copy()


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    num_views=st.integers(2, 12),
)
def test_dlt_is_exact_on_noiseless_views(seed: int, num_views: int) -> None:
    rng = np.random.default_rng(seed)
    points = rng.uniform([-0.15, -0.15, -0.05], [0.15, 0.15, 0.1], size=(8, 3))
    poses = pan_poses(num_views, seed=seed)
    tracks, visible = observe(points, poses)
    np.testing.assert_allclose(triangulate_dlt(tracks, visible, K, poses), points, atol=1e-9)


def test_dlt_uses_only_visible_views_and_needs_two() -> None:
    points = np.array([[0.05, 0.02, 0.01], [-0.04, 0.03, 0.0]])
    poses = pan_poses(6)
    tracks, visible = observe(points, poses)
    tracks[3:, 0] = np.nan  # lost after three views
    visible[3:, 0] = False
    tracks[1:, 1] = np.nan  # seen once only
    visible[1:, 1] = False
    result = triangulate_dlt(tracks, visible, K, poses)
    np.testing.assert_allclose(result[0], points[0], atol=1e-9)
    assert np.isnan(result[1]).all()


@pytest.mark.parametrize("refinement", ["pycolmap", "huber"])
def test_refinement_recovers_from_outlier_views(refinement: str) -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.1, 0.1, size=(10, 3))
    poses = pan_poses(20)
    tracks, visible = observe(points, poses)
    tracks += rng.normal(scale=0.3, size=tracks.shape)
    bad = rng.random(tracks.shape[:2]) < 0.15
    bad[0] = False
    tracks[bad] += rng.choice([-1, 1], size=(bad.sum(), 2)) * rng.uniform(15, 40, (bad.sum(), 2))
    params = point_params(refinement=refinement)
    dlt = triangulate_dlt(tracks, visible, K, poses)
    refined = refine_points(tracks, visible, no_tangents(tracks), K, poses, dlt, IMAGE_HW, params)
    dlt_error = np.linalg.norm(dlt - points, axis=1)
    refined_error = np.linalg.norm(refined - points, axis=1)
    assert np.median(refined_error) < 0.5 * np.median(dlt_error)
    assert np.median(refined_error) < 0.003


def test_contour_aware_refinement_ignores_sliding_along_the_edge() -> None:
    """Points slid along a contour (the LK aperture problem) still triangulate near the truth
    when the along-contour residual is down-weighted, not when tracks count as exact."""
    rng = np.random.default_rng(1)
    angle = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.stack([0.1 * np.cos(angle), 0.1 * np.sin(angle), np.zeros(24)], axis=-1)
    poses = pan_poses(20)
    tracks, visible = observe(ring, poses)
    tangents = contour_tangents(tracks)
    slide = np.linspace(0, 1, 20)[:, None, None] * rng.uniform(-6, 6, size=(1, 24, 1))
    slid = tracks + slide * tangents
    dlt = triangulate_dlt(slid, visible, K, poses)
    errors = {}
    for weight in (1.0, 0.1):
        params = ObjectParams(refinement="huber", tangent_weight=weight)
        refined = refine_points(slid, visible, tangents, K, poses, dlt, IMAGE_HW, params)
        errors[weight] = np.median(np.linalg.norm(refined - ring, axis=1))
    assert errors[0.1] < 0.005
    assert errors[0.1] < 0.3 * errors[1.0]


def test_assess_tracks_rejects_inconsistent_and_short_tracks() -> None:
    rng = np.random.default_rng(2)
    points = rng.uniform(-0.1, 0.1, size=(4, 3))
    poses = pan_poses(15)
    tracks, visible = observe(points, poses)
    tracks[1:, 1] += rng.uniform(-30, 30, size=(14, 2))  # matches nothing
    visible[3:, 2] = False  # three views only
    tracks[3:, 2] = np.nan
    params = point_params(min_views=5)
    dlt = triangulate_dlt(tracks, visible, K, poses)
    quality = assess_tracks(tracks, visible, no_tangents(tracks), K, poses, dlt, params)
    assert quality.keep.tolist() == [True, False, False, True]
    assert quality.rms_error_px[[0, 3]].max() < 1e-6


def test_assess_tracks_rejects_rays_without_parallax() -> None:
    point = np.array([[0.0, 0.0, 0.0]])
    poses = np.stack([look_at(np.array([0.0, -0.5, 0.4]), np.zeros(3))] * 10)  # no motion
    tracks, visible = observe(point, poses)
    quality = assess_tracks(tracks, visible, no_tangents(tracks), K, poses, point, ObjectParams())
    assert not quality.keep[0]


def test_contour_keypoints_are_evenly_spaced_on_the_outline() -> None:
    yy, xx = np.mgrid[:200, :200]
    mask = (xx - 100) ** 2 + (yy - 90) ** 2 <= 50**2
    points = contour_keypoints(mask, 32)
    radius = np.linalg.norm(points - [100, 90], axis=1)
    np.testing.assert_allclose(radius, 50, atol=1.5)
    gaps = np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1)
    assert gaps.max() < 1.2 * gaps.min()


def sweep_timeline(fps: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """4 s walking in along +y at 0.3 m/s, 1 s still, then manipulation from frame 150."""
    t_s = np.arange(200) / fps
    y = np.where(t_s < 4.0, -1.2 + 0.3 * t_s, 0.0)
    poses = np.stack([look_at(np.array([0.0, yi, 0.5]), np.array([0.0, 0.4, 0.0])) for yi in y])
    return (t_s * 1e9).astype(np.int64), poses


def test_sweep_runs_back_from_manipulation_until_the_target_baseline() -> None:
    t_ns, poses = sweep_timeline()
    params = SweepParams(target_baseline_m=0.205, max_duration_s=4.0, max_frames=200)
    idx = select_sweep_frames(t_ns, poses, 150, params)
    assert idx[0] == 149 and np.all(np.diff(idx) == -1)  # backwards, from the end
    # The camera stands still over frames 120..149; 0.205 m back at 1 cm a frame is frame 99.
    assert idx[-1] == 99


def test_sweep_is_thinned_and_bounded_in_time() -> None:
    t_ns, poses = sweep_timeline()
    params = SweepParams(target_baseline_m=5.0, max_duration_s=2.0, max_frames=16)
    idx = select_sweep_frames(t_ns, poses, 150, params)
    assert len(idx) == 16 and idx[0] == 149 and idx[-1] == 89
    assert (t_ns[idx[0]] - t_ns[idx[-1]]) * 1e-9 <= 2.0


def test_sweep_without_camera_motion_is_a_stage_error() -> None:
    t_ns, poses = sweep_timeline()
    with pytest.raises(StageError, match="camera moved only"):
        select_sweep_frames(t_ns, poses, 150, SweepParams(max_duration_s=0.9))
    with pytest.raises(StageError, match="no frame before"):
        select_sweep_frames(t_ns, poses, 0, SweepParams())


# pycolmap's RANSAC takes LK's contour tracks as exact correspondences, so their slide along
# the silhouette costs it accuracy on the textureless plate (about 2.3 cm here).
@pytest.mark.parametrize(("refinement", "max_error_m"), [("huber", 0.02), ("pycolmap", 0.025)])
def test_localize_objects_on_a_rendered_sweep_within_bounds(
    sweep_scene: SweepScene, refinement: str, max_error_m: float
) -> None:
    params = ObjectParams(refinement=refinement)
    estimates = localize_objects(
        iter(sweep_scene.images), sweep_scene.K, sweep_scene.T_world_cam, SERVE_BREAD, params
    )
    assert [e.name for e in estimates] == ["croissant", "plate"]
    for estimate in estimates:
        truth = sweep_scene.true_position_world[estimate.name]
        assert np.linalg.norm(estimate.T_world_obj[:3, 3] - truth) < max_error_m, estimate.name
        assert estimate.points_world.shape == (len(estimate.keypoints_first_frame), 3)
        assert len(estimate.points_world) >= params.min_points
        assert estimate.reprojection_error_px < params.max_reprojection_error_px
        assert estimate.num_views >= params.min_views
        np.testing.assert_allclose(estimate.T_world_obj[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)
    croissant = estimates[0]
    axis = sweep_scene.true_long_axis_world["croissant"]
    assert long_axis_error_deg(croissant.T_world_obj, axis) < 15.0


def test_an_object_missing_from_the_sweep_is_a_stage_error(sweep_scene: SweepScene) -> None:
    missing = ObjectSpec(
        name="cup",
        prompt="green cup",
        appearance=AppearanceHint(hsv_low=(50, 150, 80), hsv_high=(70, 255, 255)),
    )
    spec = TaskSpec(
        name="t", description="", objects=[missing], anchor="cup", arms=["right"], scene="t"
    )
    with pytest.raises(StageError, match="object 'cup' not found in the first sweep frame"):
        localize_objects(
            sweep_scene.images, sweep_scene.K, sweep_scene.T_world_cam, spec, ObjectParams()
        )


def test_localize_objects_checks_frames_against_poses(sweep_scene: SweepScene) -> None:
    with pytest.raises(StageError, match="30 sweep frames but 29 camera poses"):
        localize_objects(
            sweep_scene.images,
            sweep_scene.K,
            sweep_scene.T_world_cam[:29],
            SERVE_BREAD,
            ObjectParams(),
        )


class EmptySegmenter:
    def segment(self, image: np.ndarray, box_xyxy: tuple[float, float, float, float]) -> np.ndarray:
        return np.zeros(image.shape[:2], bool)


class LosingTracker:
    """Loses every point after the first frame (an occluded or textureless sweep)."""

    def track(self, frames, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        num = sum(1 for _ in frames)
        tracks = np.full((num, len(points), 2), np.nan)
        tracks[0] = points
        visible = np.zeros((num, len(points)), bool)
        visible[0] = True
        return tracks, visible


def _backends_with(**replace) -> PerceptionBackends:
    defaults = build_backends(PerceptionParams())
    return PerceptionBackends(**{**defaults.__dict__, **replace})


def test_an_empty_segmentation_is_a_stage_error(sweep_scene: SweepScene) -> None:
    backends = _backends_with(segmenter=EmptySegmenter())
    with pytest.raises(StageError, match=r"object 'croissant': segmentation .* is empty"):
        localize_objects(
            sweep_scene.images,
            sweep_scene.K,
            sweep_scene.T_world_cam,
            SERVE_BREAD,
            ObjectParams(),
            backends,
        )


def test_an_object_whose_tracks_are_all_lost_is_a_stage_error(sweep_scene: SweepScene) -> None:
    backends = _backends_with(tracker=LosingTracker())
    with pytest.raises(StageError, match="object 'croissant': only 0 of 32 keypoint tracks"):
        localize_objects(
            sweep_scene.images,
            sweep_scene.K,
            sweep_scene.T_world_cam,
            SERVE_BREAD,
            ObjectParams(),
            backends,
        )


def _made(folder: Path) -> Path:
    folder.mkdir()
    return folder


@pytest.mark.slow
def test_objects_on_synthetic_recordings_within_the_issue_bounds(
    synthetic_uploads, tmp_path: Path
) -> None:
    """Issue acceptance: median position error <= 2 cm, elongated long axis <= 15° (median).

    At the default rendering: the fixture's FAST_PARAMS images are too soft for LK on the
    croissant, a blob of about 20 x 8 px in the 240 x 320 decode (its axis is then unreliable).
    """
    results = [
        localize_synthetic(upload, _made(tmp_path / upload.name))
        for upload in synthetic_uploads(3, seed=0, params=SynthParams())
    ]
    positions = [err[0] for r in results for err in r.values()]
    axes = [r["croissant"][1] for r in results]
    assert np.median(positions) <= 0.02
    assert np.median(axes) <= 15.0
