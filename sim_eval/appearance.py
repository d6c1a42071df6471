"""Appearance presets of synthetic scenes (issue 33 item 1): scenes not built for the detector.

The nominal scene (sim_eval/scenes.py) keeps its table, walls and distractors outside every
object's HSV hint, so the default colour detector cannot fail on it. A real lab's first
recording has a wooden or stone table, often in an object's own hue, clutter that looks like
the objects, changing light, and a camera that vignettes, blurs and is noisy; and a person
whose arms are not the generator's. A preset (`PRESETS`) is the ranges one episode's
`Appearance` is drawn from (`draw_appearance`, seeded from the episode seed): the table's
material and colour, clutter with look-alikes, the lights, the sensor (sim_eval/sensor.py) and
the body (sim_eval/human.py `Body`). `nominal` draws nothing: the scene and its files stay
byte for byte what they were, and its ground truth has no appearance record.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, get_args

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sim_eval.human import SKIN_RGBA, Body, Sleeve
from sim_eval.sensor import CameraEffects

if TYPE_CHECKING:
    from schemas.task_specs import AppearanceHint, TaskSpec
    from sim_eval.scenes import SceneLayout

AppearanceName = Literal["nominal", "kitchen", "cluttered", "dim", "random"]
APPEARANCES: tuple[str, ...] = get_args(AppearanceName)
TableMaterial = Literal["wood", "stone", "cloth", "laminate"]
HSV = tuple[int, int, int]  # OpenCV units: hue 0-180, saturation and value 0-255
Range = tuple[float, float]


class TableLook(BaseModel):
    model_config = ConfigDict(frozen=True)  # hashable: its texture is cached

    material: TableMaterial
    hsv: HSV  # the base colour the texture varies around
    near_hint_of: str | None = None  # the object whose HSV hint the colour was drawn near
    seed: int  # the texture's


class ClutterItem(BaseModel):
    """A small object on the table that the task does not use (background in segmentation)."""

    shape: Literal["box", "cylinder", "ellipsoid"]
    size_m: tuple[float, float, float]  # full extents along its x, y, z
    xy: tuple[float, float]  # world position on the table top
    yaw_rad: float
    hsv: HSV
    lookalike_of: str | None = None  # the task object it imitates
    # "colour": the object's colour (inside its hint) in another shape; "shape": the object's
    # shape and size in a colour outside every hint.
    lookalike: Literal["colour", "shape"] | None = None


class Lighting(BaseModel):
    azimuth_deg: float  # the key light's direction about the table, 0 = from the person
    elevation_deg: float
    intensity: float  # scales the key, fill and head lights (nominal 1)
    ambient: float  # the head light's ambient term (nominal 0.35)
    colour_temperature_k: float


class Appearance(BaseModel):
    """One episode's appearance, recorded in its ground truth (scene.json's layout)."""

    preset: AppearanceName
    table: TableLook
    clutter: list[ClutterItem]
    lighting: Lighting
    camera: CameraEffects
    body: Body

    def describe(self) -> str:
        """One line for a contact sheet: the preset and what it drew."""
        near = f" in {self.table.near_hint_of}'s hue" if self.table.near_hint_of else ""
        alike = sum(item.lookalike is not None for item in self.clutter)
        light, camera = self.lighting, self.camera
        return (
            f"{self.preset}: {self.table.material} table{near}, clutter {len(self.clutter)} "
            f"({alike} look-alike), light x{light.intensity:.2f} "
            f"{light.colour_temperature_k:.0f} K, shutter {camera.exposure_ms:.0f} ms"
        )


class AppearanceRanges(BaseModel):
    """What a preset draws from: uniform in each range, a material from the list."""

    materials: tuple[TableMaterial, ...]
    near_hint_probability: float = Field(ge=0.0, le=1.0)  # table colour near an object's hint
    clutter: tuple[int, int]  # items, look-alikes included
    lookalikes: tuple[int, int]
    light_intensity: Range
    light_elevation_deg: Range
    ambient: Range
    colour_temperature_k: Range
    exposure_gain: Range
    exposure_wobble: Range
    exposure_ms: Range
    read_noise: Range
    shot_noise: Range
    vignetting: Range


ALL_MATERIALS: tuple[TableMaterial, ...] = get_args(TableMaterial)
PRESETS: dict[str, AppearanceRanges] = {
    # A home kitchen: wood, stone or laminate, often in an object's hue, a few items about,
    # warm indoor light, a short shutter.
    "kitchen": AppearanceRanges(
        materials=("wood", "stone", "laminate"),
        near_hint_probability=0.5,
        clutter=(1, 3),
        lookalikes=(0, 1),
        light_intensity=(0.8, 1.2),
        light_elevation_deg=(35.0, 70.0),
        ambient=(0.25, 0.4),
        colour_temperature_k=(2700.0, 5000.0),
        exposure_gain=(0.85, 1.15),
        exposure_wobble=(0.0, 0.05),
        exposure_ms=(4.0, 12.0),
        read_noise=(0.002, 0.006),
        shot_noise=(0.0005, 0.002),
        vignetting=(0.6, 1.0),
    ),
    # A busy table: many items, at least two of them look-alikes.
    "cluttered": AppearanceRanges(
        materials=ALL_MATERIALS,
        near_hint_probability=0.3,
        clutter=(5, 8),
        lookalikes=(2, 4),
        light_intensity=(0.9, 1.2),
        light_elevation_deg=(35.0, 75.0),
        ambient=(0.3, 0.4),
        colour_temperature_k=(3500.0, 6500.0),
        exposure_gain=(0.9, 1.1),
        exposure_wobble=(0.0, 0.05),
        exposure_ms=(4.0, 10.0),
        read_noise=(0.002, 0.006),
        shot_noise=(0.0005, 0.002),
        vignetting=(0.6, 1.0),
    ),
    # An evening room: a third of the light, warm, a low lamp; auto exposure raises the gain
    # (and the noise) and lengthens the shutter (and the blur).
    "dim": AppearanceRanges(
        materials=ALL_MATERIALS,
        near_hint_probability=0.3,
        clutter=(0, 2),
        lookalikes=(0, 1),
        light_intensity=(0.3, 0.5),
        light_elevation_deg=(20.0, 45.0),
        ambient=(0.08, 0.15),
        colour_temperature_k=(2200.0, 3200.0),
        exposure_gain=(1.3, 1.8),
        exposure_wobble=(0.03, 0.1),
        exposure_ms=(16.0, 33.0),
        read_noise=(0.006, 0.012),
        shot_noise=(0.002, 0.005),
        vignetting=(0.8, 1.0),
    ),
}


def _union(ranges: list[AppearanceRanges]) -> AppearanceRanges:
    """Every field over the widest range the presets give it."""
    merged: dict = {}
    for name in AppearanceRanges.model_fields:
        values = [getattr(r, name) for r in ranges]
        if name == "materials":
            merged[name] = ALL_MATERIALS
        elif name == "near_hint_probability":
            merged[name] = max(values)
        else:
            merged[name] = (min(v[0] for v in values), max(v[1] for v in values))
    return AppearanceRanges(**merged)


# `random`: each parameter independently over the union of the named presets' ranges.
PRESETS["random"] = _union(list(PRESETS.values()))

# The body, the same in every preset but nominal: the arms within +-15% of the generator's,
# the shoulder within 4 cm (issue 5: a 4 cm error took the arm mask's recall to 0.81-0.95).
BODY_SCALE = 0.15
SHOULDER_SHIFT_M = 0.04
SLEEVE_PROBABILITY = 0.8
# Skin tones from light to dark (RGB 0-1); a draw mixes two neighbours.
SKIN_TONES = np.array(
    [SKIN_RGBA[:3], (0.96, 0.80, 0.69), (0.78, 0.57, 0.44), (0.55, 0.38, 0.26), (0.34, 0.22, 0.15)]
)
# Look-alike and clutter sizes (full extents, metres).
CLUTTER_FOOTPRINT_M = (0.04, 0.10)
CLUTTER_HEIGHT_M = (0.03, 0.11)
CLEARANCE_M = 0.05  # between clutter and task objects, their paths and each other
TABLE_EDGE_MARGIN_M = 0.05


def hsv_to_rgb(hsv: HSV) -> tuple[float, float, float]:
    """OpenCV HSV to RGB in 0-1 (what MuJoCo's rgba takes)."""
    rgb = cv2.cvtColor(np.array([[hsv]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
    return tuple(float(c) / 255.0 for c in rgb)


def inside_hint(hsv: HSV, hint: AppearanceHint) -> bool:
    return all(lo <= c <= hi for c, lo, hi in zip(hsv, hint.hsv_low, hint.hsv_high, strict=True))


def _hsv_in_hint(rng: np.random.Generator, hint: AppearanceHint, inner: float) -> HSV:
    """A colour inside the hint's box, its central fraction `inner` on each channel."""
    out = []
    for lo, hi in zip(hint.hsv_low, hint.hsv_high, strict=True):
        pad = (1.0 - inner) / 2 * (hi - lo)
        out.append(round(float(rng.uniform(lo + pad, hi - pad))))
    return tuple(out)


def _hsv_outside_hints(rng: np.random.Generator, hints: list[AppearanceHint]) -> HSV:
    """A clearly coloured HSV that no hint contains."""
    while True:
        hsv = (int(rng.integers(0, 180)), int(rng.integers(90, 256)), int(rng.integers(60, 230)))
        if not any(inside_hint(hsv, h) for h in hints):
            return hsv


# Base colours of each material when not drawn near a hint: (low, high) HSV corners.
MATERIAL_HSV: dict[str, tuple[HSV, HSV]] = {
    "wood": ((6, 90, 70), (24, 200, 190)),  # oak to walnut: the croissant's hues
    "stone": ((0, 0, 60), (180, 45, 215)),  # grey, beige and white marble
    "cloth": ((0, 50, 60), (180, 220, 210)),  # any dyed colour
    "laminate": ((0, 0, 90), (180, 110, 235)),  # pale plastics
}


def _table(rng: np.random.Generator, ranges: AppearanceRanges, spec: TaskSpec) -> TableLook:
    material = ranges.materials[int(rng.integers(len(ranges.materials)))]
    near = None
    if rng.random() < ranges.near_hint_probability:
        near = spec.objects[int(rng.integers(len(spec.objects)))]
        hsv = _hsv_in_hint(rng, near.appearance, inner=0.8)
    else:
        lo, hi = MATERIAL_HSV[material]
        hsv = tuple(int(rng.integers(a, b + 1)) for a, b in zip(lo, hi, strict=True))
    return TableLook(
        material=material,
        hsv=hsv,
        near_hint_of=None if near is None else near.name,
        seed=int(rng.integers(0, 2**31 - 1)),
    )


def _proxy_shape(size_m: tuple[float, float, float]) -> Literal["cylinder", "ellipsoid"]:
    """The primitive a task object's outline resembles: round footprints are cylinders."""
    x, y, _ = size_m
    return "cylinder" if abs(x - y) < 0.2 * max(x, y) else "ellipsoid"


def _clutter(
    rng: np.random.Generator, ranges: AppearanceRanges, spec: TaskSpec, layout: SceneLayout
) -> list[ClutterItem]:
    """Items placed clear of the task objects and the paths between them, on the table's sides
    and back (not between the person and the objects, where the arm reaches through)."""
    from sim_eval.scenes import TABLE_SIZE_XY  # scenes imports this module

    count = int(rng.integers(ranges.clutter[0], ranges.clutter[1] + 1))
    lookalikes = min(count, int(rng.integers(ranges.lookalikes[0], ranges.lookalikes[1] + 1)))
    hints = [o.appearance for o in spec.objects]
    objects = {o.name: o for o in layout.objects}
    centres = np.array([o.T[:2, 3] for o in layout.objects])
    radii = np.array([0.5 * np.hypot(*o.size_m[:2]) for o in layout.objects])
    (cx, cy), (sx, sy) = layout.table_center_xy, TABLE_SIZE_XY
    front = float(centres[:, 1].min())
    placed: list[tuple[np.ndarray, float]] = []
    items = []
    for i in range(count):
        if i < lookalikes:
            target = spec.objects[i % len(spec.objects)]
            kind = "colour" if rng.random() < 0.5 else "shape"
        else:
            target, kind = None, None
        if kind == "shape":
            obj = objects[target.name]
            size = tuple(float(s * rng.uniform(0.9, 1.1)) for s in obj.size_m)
            shape = _proxy_shape(obj.size_m)
            hsv = _hsv_outside_hints(rng, hints)
        else:
            foot = rng.uniform(*CLUTTER_FOOTPRINT_M, 2)
            size = (float(foot[0]), float(foot[1]), float(rng.uniform(*CLUTTER_HEIGHT_M)))
            if target is None:
                shape = ("box", "cylinder", "ellipsoid")[int(rng.integers(3))]
                hsv = (
                    int(rng.integers(0, 180)),
                    int(rng.integers(0, 256)),
                    int(rng.integers(40, 240)),
                )
            else:
                own = _proxy_shape(objects[target.name].size_m)
                others = [s for s in ("box", "cylinder", "ellipsoid") if s != own]
                shape = others[int(rng.integers(len(others)))]
                hsv = _hsv_in_hint(rng, target.appearance, inner=0.6)
        if shape == "cylinder":
            size = (max(size[:2]), max(size[:2]), size[2])
        radius = 0.5 * float(np.hypot(*size[:2]))
        for _ in range(200):
            xy = np.array(
                [
                    rng.uniform(cx - sx / 2 + TABLE_EDGE_MARGIN_M + radius,
                                cx + sx / 2 - TABLE_EDGE_MARGIN_M - radius),
                    rng.uniform(max(front, cy - sy / 2 + TABLE_EDGE_MARGIN_M + radius),
                                cy + sy / 2 - TABLE_EDGE_MARGIN_M - radius),
                ]
            )  # fmt: skip
            if _clear(xy, radius, centres, radii, placed):
                placed.append((xy, radius))
                items.append(
                    ClutterItem(
                        shape=shape,
                        size_m=size,
                        xy=(float(xy[0]), float(xy[1])),
                        yaw_rad=float(rng.uniform(-np.pi, np.pi)),
                        hsv=hsv,
                        lookalike_of=None if target is None else target.name,
                        lookalike=kind,
                    )
                )
                break
    return items


def _clear(
    xy: np.ndarray,
    radius: float,
    centres: np.ndarray,
    radii: np.ndarray,
    placed: list[tuple[np.ndarray, float]],
) -> bool:
    """Whether a footprint circle keeps its clearance from the objects, the segments between
    each pair of them (a carried object's path) and the items already placed."""
    gap = radius + CLEARANCE_M
    if (np.linalg.norm(centres - xy, axis=1) < radii + gap).any():
        return False
    for i in range(len(centres)):
        for j in range(i + 1, len(centres)):
            a, b = centres[i], centres[j]
            s = np.clip(np.dot(xy - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0.0, 1.0)
            if np.linalg.norm(a + s * (b - a) - xy) < gap:
                return False
    return all(np.linalg.norm(xy - p) >= radius + r + CLEARANCE_M for p, r in placed)


def _body(rng: np.random.Generator) -> Body:
    nominal = Body()
    scale = rng.uniform(1 - BODY_SCALE, 1 + BODY_SCALE, 2)
    shoulder = np.array(nominal.shoulder_in_body_m) + rng.uniform(
        -SHOULDER_SHIFT_M, SHOULDER_SHIFT_M, 3
    )
    k = int(rng.integers(len(SKIN_TONES) - 1))
    skin = SKIN_TONES[k] + rng.random() * (SKIN_TONES[k + 1] - SKIN_TONES[k])
    sleeve = None
    if rng.random() < SLEEVE_PROBABILITY:
        hsv = (int(rng.integers(0, 180)), int(rng.integers(0, 256)), int(rng.integers(30, 240)))
        length = ("short", "three_quarter", "long")[int(rng.integers(3))]
        sleeve = Sleeve(rgb=hsv_to_rgb(hsv), length=length)
    return Body(
        upper_arm_m=float(nominal.upper_arm_m * scale[0]),
        forearm_m=float(nominal.forearm_m * scale[1]),
        shoulder_in_body_m=tuple(float(v) for v in shoulder),
        skin_rgb=tuple(float(v) for v in skin),
        sleeve=sleeve,
    )


def draw_appearance(
    preset: str, layout: SceneLayout, spec: TaskSpec, rng: np.random.Generator
) -> Appearance:
    """One episode's appearance from a preset's ranges (not `nominal`, which draws nothing)."""
    r = PRESETS[preset]

    def u(bounds: Range) -> float:
        return float(rng.uniform(*bounds))

    table = _table(rng, r, spec)
    clutter = _clutter(rng, r, spec, layout)
    lighting = Lighting(
        azimuth_deg=u((-180.0, 180.0)),
        elevation_deg=u(r.light_elevation_deg),
        intensity=u(r.light_intensity),
        ambient=u(r.ambient),
        colour_temperature_k=u(r.colour_temperature_k),
    )
    camera = CameraEffects(
        exposure_gain=u(r.exposure_gain),
        exposure_wobble=u(r.exposure_wobble),
        exposure_ms=u(r.exposure_ms),
        read_noise=u(r.read_noise),
        shot_noise=u(r.shot_noise),
        vignetting=u(r.vignetting),
        seed=int(rng.integers(0, 2**31 - 1)),
    )
    return Appearance(
        preset=preset,
        table=table,
        clutter=clutter,
        lighting=lighting,
        camera=camera,
        body=_body(rng),
    )


# The camera's white balance removes this much of a light's colour cast (in log space): a warm
# lamp still reads warm, but a white plate does not turn orange.
WHITE_BALANCE = 0.5


def light_tint(kelvin: float) -> np.ndarray:
    """(3,) RGB factors, mean 1, of a black body at `kelvin` against 6500 K daylight, after the
    camera's white balance (Tanner Helland's fit of the Planckian locus)."""

    def planck_rgb(k: float) -> np.ndarray:
        t = k / 100.0
        r = 1.0 if t <= 66 else 1.29293618606 * (t - 60) ** -0.1332047592
        if t <= 66:
            g = 0.390081578769 * np.log(t) - 0.631841443788
        else:
            g = 1.12989086089 * (t - 60) ** -0.0755148492
        b = (
            1.0
            if t >= 66
            else (0.0 if t <= 19 else 0.543206789110 * np.log(t - 10) - 1.19625408914)
        )
        return np.clip([r, g, b], 1e-3, 1.0)

    tint = (planck_rgb(kelvin) / planck_rgb(6500.0)) ** (1.0 - WHITE_BALANCE)
    return tint / tint.mean()
