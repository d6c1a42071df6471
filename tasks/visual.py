"""Visual stage: undistorted frames -> embodiment-agnostic policy images (paper 3.2).

Per frame: mask the hand and arm from the projected MPS hand landmarks (DESIGN.md 6: "masks
can also come from the projected MPS hand landmarks"), inpaint the masked pixels, then draw
the virtual gripper and the object keypoints (`tasks/render.py`, shared with the robot
frontend) and encode the 240x320 JPEG of the dataset's image column (DESIGN.md 4.5).

The mask is built from generic camera-frame capsules and polygons, so a robot arm's links
(from forward kinematics) mask the same way; `hand_arm_mask` only adds the human skeleton.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import INDEX_MCP, NUM_HAND_LANDMARKS, THUMB_MCP, WRIST
from schemas.errors import StageError
from schemas.geometry import invert_T, transform_points
from tasks.perception.inpaint import (
    BackgroundPlate,
    CameraView,
    Inpainter,
    InpaintParams,
    PlateInpainter,
    horizontal_plane,
    make_inpainter,
)
from tasks.render import RenderParams, project_points, render_observation

if TYPE_CHECKING:
    from tasks.dataset import EpisodeRows
    from tasks.decode import DecodedRecording

# Sub-pixel precision of cv2 drawing: coordinates are fixed point with this many fraction bits.
_SHIFT = 4
_SCALE = float(1 << _SHIFT)

# projectaria_tools' `kHandJointConnections` (Aria landmark order, DESIGN.md 4.2): wrist to
# each finger base, the finger chains, and the knuckle line.
HAND_SEGMENTS = np.array(
    [
        (5, 17), (17, 18), (18, 19), (19, 4),
        (5, 14), (14, 15), (15, 16), (16, 3),
        (5, 11), (11, 12), (12, 13), (13, 2),
        (5, 8), (8, 9), (9, 10), (10, 1),
        (5, 6), (6, 7), (7, 0),
        (6, 8), (8, 11), (11, 14), (14, 17),
    ]
)  # fmt: skip
PALM_LANDMARKS = np.array([WRIST, THUMB_MCP, INDEX_MCP, 11, 14, 17])  # palm hull corners


class ArmPrior(BaseModel):
    """The arm MPS does not track, from average adult anthropometry: a shoulder at a fixed
    offset from the head (turning with the head's yaw, not its pitch), an upper arm and a
    forearm, the elbow bent down, outward and back. The wrist often bends (a grasp from
    above), so the forearm does not continue the hand's axis; the two-bone arm follows it."""

    shoulder_lateral_m: float = Field(0.19, ge=0)  # to the hand's side of the head
    shoulder_back_m: float = 0.06
    shoulder_down_m: float = 0.22
    upper_arm_m: float = Field(0.29, gt=0)
    forearm_m: float = Field(0.26, gt=0)
    forearm_radius_m: tuple[float, float] = (0.034, 0.042)  # at the wrist, at the elbow
    upper_arm_radius_m: float = Field(0.05, gt=0)
    # Elbow bend direction in (lateral, forward, up) head axes: outward, back and down.
    elbow_hint: tuple[float, float, float] = (0.5, -0.4, -0.8)


class VisualParams(BaseModel):
    """Visual stage parameters; every field is part of the stage's artefact key.

    The paper (3.2) segments with SAM2 and inpaints with LaMa; these defaults replace the
    segmenter with the landmark mask (DESIGN.md 6) and size it to an adult hand and arm.
    """

    finger_radius_m: float = Field(0.011, gt=0)  # capsule radius around finger segments
    arm: ArmPrior = ArmPrior()
    dilation_px: int = Field(3, ge=0)  # safety margin for landmark noise
    near_m: float = Field(0.03, gt=0)  # geometry is clipped at this depth in front of the camera
    jpeg_quality: int = Field(90, ge=1, le=100)
    inpaint: InpaintParams = InpaintParams()
    render: RenderParams = RenderParams()


def landmarks_in_camera(landmarks_world: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """(2, 21, 3) world landmarks (NaN where absent) to the camera frame, NaN preserved."""
    return transform_points(invert_T(T_world_cam), landmarks_world)


def _clip_to_near(a: np.ndarray, b: np.ndarray, near_m: float):
    """Cut (S, 3) segments a->b at the plane z = near_m; returns clipped ends and a keep flag."""
    za, zb = a[:, 2], b[:, 2]
    keep = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1) & ((za > near_m) | (zb > near_m))
    with np.errstate(divide="ignore", invalid="ignore"):  # parallel or NaN: not kept or not cut
        t = ((near_m - za) / (zb - za))[:, None]
        cut = a + t * (b - a)  # where the segment crosses z = near_m
    a = np.where((za <= near_m)[:, None], cut, a)
    b = np.where((zb <= near_m)[:, None], cut, b)
    return a, b, keep


def _fill_capsules(mask: np.ndarray, p0: np.ndarray, p1: np.ndarray, r0: np.ndarray, r1) -> None:
    """Tapered 2D capsules: discs of radius r0 at p0 (S, 2) and r1 at p1, and the quads between.

    Geometry is computed for all S at once; only the cv2 calls loop (sub-pixel, fixed point).
    """
    p0, p1 = np.clip(p0, -1e4, 1e4), np.clip(p1, -1e4, 1e4)
    r0, r1 = np.clip(r0, 1.0, 1e4), np.clip(r1, 1.0, 1e4)
    d = p1 - p0
    length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    n = np.column_stack([-d[:, 1], d[:, 0]]) / length[:, None]
    quads = np.stack(
        [p0 + n * r0[:, None], p1 + n * r1[:, None], p1 - n * r1[:, None], p0 - n * r0[:, None]],
        axis=1,
    )
    for quad in np.round(quads * _SCALE).astype(np.int32):
        cv2.fillConvexPoly(mask, quad, 1, cv2.LINE_8, _SHIFT)
    discs = np.round(
        np.column_stack([np.vstack([p0, p1]), np.concatenate([r0, r1])]) * _SCALE
    ).astype(np.int64)
    for u, v, r in discs.tolist():
        cv2.circle(mask, (u, v), r, 1, -1, cv2.LINE_8, _SHIFT)


def draw_capsules(
    mask: np.ndarray,
    starts_cam: np.ndarray,
    ends_cam: np.ndarray,
    start_radius_m: float | np.ndarray,
    end_radius_m: float | np.ndarray,
    K: np.ndarray,
    near_m: float,
) -> None:
    """Draw (S, 3) camera-frame 3D capsules (radius tapering start to end) into a uint8 mask.

    The projected radius follows each end's depth; segments are clipped at `near_m`, and
    segments with a NaN end are skipped. Works for finger bones and robot links alike.
    """
    a, b = np.asarray(starts_cam, float), np.asarray(ends_cam, float)
    r_a = np.broadcast_to(np.asarray(start_radius_m, float), (len(a),))
    r_b = np.broadcast_to(np.asarray(end_radius_m, float), (len(a),))
    a_cut, b_cut, keep = _clip_to_near(a, b, near_m)
    if not keep.any():
        return
    # The radius where a clip cut the bone, by the fraction of its length the cut removed.
    with np.errstate(divide="ignore", invalid="ignore"):
        length = np.linalg.norm(b - a, axis=1)
        s_a = np.nan_to_num(np.linalg.norm(a_cut - a, axis=1) / length)
        s_b = np.nan_to_num(np.linalg.norm(b_cut - a, axis=1) / length, nan=1.0)
    r_a, r_b = r_a + s_a * (r_b - r_a), r_a + s_b * (r_b - r_a)
    a, b, r_a, r_b = a_cut[keep], b_cut[keep], r_a[keep], r_b[keep]
    uv_a, _ = project_points(a, K, near_m * 0.999)
    uv_b, _ = project_points(b, K, near_m * 0.999)
    _fill_capsules(mask, uv_a, uv_b, K[0, 0] * r_a / a[:, 2], K[0, 0] * r_b / b[:, 2])


def _two_bone_elbow(
    shoulder: np.ndarray, wrist: np.ndarray, upper_m: float, fore_m: float, hint: np.ndarray
) -> np.ndarray:
    """The elbow of a shoulder-elbow-wrist chain, bent toward `hint` (reach clamped)."""
    axis = wrist - shoulder
    reach = float(np.linalg.norm(axis))
    axis = axis / max(reach, 1e-9)
    reach = float(np.clip(reach, abs(upper_m - fore_m) + 1e-4, upper_m + fore_m - 1e-4))
    along = (upper_m**2 + reach**2 - fore_m**2) / (2 * reach)
    bend = hint - (hint @ axis) * axis
    bend = bend / max(float(np.linalg.norm(bend)), 1e-9)
    return shoulder + along * axis + np.sqrt(max(upper_m**2 - along**2, 0.0)) * bend


def arm_joints_cam(landmarks_cam: np.ndarray, up_cam: np.ndarray, prior: ArmPrior) -> np.ndarray:
    """(2, 2, 3) elbow and shoulder per hand (left, right) in the camera frame; NaN for an
    absent hand. `up_cam`: the world's up direction in the camera frame (gravity)."""
    up = np.asarray(up_cam, float) / np.linalg.norm(up_cam)
    forward = np.array([0.0, 0.0, 1.0]) - up[2] * up  # the view direction, levelled
    if np.linalg.norm(forward) < 1e-3:  # looking straight down: the image top is forward
        forward = np.array([0.0, -1.0, 0.0]) - up[1] * up
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    joints = np.full((2, 2, 3), np.nan)
    for hand, side in ((0, -1.0), (1, 1.0)):
        wrist = landmarks_cam[hand, WRIST]
        if not np.isfinite(wrist).all():
            continue
        shoulder = (
            side * prior.shoulder_lateral_m * right
            - prior.shoulder_back_m * forward
            - prior.shoulder_down_m * up
        )
        lateral, ahead, upward = prior.elbow_hint
        hint = side * lateral * right + ahead * forward + upward * up
        elbow = _two_bone_elbow(shoulder, wrist, prior.upper_arm_m, prior.forearm_m, hint)
        joints[hand] = elbow, shoulder
    return joints


def up_in_camera(T_world_cam: np.ndarray) -> np.ndarray:
    """The world's up (MPS world is z-up, DESIGN.md 4.2) as a camera-frame direction."""
    return T_world_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def capsule_mask(
    starts_cam: np.ndarray,
    ends_cam: np.ndarray,
    radius_m: float | np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    params: VisualParams,
) -> np.ndarray:
    """(H, W) bool mask of any arm given as (S, 3) camera-frame links (a robot's from forward
    kinematics), with per-link radii, dilated like the hand mask: the robot side of 3.2."""
    mask = np.zeros((height, width), dtype=np.uint8)
    draw_capsules(mask, starts_cam, ends_cam, radius_m, radius_m, K, params.near_m)
    return _dilated(mask, params.dilation_px)


def _dilated(mask: np.ndarray, dilation_px: int) -> np.ndarray:
    if dilation_px:
        size = 2 * dilation_px + 1
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    return mask.astype(bool)


def hand_arm_mask(
    landmarks_cam: np.ndarray,
    up_cam: np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    params: VisualParams,
) -> np.ndarray:
    """(H, W) bool mask of both hands and arms from (2, 21, 3) camera-frame landmarks.

    Finger and palm bones become capsules, the palm its convex hull, and the arm a forearm
    and an upper-arm capsule to the shoulder prior (`ArmPrior`; `up_cam` from `up_in_camera`).
    The union is dilated by `dilation_px`. A hand with NaN landmarks (not tracked) adds nothing.
    """
    landmarks_cam = np.asarray(landmarks_cam, dtype=np.float64)
    if landmarks_cam.shape != (2, NUM_HAND_LANDMARKS, 3):
        raise StageError(f"hand landmarks: expected (2, 21, 3), got {landmarks_cam.shape}")
    mask = np.zeros((height, width), dtype=np.uint8)
    arm = params.arm
    joints = arm_joints_cam(landmarks_cam, up_cam, arm)
    for hand, (elbow, shoulder) in zip(landmarks_cam, joints, strict=True):
        if not np.isfinite(hand).any():
            continue
        draw_capsules(
            mask,
            hand[HAND_SEGMENTS[:, 0]],
            hand[HAND_SEGMENTS[:, 1]],
            params.finger_radius_m,
            params.finger_radius_m,
            K,
            params.near_m,
        )
        palm_uv, palm_ok = project_points(hand[PALM_LANDMARKS], K, params.near_m)
        if palm_ok.sum() >= 3:
            hull = cv2.convexHull(np.round(np.clip(palm_uv[palm_ok], -1e4, 1e4)).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1)
        draw_capsules(
            mask,
            np.stack([hand[WRIST], elbow]),
            np.stack([elbow, shoulder]),
            np.array([arm.forearm_radius_m[0], arm.upper_arm_radius_m]),
            np.array([arm.forearm_radius_m[1], arm.upper_arm_radius_m]),
            K,
            params.near_m,
        )
    return _dilated(mask, params.dilation_px)


def make_policy_image(
    image: np.ndarray,
    mask: np.ndarray,
    T_cam_ee: np.ndarray,
    ee_valid: np.ndarray,
    grasp: np.ndarray,
    closed: np.ndarray,
    keypoints_cam: Sequence[np.ndarray],
    view: CameraView,
    params: VisualParams,
    inpainter: Inpainter,
) -> np.ndarray:
    """Inpaint the masked arm, then draw grippers and object keypoints (paper 3.2).

    image: (H, W, 3) uint8 RGB undistorted pinhole frame; mask: (H, W) bool; T_cam_ee:
    (2, 4, 4); ee_valid, grasp in [0, 1], closed: (2,); keypoints_cam: one (P, 3) array per
    object in the camera frame; view: the frame's K and T_world_cam.
    """
    inpainted = inpainter.inpaint(image, mask, view)
    return render_observation(
        inpainted, T_cam_ee, ee_valid, grasp, closed, keypoints_cam, view.K, params.render
    )


@dataclass(frozen=True)
class VisualFrame:
    """One frame through the stage: what the preview shows side by side."""

    raw: np.ndarray  # (H, W, 3) uint8 undistorted frame
    mask: np.ndarray  # (H, W) bool hand-arm mask
    inpainted: np.ndarray
    rendered: np.ndarray  # the policy image (dataset image column)


def background_plates(
    images: Iterable[np.ndarray],
    K: np.ndarray,
    T_world_cam: np.ndarray,
    landmarks_world: np.ndarray,
    params: VisualParams,
) -> list[BackgroundPlate]:
    """Plates from scene-sweep frames (paper E.1: the table seen before the hands reach in),
    each with its own hand-arm mask kept out. T_world_cam: (S, 4, 4); landmarks: (S, 2, 21, 3)."""
    plates = []
    for image, T, landmarks in zip(images, T_world_cam, landmarks_world, strict=True):
        height, width = image.shape[:2]
        mask = hand_arm_mask(
            landmarks_in_camera(landmarks, T), up_in_camera(T), K, height, width, params
        )
        plates.append(BackgroundPlate(image, ~mask, CameraView(K, T)))
    return plates


def visual_frames(
    images: Iterable[np.ndarray],
    K: np.ndarray,
    T_world_cam: np.ndarray,
    landmarks_world: np.ndarray,
    T_world_ee: np.ndarray,
    ee_valid: np.ndarray,
    grasp: np.ndarray,
    closed: np.ndarray,
    keypoints_world: np.ndarray,
    params: VisualParams,
    inpainter: Inpainter,
) -> Iterator[VisualFrame]:
    """The visual stage over an episode's frames, streamed (paper 3.2).

    Per frame n: T_world_cam (n, 4, 4); landmarks_world (n, 2, 21, 3), NaN where absent;
    T_world_ee (n, 2, 4, 4); ee_valid, grasp, closed (n, 2); keypoints_world (n, M, P, 3)
    per object, NaN-padded (object centres are P = 1).
    """
    start = np.asarray(keypoints_world[0], dtype=np.float64) if len(keypoints_world) else None
    forgotten = np.zeros(0 if start is None else len(start), dtype=bool)
    for n, image in enumerate(images):
        if isinstance(inpainter, PlateInpainter):
            # An object that has left its place: the plates' and memory's view of that place
            # is stale (it would come back as a ghost under the hand that carries it).
            moved = np.linalg.norm(keypoints_world[n] - start, axis=-1)
            moved = np.where(np.isfinite(moved), moved, 0.0).max(axis=-1, initial=0.0)
            for m in np.nonzero((moved > params.inpaint.moved_object_after_m) & ~forgotten)[0]:
                inpainter.forget(start[m], params.inpaint.moved_object_radius_m)
                forgotten[m] = True
        T_cam_world = invert_T(T_world_cam[n])
        height, width = image.shape[:2]
        mask = hand_arm_mask(
            transform_points(T_cam_world, landmarks_world[n]),
            up_in_camera(T_world_cam[n]),
            K,
            height,
            width,
            params,
        )
        view = CameraView(K, T_world_cam[n])
        inpainted = inpainter.inpaint(image, mask, view)
        rendered = render_observation(
            inpainted,
            T_cam_world @ T_world_ee[n],
            ee_valid[n],
            grasp[n],
            closed[n],
            list(transform_points(T_cam_world, keypoints_world[n])),
            K,
            params.render,
        )
        yield VisualFrame(image, mask, inpainted, rendered)


def episode_visual_frames(
    decoded: DecodedRecording,
    rows: EpisodeRows,
    sweep: np.ndarray,
    params: VisualParams,
) -> Iterator[VisualFrame]:
    """The visual stage of one episode from its decode artefact and rows (what the dataset's
    image column and `humanego preview --dataset` both show). `sweep`: frame indices of the
    scene sweep before the recording's first manipulation (`tasks.objects.select_sweep_frames`).

    Object keypoints drawn are the latched object centres; the table plane lies under them.
    """
    arrays, K = decoded.arrays, decoded.camera.K
    plates = background_plates(
        decoded.iter_images_at(sweep),
        K,
        arrays.T_world_camera[sweep],
        arrays.landmarks_world[sweep],
        params,
    )
    T_world_objects = rows.T_world_ref @ rows.T_ref_objects  # (n, M, 4, 4)
    # Object centres sit a centimetre or two above the table; for a head that stands still
    # while manipulating, that height error moves the warped plate by well under a pixel.
    plane = horizontal_plane(T_world_objects[:, :, :3, 3])
    span = slice(rows.first_frame, rows.last_frame + 1)
    return visual_frames(
        decoded.iter_images(rows.first_frame, rows.last_frame + 1),
        K,
        arrays.T_world_camera[span],
        arrays.landmarks_world[span],
        rows.T_world_ref @ rows.T_ref_ee,
        rows.hand_valid,
        rows.grasp,
        rows.grasp_closed,
        T_world_objects[:, :, None, :3, 3],
        params,
        make_inpainter(params.inpaint, plates, plane),  # one per episode: its memory
    )


def mask_overlay(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The frame dimmed, with the mask in red: what the preview's mask panel shows."""
    out = (image.astype(np.uint16) * 2 // 5).astype(np.uint8)
    out[mask] = (out[mask].astype(np.uint16) // 2 + np.array([128, 0, 0], np.uint16)).astype(
        np.uint8
    )
    return out


def write_episode_preview(
    frames: Iterable[VisualFrame],
    mp4_path: Path,
    rrd_path: Path,
    fps: float,
) -> int:
    """Write a side-by-side MP4 (raw | mask | inpainted | rendered) and a Rerun `.rrd`.

    `frames` is streamed (from `visual_frames`), so no episode is held in memory. Returns the
    number of frames written.
    """
    import av
    import rerun as rr

    mp4_path.parent.mkdir(parents=True, exist_ok=True)
    rrd_path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("humanego_preview")
    rec.save(rrd_path)
    count = 0
    with av.open(str(mp4_path), mode="w") as container:
        stream = None
        for frame in frames:
            raw, mask, inpainted, rendered = frame.raw, frame.mask, frame.inpainted, frame.rendered
            panels = np.concatenate([raw, mask_overlay(raw, mask), inpainted, rendered], axis=1)
            if stream is None:
                stream = container.add_stream("libx264", rate=round(fps))
                stream.height, stream.width = panels.shape[:2]
                stream.pix_fmt = "yuv420p"
            for packet in stream.encode(av.VideoFrame.from_ndarray(panels, format="rgb24")):
                container.mux(packet)
            rec.set_time("frame", sequence=count)
            rec.log("preview/raw", rr.Image(raw).compress(jpeg_quality=85))
            rec.log("preview/mask", rr.SegmentationImage(mask.astype(np.uint8)))
            rec.log("preview/inpainted", rr.Image(inpainted).compress(jpeg_quality=85))
            rec.log("preview/rendered", rr.Image(rendered).compress(jpeg_quality=85))
            count += 1
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    rec.flush()
    if count == 0:
        raise StageError(f"preview {mp4_path}: the episode has no frames")
    return count
