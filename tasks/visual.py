"""Visual stage: undistorted frames -> embodiment-agnostic policy images (paper 3.2).

Per frame: mask the hand and arm from the projected MPS hand landmarks (DESIGN.md 6: "masks
can also come from the projected MPS hand landmarks"), inpaint the masked pixels, then draw
the virtual gripper and the object keypoints (`tasks/render.py`, shared with the robot
frontend) and encode the 240x320 JPEG of the dataset's image column (DESIGN.md 4.5).

The mask is built from generic camera-frame capsules and polygons, so a robot arm's links
(from forward kinematics) mask the same way; `hand_arm_mask` only adds the human skeleton.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import INDEX_MCP, NUM_HAND_LANDMARKS, THUMB_MCP, WRIST
from schemas.errors import StageError
from schemas.geometry import invert_T, transform_points
from tasks.perception.inpaint import CameraView, Inpainter, InpaintParams
from tasks.render import RenderParams, project_points, render_observation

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
FINGER_MCPS = np.array([INDEX_MCP, 11, 14, 17])  # their centroid sets the forearm's direction


class VisualParams(BaseModel):
    """Visual stage parameters; every field is part of the stage's artefact key.

    The paper (3.2) segments with SAM2 and inpaints with LaMa; these defaults replace the
    segmenter with the landmark mask (DESIGN.md 6) and size it to an adult hand.
    """

    finger_radius_m: float = Field(0.011, gt=0)  # capsule radius around finger segments
    forearm_width_m: float = Field(0.07, gt=0)  # at the wrist
    forearm_taper: float = Field(1.4, ge=1.0)  # width at the image border / width at the wrist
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
    with np.errstate(divide="ignore", invalid="ignore"):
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
    radius_m: float,
    K: np.ndarray,
    near_m: float,
) -> None:
    """Draw (S, 3) camera-frame 3D capsules of `radius_m` into a uint8 mask, in place.

    The projected radius follows each end's depth; segments are clipped at `near_m`, and
    segments with a NaN end are skipped. Works for finger bones and robot links alike.
    """
    a, b, keep = _clip_to_near(np.asarray(starts_cam, float), np.asarray(ends_cam, float), near_m)
    if not keep.any():
        return
    a, b = a[keep], b[keep]
    uv_a, _ = project_points(a, K, near_m * 0.999)
    uv_b, _ = project_points(b, K, near_m * 0.999)
    _fill_capsules(mask, uv_a, uv_b, K[0, 0] * radius_m / a[:, 2], K[0, 0] * radius_m / b[:, 2])


def _distance_to_border(p: np.ndarray, d: np.ndarray, height: int, width: int) -> float:
    """How far along unit direction d a ray from p runs before it leaves the image."""
    limits = []
    for value, step, size in ((p[0], d[0], width), (p[1], d[1], height)):
        if step > 1e-9:
            limits.append((size - value) / step)
        elif step < -1e-9:
            limits.append(-value / step)
    return max(min(limits), 0.0) if limits else 0.0


def _draw_forearm(
    mask: np.ndarray, hand_cam: np.ndarray, K: np.ndarray, params: VisualParams
) -> None:
    """The forearm, which MPS does not track: from the wrist away from the knuckles, in the
    image, as far as the image border, widening by `forearm_taper` toward the border."""
    wrist = hand_cam[WRIST]
    mcps = hand_cam[FINGER_MCPS]
    mcps = mcps[np.isfinite(mcps).all(axis=1) & (mcps[:, 2] > params.near_m)]
    if not (np.isfinite(wrist).all() and wrist[2] > params.near_m and len(mcps)):
        return
    (wrist_uv, mcp_uv), _ = project_points(np.stack([wrist, mcps.mean(axis=0)]), K, params.near_m)
    direction = wrist_uv - mcp_uv
    length = float(np.hypot(*direction))
    if length < 1.0:  # forearm along the viewing ray: its wrist disc covers it
        return
    direction /= length
    height, width = mask.shape
    half_width = K[0, 0] * params.forearm_width_m / 2 / wrist[2]
    end_half_width = half_width * params.forearm_taper
    reach = _distance_to_border(wrist_uv, direction, height, width) + end_half_width
    end_uv = wrist_uv + direction * min(reach, 1e4)
    _fill_capsules(
        mask, wrist_uv[None], end_uv[None], np.array([half_width]), np.array([end_half_width])
    )


def hand_arm_mask(
    landmarks_cam: np.ndarray, K: np.ndarray, height: int, width: int, params: VisualParams
) -> np.ndarray:
    """(H, W) bool mask of both hands and forearms from (2, 21, 3) camera-frame landmarks.

    Finger and palm bones become capsules, the palm its convex hull, the forearm a widening
    band from the wrist to the image border; the union is dilated by `dilation_px`. A hand
    whose landmarks are NaN (not tracked) contributes nothing.
    """
    landmarks_cam = np.asarray(landmarks_cam, dtype=np.float64)
    if landmarks_cam.shape[-2:] != (NUM_HAND_LANDMARKS, 3):
        raise StageError(f"hand landmarks: expected (hands, 21, 3), got {landmarks_cam.shape}")
    mask = np.zeros((height, width), dtype=np.uint8)
    for hand in landmarks_cam:
        if not np.isfinite(hand).any():
            continue
        draw_capsules(
            mask,
            hand[HAND_SEGMENTS[:, 0]],
            hand[HAND_SEGMENTS[:, 1]],
            params.finger_radius_m,
            K,
            params.near_m,
        )
        palm_uv, palm_ok = project_points(hand[PALM_LANDMARKS], K, params.near_m)
        if palm_ok.sum() >= 3:
            hull = cv2.convexHull(np.round(np.clip(palm_uv[palm_ok], -1e4, 1e4)).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1)
        _draw_forearm(mask, hand, K, params)
    if params.dilation_px:
        size = 2 * params.dilation_px + 1
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    return mask.astype(bool)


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


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """RGB uint8 image to JPEG bytes (the dataset's image column)."""
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise StageError(f"JPEG encoding failed for an image of shape {image.shape}")
    return data.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes to an RGB uint8 image."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise StageError("image column: bytes are not a decodable JPEG")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def mask_overlay(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The frame dimmed, with the mask in red: what the preview's mask panel shows."""
    out = (image.astype(np.uint16) * 2 // 5).astype(np.uint8)
    out[mask] = (out[mask].astype(np.uint16) // 2 + np.array([128, 0, 0], np.uint16)).astype(
        np.uint8
    )
    return out


def write_episode_preview(
    frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    mp4_path: Path,
    rrd_path: Path,
    fps: float,
) -> int:
    """Write a side-by-side MP4 (raw | mask | inpainted | rendered) and a Rerun `.rrd`.

    `frames` yields (raw, mask, inpainted, rendered) per frame: three (H, W, 3) uint8 RGB
    images and an (H, W) bool mask, streamed so no episode is held in memory. Returns the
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
        for raw, mask, inpainted, rendered in frames:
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
