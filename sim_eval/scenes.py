"""Task scenes, defined once: the synthetic human renderer and the simulated robot both build them.

A task (`sim_eval/task.py`) samples a `SceneLayout`, one trial's randomisation (paper appendix
D.2); `build_scene_spec` turns a layout into an `mujoco.MjSpec` (floor, walls, textured table,
distractors, lights) with the task's objects added by the task itself; the human renderer and
the robot evaluation attach their own bodies to it. Section 4.3's conditions (`CONDITIONS`)
vary the scene one factor at a time. A synthetic demonstration's layout may carry an
`Appearance` (sim_eval/appearance.py): its table material, clutter and lights replace the
condition's table and light.

World frame (DESIGN.md 4.2, z up): the table's front edge (the demonstrator's side) runs along
y = 0, the table extends towards +y, x points to the demonstrator's right. Object poses are
T_world_object with the object frame at the object's centre, z up.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import mujoco
import numpy as np
from pydantic import BaseModel, Field, SerializerFunctionWrapHandler, model_serializer

from schemas.errors import HumanEgoError
from schemas.geometry import make_T, matrix_to_quat_xyzw
from sim_eval.appearance import Appearance, TableLook, hsv_to_rgb, light_tint
from sim_eval.articulation import ArticulatedJoint, couple
from sim_eval.human import Body

TABLE_SIZE_XY = (1.4, 0.9)  # metres
TABLE_THICKNESS = 0.04
ROOM_HALF_SIZE = 2.5  # walls around the table, so that no view shows empty space

# Table, floor and wall colours (RGB 0..1) stay outside every task's detector hints
# (schemas/task_specs.py; tests/test_synth.py checks them): for Serve Bread, hue away from the
# croissant's golden brown (OpenCV H 8-25) or saturation below 120, and either saturated or
# darker than V 170 so that nothing reads as the white plate.
TABLE_COLOURS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "slate": ((0.16, 0.23, 0.31), (0.40, 0.50, 0.60)),
    "green": ((0.12, 0.26, 0.18), (0.30, 0.52, 0.40)),
    "grey": ((0.22, 0.22, 0.24), (0.48, 0.48, 0.51)),
}
FLOOR_RGB = (0.34, 0.33, 0.35)
WALL_RGB = (0.50, 0.53, 0.47)  # muted sage, V below 170


class SceneCondition(BaseModel):
    """Appearance and viewpoint conditions; the default is the nominal scene."""

    table_texture: str = Field("slate", description=f"one of {sorted(TABLE_COLOURS)}")
    light_intensity: float = 1.0  # scales the key light's diffuse colour
    light_azimuth_deg: float = 30.0
    distractors: int = 0  # small clutter objects in colours outside every detector hint
    camera_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # robot camera viewpoint shift
    # A novel object instance (section 4.3): the anchor object's sampled size scaled per axis.
    anchor_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


# Section 4.3: one factor at a time against the nominal scene.
CONDITIONS: dict[str, SceneCondition] = {
    "nominal": SceneCondition(),
    "camera_viewpoint": SceneCondition(camera_offset_m=(0.10, -0.05, 0.06)),
    "lighting": SceneCondition(light_intensity=0.55, light_azimuth_deg=-45.0),
    "table_texture": SceneCondition(table_texture="green"),
    "distractors": SceneCondition(distractors=4),
    "novel_object": SceneCondition(anchor_scale=(1.2, 0.9, 0.8)),
}


def get_condition(name: str) -> SceneCondition:
    try:
        return CONDITIONS[name]
    except KeyError:
        known = ", ".join(CONDITIONS)
        raise HumanEgoError(f"unknown condition {name!r}: expected one of {known}") from None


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
    joints: list[ArticulatedJoint] = []  # articulated parts (sim_eval/articulation.py)
    appearance: Appearance | None = None  # a synthetic preset's draw; None: nominal

    def object(self, name: str) -> ObjectLayout:
        return next(o for o in self.objects if o.name == name)

    def joint(self, name: str) -> ArticulatedJoint:
        return next(j for j in self.joints if j.name == name)

    @property
    def articulated_objects(self) -> set[str]:
        """The objects a joint moves (they have no free joint)."""
        return {j.object for j in self.joints if j.object is not None}

    @property
    def body(self) -> Body:
        """The demonstrator's body: the appearance's, else the generator's fixed one."""
        return Body() if self.appearance is None else self.appearance.body

    @model_serializer(mode="wrap")
    def _without_joints_as_before(self, handler: SerializerFunctionWrapHandler) -> dict:
        """A scene without articulated parts or an appearance serialises as before (scene.json,
        records)."""
        data = handler(self)
        if not self.joints:
            data.pop("joints", None)
        if self.appearance is None:
            data.pop("appearance", None)
        return data


def uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(*bounds))


def pose_on_table(x: float, y: float, z: float, yaw: float) -> list[list[float]]:
    """T_world_object (4, 4) as a list: at (x, y, z), turned by `yaw` about the world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_T(R, np.array([x, y, z])).tolist()


# --- Textures ---------------------------------------------------------------------------------


def value_noise(rng: np.random.Generator, size: int, octaves: tuple[int, ...]) -> np.ndarray:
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
    mix = 0.35 * value_noise(rng, size, (6,)) + 0.65 * value_noise(rng, size, (40, 90))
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
def _material_texture(look: TableLook, size: int = 512) -> bytes:
    """A table of one material around its base colour (`look.hsv`), at the nominal table's
    scale (a texel is about 1.3 mm): wood has growth rings and grain along the table's x,
    stone isotropic mottling and grains, cloth a weave of 8 mm threads, laminate next to no
    texture at all (nothing for a point tracker to hold on to)."""
    import cv2

    rng = np.random.default_rng(look.seed)
    yy, xx = (a.astype(np.float32) / size for a in np.mgrid[0:size, 0:size])
    hue_jitter = np.zeros((size, size), np.float32)
    if look.material == "wood":
        warp = value_noise(rng, size, (3, 6))
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (yy * rng.uniform(10, 18) + 2.5 * warp))
        grain = cv2.resize(rng.random((160, 5)).astype(np.float32), (size, size))
        shade = 0.55 * rings**2 + 0.45 * grain
        value, saturation = 0.7 + 0.5 * shade, 1.0 + 0.15 * (shade - 0.5)
        hue_jitter = 2.0 * (shade - 0.5)
    elif look.material == "stone":
        mottle = value_noise(rng, size, (4, 16, 64))
        specks = rng.random((size, size)).astype(np.float32)
        value = 0.8 + 0.35 * mottle + 0.2 * (specks > 0.985) - 0.2 * (specks < 0.015)
        saturation = np.ones_like(value)
        hue_jitter = 3.0 * (value_noise(rng, size, (6,)) - 0.5)
    elif look.material == "cloth":
        period = 6.0  # texels: 8 mm threads
        phase = 2 * np.pi * size / period
        warp_threads = 0.5 + 0.5 * np.cos(phase * xx)
        weft_threads = 0.5 + 0.5 * np.cos(phase * yy)
        over = ((np.floor(xx * size / period) + np.floor(yy * size / period)) % 2).astype(bool)
        weave = np.where(over, warp_threads, weft_threads)
        value = 0.8 + 0.3 * weave + 0.15 * (value_noise(rng, size, (5,)) - 0.5)
        saturation = np.ones_like(value)
    else:  # laminate
        value = 0.97 + 0.06 * value_noise(rng, size, (8, 32))
        saturation = np.ones_like(value)
    h, s, v = look.hsv
    hsv = np.stack(
        [
            np.clip(np.round(h + hue_jitter), 0, 179),
            np.clip(np.round(s * saturation), 0, 255),
            np.clip(np.round(v * value), 0, 255),
        ],
        axis=-1,
    ).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).tobytes()


def add_texture(spec: mujoco.MjSpec, name: str, data: bytes, size: int, repeat: float) -> str:
    spec.add_texture(
        name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, width=size, height=size, nchannel=3
    ).data = data
    material = spec.add_material(name=name, texrepeat=[repeat, repeat], texuniform=True)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    return name


@cache
def mottled_texture(rgb: tuple[float, float, float], seed: int, size: int = 64) -> bytes:
    """A part's colour with a faint mottle: corners for point tracking, inside its HSV hint."""
    rng = np.random.default_rng(seed)
    shade = 0.88 + 0.12 * value_noise(rng, size, (4, 24))
    img = shade[..., None] * np.array(rgb, np.float32)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).tobytes()


def add_box(body: mujoco.MjsBody, name: str, half, pos, mass: float = 1.0, **look) -> None:
    """A box geom of half extents `half` at `pos` in `body`'s frame."""
    body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), mass=mass,
        **look,
    )  # fmt: skip


# --- Scene spec -------------------------------------------------------------------------------


def quat_wxyz(T: np.ndarray) -> list[float]:
    x, y, z, w = matrix_to_quat_xyzw(T[:3, :3])
    return [w, x, y, z]


def build_scene_spec(
    layout: SceneLayout,
    add_objects: Callable[[mujoco.MjSpec, SceneLayout], None],
    offscreen_size: int = 1024,
) -> mujoco.MjSpec:
    """The task scene as an MjSpec: floor, textured table, the task's objects (`add_objects`,
    a task's `SimTask.add_objects`: free joints, geoms named `<object>_*`), lights.

    Everything but the objects is background. Callers attach their own bodies (the human hand,
    the robot arms) before compiling.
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

    look = layout.appearance
    if look is None:
        table_data = _table_texture(cond.table_texture, layout.texture_seed)
    else:
        table_data = _material_texture(look.table)
    table_mat = add_texture(spec, "table", table_data, 512, 1.5)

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
    if look is not None:
        _add_clutter(world, look, top)
    add_objects(spec, layout)  # after the background: geom order is contact order
    for joint in layout.joints:
        if joint.follows is not None:
            couple(spec, joint)

    if look is not None:
        _add_lights(spec, look, (cx, cy, top))
        return spec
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


_CLUTTER_GEOMS = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}


def _add_clutter(world: mujoco.MjsBody, look: Appearance, top: float) -> None:
    """The appearance's clutter standing on the table top (background: geoms `clutter_<i>`)."""
    for i, item in enumerate(look.clutter):
        x, y, z = (s / 2 for s in item.size_m)
        world.add_geom(
            name=f"clutter_{i}",
            type=_CLUTTER_GEOMS[item.shape],
            size=[x, z, 0] if item.shape == "cylinder" else [x, y, z],
            pos=[*item.xy, top + z],
            quat=[np.cos(item.yaw_rad / 2), 0, 0, np.sin(item.yaw_rad / 2)],
            rgba=[*hsv_to_rgb(item.hsv), 1.0],
        )


def _add_lights(spec: mujoco.MjSpec, look: Appearance, centre: tuple[float, float, float]) -> None:
    """The appearance's lights: a key light from its azimuth and elevation, the overhead fill
    and the head light, all scaled by its intensity and tinted by its colour temperature."""
    light = look.lighting
    tint = light_tint(light.colour_temperature_k)
    spec.visual.headlight.ambient = (light.ambient * tint).tolist()
    spec.visual.headlight.diffuse = (0.25 * light.intensity * tint).tolist()
    az, el = np.deg2rad(light.azimuth_deg), np.deg2rad(light.elevation_deg)
    cx, cy, top = centre
    offset = 2.2 * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
    spec.worldbody.add_light(
        name="key",
        pos=[cx + offset[0], cy + offset[1], top + offset[2]],
        dir=(-offset).tolist(),
        diffuse=(0.7 * light.intensity * tint).tolist(),
        specular=[0.1, 0.1, 0.1],
        castshadow=False,
    )
    spec.worldbody.add_light(
        name="fill",
        pos=[cx, cy, top + 2.0],
        dir=[0, 0, -1],
        diffuse=(0.3 * light.intensity * tint).tolist(),
        castshadow=False,
    )


def object_geom_ids(model: mujoco.MjModel, object_names: list[str]) -> dict[str, np.ndarray]:
    """Geom ids of each task object in a compiled model (geoms named `<object>_*`)."""
    names = [model.geom(i).name for i in range(model.ngeom)]
    return {
        obj: np.array([i for i, n in enumerate(names) if n.startswith(f"{obj}_")], dtype=np.int64)
        for obj in object_names
    }
