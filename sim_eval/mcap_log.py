"""MCAP logs of simulated rollouts (DESIGN.md 5), in the format robotics tools (Foxglove) read.

JSON-encoded channels with a JSON schema each:
- `/joint_states`: time, arm joint positions (2, 6), gripper openings (2,), every cycle;
- `/ee_targets`: the controller's per-arm EE targets in REF (2, 4, 4), closed flags, caged flags;
- `/actions`: the plan's executed chunk waypoint per arm (position, 6D rotation, grasp);
- `/ground_truth`: what the policy does not see, every cycle: the true object poses and the
  forward-kinematics EE poses in REF, and the IK's position residual per arm (a target the
  arm cannot reach shows here, not as a policy error);
- `/camera/rgb`: JPEG frames (base64) at a low rate (`camera_every` cycles);
- `/outcome`: the trial's verdict, once.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

TOPICS = ("/joint_states", "/ee_targets", "/actions", "/ground_truth", "/camera/rgb", "/outcome")


def _schema(topic: str) -> dict[str, Any]:
    return {"type": "object", "title": topic.strip("/").replace("/", "_")}


class RolloutLog:
    """Write one trial's MCAP file; use as a context manager."""

    def __init__(self, path: Path, camera_every: int = 5, jpeg_quality: int = 80) -> None:
        self.path = Path(path)
        self.camera_every = camera_every
        self.jpeg_quality = jpeg_quality
        self._cycle = 0

    def __enter__(self) -> RolloutLog:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="humanego")
        self._channels = {}
        for topic in TOPICS:
            schema = self._writer.register_schema(
                name=topic, encoding="jsonschema", data=json.dumps(_schema(topic)).encode()
            )
            self._channels[topic] = self._writer.register_channel(topic, "json", schema)
        return self

    def __exit__(self, *exc: object) -> None:
        self._writer.finish()
        self._file.close()

    def write(self, topic: str, time_s: float, message: dict[str, Any]) -> None:
        t_ns = round(time_s * 1e9)
        data = json.dumps(message, default=_to_list).encode()
        self._writer.add_message(self._channels[topic], log_time=t_ns, data=data, publish_time=t_ns)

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
        """Log one control cycle (camera frames only every `camera_every` cycles); `truth` is
        the `/ground_truth` message."""
        self.write("/joint_states", time_s, {"q": q, "gripper_opening": gripper_opening})
        self.write(
            "/ee_targets", time_s, {"T_ref_ee": T_ref_ee_target, "closed": closed, "caged": caged}
        )
        self.write("/actions", time_s, {"action": action})
        self.write("/ground_truth", time_s, truth)
        if self._cycle % self.camera_every == 0:
            ok, jpeg = cv2.imencode(
                ".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
            )
            if ok:
                self.write(
                    "/camera/rgb",
                    time_s,
                    {"format": "jpeg", "data": base64.b64encode(jpeg.tobytes()).decode()},
                )
        self._cycle += 1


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
