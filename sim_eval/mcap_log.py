"""MCAP logs of simulated rollouts (DESIGN.md 5) that Foxglove shows as camera, frames and poses.

JSON-encoded channels, each with its schema's JSON Schema as the schema data (sim_eval/
mcap_schemas.py). REF on the robot is the static camera: frame `camera`, pinhole x right, y down,
z forward, as Foxglove's camera frames are. Per cycle unless said:
- `/camera/rgb` (foxglove.CompressedImage): JPEG frames every `camera_every` cycles, with
  `/camera/calibration` (foxglove.CameraCalibration) beside each, so the 3D panel can place them;
- `/tf` (foxglove.FrameTransforms): world -> camera, camera -> `{left,right}_base` (the hand–eye
  extrinsics) and camera -> `{left,right}_ee` (forward kinematics of the measured joints);
- `/ee_targets` (foxglove.PosesInFrame): the controller's EE targets in REF, left arm first;
- `/ground_truth/objects/<name>` (foxglove.PoseInFrame): what the policy does not see, each
  object's true pose in REF;
- `/ground_truth/ik_error` (humanego.IKResidual): the IK's position residual per arm;
- `/joint_states` (humanego.JointStates), `/controller` (humanego.ControllerFlags: closed and
  caged per arm), `/actions` (humanego.Action: the executed chunk step);
- `/ground_truth/joints` (humanego.ArticulatedJoints): the articulated parts' joint positions
  (sim_eval/articulation.py), only in a scene that has any;
- `/outcome` (humanego.Outcome): the trial's verdict, once, and `/outcome/details`
  (humanego.OutcomeDetails) beside it when the check measured any (`Outcome.details`).
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from schemas.constants import HANDS
from schemas.geometry import invert_T, matrix_to_quat_xyzw
from sim_eval.mcap_schemas import SCHEMAS

if TYPE_CHECKING:
    from sim_eval.robot import RobotModel
    from sim_eval.success import Outcome

WORLD, REF = "world", "camera"
OBJECTS = "/ground_truth/objects/"  # + object name: one pose channel per object
TOPICS = {
    "/camera/rgb": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransforms",
    "/ee_targets": "foxglove.PosesInFrame",
    OBJECTS: "foxglove.PoseInFrame",
    "/ground_truth/ik_error": "humanego.IKResidual",
    "/joint_states": "humanego.JointStates",
    "/controller": "humanego.ControllerFlags",
    "/actions": "humanego.Action",
    "/ground_truth/joints": "humanego.ArticulatedJoints",
    "/outcome": "humanego.Outcome",
    "/outcome/details": "humanego.OutcomeDetails",
}


class RolloutLog:
    """Write one trial's MCAP file; use as a context manager."""

    def __init__(
        self, path: Path, robot: RobotModel, camera_every: int = 5, jpeg_quality: int = 80
    ) -> None:
        self.path = Path(path)
        self.camera_every = camera_every
        self.jpeg_quality = jpeg_quality
        self._K = robot.K
        # The rig is static within a trial; sent every cycle all the same, so that a viewer that
        # opens the file at any time has the whole tree.
        self._rig = [(WORLD, REF, robot.T_world_cam)] + [
            (REF, f"{side}_base", invert_T(robot.T_base_cam(side))) for side in HANDS
        ]
        self._cycle = 0

    def __enter__(self) -> RolloutLog:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="humanego")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        return self

    def __exit__(self, *exc: object) -> None:
        self._writer.finish()
        self._file.close()

    def write(self, topic: str, time_s: float, message: dict[str, Any]) -> None:
        t_ns = round(time_s * 1e9)
        data = json.dumps(message, default=_to_list).encode()
        self._writer.add_message(self._channel(topic), log_time=t_ns, data=data, publish_time=t_ns)

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            name = TOPICS[OBJECTS if topic.startswith(OBJECTS) else topic]
            if name not in self._schemas:
                data = json.dumps(SCHEMAS[name]).encode()
                self._schemas[name] = self._writer.register_schema(name, "jsonschema", data)
            self._channels[topic] = self._writer.register_channel(
                topic, "json", self._schemas[name]
            )
        return self._channels[topic]

    def cycle(
        self,
        time_s: float,
        q: np.ndarray,
        gripper_opening: np.ndarray,
        T_ref_ee_target: np.ndarray,
        closed: np.ndarray,
        caged: np.ndarray,
        action: np.ndarray,
        rgb: np.ndarray,
        truth: dict[str, Any],
    ) -> None:
        """Log one control cycle (camera frames only every `camera_every` cycles). `truth`
        (RobotEnv.ground_truth) holds `T_ref_objects` {name: (4, 4)}, the forward-kinematics
        `T_ref_ee` (2, 4, 4) and `ik_error_m` (2,)."""
        stamp = _stamp(time_s)
        self.write("/joint_states", time_s, {"q": q, "gripper_opening": gripper_opening})
        self.write("/controller", time_s, {"closed": closed, "caged": caged})
        self.write("/actions", time_s, {"action": action})
        ee = [(REF, f"{side}_ee", T) for side, T in zip(HANDS, truth["T_ref_ee"], strict=True)]
        transforms = [_transform(stamp, *frames) for frames in self._rig + ee]
        self.write("/tf", time_s, {"transforms": transforms})
        targets = [_pose(T) for T in T_ref_ee_target]
        self.write("/ee_targets", time_s, {"timestamp": stamp, "frame_id": REF, "poses": targets})
        for name, T in truth["T_ref_objects"].items():
            message = {"timestamp": stamp, "frame_id": REF, "pose": _pose(T)}
            self.write(OBJECTS + name, time_s, message)
        self.write("/ground_truth/ik_error", time_s, {"ik_error_m": truth["ik_error_m"]})
        if "joint_positions" in truth:
            joints = truth["joint_positions"]
            message = {"name": list(joints), "position": list(joints.values())}
            self.write("/ground_truth/joints", time_s, message)
        if self._cycle % self.camera_every == 0:
            self._camera(time_s, stamp, rgb)
        self._cycle += 1

    def outcome(self, time_s: float, outcome: Outcome) -> None:
        """The trial's verdict, and what the check measured of it when it measured anything."""
        verdict = {"success": outcome.success, "failure_mode": outcome.failure_mode,
                   "time_s": outcome.time_s}  # fmt: skip
        self.write("/outcome", time_s, verdict)
        if outcome.details:
            self.write("/outcome/details", time_s, {"details": outcome.details})

    def _camera(self, time_s: float, stamp: dict[str, int], rgb: np.ndarray) -> None:
        ok, jpeg = cv2.imencode(
            ".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
        )
        if not ok:
            raise ValueError(f"JPEG encoding failed for a {rgb.shape} frame")
        data = base64.b64encode(jpeg.tobytes()).decode()
        image = {"timestamp": stamp, "frame_id": REF, "data": data, "format": "jpeg"}
        self.write("/camera/rgb", time_s, image)
        P = np.concatenate([self._K, np.zeros((3, 1))], axis=1)
        calibration = {
            "timestamp": stamp,
            "frame_id": REF,
            "height": rgb.shape[0],
            "width": rgb.shape[1],
            "distortion_model": "plumb_bob",  # the renderer's ideal pinhole: all zeros
            "D": [0.0] * 5,
            "K": self._K.ravel(),
            "R": np.eye(3).ravel(),
            "P": P.ravel(),
        }
        self.write("/camera/calibration", time_s, calibration)


def _stamp(time_s: float) -> dict[str, int]:
    """Foxglove's time: whole seconds and nanoseconds."""
    sec, nsec = divmod(round(time_s * 1e9), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _xyz(v: np.ndarray) -> dict[str, float]:
    return dict(zip("xyz", map(float, v), strict=True))


def _quaternion(R: np.ndarray) -> dict[str, float]:
    return dict(zip("xyzw", map(float, matrix_to_quat_xyzw(R)), strict=True))


def _pose(T: np.ndarray) -> dict[str, Any]:
    T = np.asarray(T)
    return {"position": _xyz(T[:3, 3]), "orientation": _quaternion(T[:3, :3])}


def _transform(
    stamp: dict[str, int], parent: str, child: str, T_parent_child: np.ndarray
) -> dict[str, Any]:
    """A Foxglove FrameTransform: the child frame's pose in the parent frame."""
    return {
        "timestamp": stamp,
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _xyz(T_parent_child[:3, 3]),
        "rotation": _quaternion(T_parent_child[:3, :3]),
    }


def _to_list(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def read_log(path: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """Every message per topic as (log_time_ns, decoded JSON), with the mcap reader."""
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return out
