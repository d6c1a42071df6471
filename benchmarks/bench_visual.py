"""Visual stage cost per 240x320 frame on one core: mask, inpaint (each backend), render.

Budget (issue 5): mask + inpaint + render <= 10 ms a frame. Printed beside the cost of
encoding the same frame as JPEG (the stage's own output step), as the in-process baseline.
Run: `.venv/bin/python -m benchmarks.bench_visual`.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from schemas.geometry import gram_schmidt, make_T
from tasks.decode import encode_jpeg
from tasks.perception.inpaint import BackgroundPlate, CameraView, InpaintParams, make_inpainter
from tasks.render import render_observation
from tasks.visual import VisualParams, hand_arm_mask
from tests.fixtures.visual import (
    HEIGHT,
    K_POLICY,
    TABLE,
    UP_CAM,
    WIDTH,
    camera_looking_at,
    default_hand_pose,
    draw_arm,
    hand_landmarks_cam,
    render_table,
    table_texture,
)

BUDGET_MS = 10.0
FRAMES = 150


def _ee_pose(landmarks: np.ndarray) -> np.ndarray:
    """T_cam_ee from landmarks as retargeting builds it (paper eq. ee_orientation)."""
    x = landmarks[8] - landmarks[6]
    y = 0.5 * (landmarks[6] + landmarks[8]) - landmarks[5]
    return make_T(gram_schmidt(x, y), 0.5 * (landmarks[0] + landmarks[1]))


def _frames(texture: np.ndarray, T_world_cam: np.ndarray):
    """Two hands sweeping across a textured table, one frame per step."""
    background = render_table(texture, T_world_cam, K_POLICY)
    for i in range(FRAMES):
        phase = 2 * np.pi * i / FRAMES
        hands = np.stack(
            [
                hand_landmarks_cam(default_hand_pose(-0.09 + 0.03 * np.sin(phase)), 0.5),
                hand_landmarks_cam(default_hand_pose(0.09 + 0.03 * np.cos(phase)), 0.2),
            ]
        )
        image, _ = draw_arm(background, hands, K_POLICY)
        yield image, hands


def main() -> None:
    cv2.setNumThreads(1)
    params = VisualParams()
    texture = table_texture(seed=3, smooth_px=1.0)
    T_plate = camera_looking_at(np.array([0.0, -0.45, 0.45]), np.array([0.0, 0.05, 0.0]))
    T_now = camera_looking_at(np.array([0.04, -0.43, 0.44]), np.array([0.02, 0.07, 0.0]))
    view = CameraView(K_POLICY, T_now)
    plate = BackgroundPlate(
        render_table(texture, T_plate, K_POLICY),
        np.ones((HEIGHT, WIDTH), bool),
        CameraView(K_POLICY, T_plate),
    )
    frames = list(_frames(texture, T_now))
    keypoints = [np.array([[0.0, 0.0, 0.5], [0.03, 0.01, 0.5], [0.01, 0.03, 0.52]])] * 2
    grasp, closed, valid = np.array([0.5, 0.2]), np.array([False, True]), np.array([True, True])

    timings: dict[str, float] = {}

    def timed(name: str, fn, *args):
        # CPU time of this process: the machine's other work does not count against us.
        start = time.process_time()
        result = fn(*args)
        timings[name] = timings.get(name, 0.0) + (time.process_time() - start) * 1e3 / FRAMES
        return result

    inpainters = {
        backend: make_inpainter(InpaintParams(backend=backend), [plate], TABLE)
        for backend in ("opencv", "plate")
    }
    area = 0.0
    for image, hands in frames:
        mask = timed("mask", hand_arm_mask, hands, UP_CAM, K_POLICY, HEIGHT, WIDTH, params)
        area += mask.mean() / FRAMES
        T_cam_ee = np.stack([_ee_pose(hand) for hand in hands])
        for backend, inpainter in inpainters.items():
            filled = timed(f"inpaint:{backend}", inpainter.inpaint, image, mask, view)
        rendered = timed(
            "render",
            render_observation,
            *(filled, T_cam_ee, valid, grasp, closed, keypoints, K_POLICY, params.render),
        )
        timed("jpeg (baseline)", encode_jpeg, rendered, params.jpeg_quality)

    print(f"visual stage, {FRAMES} frames of {HEIGHT}x{WIDTH}, one core, mask area {area:.1%}")
    for name, ms in timings.items():
        print(f"  {name:18s} {ms:6.2f} ms/frame  ({ms / timings['jpeg (baseline)']:.1f}x jpeg)")
    for backend in inpainters:
        total = timings["mask"] + timings[f"inpaint:{backend}"] + timings["render"]
        print(
            f"  total ({backend:6s})    {total:6.2f} ms/frame  "
            f"({total / BUDGET_MS:.2f}x the {BUDGET_MS:.0f} ms budget)"
        )


if __name__ == "__main__":
    main()
