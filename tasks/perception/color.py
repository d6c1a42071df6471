"""CPU detection and segmentation (DESIGN.md 6): an HSV colour detector driven by the task
spec's appearance hint, and a GrabCut segmenter that refines its box into a mask.

They stand in for the paper's Grounding DINO and SAM2 (section 3.3) where no weights are
configured: a colour blob of plausible size is the object, and GrabCut recovers its outline.
"""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import BaseModel, Field

from schemas.task_specs import AppearanceHint
from tasks.perception.protocols import Detection


class ColorDetectorParams(BaseModel):
    # Morphology kernels as fractions of the image's short side, so that the same values work
    # at 240x320 and at 1408x1408: opening removes specks, closing fills glints and seams.
    open_frac: float = Field(0.012, gt=0.0)
    close_frac: float = Field(0.02, gt=0.0)


class GrabCutParams(BaseModel):
    iterations: int = Field(4, ge=1)
    # The box is grown by this fraction of its size on each side before GrabCut, so that an
    # edge the detector shaved off is still inside the "probably foreground" region.
    box_margin_frac: float = Field(0.08, ge=0.0)
    # Background context around the grown box that GrabCut models as "surely background".
    context_frac: float = Field(0.25, gt=0.0)
    # ... but at least this many pixels of it, so that a small object keeps a background.
    min_context_px: int = Field(8, ge=1)
    # GrabCut runs on a crop scaled so that its long side lies between these: at most the
    # maximum for speed on CPU, at least the minimum so that a small object has enough pixels
    # for its colour model.
    min_side_px: int = Field(96, ge=16)
    max_side_px: int = Field(256, ge=32)


def _odd_kernel(size_frac: float, image_shape: tuple[int, ...]) -> np.ndarray:
    side = max(3, round(size_frac * min(image_shape[:2])) | 1)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side))


def color_mask(image: np.ndarray, hint: AppearanceHint, params: ColorDetectorParams) -> np.ndarray:
    """(H, W) bool: pixels inside the hint's HSV range (OpenCV units), opened then closed."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    raw = cv2.inRange(hsv, np.array(hint.hsv_low, np.uint8), np.array(hint.hsv_high, np.uint8))
    opened = cv2.morphologyEx(raw, cv2.MORPH_OPEN, _odd_kernel(params.open_frac, image.shape))
    closed = cv2.morphologyEx(opened, cv2.MORPH_CLOSE, _odd_kernel(params.close_frac, image.shape))
    return closed > 0


class ColorDetector:
    """Connected components of the hint's colour whose area lies in the hint's plausible range,
    largest first; the score is the area relative to the largest such component."""

    def __init__(self, params: ColorDetectorParams | None = None) -> None:
        self.params = params or ColorDetectorParams()

    def detect(self, image: np.ndarray, prompt: str, hint: AppearanceHint) -> list[Detection]:
        mask = color_mask(image, hint, self.params)
        count, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
        image_area = image.shape[0] * image.shape[1]
        plausible = [
            stats[i]
            for i in range(1, count)
            if hint.min_area_frac <= stats[i, cv2.CC_STAT_AREA] / image_area <= hint.max_area_frac
        ]
        plausible.sort(key=lambda s: -s[cv2.CC_STAT_AREA])
        if not plausible:
            return []
        largest = float(plausible[0][cv2.CC_STAT_AREA])
        return [
            Detection(
                box_xyxy=(
                    float(s[cv2.CC_STAT_LEFT]),
                    float(s[cv2.CC_STAT_TOP]),
                    float(s[cv2.CC_STAT_LEFT] + s[cv2.CC_STAT_WIDTH]),
                    float(s[cv2.CC_STAT_TOP] + s[cv2.CC_STAT_HEIGHT]),
                ),
                score=float(s[cv2.CC_STAT_AREA]) / largest,
            )
            for s in plausible
        ]


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of a bool mask (all False stays all False)."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8
    )
    if count <= 1:
        return np.zeros_like(mask, dtype=bool)
    return labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


class GrabCutSegmenter:
    """GrabCut initialised from the box: outside the grown box is background, inside is
    probably foreground; the mask is the largest foreground component."""

    def __init__(self, params: GrabCutParams | None = None) -> None:
        self.params = params or GrabCutParams()

    def segment(self, image: np.ndarray, box_xyxy: tuple[float, float, float, float]) -> np.ndarray:
        p = self.params
        height, width = image.shape[:2]
        x0, y0, x1, y1 = box_xyxy
        grow_x, grow_y = p.box_margin_frac * (x1 - x0), p.box_margin_frac * (y1 - y0)
        ctx_x = max(p.context_frac * (x1 - x0), p.min_context_px)
        ctx_y = max(p.context_frac * (y1 - y0), p.min_context_px)
        # Crop: the grown box plus background context, clipped to the image.
        cx0, cy0 = max(0, int(x0 - grow_x - ctx_x)), max(0, int(y0 - grow_y - ctx_y))
        cx1 = min(width, int(np.ceil(x1 + grow_x + ctx_x)))
        cy1 = min(height, int(np.ceil(y1 + grow_y + ctx_y)))
        crop = np.ascontiguousarray(image[cy0:cy1, cx0:cx1])  # colour order is irrelevant to GMMs
        long_side = max(crop.shape[:2])
        scale = float(np.clip(1.0, p.min_side_px / long_side, p.max_side_px / long_side))
        if scale != 1.0:
            interpolation = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
            crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=interpolation)
        init = np.full(crop.shape[:2], cv2.GC_BGD, np.uint8)
        bx0, by0 = int((x0 - grow_x - cx0) * scale), int((y0 - grow_y - cy0) * scale)
        bx1 = int(np.ceil((x1 + grow_x - cx0) * scale))
        by1 = int(np.ceil((y1 + grow_y - cy0) * scale))
        init[max(0, by0) : by1, max(0, bx0) : bx1] = cv2.GC_PR_FGD
        background, foreground = np.zeros((1, 65)), np.zeros((1, 65))
        cv2.grabCut(crop, init, None, background, foreground, p.iterations, cv2.GC_INIT_WITH_MASK)
        fg = ((init == cv2.GC_FGD) | (init == cv2.GC_PR_FGD)).astype(np.uint8)
        if scale != 1.0:
            fg = cv2.resize(fg, (cx1 - cx0, cy1 - cy0), interpolation=cv2.INTER_NEAREST)
        mask = np.zeros((height, width), bool)
        mask[cy0:cy1, cx0:cx1] = fg > 0
        return largest_component(mask)
