"""Task scenes, defined once: the synthetic human renderer and the simulated robot both build them.

`sample_layout` draws one trial's randomisation (paper appendix D.2); `build_scene_spec` turns a
layout into an `mujoco.MjSpec` (table, objects with free joints, lights, floor) that the human
renderer and the robot evaluation attach their own bodies to.

World frame (DESIGN.md 4.2, z up): the table's front edge (the demonstrator's side) runs along
y = 0, the table extends towards +y, x points to the demonstrator's right. Object poses are
T_world_object with the object frame at the object's centre, z up.
"""

from __future__ import annotations

from functools import cache

import mujoco
import numpy as np
from pydantic import BaseModel, Field

from schemas.errors import UnknownTaskError
from schemas.geometry import make_T, matrix_to_quat_xyzw

TABLE_SIZE_XY = (1.4, 0.9)  # metres
TABLE_THICKNESS = 0.04
PLATE_THICKNESS = 0.018
RIM_SEGMENTS = 10
ROOM_HALF_SIZE = 2.5  # walls around the table, so that no view shows empty space

# Table and floor colours (RGB 0..1) stay outside the detector hints of schemas/task_specs.py
# SERVE_BREAD: hue away from the croissant's golden brown (OpenCV H 8-25) or saturation below
# 120, and either saturated or darker than V 170 so that nothing reads as the white plate.
TABLE_COLOURS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "slate": ((0.16, 0.23, 0.31), (0.40, 0.50, 0.60)),
    "green": ((0.12, 0.26, 0.18), (0.30, 0.52, 0.40)),
    "grey": ((0.22, 0.22, 0.24), (0.48, 0.48, 0.51)),
}
FLOOR_RGB = (0.34, 0.33, 0.35)
WALL_RGB = (0.50, 0.53, 0.47)  # muted sage, V below the plate's 170
CROISSANT_RGB = (0.80, 0.52, 0.20)  # golden brown: OpenCV HSV about (16, 191, 204)
CROISSANT_DARK_RGB = (0.58, 0.33, 0.11)
PLATE_RGB = (0.95, 0.95, 0.93)


class SceneCondition(BaseModel):
    """Appearance and viewpoint conditions; the default is the nominal scene."""

    table_texture: str = Field("slate", description=f"one of {sorted(TABLE_COLOURS)}")
    light_intensity: float = 1.0  # scales the key light's diffuse colour
    light_azimuth_deg: float = 30.0
    distractors: int = 0  # small clutter objects in colours outside every detector hint
    camera_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # robot camera viewpoint shift
    # A novel object instance (section 4.3): the anchor object's sampled size scaled per axis.
    anchor_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


class ObjectLayout(BaseModel):
    name: str
    T_world_object: list[list[float]]  # (4, 4)
    size_m: tuple[float, float, float]  # full extents along the object's x, y, z

    @property
    def T(self) -> np.ndarray:
        return np.asarray(self.T_world_object, dtype=np.float64)


class SceneLayout(BaseModel):
    """One trial's scene: what both the human renderer and the robot scene are built from."""

    task: str
    table_height_m: float
    table_center_xy: tuple[float, float]
    objects: list[ObjectLayout]
    distractors_xy: list[tuple[float, float]] = []
    condition: SceneCondition = SceneCondition()
    texture_seed: int = 0

    def object(self, name: str) -> ObjectLayout:
        return next(o for o in self.objects if o.name == name)


class ServeBreadRandomisation(BaseModel):
    """Appendix D.2, Serve Bread: gap and depths independent, so the pair is rarely colinear."""

    # The lateral gap between the plate's rim and the croissant's nearest point (D.2: 0-50 cm).
    lateral_gap_m: tuple[float, float] = (0.0, 0.5)
    depth_m: tuple[float, float] = (0.18, 0.40)  # object centre distance from the front edge
    min_depth_difference_m: float = 0.03
    table_height_m: tuple[float, float] = (0.68, 0.82)
    pair_center_x_m: tuple[float, float] = (-0.05, 0.05)
    croissant_yaw_deg: tuple[float, float] = (-40.0, 40.0)  # long axis about the table's x
    croissant_size_m: tuple[tuple[float, float], ...] = (
        (0.11, 0.13),
        (0.055, 0.065),
        (0.035, 0.045),
    )
    plate_diameter_m: tuple[float, float] = (0.25, 0.27)


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(*bounds))


def _pose(x: float, y: float, z: float, yaw: float) -> list[list[float]]:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_T(R, np.array([x, y, z])).tolist()


def sample_serve_bread(
    rng: np.random.Generator,
    condition: SceneCondition | None = None,
    params: ServeBreadRandomisation | None = None,
) -> SceneLayout:
    """A croissant right of a dinner plate at independent depths (appendix D.2)."""
    p = params or ServeBreadRandomisation()
    cond = condition or SceneCondition()
    table_h = _uniform(rng, p.table_height_m)
    size = tuple(
        _uniform(rng, b) * k for b, k in zip(p.croissant_size_m, cond.anchor_scale, strict=True)
    )
    plate_d = _uniform(rng, p.plate_diameter_m)
    gap = _uniform(rng, p.lateral_gap_m)
    yaw = np.deg2rad(_uniform(rng, p.croissant_yaw_deg))
    # Lateral half-extent of the yawed croissant's footprint.
    half_x = 0.5 * (abs(np.cos(yaw)) * size[0] + abs(np.sin(yaw)) * size[1])
    centre_dx = plate_d / 2 + gap + half_x
    cx = _uniform(rng, p.pair_center_x_m)
    depth_plate = _uniform(rng, p.depth_m)
    while True:
        depth_bread = _uniform(rng, p.depth_m)
        if abs(depth_bread - depth_plate) >= p.min_depth_difference_m:
            break
    plate = ObjectLayout(
        name="plate",
        T_world_object=_pose(cx - centre_dx / 2, depth_plate, table_h + PLATE_THICKNESS / 2, 0.0),
        size_m=(plate_d, plate_d, PLATE_THICKNESS),
    )
    croissant = ObjectLayout(
        name="croissant",
        T_world_object=_pose(cx + centre_dx / 2, depth_bread, table_h + size[2] / 2, yaw),
        size_m=size,
    )
    distractors = [
        (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(0.55, 0.8)))
        for _ in range(cond.distractors)
    ]
    return SceneLayout(
        task="serve_bread",
        table_height_m=table_h,
        table_center_xy=(0.0, TABLE_SIZE_XY[1] / 2),
        objects=[croissant, plate],
        distractors_xy=distractors,
        condition=cond,
        texture_seed=int(rng.integers(0, 2**31 - 1)),
    )


def sample_layout(
    task: str, rng: np.random.Generator, condition: SceneCondition | None = None
) -> SceneLayout:
    """One trial's randomised layout of a task scene."""
    if task == "serve_bread":
        return sample_serve_bread(rng, condition)
    raise UnknownTaskError(f"no sim_eval scene for task {task!r}: expected serve_bread")


# --- Textures ---------------------------------------------------------------------------------


def _value_noise(rng: np.random.Generator, size: int, octaves: tuple[int, ...]) -> np.ndarray:
    """(size, size) smooth noise in [0, 1]: summed bilinear-upsampled random grids."""
    import cv2

    total = np.zeros((size, size), np.float32)
    for i, cells in enumerate(octaves):
        grid = rng.random((cells, cells)).astype(np.float32)
        total += cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC) / (i + 1)
    total -= total.min()
    return total / max(float(total.max()), 1e-6)


@cache
def _table_texture(name: str, seed: int, size: int = 512) -> bytes:
    """Cloth-like mottling with centimetre-scale blotches and flecks: corners for point tracking
    at the head camera's ~3 mm per pixel, in one hue."""
    rng = np.random.default_rng(seed)
    dark, light = (np.array(c, np.float32) for c in TABLE_COLOURS[name])
    mix = 0.35 * _value_noise(rng, size, (6,)) + 0.65 * _value_noise(rng, size, (40, 90))
    mix = np.clip((mix - 0.5) * 1.6 + 0.5, 0.0, 1.0)
    yy, xx = np.mgrid[0:size, 0:size]
    for _ in range(260):  # flecks of 0.5-1.3 cm (a texel is about 1.3 mm on the table)
        cx, cy, r = rng.integers(0, size), rng.integers(0, size), rng.uniform(2.0, 5.0)
        disc = (
            np.minimum(abs(xx - cx), size - abs(xx - cx)) ** 2
            + np.minimum(abs(yy - cy), size - abs(yy - cy)) ** 2
        ) < r * r
        mix[disc] = rng.choice([0.0, 1.0])
    img = dark[None, None] + (light - dark)[None, None] * mix[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).tobytes()


@cache
def _croissant_texture(seed: int, size: int = 256) -> bytes:
    """Golden crust with darker flaky streaks, all inside the croissant's HSV hint."""
    rng = np.random.default_rng(seed)
    streaks = 0.5 + 0.5 * np.sin(np.linspace(0, 18 * np.pi, size))[None, :]
    mix = np.clip(0.55 * streaks + 0.45 * _value_noise(rng, size, (16, 64)), 0, 1)
    dark, light = np.array(CROISSANT_DARK_RGB, np.float32), np.array(CROISSANT_RGB, np.float32)
    img = dark + (light - dark) * mix[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).tobytes()


@cache
def _plate_texture(seed: int, size: int = 256) -> bytes:
    """Near-white glaze with faint grey speckle (stays within the plate's low-saturation hint)."""
    rng = np.random.default_rng(seed)
    shade = (
        0.93 + 0.05 * _value_noise(rng, size, (8, 48)) - 0.12 * (rng.random((size, size)) > 0.985)
    )
    img = np.repeat(shade[..., None], 3, axis=-1) * np.array(PLATE_RGB, np.float32) / 0.95
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).tobytes()


def _add_texture(spec: mujoco.MjSpec, name: str, data: bytes, size: int, repeat: float) -> str:
    spec.add_texture(
        name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, width=size, height=size, nchannel=3
    ).data = data
    material = spec.add_material(name=name, texrepeat=[repeat, repeat], texuniform=True)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    return name


# --- Scene spec -------------------------------------------------------------------------------


def _add_croissant(spec: mujoco.MjSpec, obj: ObjectLayout, material: str) -> None:
    """A crescent of five ellipsoids: a fat middle and two tapering, bent horns."""
    length, width, height = obj.size_m
    body = spec.worldbody.add_body(name=obj.name, pos=obj.T[:3, 3], quat=_quat_wxyz(obj.T))
    body.add_freejoint(name=f"{obj.name}_joint")
    pieces = (  # (x, y offset as fractions of length/width, half-sizes as fractions, yaw)
        (0.0, 0.0, (0.22, 0.5, 0.5), 0.0),
        (0.2, -0.08, (0.16, 0.4, 0.4), 0.35),
        (-0.2, -0.08, (0.16, 0.4, 0.4), -0.35),
        (0.36, -0.22, (0.12, 0.26, 0.27), 0.7),
        (-0.36, -0.22, (0.12, 0.26, 0.27), -0.7),
    )
    for i, (fx, fy, (sx, sy, sz), yaw) in enumerate(pieces):
        body.add_geom(
            name=f"{obj.name}_{i}",
            type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            size=[sx * length, sy * width, sz * height],
            pos=[fx * length, fy * width, (sz - 0.5) * height],
            quat=[np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)],
            material=material,
            mass=0.04,
            friction=[1.0, 0.01, 0.001],
        )


def _add_plate(spec: mujoco.MjSpec, obj: ObjectLayout, material: str) -> None:
    """A flat disc with a raised rim ring."""
    diameter, _, thickness = obj.size_m
    body = spec.worldbody.add_body(name=obj.name, pos=obj.T[:3, 3], quat=_quat_wxyz(obj.T))
    body.add_freejoint(name=f"{obj.name}_joint")
    body.add_geom(
        name=f"{obj.name}_base",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[diameter / 2 * 0.97, thickness / 2 * 0.6, 0],
        pos=[0, 0, -thickness * 0.2],
        material=material,
        mass=0.4,
    )
    for k in range(RIM_SEGMENTS):  # the rim as a ring of short capsules
        a0, a1 = 2 * np.pi * k / RIM_SEGMENTS, 2 * np.pi * (k + 1) / RIM_SEGMENTS
        r = diameter / 2 * 0.95
        body.add_geom(
            name=f"{obj.name}_rim_{k}",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[r * np.cos(a0), r * np.sin(a0), 0.0, r * np.cos(a1), r * np.sin(a1), 0.0],
            size=[thickness / 2, 0, 0],
            material=material,
            mass=0.01,
        )


def _quat_wxyz(T: np.ndarray) -> list[float]:
    x, y, z, w = matrix_to_quat_xyzw(T[:3, :3])
    return [w, x, y, z]


def build_scene_spec(layout: SceneLayout, offscreen_size: int = 1024) -> mujoco.MjSpec:
    """The task scene as an MjSpec: floor, textured table, task objects (free joints), lights.

    Object geoms are named `<object>_*`; everything else is background. Callers attach their own
    bodies (the human hand, the robot arms) before compiling.
    """
    cond = layout.condition
    spec = mujoco.MjSpec()
    spec.modelname = f"scene_{layout.task}"
    spec.visual.quality.shadowsize = 0  # no shadows, reflections or multisampling: speed
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = offscreen_size
    spec.visual.global_.offheight = offscreen_size
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.25, 0.25, 0.25]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.visual.map.znear = 0.005
    # Coarse primitive tessellation: capsules and ellipsoids dominate the software renderer.
    spec.visual.quality.numslices = 24
    spec.visual.quality.numstacks = 8

    seed = layout.texture_seed
    table_mat = _add_texture(spec, "table", _table_texture(cond.table_texture, seed), 512, 1.5)
    croissant_mat = _add_texture(spec, "croissant", _croissant_texture(seed + 2), 256, 12.0)
    plate_mat = _add_texture(spec, "plate", _plate_texture(seed + 3), 256, 6.0)

    world = spec.worldbody
    # Floor and walls stay untextured: texture sampling dominates the software renderer's cost,
    # and point tracking needs features on the table and the objects only. A plane's third
    # size is its rendering grid spacing: a fine grid costs many quads.
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[ROOM_HALF_SIZE, ROOM_HALF_SIZE, 1.0],
        rgba=[*FLOOR_RGB, 1.0],
    )
    half = ROOM_HALF_SIZE
    walls = ((0, half, 0), (0, -half, np.pi), (half, 0, -np.pi / 2), (-half, 0, np.pi / 2))
    for i, (x, y, yaw) in enumerate(walls):
        world.add_geom(
            name=f"wall_{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[half, 0.02, 1.4],
            pos=[x, y, 1.4],
            quat=[np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)],
            rgba=[*WALL_RGB, 1.0],
        )
    cx, cy = layout.table_center_xy
    top = layout.table_height_m
    world.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[TABLE_SIZE_XY[0] / 2, TABLE_SIZE_XY[1] / 2, TABLE_THICKNESS / 2],
        pos=[cx, cy, top - TABLE_THICKNESS / 2],
        material=table_mat,
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            world.add_geom(
                name=f"table_leg_{sx}_{sy}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.025, 0.025, (top - TABLE_THICKNESS) / 2],
                pos=[
                    cx + sx * (TABLE_SIZE_XY[0] / 2 - 0.05),
                    cy + sy * (TABLE_SIZE_XY[1] / 2 - 0.05),
                    (top - TABLE_THICKNESS) / 2,
                ],
                rgba=[0.2, 0.2, 0.22, 1],
            )
    for i, (dx, dy) in enumerate(layout.distractors_xy):
        world.add_geom(
            name=f"distractor_{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.03, 0.03, 0.04],
            pos=[dx, dy, top + 0.04],
            rgba=[0.2, 0.25, 0.7, 1] if i % 2 else [0.6, 0.15, 0.45, 1],
        )
    for obj in layout.objects:
        if obj.name == "croissant":
            _add_croissant(spec, obj, croissant_mat)
        elif obj.name == "plate":
            _add_plate(spec, obj, plate_mat)

    az = np.deg2rad(cond.light_azimuth_deg)
    key = cond.light_intensity * 0.7
    world.add_light(
        name="key",
        pos=[1.5 * np.sin(az), cy - 1.5 * np.cos(az), top + 1.6],
        dir=[-np.sin(az), np.cos(az), -1.1],
        diffuse=[key, key, key],
        specular=[0.1, 0.1, 0.1],
        castshadow=False,
    )
    world.add_light(
        name="fill",
        pos=[0, cy, top + 2.0],
        dir=[0, 0, -1],
        diffuse=[0.3, 0.3, 0.3],
        castshadow=False,
    )
    return spec


def object_geom_ids(model: mujoco.MjModel, object_names: list[str]) -> dict[str, np.ndarray]:
    """Geom ids of each task object in a compiled model (geoms named `<object>_*`)."""
    names = [model.geom(i).name for i in range(model.ngeom)]
    return {
        obj: np.array([i for i, n in enumerate(names) if n.startswith(f"{obj}_")], dtype=np.int64)
        for obj in object_names
    }
