"""JSON schemas of the evaluation MCAP channels (sim_eval/mcap_log.py), keyed by schema name.

Foxglove's well-known schemas (camera, frames, poses) are the published files, vendored unchanged
in `sim_eval/assets/foxglove_schemas/` (provenance in its NOTICE.md): Foxglove recognises a
channel by that exact name and shape. What Foxglove has no schema for gets a typed one of ours,
named `humanego.*`. Per-arm arrays are left arm first (schemas/constants.py HANDS).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

FOXGLOVE_DIR = Path(__file__).parent / "assets" / "foxglove_schemas"
FOXGLOVE = (
    "CompressedImage",
    "CameraCalibration",
    "FrameTransforms",
    "PoseInFrame",
    "PosesInFrame",
)

_NUMBER = {"type": "number"}
_BOOLEAN = {"type": "boolean"}


def _per_arm(items: dict[str, Any], description: str) -> dict[str, Any]:
    return {
        "type": "array",
        "items": items,
        "minItems": 2,
        "maxItems": 2,
        "description": description,
    }


def _floats(n: int) -> dict[str, Any]:
    return {"type": "array", "items": _NUMBER, "minItems": n, "maxItems": n}


def _ours(name: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {
        "title": name,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }


_OURS = (
    _ours(
        "humanego.JointStates",
        "The arms' measured joint state, every control cycle",
        {
            "q": _per_arm(_floats(6), "Arm joint positions (6), radians"),
            "gripper_opening": _per_arm(_NUMBER, "Gripper opening: 0 closed, 1 fully open"),
        },
    ),
    _ours(
        "humanego.ControllerFlags",
        "The chunk controller's per-arm flags for this cycle's targets",
        {
            "closed": _per_arm(_BOOLEAN, "Gripper commanded closed"),
            "caged": _per_arm(_BOOLEAN, "The safety cage shortened the step to the target"),
        },
    ),
    _ours(
        "humanego.Action",
        "The plan's chunk step the controller executes this cycle",
        {"action": _per_arm(_floats(10), "Position (3) and 6D rotation (6) in REF, grasp (1)")},
    ),
    _ours(
        "humanego.IKResidual",
        "How far the IK solution misses each arm's target: a target the arm cannot reach shows"
        " here, not as a policy error",
        {"ik_error_m": _per_arm(_NUMBER, "Position residual, metres")},
    ),
    _ours(
        "humanego.ArticulatedJoints",
        "What the policy does not see: each articulated part's joint position, every control"
        " cycle (a scene with articulated parts only)",
        {
            "name": {"type": "array", "items": {"type": "string"}, "description": "Joint names"},
            "position": {
                "type": "array",
                "items": _NUMBER,
                "description": "Joint positions in name order: radians (hinge), metres (slide)",
            },
        },
    ),
    _ours(
        "humanego.Outcome",
        "The trial's verdict, once at its end",
        {
            "success": _BOOLEAN,
            "failure_mode": {"type": ["string", "null"], "description": "Null on success"},
            "time_s": {"type": "number", "description": "Simulated time of the verdict"},
        },
    ),
    _ours(
        "humanego.OutcomeDetails",
        "What the success check measured of the verdict (e.g. the revolutions reached)",
        {"details": {"type": "object", "additionalProperties": _NUMBER}},
    ),
)


def _foxglove(name: str) -> dict[str, Any]:
    return json.loads((FOXGLOVE_DIR / f"{name}.json").read_text())


SCHEMAS: dict[str, dict[str, Any]] = {
    schema["title"]: schema for schema in (*map(_foxglove, FOXGLOVE), *_OURS)
}
