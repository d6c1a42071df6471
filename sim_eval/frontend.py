"""The robot-side frontend (paper section 3.5, appendix G.1): camera frames + forward kinematics
-> the policy's two inputs, the embodiment-agnostic image and the ICT tokens, in REF = the
static camera frame.

Once per episode (`RobotFrontend.start`): detect and segment each task object through the
perception protocols (`tasks.perception`), and lift it by depth back-projection (the training
frontend's triangulation replaced): their principal axes (`PrincipalAxesOrientation`,
gravity-aligned) are the orientation, the centre of their extent along those axes the position
(or the keypoints' centroid: `FrontendParams.object_position`), and contour keypoints
(`tasks.objects.contour_keypoints`, as the sweep samples them) lifted the same way are the
keypoints drawn. In simulation the detector and segmenter are
`OracleSegmentationDetector`, an ORACLE that reads the simulator's segmentation render instead
of looking at pixels; a neural backend (Grounding DINO + SAM2) fits the same protocols.

Every cycle (`RobotFrontend.step`): mask the robot arm (the segmentation render of the arm
geoms, dilated), inpaint it (`tasks.perception.inpaint`, a background plate from the first
frame), draw the virtual gripper and the object keypoints (`tasks.render.render_observation`,
the renderer of the training images), and build the tokens with `tasks.tokens.build_tokens`
from FK, the gripper state and the latched object poses (`tasks.latching.Latch`, the one
latching rule, with the end effector in place of the hand), the active anchor first
(`tasks.anchor.ActiveAnchor`, the one anchor rule).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import HANDS, LEFT, NUM_TRACE_KEYPOINTS, RIGHT
from schemas.errors import StageError
from schemas.geometry import invert_T, make_T, transform_points
from schemas.task_specs import AppearanceHint, TaskSpec
from tasks.anchor import ActiveAnchor, AnchorParams
from tasks.latching import Latch, LatchParams
from tasks.objects import contour_keypoints
from tasks.perception import Detection, Detector, OrientationEstimator, Segmenter
from tasks.perception.inpaint import (
    BackgroundPlate,
    CameraView,
    InpaintParams,
    horizontal_plane,
    make_inpainter,
)
from tasks.perception.orientation import PrincipalAxesOrientation
from tasks.render import render_observation
from tasks.tokens import build_tokens, project_keypoints_2d
from tasks.visual import VisualParams


class OracleSegmentationDetector:
    """ORACLE detector and segmenter: reads the simulator's segmentation labels, not pixels.

    Implements `tasks.perception.Detector` and `Segmenter`; allowed in simulation only, and
    named so that no result obtained with it passes for real perception.
    """

    def __init__(self, labels: np.ndarray, label_of_prompt: dict[str, int]) -> None:
        self.labels = labels  # (H, W) uint8 segmentation of the frame being perceived
        self.label_of_prompt = label_of_prompt

    def detect(self, image: np.ndarray, prompt: str, hint: AppearanceHint) -> list[Detection]:
        mask = self.labels == self.label_of_prompt[prompt]
        if not mask.any():
            return []
        rows, cols = np.nonzero(mask)
        return [Detection((cols.min(), rows.min(), cols.max() + 1, rows.max() + 1), 1.0)]

    def segment(self, image: np.ndarray, box_xyxy: tuple[float, float, float, float]) -> np.ndarray:
        x0, y0, x1, y1 = (round(v) for v in box_xyxy)
        inside = np.zeros(self.labels.shape, dtype=bool)
        inside[max(y0, 0) : y1, max(x0, 0) : x1] = True
        objects = np.array(sorted(self.label_of_prompt.values()))
        counts = [np.count_nonzero(inside & (self.labels == label)) for label in objects]
        if max(counts, default=0) == 0:
            return np.zeros(self.labels.shape, dtype=bool)
        return inside & (self.labels == objects[int(np.argmax(counts))])  # the box's object


ObjectPosition = Literal["keypoint_centroid", "extent_centre"]


class FrontendParams(BaseModel):
    num_keypoints: int = Field(32, ge=4)  # as the objects stage samples contours
    # Where a lifted object's position is. `extent_centre`, the default: the centre of all
    # visible points' extent along the principal axes, nearest the truth. `keypoint_centroid`:
    # the centroid of the contour keypoints lifted by depth, the training frontend's estimator
    # (eq. p_obj, appendix E.1) with triangulation replaced by depth back-projection, as
    # section 3.5 reads. On the croissant the human pipeline's estimate lay 0.6 cm towards the
    # camera across the bread and 0.5 cm low (45 synthetic recordings); on the robot (16
    # seeds) the keypoint centroid lay 0.9 cm towards it and 0.1 cm high, the extent centre
    # 0.3 cm and 0.4 cm. Neither matches better on both axes, and neither served clearly better
    # on the robot (docs/results.md, "Object position on the robot").
    object_position: ObjectPosition = "extent_centre"
    arm_dilation_px: int = Field(2, ge=0)
    # The training images' look (tasks/visual.py): the same renderer and inpainting settings.
    visual: VisualParams = Field(default_factory=VisualParams)
    # The robot's gripper closes where the controller's close gate lets it, at rest or at the
    # plan's close pose (sim_eval/controller.py), so its close is the grasp and the part is
    # attached at the onset: any step passes the rest rule, which is for human hands that read
    # as closed while still reaching (tasks/latching.py). With the rest rule on the robot, the
    # 45-episode main-job policy dropped the croissant on seed 3 of 0-4 (docs/results.md).
    latch: LatchParams = Field(default_factory=lambda: LatchParams(rest_step_m=1.0))
    anchor: AnchorParams = Field(default_factory=AnchorParams)


@dataclass(frozen=True)
class LiftedObject:
    T_cam_obj: np.ndarray  # (4, 4) in REF
    keypoints_obj: np.ndarray  # (P, 3) in the object frame
    mask: np.ndarray  # (H, W) bool, the first frame's segmentation


@dataclass(frozen=True)
class FrontendOutput:
    """The policy inputs of one cycle (`tasks.policy.inference.Observation`'s fields) and what
    made them, for logs and videos."""

    image: np.ndarray  # (H, W, 3) uint8 policy image
    ict: np.ndarray  # (MAX_ENTITIES, 29) float32
    ict_mask: np.ndarray  # (MAX_ENTITIES,)
    anchor_uv: np.ndarray | None  # (2,) normalised, None when the anchor is not in view
    arm_mask: np.ndarray  # (H, W) bool
    T_ref_objects: np.ndarray  # (M, 4, 4) latched object poses in REF


def backproject(mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(P, 3) camera-frame points of the mask's pixels with a finite, positive depth."""
    rows, cols = np.nonzero(mask & np.isfinite(depth_m) & (depth_m > 0))
    z = depth_m[rows, cols]
    x = (cols - K[0, 2]) * z / K[0, 0]
    y = (rows - K[1, 2]) * z / K[1, 1]
    return np.column_stack([x, y, z])


def lift_object(
    image: np.ndarray,
    mask: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    orientation: OrientationEstimator,
    num_keypoints: int,
    position: ObjectPosition = "extent_centre",
) -> LiftedObject:
    """Depth back-projection of one segmented object: principal axes, a position
    (`FrontendParams.object_position`), keypoints. The camera sees the top and the near side
    only: on the croissant (16 seeds) all points' mean lay 1.1 cm towards the camera across
    the bread and 0.7 cm high, the contour keypoints' centroid 0.9 and 0.1 cm, the centre of
    all points' extent 0.3 and 0.4 cm."""
    points_cam = backproject(mask, depth_m, K)
    if len(points_cam) < 3:
        raise StageError(f"robot frontend: {len(points_cam)} depth points on the object mask")
    points_world = transform_points(T_world_cam, points_cam)
    R_world_obj = orientation.estimate(
        points_world, image=image, mask=mask, K=K, T_world_cam=T_world_cam
    )
    uv = np.round(contour_keypoints(mask, num_keypoints)).astype(int)
    uv[:, 0] = np.clip(uv[:, 0], 0, mask.shape[1] - 1)
    uv[:, 1] = np.clip(uv[:, 1], 0, mask.shape[0] - 1)
    keypoint_mask = np.zeros_like(mask)
    keypoint_mask[uv[:, 1], uv[:, 0]] = True
    keypoints_cam = backproject(keypoint_mask & mask, depth_m, K)
    # The extent centre when it is chosen, and when no contour keypoint has a depth.
    if position == "keypoint_centroid" and len(keypoints_cam):
        centre = transform_points(T_world_cam, keypoints_cam).mean(axis=0)
    else:
        local = points_world @ R_world_obj
        centre = R_world_obj @ ((local.min(axis=0) + local.max(axis=0)) / 2)
    T_cam_obj = invert_T(T_world_cam) @ make_T(R_world_obj, centre)
    keypoints_obj = transform_points(invert_T(T_cam_obj), keypoints_cam)
    return LiftedObject(T_cam_obj, keypoints_obj, mask)


class RobotFrontend:
    """Per-episode state: the lifted objects, the latch and the background plate."""

    def __init__(
        self,
        task_spec: TaskSpec,
        K: np.ndarray,
        T_world_cam: np.ndarray,
        params: FrontendParams | None = None,
        orientation: OrientationEstimator | None = None,
    ) -> None:
        self.task_spec, self.K, self.T_world_cam = task_spec, K, T_world_cam
        self.params = params or FrontendParams()
        self.orientation = orientation or PrincipalAxesOrientation()
        self.arm_valid = np.array([hand in task_spec.arms for hand in HANDS])

    def start(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        arm_mask: np.ndarray,
        detector: Detector,
        segmenter: Segmenter,
    ) -> list[LiftedObject]:
        """Once per episode: find, segment and lift every task object; set up latching and
        the background plate (the first frame without the arm and the movable objects)."""
        self.objects = []
        for spec in self.task_spec.objects:
            detections = detector.detect(rgb, spec.prompt, spec.appearance)
            if not detections:
                raise StageError(f"robot frontend: {spec.name!r} ({spec.prompt!r}) not detected")
            mask = segmenter.segment(rgb, detections[0].box_xyxy)
            lifted = lift_object(
                rgb, mask, depth_m, self.K, self.T_world_cam, self.orientation,
                self.params.num_keypoints, self.params.object_position,
            )  # fmt: skip
            self.objects.append(lifted)
        T_ref_objects = np.stack([o.T_cam_obj for o in self.objects])
        up = self.T_world_cam[2, :3]  # world z in the camera frame (REF)
        spec = self.task_spec
        self.latch = Latch(
            T_ref_objects, self.params.latch, spec.pushed_indices, up, spec.hinged_indices,
            spec.slid_indices,
        )  # fmt: skip
        self.active_anchor = ActiveAnchor(self.task_spec, self.params.anchor)
        self.T_ref_objects = T_ref_objects
        movable = np.logical_or.reduce([o.mask for o in self.objects]) | arm_mask
        movable = cv2.dilate(movable.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        view = CameraView(self.K, self.T_world_cam)
        points_world = np.concatenate(
            [
                transform_points(self.T_world_cam, backproject(o.mask, depth_m, self.K))
                for o in self.objects
            ]
        )
        inpaint: InpaintParams = self.params.visual.inpaint
        self.inpainter = make_inpainter(
            inpaint, [BackgroundPlate(rgb.copy(), ~movable, view)], horizontal_plane(points_world)
        )
        self.view = view
        return self.objects

    def arm_mask(self, segmentation: np.ndarray, arm_labels: tuple[int, ...]) -> np.ndarray:
        """(H, W) bool: the robot arms' pixels in the segmentation render, dilated."""
        mask = np.isin(segmentation, arm_labels).astype(np.uint8)
        d = self.params.arm_dilation_px
        if d:
            mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * d + 1,) * 2))
        return mask.astype(bool)

    def step(
        self,
        rgb: np.ndarray,
        arm_mask: np.ndarray,
        T_cam_ee: np.ndarray,
        gripper_opening: np.ndarray,
        gripper_closed: np.ndarray,
    ) -> FrontendOutput:
        """One cycle's policy inputs from the frame, the arm mask and FK (2, 4, 4) in REF."""
        valid = self.arm_valid
        closed = np.asarray(gripper_closed, dtype=bool) & valid
        T_ref_objects = self.latch.update(T_cam_ee, closed, valid)
        self.T_ref_objects = T_ref_objects
        anchor = self.active_anchor.update(T_ref_objects, self.latch.holder)
        ict, ict_mask = build_tokens(
            T_cam_ee[None],
            valid[None],
            closed[None],
            T_ref_objects[None],
            np.ones((1, len(self.objects)), dtype=bool),
            anchor,
        )
        keypoints_cam = [
            transform_points(T, o.keypoints_obj)
            for T, o in zip(T_ref_objects, self.objects, strict=True)
        ]
        inpainted = self.inpainter.inpaint(rgb, arm_mask, self.view)
        image = render_observation(
            inpainted, T_cam_ee, valid, gripper_opening, closed, keypoints_cam, self.K,
            self.params.visual.render,
        )  # fmt: skip
        points = np.zeros((1, NUM_TRACE_KEYPOINTS, 3))
        points[0, 0], points[0, 1] = T_cam_ee[LEFT, :3, 3], T_cam_ee[RIGHT, :3, 3]
        points[0, 2] = T_ref_objects[anchor, :3, 3]
        height, width = rgb.shape[:2]
        trace_valid = np.array([[valid[LEFT], valid[RIGHT], True]])
        uv, uv_mask = project_keypoints_2d(
            points, trace_valid, self.K, width, height, np.eye(4)[None]
        )
        anchor_uv = uv[0, 4:6] if uv_mask[0, 2] else None
        return FrontendOutput(image, ict[0], ict_mask[0], anchor_uv, arm_mask, T_ref_objects)
