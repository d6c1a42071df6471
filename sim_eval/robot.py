"""The simulated robot rig of appendix G.2: two Trossen WidowX AI arms and a static RGB-D camera.

`build_robot_model` takes a task scene from `sim_eval/scenes.py` (the same definitions the
synthetic human demonstrations render) and attaches, with `MjSpec.attach_body`:
- two `wxai_follower.xml` arms (prefixes `left_`, `right_`) side by side at the table's front
  edge, bases facing into the table (+y);
- one static camera above and behind the arms, where a person's head would be, with D405-like
  intrinsics. The asset's camera `fovy` (87°) is the D405's *horizontal* field of view; MuJoCo
  reads `fovy` as vertical, so it is converted for the image aspect (`vertical_fov_deg`);
- contact settings that hold a grasp (DESIGN.md 10): finger friction 2, condim 4, impratio 10,
  elliptic cones, and the task's grasp proxies (`SimTask.add_grasp_proxies`: for Serve Bread
  a box for the croissant's ellipsoids).

End-effector frame (paper eq. ee_position / ee_orientation, the frame policy actions use):
x = jaw opening axis, y = forward (wrist -> fingers), z = x × y, origin between the finger
pads. On the WidowX the carriages slide along the `ee_site` frame's y and the fingers point
along its x, so R_site_ee = [y_site | x_site | -z_site]. The origin is the point between the
pads' fingertip ends, read from the model (`_site_to_ee`): the human EE point is the fingertip
midpoint (paper 3.2), which pinches a croissant at about its mid-height, and so does this
point when the fingertips just clear the table. At the pads' centre, 2.75 cm further up the
fingers, the robot held the bread 2.6 cm above the point where every human hand had held it.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import HANDS, POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH
from schemas.errors import HumanEgoError
from schemas.geometry import invert_T, make_T, matrix_to_quat_xyzw
from sim_eval.scenes import SceneLayout, build_scene_spec, object_geom_ids

if TYPE_CHECKING:
    from sim_eval.task import SimTask

ARM_JOINTS = 6
GRIPPER_MAX_M = 0.044  # carriage travel of one finger (asset joint range)
# Segmentation labels of `RobotModel.labels`: background, arms, then task objects in layout order.
SEG_BACKGROUND = 0
SEG_ARM = {"left": 1, "right": 2}
SEG_FIRST_OBJECT = 3
# R_mjcam_cv: MuJoCo cameras look along -z with y up; ours (pinhole) along +z with y down.
R_MJCAM_CV = np.diag([1.0, -1.0, -1.0])
# R_site_ee (module docstring): ee x = site y, ee y = site x, ee z = -site z.
R_SITE_EE = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def arm_assets_dir() -> Path:
    """`trossen_arm_sim/assets/`, found without importing the package (DESIGN.md 10)."""
    spec = importlib.util.find_spec("trossen_arm_sim")
    if spec is None or not spec.submodule_search_locations:
        raise HumanEgoError("trossen-arm-sim is not installed: pip install trossen-arm-sim")
    return Path(next(iter(spec.submodule_search_locations))) / "assets"


def vertical_fov_deg(horizontal_fov_deg: float, width: int, height: int) -> float:
    """The vertical field of view of a pinhole image with the given horizontal one."""
    half = math.radians(horizontal_fov_deg) / 2
    return math.degrees(2 * math.atan(math.tan(half) * height / width))


def intrinsics(horizontal_fov_deg: float, width: int, height: int) -> np.ndarray:
    """K (3, 3) of a centred square-pixel pinhole; pixel centres at integer coordinates."""
    f = (width / 2) / math.tan(math.radians(horizontal_fov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_cam (4, 4) of a pinhole camera (x right, y down, z forward) at `eye`, world z up."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    return make_T(np.stack([x, np.cross(z, x), z], axis=-1), eye)


class RobotSceneParams(BaseModel):
    """Rig geometry and contact settings (appendix G.2; DESIGN.md 10 for the contacts)."""

    # Arm bases relative to the table's front edge centre, on the table top (metres), left and
    # right, 0.3 m apart. The right arm, which serves single-arm tasks, sits between the
    # plate's and the bread's ranges (appendix D.2) so that both stay within its reach.
    arm_base_x_m: tuple[float, float] = (-0.32, 0.0)
    arm_base_y_m: float = 0.0  # at the edge: the bases stay clear of the nearest plate rim
    # Camera eye and look-at point relative to (table centre x, front edge, table top): above
    # and behind the arms like the demonstrator's head (sim_eval/demonstration.py: 0.10-0.20 m
    # behind the edge, 0.58-0.72 m above the table).
    camera_eye_m: tuple[float, float, float] = (0.0, -0.15, 0.65)
    camera_target_m: tuple[float, float, float] = (0.0, 0.30, 0.0)
    width: int = POLICY_IMAGE_WIDTH
    height: int = POLICY_IMAGE_HEIGHT
    d405_hfov_deg: float | None = None  # None: the asset camera's fovy (the D405's 87°)
    finger_friction: float = 2.0
    condim: int = 4
    impratio: float = 10.0
    gripper_force_n: float = Field(25.0, gt=0)  # the asset's 400 N crushes contacts
    timestep_s: float = 0.002
    # The left arm's home: turned outward (-x), upper arm vertical, forearm level, clear of
    # the plate and of the right arm's workspace; the right arm starts above the bread.
    left_home_q: tuple[float, ...] = (math.pi / 2, math.pi / 2, math.pi / 2, 0.0, 0.0, 0.0)
    right_home_q: tuple[float, ...] = (-math.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class ArmIndex:
    """Where one arm lives in the compiled model."""

    side: str
    qpos: np.ndarray  # (6,) qpos addresses of joint_0..joint_5
    dof: np.ndarray  # (6,) dof addresses
    actuators: np.ndarray  # (6,) position actuators
    gripper_actuator: int
    gripper_qpos: int  # the actuated carriage's qpos address
    site: int  # ee_site
    T_world_base: np.ndarray  # (4, 4), the arm's hand–eye extrinsic with T_world_cam
    q_lower: np.ndarray
    q_upper: np.ndarray
    home_q: np.ndarray
    body_ids: np.ndarray  # every body of the arm (for contacts and the segmentation)


@dataclass
class RobotModel:
    model: mujoco.MjModel
    layout: SceneLayout
    arms: dict[str, ArmIndex]
    T_site_ee: np.ndarray  # (4, 4), the same for both arms
    K: np.ndarray  # (3, 3) static camera intrinsics
    T_world_cam: np.ndarray  # (4, 4) static camera pose (pinhole convention)
    width: int
    height: int
    geom_labels: np.ndarray  # (ngeom,) segmentation label per geom
    object_geoms: dict[str, np.ndarray]  # task object -> geom ids (visual and proxy)

    def T_base_cam(self, side: str) -> np.ndarray:
        """The hand–eye extrinsic of one arm: camera frame -> arm base frame."""
        return invert_T(self.arms[side].T_world_base) @ self.T_world_cam


def _quat_wxyz(R: np.ndarray) -> list[float]:
    x, y, z, w = matrix_to_quat_xyzw(R)
    return [w, x, y, z]


def _attach_arms(spec: mujoco.MjSpec, layout: SceneLayout, params: RobotSceneParams) -> None:
    root = arm_assets_dir()
    cx = layout.table_center_xy[0]
    for side, x in zip(HANDS, params.arm_base_x_m, strict=True):
        arm = mujoco.MjSpec.from_file(str(root / "wxai_follower.xml"))
        for cam in arm.cameras:  # the D405 wrist camera: horizontal 87° -> vertical
            cam.fovy = vertical_fov_deg(cam.fovy, params.width, params.height)
        for geom in arm.geoms:
            if geom.classname.name == "collision" or geom.group == 3:
                geom.friction = [params.finger_friction, 0.01, 0.001]
                geom.condim = params.condim
        for actuator in arm.actuators:
            if actuator.name == "left_gripper":
                actuator.forcerange = [-params.gripper_force_n, params.gripper_force_n]
        frame = spec.worldbody.add_frame(
            pos=[cx + x, params.arm_base_y_m, layout.table_height_m],
            quat=[math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)],  # base x -> world +y
        )
        frame.attach_body(arm.body("base_link"), f"{side}_", "")


def _asset_hfov_deg() -> float:
    arm = mujoco.MjSpec.from_file(str(arm_assets_dir() / "wxai_follower.xml"))
    return float(arm.cameras[0].fovy)


def _site_to_ee(model: mujoco.MjModel, data: mujoco.MjData, arm: ArmIndex) -> np.ndarray:
    """T_site_ee: origin on the jaw axis at the finger pad boxes' fingertip end (site frame;
    a pad box's long axis is its local x, along the fingers, which point along site +x)."""
    mujoco.mj_forward(model, data)
    T_world_site = make_T(data.site_xmat[arm.site].reshape(3, 3), data.site_xpos[arm.site])
    pads, half_lengths = [], []
    for g in range(model.ngeom):
        body = model.body(model.geom_bodyid[g]).name
        is_pad = model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX and model.geom_size[g, 0] > 0.02
        if body.startswith(f"{arm.side}_carriage") and is_pad:
            pads.append(data.geom_xpos[g])
            half_lengths.append(model.geom_size[g, 0])
    centre_site = invert_T(T_world_site) @ np.append(np.mean(pads, axis=0), 1.0)
    return make_T(R_SITE_EE, np.array([centre_site[0] + np.mean(half_lengths), 0.0, 0.0]))


def _arm_index(model: mujoco.MjModel, side: str, home_q: tuple[float, ...]) -> ArmIndex:
    joints = [model.joint(f"{side}_joint_{i}") for i in range(ARM_JOINTS)]
    base = model.body(f"{side}_base_link")
    T_world_base = make_T(
        np.array(_quat_matrix(model.body_quat[base.id])), model.body_pos[base.id].copy()
    )
    bodies = [b for b in range(model.nbody) if model.body(b).name.startswith(f"{side}_")]
    return ArmIndex(
        side=side,
        qpos=np.array([j.qposadr[0] for j in joints]),
        dof=np.array([j.dofadr[0] for j in joints]),
        actuators=np.array([model.actuator(f"{side}_joint_{i}").id for i in range(ARM_JOINTS)]),
        gripper_actuator=model.actuator(f"{side}_left_gripper").id,
        gripper_qpos=model.joint(f"{side}_left_carriage_joint").qposadr[0],
        site=model.site(f"{side}_ee_site").id,
        T_world_base=T_world_base,
        q_lower=np.array([j.range[0] for j in joints]),
        q_upper=np.array([j.range[1] for j in joints]),
        home_q=np.array(home_q, dtype=np.float64),
        body_ids=np.array(bodies),
    )


def _quat_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q_wxyz, dtype=np.float64))
    return R.reshape(3, 3)


def build_robot_model(
    task: SimTask, layout: SceneLayout, params: RobotSceneParams | None = None
) -> RobotModel:
    """Compile the task scene with both arms, the static camera and grasp-holding contacts."""
    p = params or RobotSceneParams()
    spec = build_scene_spec(layout, task.add_objects, offscreen_size=max(p.width, p.height, 64))
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = p.impratio
    spec.option.timestep = p.timestep_s
    task.add_grasp_proxies(spec, layout)
    _attach_arms(spec, layout, p)

    hfov = p.d405_hfov_deg or _asset_hfov_deg()
    cx, top = layout.table_center_xy[0], layout.table_height_m
    offset = np.asarray(layout.condition.camera_offset_m)
    eye = np.array([cx, 0.0, top]) + np.asarray(p.camera_eye_m) + offset
    T_world_cam = look_at(eye, np.array([cx, 0.0, top]) + np.asarray(p.camera_target_m))
    spec.worldbody.add_camera(
        name="static",
        pos=T_world_cam[:3, 3],
        quat=_quat_wxyz(T_world_cam[:3, :3] @ R_MJCAM_CV),
        fovy=vertical_fov_deg(hfov, p.width, p.height),
    )
    model = spec.compile()

    arms = {
        side: _arm_index(model, side, q)
        for side, q in (("left", p.left_home_q), ("right", p.right_home_q))
    }
    names = [o.name for o in layout.objects]
    object_geoms = object_geom_ids(model, names)
    labels = np.full(model.ngeom, SEG_BACKGROUND, dtype=np.uint8)
    for side, arm in arms.items():
        labels[np.isin(model.geom_bodyid, arm.body_ids)] = SEG_ARM[side]
    for i, name in enumerate(names):
        labels[object_geoms[name]] = SEG_FIRST_OBJECT + i
    data = mujoco.MjData(model)
    T_site_ee = _site_to_ee(model, data, arms["right"])
    return RobotModel(
        model=model,
        layout=layout,
        arms=arms,
        T_site_ee=T_site_ee,
        K=intrinsics(hfov, p.width, p.height),
        T_world_cam=T_world_cam,
        width=p.width,
        height=p.height,
        geom_labels=labels,
        object_geoms=object_geoms,
    )
