"""Offscreen renders of a task scene from the head-mounted Aria RGB camera, human included.

A MuJoCo camera on a mocap body renders an upright wide pinhole view (MUJOCO_GL=egl, no shadows,
reflections or multisampling); `fisheye.FisheyeWarp` turns it into the stored fisheye frame.
Three kinds of image share one scene: RGB, a segmentation (ids below) and RGB with the human
hidden (geom group 2 switched off).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

from sim_eval.fisheye import R_RGB_MJCAM, fisheye_warp
from sim_eval.human import add_hand_bodies, pose_hand_bodies
from sim_eval.scenes import SceneLayout, build_scene_spec

if TYPE_CHECKING:
    from sim_eval.task import SimTask

# Segmentation ids in ground-truth renders: background (table, floor, ...), the two humans'
# hands and arms, then the task objects in layout order.
SEG_BACKGROUND = 0
SEG_LEFT_HAND = 1
SEG_RIGHT_HAND = 2
SEG_FIRST_OBJECT = 3
# Each hand in its own geom group, so that renders skip absent hands and can hide the human.
HAND_GEOM_GROUPS = {"left": 3, "right": 2}


def segment_ids(layout: SceneLayout) -> dict[str, int]:
    """Name -> segmentation id: `left_hand`, `right_hand` and each task object."""
    ids = {"background": SEG_BACKGROUND, "left_hand": SEG_LEFT_HAND, "right_hand": SEG_RIGHT_HAND}
    ids.update({o.name: SEG_FIRST_OBJECT + i for i, o in enumerate(layout.objects)})
    return ids


class HeadCameraRenderer:
    """Renders stored-orientation fisheye frames of one layout with a posed human."""

    def __init__(
        self,
        task: SimTask,
        layout: SceneLayout,
        calibration_json: str,
        width: int,
        render_size: int,
        fovy_deg: float,
    ) -> None:
        spec = build_scene_spec(layout, task.add_objects, offscreen_size=max(render_size, 64))
        for side, group in HAND_GEOM_GROUPS.items():
            add_hand_bodies(spec, side, group=group, body=layout.body)
        head = spec.worldbody.add_body(name="head", mocap=True)
        head.add_camera(name="rgb", fovy=fovy_deg)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.layout = layout
        self.warp = fisheye_warp(calibration_json, width, render_size, fovy_deg)
        self.renderer = mujoco.Renderer(self.model, render_size, render_size)
        self._head = self.model.body("head").mocapid[0]
        self._free_qpos = {
            o.name: self.model.joint(f"{o.name}_joint").qposadr[0]
            for o in layout.objects
            if o.name not in layout.articulated_objects
        }
        self._joint_qpos = {j.name: self.model.joint(j.name).qposadr[0] for j in layout.joints}
        self._seg_lut = self._segmentation_lut()
        self._option = mujoco.MjvOption()
        self._no_human = mujoco.MjvOption()
        for group in HAND_GEOM_GROUPS.values():
            self._no_human.geomgroup[group] = 0

    def _segmentation_lut(self) -> np.ndarray:
        """Segmentation id of every geom: hand geoms are `hand_<side>_*`, objects `<name>_*`."""
        lut = np.full(self.model.ngeom, SEG_BACKGROUND, dtype=np.uint8)
        ids = segment_ids(self.layout)
        prefixes = {f"hand_{side}_": ids[f"{side}_hand"] for side in HAND_GEOM_GROUPS}
        prefixes.update({f"{o.name}_": ids[o.name] for o in self.layout.objects})
        for g in range(self.model.ngeom):
            name = self.model.geom(g).name
            for prefix, value in prefixes.items():
                if name.startswith(prefix):
                    lut[g] = value
        return lut

    def set_state(
        self,
        T_world_rgb: np.ndarray,
        hands: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
        object_poses: dict[str, np.ndarray],
        joint_positions: dict[str, float] | None = None,
    ) -> None:
        """Pose the camera, hands (side -> landmarks, elbow, shoulder; absent = hidden), objects
        (those on a joint by its position, sim_eval/articulation.py)."""
        R = T_world_rgb[:3, :3] @ R_RGB_MJCAM
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R.ravel())
        self.data.mocap_pos[self._head] = T_world_rgb[:3, 3]
        self.data.mocap_quat[self._head] = quat
        for side, group in HAND_GEOM_GROUPS.items():
            lm, elbow, shoulder = hands.get(side, (np.full((21, 3), np.nan), None, None))
            present = bool(np.isfinite(lm).all())
            self._option.geomgroup[group] = present
            if present:
                pose_hand_bodies(self.model, self.data, side, lm, elbow, shoulder)
        for name, q in (joint_positions or {}).items():
            self.data.qpos[self._joint_qpos[name]] = q
        for name, T in object_poses.items():
            if name not in self._free_qpos:
                continue  # posed by its joint
            adr = self._free_qpos[name]
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3]).ravel())
            self.data.qpos[adr : adr + 3] = T[:3, 3]
            self.data.qpos[adr + 3 : adr + 7] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def render_rgb(self, human: bool = True) -> np.ndarray:
        """(H, W, 3) uint8 stored fisheye RGB of the current state."""
        option = self._option if human else self._no_human
        self.renderer.update_scene(self.data, camera="rgb", scene_option=option)
        return self.warp(self.renderer.render())

    def render_segmentation(self) -> np.ndarray:
        """(H, W) uint8 segmentation ids (see `segment_ids`) of the current state."""
        self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(self.data, camera="rgb", scene_option=self._option)
            seg = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        geom = seg[..., 0].astype(np.int64)
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        valid = is_geom & (geom >= 0) & (geom < len(self._seg_lut))
        labels = np.where(valid, self._seg_lut[np.clip(geom, 0, len(self._seg_lut) - 1)], 0)
        return self.warp(labels.astype(np.uint8), nearest=True)

    def close(self) -> None:
        self.renderer.close()
