"""Object poses from the pre-episode scene sweep (paper section 3.3, appendix E.1).

Sweep frames + camera poses + task spec -> one world pose per object: detect and segment each
object in the first sweep frame, sample keypoints evenly along the mask's contour, track them
through the sweep, triangulate every track by DLT over all its visible views, refine it robustly,
reject tracks that do not fit, and take the centroid of the rest as the position and their
principal axes as the orientation.

Two departures from the paper, both because the default tracker is Lucas–Kanade, not
CoTracker3: `select_sweep_frames` orders the sweep from the frame nearest manipulation backwards
(objects are largest there, and a head pan that mostly rotates needs the walk-in before it for
parallax), and the default Huber refinement down-weights each track's residual along its
contour (`track_residuals`), where LK slides on a textureless silhouette.

The keypoints lie on the silhouette, not on the object's centre, and no correction is applied:
the silhouette of a flat round plate seen from above is its rim, whose centroid is the plate's
centre at rim height; the occluding contour of a capsule-like croissant lies around its waist,
whose centroid is on its axis. Measured on synthetic Serve Bread recordings (benchmarks/
bench_objects.py --synthetic), the croissant's centroid sits about 1 cm towards the camera and
the plate's within 1 cm, inside the issue's 2 cm bound.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import pycolmap
from pydantic import BaseModel, Field
from scipy.spatial.distance import pdist

from schemas.errors import StageError
from schemas.geometry import invert_T, make_T
from schemas.task_specs import ObjectSpec, TaskSpec
from tasks.perception import PerceptionBackends, PerceptionParams, build_backends

log = logging.getLogger(__name__)


class SweepParams(BaseModel):
    """Which frames triangulate the objects: the static scene before manipulation (E.1)."""

    # The sweep ends this long before the first manipulation frame (the scene is static until
    # the grasp, but a hand reaching in may hide part of an object).
    end_margin_s: float = Field(0.0, ge=0.0)
    # Look back from the end until the camera centre has moved `target_baseline_m` away from
    # the end's, at most `max_duration_s`: the scene sweep (~1-2 s, appendix E.1), and the
    # walk-in before it when a head pan that mostly rotates gives too little parallax.
    target_baseline_m: float = Field(0.25, gt=0.0)
    max_duration_s: float = Field(4.0, gt=0.0)
    # Fewer than this much camera motion in the window: no parallax to triangulate from.
    min_baseline_m: float = Field(0.03, gt=0.0)
    max_frames: int = Field(60, ge=2)  # evenly thinned beyond this (tracking cost)


class ObjectParams(BaseModel):
    """Parameters of the objects stage (part of its artefact key)."""

    num_keypoints: int = Field(32, ge=4)  # N contour keypoints per object (paper section 3.3)
    sweep: SweepParams = Field(default_factory=SweepParams)
    min_views: int = Field(5, ge=2)  # inlier views a track needs to be kept
    max_reprojection_error_px: float = Field(2.0, gt=0.0)  # inlier threshold per view
    # Rays of a kept track must span at least this angle: below it depth is unobservable.
    min_triangulation_angle_deg: float = Field(1.0, ge=0.0)
    refinement: Literal["pycolmap", "huber"] = "huber"  # robust step after the DLT
    huber_scale_px: float = Field(1.0, gt=0.0)  # where the Huber loss turns linear
    # Weight of a tracked point's residual along its contour against across it: silhouette
    # keypoints slide along the edge under Lucas–Kanade (see `track_residuals`); 1 treats
    # tracks as exact correspondences (a tracker that matches texture, such as CoTracker3).
    tangent_weight: float = Field(0.1, ge=0.0, le=1.0)
    # A triangulated point further from the object's median point than this multiple of the
    # median such distance is an outlier (a track that slid onto the background).
    max_spread_ratio: float = Field(2.5, gt=1.0)
    min_points: int = Field(6, ge=3)  # kept tracks an object needs, or it is not localized
    perception: PerceptionParams = Field(default_factory=PerceptionParams)


@dataclass(frozen=True)
class ObjectEstimate:
    """One object's world pose from the sweep.

    T_world_obj: (4, 4), position = centroid of the kept points, rotation by the orientation
    backend (principal axes: tasks/perception/orientation.py for the axis conventions).
    points_world: (P, 3) the kept triangulated keypoints; keypoints_first_frame: (P, 2) the
    same keypoints in pixels of the first sweep frame. reprojection_error_px: mean over kept
    tracks of their RMS contour-aware residual (`track_residuals`) in inlier views;
    num_views: median inlier views per kept track.
    """

    name: str
    T_world_obj: np.ndarray
    points_world: np.ndarray
    reprojection_error_px: float
    num_views: int
    keypoints_first_frame: np.ndarray


def select_sweep_frames(
    timestamps_ns: np.ndarray,
    T_world_cam: np.ndarray,
    first_manipulation_index: int,
    params: SweepParams,
) -> np.ndarray:
    """Indices of the sweep frames in tracking order: from the last frame before manipulation
    (less `end_margin_s`) back in time, evenly thinned to `max_frames`.

    Rule: before manipulation the scene is static and the head moves (the scene sweep,
    appendix E.1). The window reaches back until the camera centre lies `target_baseline_m`
    from the end frame's, or `max_duration_s`. Tracking runs backwards because the end frame
    is where the demonstrator is closest to the objects and looks at them, so they are largest
    there: the detector sees them in the first frame it is given. Raises StageError when the
    window's camera centres spread less than `min_baseline_m`.
    """
    t = np.asarray(timestamps_ns, np.int64)
    if not 0 < first_manipulation_index < len(t):
        raise StageError(
            f"sweep: first manipulation frame {first_manipulation_index} leaves no frame before it "
            f"(recording has {len(t)} frames)"
        )
    end_ns = t[first_manipulation_index] - round(params.end_margin_s * 1e9)
    last = min(int(np.searchsorted(t, end_ns, side="right")) - 1, first_manipulation_index - 1)
    if last < 1:
        raise StageError(f"sweep: no frames {params.end_margin_s} s before manipulation")
    earliest = int(np.searchsorted(t, t[last] - round(params.max_duration_s * 1e9)))
    centres = T_world_cam[earliest : last + 1, :3, 3]
    reached = np.linalg.norm(centres - centres[-1], axis=1) >= params.target_baseline_m
    first = earliest + int(np.flatnonzero(reached)[-1]) if reached.any() else earliest
    idx = np.arange(last, first - 1, -1)
    baseline_m = float(pdist(T_world_cam[idx, :3, 3]).max()) if len(idx) > 1 else 0.0
    if baseline_m < params.min_baseline_m:
        raise StageError(
            f"sweep: the camera moved only {100 * baseline_m:.1f} cm in the "
            f"{(t[last] - t[first]) * 1e-9:.1f} s before manipulation (need "
            f"{100 * params.min_baseline_m:.1f} cm of parallax): no scene sweep to triangulate from"
        )
    if len(idx) > params.max_frames:
        idx = idx[np.unique(np.round(np.linspace(0, len(idx) - 1, params.max_frames)).astype(int))]
    return idx


def contour_keypoints(mask: np.ndarray, num: int) -> np.ndarray:
    """(num, 2) pixels spaced evenly by arc length along the outer contour of the mask's
    largest region."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    closed = np.vstack([contour, contour[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    s = (np.arange(num) + 0.5) * arc[-1] / num
    return np.stack([np.interp(s, arc, closed[:, 0]), np.interp(s, arc, closed[:, 1])], axis=-1)


def world_to_camera(T_world_cam: np.ndarray) -> np.ndarray:
    """(F, 3, 4) [R^T | -R^T t] from camera-to-world poses (F, 4, 4) (appendix E.1)."""
    return invert_T(T_world_cam)[:, :3, :]


def project(
    K: np.ndarray, T_world_cam: np.ndarray, points_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (F, P, 2) and depths (F, P) of world points (P, 3) in every camera (F, 4, 4)."""
    cam_from_world = world_to_camera(T_world_cam)
    pc = (
        np.einsum("fij,pj->fpi", cam_from_world[:, :, :3], points_world)
        + cam_from_world[:, None, :, 3]
    )
    uv = np.einsum("ij,fpj->fpi", K, pc)
    return uv[..., :2] / uv[..., 2:3], pc[..., 2]


def triangulate_dlt(
    tracks: np.ndarray, visible: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray
) -> np.ndarray:
    """World points (P, 3) from tracks (F, P, 2) over their visible views by DLT (eq.
    triangulation, appendix E.1): the right singular vector of the stacked 2F x 4 system.

    The equations are written in normalised image coordinates K^-1 u with P_i = [R^T | -R^T t],
    which has the same exact solution as the pixel form K [R^T | -R^T t] and better conditioning.
    Tracks with fewer than 2 visible views come back as NaN.
    """
    num_frames, num_points = visible.shape
    uv1 = np.concatenate([np.nan_to_num(tracks), np.ones((num_frames, num_points, 1))], axis=-1)
    xy = np.einsum("ij,fpj->fpi", np.linalg.inv(K), uv1)[..., :2]
    P = world_to_camera(T_world_cam)  # (F, 3, 4)
    rows_u = xy[..., 0, None] * P[:, None, 2, :] - P[:, None, 0, :]  # (F, P, 4)
    rows_v = xy[..., 1, None] * P[:, None, 2, :] - P[:, None, 1, :]
    A = np.concatenate([rows_u, rows_v], axis=0) * np.concatenate([visible, visible])[..., None]
    _, _, vt = np.linalg.svd(np.transpose(A, (1, 0, 2)))  # (P, 2F, 4)
    X = vt[:, -1, :]
    points = X[:, :3] / X[:, 3:4]
    points[visible.sum(axis=0) < 2] = np.nan
    return points


def contour_tangents(tracks: np.ndarray) -> np.ndarray:
    """(F, P, 2) unit tangents of one object's tracked contour (F, P, 2), points in contour
    order: the chord between the nearest visible neighbours on either side (up to 3 away),
    else the point's tangent in the first frame, where every point is visible."""
    tangents = np.full_like(tracks, np.nan)
    for k in (1, 2, 3):
        chord = np.roll(tracks, -k, axis=1) - np.roll(tracks, k, axis=1)
        tangents = np.where(np.isnan(tangents), chord, tangents)
    tangents = np.where(np.isnan(tangents), tangents[:1], tangents)
    return tangents / np.maximum(np.linalg.norm(tangents, axis=-1, keepdims=True), 1e-9)


def track_residuals(
    uv_projected: np.ndarray, tracks: np.ndarray, tangents: np.ndarray, tangent_weight: float
) -> np.ndarray:
    """(F, P, 2) residuals [across the contour, tangent_weight x along it] of projections
    against tracks; the first frame's query points count fully in both directions.

    Lucas–Kanade slides along a silhouette edge (the aperture problem): across the edge a
    track is precise, along it much less, so the along-contour part is down-weighted.
    """
    r = uv_projected - tracks
    normals = np.stack([-tangents[..., 1], tangents[..., 0]], axis=-1)
    weight = np.full(tracks.shape[:-1], tangent_weight)
    weight[0] = 1.0
    along = np.sum(r * tangents, axis=-1) * weight
    return np.stack([np.sum(r * normals, axis=-1), along], axis=-1)


def _projection_jacobian(
    K: np.ndarray, T_world_cam: np.ndarray, points_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (F, P, 2) of points (P, 3) in cameras (F, 4, 4) and their Jacobian (F, P, 2, 3)."""
    cam_from_world = world_to_camera(T_world_cam)
    R = cam_from_world[:, :, :3]
    pc = np.einsum("fij,pj->fpi", R, points_world) + cam_from_world[:, None, :, 3]
    z = np.where(np.abs(pc[..., 2]) > 1e-9, pc[..., 2], 1e-9)
    x, y = pc[..., 0] / z, pc[..., 1] / z
    uv = np.stack([K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)
    du = K[0, 0] / z[..., None] * (R[:, None, 0] - x[..., None] * R[:, None, 2])
    dv = K[1, 1] / z[..., None] * (R[:, None, 1] - y[..., None] * R[:, None, 2])
    return uv, np.stack([du, dv], axis=-2)


def refine_huber(
    tracks: np.ndarray,
    visible: np.ndarray,
    tangents: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    initial_world: np.ndarray,
    params: ObjectParams,
    iterations: int = 10,  # the points then move by under 1 mm
) -> np.ndarray:
    """Huber least squares of every point's contour-aware residuals (`track_residuals`) over
    its visible views, all points at once: Gauss–Newton with iteratively reweighted residuals
    (the Huber weight min(1, scale / |r|) per residual), started at `initial_world` (P, 3)."""
    X = np.nan_to_num(initial_world).copy()
    normals = np.stack([-tangents[..., 1], tangents[..., 0]], axis=-1)
    along_weight = np.full(visible.shape, params.tangent_weight)
    along_weight[0] = 1.0
    mask = visible[..., None].astype(np.float64)  # (F, P, 1)
    for _ in range(iterations):
        uv, J_uv = _projection_jacobian(K, T_world_cam, X)
        r = np.nan_to_num(track_residuals(uv, tracks, tangents, params.tangent_weight))
        J = np.stack(
            [
                np.einsum("fpk,fpkj->fpj", normals, J_uv),
                along_weight[..., None] * np.einsum("fpk,fpkj->fpj", tangents, J_uv),
            ],
            axis=-2,
        )  # (F, P, 2, 3)
        J = np.nan_to_num(J)
        w = mask * np.minimum(1.0, params.huber_scale_px / np.maximum(np.abs(r), 1e-12))
        wJ = w[..., None] * J
        H = np.einsum("fpki,fpkj->pij", wJ, J) + 1e-9 * np.eye(3)
        g = np.einsum("fpki,fpk->pi", wJ, r)
        step = -np.linalg.solve(H, g[..., None])[..., 0]
        X += step
        if np.abs(step).max() < 1e-6:  # metres
            break
    return np.where(np.isfinite(initial_world), X, np.nan)


def _refine_pycolmap(
    uv: np.ndarray,
    camera: pycolmap.Camera,
    T_world_cam: np.ndarray,
    max_error_px: float,
    min_angle_deg: float,
) -> np.ndarray | None:
    """One point by pycolmap's LO-RANSAC triangulation over its views; None if it fails."""
    cams_from_world = [
        pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]) for T in invert_T(T_world_cam)
    ]
    options = pycolmap.EstimateTriangulationOptions()
    options.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    options.ransac.max_error = max_error_px
    options.ransac.random_seed = 0  # deterministic artefacts
    options.min_tri_angle = np.radians(min_angle_deg)
    result = pycolmap.estimate_triangulation(
        uv.astype(np.float64), cams_from_world, [camera] * len(uv), options
    )
    return None if result is None else np.asarray(result["xyz"], np.float64).reshape(3)


def refine_points(
    tracks: np.ndarray,
    visible: np.ndarray,
    tangents: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    initial_world: np.ndarray,
    image_hw: tuple[int, int],
    params: ObjectParams,
) -> np.ndarray:
    """Robustly refined world points (P, 3); NaN where the refinement fails or a track has too
    few views. `initial_world` is the DLT solution, where the Huber fit starts; pycolmap's
    RANSAC treats tracks as exact point correspondences and ignores `tangents`."""
    enough = (visible.sum(axis=0) >= params.min_views) & np.all(np.isfinite(initial_world), axis=1)
    if params.refinement == "huber":
        refined = refine_huber(tracks, visible, tangents, K, T_world_cam, initial_world, params)
        return np.where(enough[:, None], refined, np.nan)
    refined = np.full_like(initial_world, np.nan)
    camera = pycolmap.Camera(
        model="PINHOLE",
        width=image_hw[1],
        height=image_hw[0],
        params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
    )
    for p in np.flatnonzero(enough):
        views = np.flatnonzero(visible[:, p])
        point = _refine_pycolmap(
            tracks[views, p],
            camera,
            T_world_cam[views],
            params.max_reprojection_error_px,
            params.min_triangulation_angle_deg,
        )
        if point is not None:
            refined[p] = point
    return refined


def max_ray_angle_deg(T_world_cam: np.ndarray, point_world: np.ndarray) -> float:
    """The widest angle between the viewing rays of one point from cameras (V, 4, 4)."""
    rays = point_world - T_world_cam[:, :3, 3]
    rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))


@dataclass(frozen=True)
class TrackQuality:
    keep: np.ndarray  # (P,) bool
    rms_error_px: np.ndarray  # (P,) contour-aware reprojection error over inlier views
    inlier_views: np.ndarray  # (P,) int


def assess_tracks(
    tracks: np.ndarray,
    visible: np.ndarray,
    tangents: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    points_world: np.ndarray,
    params: ObjectParams,
) -> TrackQuality:
    """Keep a track when enough views reproject within the threshold (the contour-aware
    residual of `track_residuals`) with positive depth, and its inlier rays span enough
    angle to fix the depth."""
    finite = np.all(np.isfinite(points_world), axis=1)
    uv, depth = project(K, T_world_cam, np.where(finite[:, None], points_world, 0.0))
    residual = track_residuals(uv, tracks, tangents, params.tangent_weight)
    error = np.linalg.norm(residual, axis=-1)  # (F, P), NaN where invisible
    inlier = (
        visible
        & finite[None]
        & (depth > 0)
        & (np.nan_to_num(error, nan=np.inf) <= params.max_reprojection_error_px)
    )
    inlier_views = inlier.sum(axis=0)
    keep = inlier_views >= params.min_views
    for p in np.flatnonzero(keep):
        angle = max_ray_angle_deg(T_world_cam[inlier[:, p]], points_world[p])
        keep[p] = angle >= params.min_triangulation_angle_deg
    squared = np.where(inlier, np.nan_to_num(error) ** 2, 0.0).sum(axis=0)
    rms = np.sqrt(squared / np.maximum(inlier_views, 1))
    return TrackQuality(keep=keep, rms_error_px=rms, inlier_views=inlier_views)


def reject_spread_outliers(points_world: np.ndarray, max_spread_ratio: float) -> np.ndarray:
    """(P,) bool: points within `max_spread_ratio` x the median distance from the median point."""
    centre = np.median(points_world, axis=0)
    distance = np.linalg.norm(points_world - centre, axis=1)
    return distance <= max_spread_ratio * max(float(np.median(distance)), 1e-6)


def _detect_and_segment(
    image: np.ndarray, spec: ObjectSpec, backends: PerceptionBackends
) -> np.ndarray:
    detections = backends.detector.detect(image, spec.prompt, spec.appearance)
    if not detections:
        raise StageError(
            f"object {spec.name!r} not found in the first sweep frame "
            f"(prompt {spec.prompt!r}, colour range {spec.appearance.hsv_low}-"
            f"{spec.appearance.hsv_high}, area {spec.appearance.min_area_frac}-"
            f"{spec.appearance.max_area_frac} of the image)"
        )
    mask = backends.segmenter.segment(image, detections[0].box_xyxy)
    if mask.sum() < 16:
        raise StageError(
            f"object {spec.name!r}: segmentation of its detection {detections[0].box_xyxy} "
            "in the first sweep frame is empty"
        )
    return mask


def localize_objects(
    sweep_images: Iterable[np.ndarray],
    K: np.ndarray,
    T_world_cam: np.ndarray,
    task_spec: TaskSpec,
    params: ObjectParams,
    backends: PerceptionBackends | None = None,
) -> list[ObjectEstimate]:
    """World poses of the task's objects, in `task_spec.objects` order.

    sweep_images: the F sweep frames, (H, W, 3) uint8 RGB pinhole images with intrinsics K
    (3, 3), streamed once; T_world_cam: (F, 4, 4) the camera pose of each. `backends` defaults
    to those `params.perception` names (the robot frontend passes its own). Raises StageError
    when an object is not found or too few of its tracks survive.
    """
    backends = backends or build_backends(params.perception)
    K = np.asarray(K, np.float64)
    T_world_cam = np.asarray(T_world_cam, np.float64)
    frames = iter(sweep_images)
    first = next(frames, None)
    if first is None:
        raise StageError("objects: the sweep has no frames")
    masks = [_detect_and_segment(first, spec, backends) for spec in task_spec.objects]
    keypoints = [contour_keypoints(mask, params.num_keypoints) for mask in masks]
    # One tracking pass for all objects, so the frames are streamed once.
    tracks, visible = backends.tracker.track(itertools.chain([first], frames), np.vstack(keypoints))
    if len(tracks) != len(T_world_cam):
        raise StageError(f"objects: {len(tracks)} sweep frames but {len(T_world_cam)} camera poses")
    offsets = np.cumsum([0] + [len(k) for k in keypoints])
    tangents = np.concatenate(
        [contour_tangents(tracks[:, a:b]) for a, b in itertools.pairwise(offsets)], axis=1
    )
    dlt = triangulate_dlt(tracks, visible, K, T_world_cam)
    refined = refine_points(tracks, visible, tangents, K, T_world_cam, dlt, first.shape[:2], params)
    quality = assess_tracks(tracks, visible, tangents, K, T_world_cam, refined, params)

    estimates = []
    for o, spec in enumerate(task_spec.objects):
        ids = np.arange(offsets[o], offsets[o + 1])
        ids = ids[quality.keep[ids]]
        if len(ids) >= params.min_points:
            ids = ids[reject_spread_outliers(refined[ids], params.max_spread_ratio)]
        if len(ids) < params.min_points:
            raise StageError(
                f"object {spec.name!r}: only {len(ids)} of {params.num_keypoints} keypoint tracks "
                f"triangulate within {params.max_reprojection_error_px} px in at least "
                f"{params.min_views} views (need {params.min_points})"
            )
        points = refined[ids]
        R_world_obj = backends.orientation.estimate(
            points, image=first, mask=masks[o], K=K, T_world_cam=T_world_cam[0]
        )
        estimate = ObjectEstimate(
            name=spec.name,
            T_world_obj=make_T(R_world_obj, points.mean(axis=0)),  # centroid (eq. p_obj, E.1)
            points_world=points,
            reprojection_error_px=float(quality.rms_error_px[ids].mean()),
            num_views=int(np.median(quality.inlier_views[ids])),
            keypoints_first_frame=tracks[0, ids],
        )
        log.info(
            "object %s: %d/%d tracks kept, %.2f px, %d views",
            spec.name,
            len(ids),
            params.num_keypoints,
            estimate.reprojection_error_px,
            estimate.num_views,
        )
        estimates.append(estimate)
    return estimates
