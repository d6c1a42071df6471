"""Perception backends behind small protocols (DESIGN.md 6), chosen by name in `PerceptionParams`.

The defaults run offline on CPU with OpenCV and NumPy. A neural backend (Grounding DINO, SAM2,
CoTracker3, Orient-Anything) joins by adding its name to the matching `Literal`, a parameter
model that names its local weights file (never downloaded at run time), and a branch in
`build_backends`; the robot frontend may also pass its own `PerceptionBackends` (an oracle).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, Field

from tasks.perception.color import (
    ColorDetector,
    ColorDetectorParams,
    GrabCutParams,
    GrabCutSegmenter,
)
from tasks.perception.lucas_kanade import LucasKanadeParams, LucasKanadeTracker
from tasks.perception.orientation import PrincipalAxesOrientation, PrincipalAxesParams
from tasks.perception.protocols import (
    Detection,
    Detector,
    OrientationEstimator,
    PointTracker,
    Segmenter,
)

__all__ = [
    "Detection",
    "Detector",
    "OrientationEstimator",
    "PerceptionBackends",
    "PerceptionParams",
    "PointTracker",
    "Segmenter",
    "build_backends",
]


class PerceptionParams(BaseModel):
    """Which backend runs each perception step, and its parameters (part of the artefact key)."""

    detector: Literal["color"] = "color"
    segmenter: Literal["grabcut"] = "grabcut"
    tracker: Literal["lucas_kanade"] = "lucas_kanade"
    orientation: Literal["principal_axes"] = "principal_axes"
    color: ColorDetectorParams = Field(default_factory=ColorDetectorParams)
    grabcut: GrabCutParams = Field(default_factory=GrabCutParams)
    lucas_kanade: LucasKanadeParams = Field(default_factory=LucasKanadeParams)
    principal_axes: PrincipalAxesParams = Field(default_factory=PrincipalAxesParams)


@dataclass(frozen=True)
class PerceptionBackends:
    detector: Detector
    segmenter: Segmenter
    tracker: PointTracker
    orientation: OrientationEstimator


def build_backends(params: PerceptionParams) -> PerceptionBackends:
    """Instantiate the backends `params` names (each Literal has one CPU default for now)."""
    return PerceptionBackends(
        detector=ColorDetector(params.color),
        segmenter=GrabCutSegmenter(params.grabcut),
        tracker=LucasKanadeTracker(params.lucas_kanade),
        orientation=PrincipalAxesOrientation(params.principal_axes),
    )
