"""What the head camera's sensor does to a rendered frame: exposure, motion blur, vignetting, noise.

The renderer draws an ideal image; a real Aria RGB frame is darker at its rim (the device's
vignetting: projectaria_tools' mask, `assets/aria_gen1_rgb_vignetting.png`), smeared along the
head's motion during the shutter time, brightened or darkened by auto exposure as the view
changes, and noisy. `SensorEffects` applies these to the stored (rotated fisheye) frames in
linear light, deterministically from the episode: frame k's noise comes from its own seed.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cv2
import numpy as np
from projectaria_tools.core import calibration
from pydantic import BaseModel, Field

from schemas.geometry import invert_T, transform_points

# The Aria Gen1 RGB vignetting mask (1408x1408, stored orientation, 255 at the optical centre),
# channel 0 of projectaria_tools' data/vignetting_mask/rgb_vignetting_half_reso_mask.png
# (assets/NOTICE.md; the three channels are equal).
VIGNETTING_MASK = Path(__file__).parent / "assets" / "aria_gen1_rgb_vignetting.png"
GAMMA = 2.2  # stored frames are gamma-encoded; light adds and scales in linear units
# The image motion of a point this far ahead of the camera stands for the whole frame's blur.
BLUR_DEPTH_M = 1.0


class CameraEffects(BaseModel):
    """One episode's sensor: drawn by an appearance preset (sim_eval/appearance.py)."""

    exposure_gain: float = Field(gt=0.0)  # mean brightness factor on linear intensity
    # Auto exposure's slow drift: the log gain wanders by about this much (0.1 = +-10%).
    exposure_wobble: float = Field(ge=0.0)
    exposure_ms: float = Field(ge=0.0)  # shutter time: the motion blur's length
    read_noise: float = Field(ge=0.0)  # noise std in linear units (0-1), signal independent
    shot_noise: float = Field(ge=0.0)  # noise variance per unit of linear signal
    vignetting: float = Field(ge=0.0, le=1.0)  # 0 none, 1 the measured mask
    seed: int


@cache
def vignetting_mask(width: int) -> np.ndarray:
    """(width, width) float32 relative illumination in [0, 1] of the stored image."""
    mask = cv2.imread(str(VIGNETTING_MASK), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise FileNotFoundError(VIGNETTING_MASK)
    if mask.shape[0] != width:
        mask = cv2.resize(mask, (width, width), interpolation=cv2.INTER_AREA)
    return mask.astype(np.float32) / 255.0


_TO_LINEAR = ((np.arange(256, dtype=np.float32) / 255.0) ** GAMMA).astype(np.float32)


def blur_kernel(motion_px: np.ndarray) -> np.ndarray | None:
    """A normalised line kernel along a (2,) image displacement (u, v); None under half a pixel."""
    length = float(np.linalg.norm(motion_px))
    if length < 0.5:
        return None
    half = int(np.ceil(length / 2)) + 1
    kernel = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    steps = max(2, int(np.ceil(2 * length)))
    for s in np.linspace(-0.5, 0.5, steps):
        u, v = half + s * motion_px[0], half + s * motion_px[1]
        u0, v0 = int(np.floor(u)), int(np.floor(v))
        fu, fv = u - u0, v - v0
        kernel[v0, u0] += (1 - fu) * (1 - fv)
        kernel[v0, u0 + 1] += fu * (1 - fv)
        kernel[v0 + 1, u0] += (1 - fu) * fv
        kernel[v0 + 1, u0 + 1] += fu * fv
    return kernel / kernel.sum()


def head_motion_px(
    camera: calibration.CameraCalibration,
    T_world_rgb_open: np.ndarray,
    T_world_rgb_close: np.ndarray,
) -> np.ndarray:
    """(N, 2) the stored image's displacement (u, v) during each frame's shutter: a point
    `BLUR_DEPTH_M` ahead of the optical axis mid-exposure, seen from the opening and closing
    camera poses (`camera`: the RGB calibration)."""
    T_mid = T_world_rgb_open.copy()
    T_mid[:, :3, 3] = 0.5 * (T_world_rgb_open[:, :3, 3] + T_world_rgb_close[:, :3, 3])
    ahead = transform_points(T_mid, np.array([0.0, 0.0, BLUR_DEPTH_M]))  # (N, 3)
    motion = np.zeros((len(ahead), 2))
    for k, point in enumerate(ahead):
        uv = [
            camera.project(transform_points(invert_T(T[k]), point))
            for T in (T_world_rgb_open, T_world_rgb_close)
        ]
        if uv[0] is not None and uv[1] is not None:
            motion[k] = np.asarray(uv[1]) - np.asarray(uv[0])
    return motion


def exposure_gains(effects: CameraEffects, t_s: np.ndarray) -> np.ndarray:
    """(N,) auto exposure's gain at frame times: the mean gain times a slow wander in log gain
    (three sinusoids of 0.05-0.5 Hz, their summed amplitude `exposure_wobble`)."""
    rng = np.random.default_rng(np.random.SeedSequence([effects.seed, 0]))
    freqs, phases = rng.uniform(0.05, 0.5, 3), rng.uniform(0.0, 2 * np.pi, 3)
    wander = np.sin(2 * np.pi * freqs[None] * np.asarray(t_s)[:, None] + phases[None]).sum(1) / 3
    return effects.exposure_gain * np.exp(effects.exposure_wobble * wander)


class SensorEffects:
    """Applies one episode's `CameraEffects` to its stored frames, frame by frame."""

    def __init__(
        self, effects: CameraEffects, gains: np.ndarray, motion_px: np.ndarray, width: int
    ) -> None:
        self.effects = effects
        self.gains = gains  # (N,) from `exposure_gains`
        self.motion_px = motion_px  # (N, 2) from `head_motion_px`
        mask = vignetting_mask(width)
        self.vignette = (1.0 - effects.vignetting * (1.0 - mask)).astype(np.float32)  # (W, W)

    def __call__(self, k: int, image: np.ndarray) -> np.ndarray:
        """Frame k (H, W, 3) uint8 as the sensor records it: blur, then exposure and
        vignetting, then noise (shot noise grows with the signal), in linear light. OpenCV's
        generator draws the noise (faster than NumPy's on a whole frame), seeded per frame in
        the calling thread."""
        linear = cv2.LUT(image, _TO_LINEAR)
        kernel = blur_kernel(self.motion_px[k])
        if kernel is not None:
            linear = cv2.filter2D(linear, -1, kernel, borderType=cv2.BORDER_REFLECT)
        linear = cv2.multiply(linear, cv2.merge([self.vignette * float(self.gains[k])] * 3))
        sigma = cv2.sqrt(linear * self.effects.shot_noise + self.effects.read_noise**2)
        noise = np.empty_like(linear)
        cv2.setRNGSeed(
            int(np.random.SeedSequence([self.effects.seed, k]).generate_state(1)[0] >> 1)
        )
        cv2.randn(noise, 0.0, 1.0)
        linear = cv2.max(cv2.add(linear, cv2.multiply(sigma, noise)), 0.0)
        return cv2.convertScaleAbs(cv2.pow(linear, 1.0 / GAMMA), alpha=255.0)
